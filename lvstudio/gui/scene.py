"""Engine arrays as pyvista datasets, for drawing (no Qt; no field is computed here).

Building geometry to draw -- a triangle list, the background grid's image, a subset of cells,
arrows at sampled grid points -- is the viewer's job; everything drawn comes from a file the
user opened or from an event a worker streamed.
"""

from __future__ import annotations

import numpy as np
import pyvista as pv

from lvstudio.engine.tetmesh import all_faces, single_faces

#: Colours (hex) shared by the views, chosen to stay distinct for colour-blind readers.
COLOURS = {
    "context": "#c9c3b8",
    "selection": "#e0452f",
    "cap": "#2fb3c6",
    "target": "#e8e2d6",
    "template": "#f0a43a",
    "background_bottom": "#1b1f27",
    "background_top": "#3a4252",
}
#: Arrows drawn along each axis of the field view's plane at most.
GLYPHS_PER_AXIS = 28


def triangles(points: np.ndarray, faces: np.ndarray) -> pv.PolyData:
    """A triangle surface, ``points (n, 3)``, ``faces (k, 3)``."""
    return pv.PolyData.from_regular_faces(np.asarray(points, float), np.asarray(faces))


#: Cells per axis of the vertex-clustering grid of :func:`coarse_copy`.
CLUSTER_DIVISIONS = 32


def coarse_copy(poly: pv.PolyData, max_faces: int) -> pv.PolyData:
    """A coarse look-alike of ``poly`` for drawing (itself if it has at most ``max_faces``).

    Vertex clustering on a 32^3 grid over the bounds (``vtkQuadricClustering``): ~10-15k
    triangles in ~40 ms for 143k, where quadric decimation takes a second. Only for context
    drawn translucent; picking and the selection use the real surface.
    """
    if poly.n_cells <= max_faces:
        return poly
    from vtkmodules.vtkFiltersCore import vtkQuadricClustering

    q = vtkQuadricClustering()
    q.SetInputData(poly)
    q.AutoAdjustNumberOfDivisionsOff()
    q.SetNumberOfDivisions(CLUSTER_DIVISIONS, CLUSTER_DIVISIONS, CLUSTER_DIVISIONS)
    q.Update()
    return pv.wrap(q.GetOutput())


def face_mask(face_source: np.ndarray, n_source: int, file_faces: np.ndarray) -> np.ndarray:
    """(k,) bool: the triangles whose file face is in ``file_faces`` (sorted, in range)."""
    chosen = np.zeros(n_source, dtype=bool)
    chosen[file_faces] = True
    return chosen[face_source]


def set_triangles(poly: pv.PolyData, faces: np.ndarray) -> None:
    """Replace the triangles of ``poly`` in place (its points stay)."""
    poly.faces = np.column_stack([np.full(len(faces), 3), faces]).ravel()


def grid_image(origin, h: float, shape) -> pv.ImageData:
    """The background grid (meta of the ``background`` event) as an image of its vertices."""
    dims = tuple(int(s) + 1 for s in shape)
    return pv.ImageData(dimensions=dims, spacing=(h, h, h), origin=tuple(map(float, origin)))


def to_image_order(values: np.ndarray, point_shape) -> np.ndarray:
    """Background vertex values in the engine's order (z fastest) -> VTK's (x fastest).

    ``values`` is ``(n_bg,)`` or ``(n_bg, c)``; the result has the same shape.
    """
    nx, ny, nz = point_shape
    v = np.asarray(values)
    tail = v.shape[1:]
    return (
        v.reshape(nx, ny, nz, *tail).transpose(2, 1, 0, *range(3, 3 + len(tail))).reshape(v.shape)
    )


def glyph_stride(point_shape) -> int:
    """Sample every ``stride``-th grid vertex so that about :data:`GLYPHS_PER_AXIS` remain."""
    return max(1, int(np.ceil(max(point_shape) / GLYPHS_PER_AXIS)))


def sampled_vertices(origin, h: float, dims, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Every ``stride``-th vertex of an image grid: VTK point ids (x fastest) and coordinates."""
    axes = [np.arange(0, n, stride) for n in dims]
    k, j, i = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    ids = (i + dims[0] * (j + dims[1] * k)).ravel()
    pts = np.asarray(origin, float) + h * np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)
    return ids, pts


def arrows(sample: pv.DataSet, vectors: str, length: float) -> pv.PolyData:
    """Arrows at ``sample``'s points along ``vectors``, the longest ``length`` long."""
    U = np.asarray(sample.point_data[vectors])
    mag = np.linalg.norm(U, axis=1) if len(U) else np.zeros(0)
    top = float(mag.max()) if mag.size else 0.0
    if top <= 0:
        return pv.PolyData()
    sample = sample.copy(deep=False)
    sample.point_data["_scale"] = mag / top
    geom = pv.Arrow(
        tip_length=0.35, tip_radius=0.12, shaft_radius=0.04, tip_resolution=8, shaft_resolution=6
    )
    return sample.glyph(orient=vectors, scale="_scale", factor=length, geom=geom)


def boundary_faces(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The triangles of ``tets (c, 4)`` that belong to one tetrahedron only (its surface).

    Returns ``(faces (f, 3), cell (f,))``: vertex ids, and the tetrahedron of each face.
    """
    faces = all_faces(np.asarray(tets, dtype=np.int64))
    once = single_faces(faces)
    return faces[once], once // 4


def half_space_cells(points: np.ndarray, tets: np.ndarray, origin, normal) -> np.ndarray:
    """(c,) int64: the cells whose centroid lies behind the plane (a crinkle clip)."""
    c = np.asarray(points)[tets].mean(axis=1)
    side = (c - np.asarray(origin, float)) @ np.asarray(normal, float)
    return np.flatnonzero(side <= 0)
