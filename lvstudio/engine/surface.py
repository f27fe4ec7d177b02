"""Triangulated surfaces: the type every reader returns and every stage consumes."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ._arrays import as_cells, as_per_cell, as_points

#: Face tag of the ventricle wall; cap ``k`` (1-based, in the order the caps were made) is ``k``.
WALL = 0


def face_cross(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(k, 3) ``(b - a) x (c - a)`` for the triangles ``faces (k, 3)`` of ``points (n, 3)``:
    twice the area-weighted normal, pointing by the right-hand rule."""
    x = np.take(points, faces, axis=0)
    return np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])


def vertex_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) unit area-weighted normals at the vertices of the triangles ``faces (k, 3)``
    (zero at vertices no triangle uses and where the normals cancel)."""
    fn = face_cross(points, faces)
    # One bincount per component over the corners in corner-major order: the same sums, in
    # the same order, as np.add.at corner by corner (with np.take above: 7.1 -> 2.7 ms on the
    # 27.6k template's 13.2k boundary facets; the optimiser asks for them every sweep).
    corners, weights = faces.T.ravel(), np.tile(fn, (3, 1))
    vn = np.zeros((len(points), 3))
    for c in range(3):
        vn[:, c] = np.bincount(corners, weights[:, c], minlength=len(points))
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, norm, out=np.zeros_like(vn), where=norm > 0)


@dataclass(frozen=True, eq=False)
class Surface:
    """A triangle surface with optional per-face tags and labels.

    Attributes
    ----------
    points : (n, 3) float64
        Vertex coordinates, in the file's units (millimetres for patient data).
    faces : (k, 3) int64
        Vertex indices of each triangle, counter-clockwise seen from outside when the surface is
        closed and oriented.
    face_source : (k,) int64
        For each triangle, the index of the file's face it came from (polygons with more than
        three vertices are split into several triangles that share one source face); equal to
        ``arange(k)`` when every file face was a triangle.
    labels : (k,) int32 or None
        Part labels read from the file (e.g. VTP cell data), if it had any.
    face_tags : (k,) int32 or None
        Boundary tags of a capped target: :data:`WALL` for the wall, ``k`` for cap ``k``.
    path : str or None
        The file the surface was read from, for messages and reports.
    """

    points: np.ndarray
    faces: np.ndarray
    face_source: np.ndarray = field(default=None)  # type: ignore[assignment]
    labels: np.ndarray | None = None
    face_tags: np.ndarray | None = None
    path: str | None = None

    def __post_init__(self):
        pts = as_points(self.points)
        object.__setattr__(self, "points", pts)
        faces = as_cells(self.faces, len(pts), 3, "faces")
        object.__setattr__(self, "faces", faces)
        k = len(faces)
        src = np.arange(k, dtype=np.int64) if self.face_source is None else self.face_source
        object.__setattr__(self, "face_source", as_per_cell(src, k, np.int64, "face_source"))
        object.__setattr__(self, "labels", as_per_cell(self.labels, k, np.int32, "labels"))
        object.__setattr__(self, "face_tags", as_per_cell(self.face_tags, k, np.int32, "face_tags"))

    replace = replace

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def n_source_faces(self) -> int:
        """Number of faces in the file (before polygons were split into triangles)."""
        return int(self.face_source.max()) + 1 if self.n_faces else 0

    @property
    def triangles(self) -> np.ndarray:
        """(k, 3, 3) float64: the corner coordinates of every triangle."""
        return self.points[self.faces]

    @property
    def face_cross(self) -> np.ndarray:
        """(k, 3) float64: (b - a) x (c - a) per triangle, twice the area-weighted normal."""
        return face_cross(self.points, self.faces)

    @property
    def face_areas(self) -> np.ndarray:
        """(k,) float64: triangle areas, in squared file units."""
        return 0.5 * np.linalg.norm(self.face_cross, axis=1)

    @property
    def face_normals(self) -> np.ndarray:
        """(k, 3) float64: unit normals (zero for degenerate triangles)."""
        c = self.face_cross
        n = np.linalg.norm(c, axis=1, keepdims=True)
        return np.divide(c, n, out=np.zeros_like(c), where=n > 0)

    @property
    def area(self) -> float:
        return float(self.face_areas.sum())

    @property
    def signed_volume(self) -> float:
        """Enclosed volume by the divergence theorem, in cubic file units.

        Positive for a closed surface with outward normals; meaningless for an open one.
        Computed relative to the centroid of the points so that round-off does not grow with the
        distance of the model from the origin.
        """
        t = self.triangles - self.points.mean(axis=0)
        return float(np.einsum("ij,ij->", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64: min and max corner of the bounding box."""
        return np.stack([self.points.min(axis=0), self.points.max(axis=0)])

    @property
    def diagonal(self) -> float:
        """Length of the bounding-box diagonal, the scale of relative tolerances."""
        return float(np.linalg.norm(np.ptp(self.points, axis=0))) if self.n_points else 0.0


def barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(q, 3) barycentric coordinates of points ``p (q, 3)`` in triangles ``tri (q, 3, 3)``
    (least squares in the triangle's plane; clamped to the triangle and renormalised)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(den > 0, (d11 * d20 - d01 * d21) / den, 1 / 3)
        w = np.where(den > 0, (d00 * d21 - d01 * d20) / den, 1 / 3)
    bary = np.clip(np.stack([1 - v - w, v, w], axis=1), 0.0, 1.0)
    return bary / bary.sum(axis=1, keepdims=True)
