"""A cardiac cycle with one connectivity: frames after the first follow a reference fit.

Model-based segmentations (and the synthetic phantom) give every frame the *same* surface
connectivity, so the surface says where each point goes: a boundary vertex of the reference
fit keeps its barycentric position on the same target triangle in frame ``k``, and only the
interior has to follow (a quality-weighted extension from the reference mesh, in increments,
then the same quality optimisation as every fit). The reference is frame 0's fit
(``from_first``) or the previous frame's (a chain).

Caps are consistent across frames too: frame ``k``'s target reuses frame 0's cap triangulation,
its interior cap vertices moved by the harmonic extension of the orifice loop's motion, so every
frame's capped target has frame 0's faces and tags.

A frame whose surface does not match frame 0's (face count or connectivity) cannot follow by
correspondence; :func:`check_same_connectivity` says so, naming the frame.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .boundary_map import sliding_by_tags
from .distance import SurfaceDistance
from .errors import InputError
from .events import Event
from .flow import BoundaryTopology, FlowOutcome
from .params import FitParams
from .pipeline import FitResult, _Clock, extend_snap, finish_events
from .surface import Surface, barycentric
from .target import Target


def natural_key(path: str | Path) -> list:
    """Sort key that orders ``t9`` before ``t10`` (numbers compared as numbers)."""
    parts = re.split(r"(\d+)", Path(path).name)
    return [int(p) if p.isdigit() else p.lower() for p in parts]


def natural_sort(paths) -> list[Path]:
    return sorted((Path(p) for p in paths), key=natural_key)


def check_same_connectivity(first: Surface, other: Surface, name: str) -> None:
    """Raise :class:`InputError` naming ``name`` if ``other``'s faces are not ``first``'s."""
    if other.n_source_faces != first.n_source_faces:
        raise InputError(
            f"{name}: has {other.n_source_faces} faces but the series' first frame has "
            f"{first.n_source_faces}; every frame of a series must share one connectivity"
        )
    if other.n_points != first.n_points or not np.array_equal(other.faces, first.faces):
        raise InputError(
            f"{name}: its faces connect other vertices than the first frame's; every frame of "
            "a series must share one connectivity"
        )


def follow_target(first: Target, wall_points: np.ndarray) -> Target:
    """Frame ``k``'s target with frame 0's faces and tags: the wall at ``wall_points`` and the
    caps' interior vertices moved harmonically with their loops.

    ``wall_points (n_w, 3)`` are frame ``k``'s extracted-surface vertices, in the order of
    frame 0's extraction (the first ``n_w`` points of ``first.surface``; caps append theirs).
    """
    surf = first.surface
    n_w = len(wall_points)
    moved = surf.points.copy()
    delta = np.zeros_like(moved)
    delta[:n_w] = wall_points - surf.points[:n_w]
    moved[:n_w] = wall_points
    if surf.n_points > n_w:
        cap_faces = surf.faces[surf.face_tags > 0]
        delta[n_w:] = _harmonic_interior(surf.points, cap_faces, delta, n_w)
        moved[n_w:] = surf.points[n_w:] + delta[n_w:]
    return Target(
        surf.replace(points=moved), dict(first.markers), first.caps, selection=first.selection
    )


def _harmonic_interior(points, faces, delta, n_fixed) -> np.ndarray:
    """Cotangent-weighted harmonic extension of ``delta[:n_fixed]`` to the vertices
    ``n_fixed..`` of ``faces`` (frame 0's cap geometry gives the weights)."""
    n = len(points)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        u, v = points[i] - points[o], points[j] - points[o]
        cot = np.einsum("ij,ij->i", u, v) / np.linalg.norm(np.cross(u, v), axis=1)
        # Clamping keeps the weights positive (an M-matrix) on obtuse cap triangles.
        w = 0.5 * np.maximum(cot, 1e-3)
        rows += [i, j, i, j]
        cols += [j, i, i, j]
        vals += [-w, -w, w, w]
    L = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    free = np.arange(n_fixed, n)
    fixed = np.arange(n_fixed)
    A = L[free][:, free].tocsc()
    b = -(L[free][:, fixed] @ delta[:n_fixed])
    return np.asarray(spla.splu(A).solve(b))


@dataclass(frozen=True)
class Anchors:
    """Where the reference fit's boundary vertices sit on its target.

    Attributes
    ----------
    vertices : (nb,) int64, boundary vertices of the reference mesh.
    faces : (nb,) int64, the target triangle each lies on.
    bary : (nb, 3) float64, its barycentric coordinates in that triangle.
    """

    vertices: np.ndarray
    faces: np.ndarray
    bary: np.ndarray

    @classmethod
    def of(cls, fit: FitResult, target: Target, dist: SurfaceDistance | None = None) -> Anchors:
        dist = dist or SurfaceDistance(target.surface)
        vertices = np.unique(fit.facets)
        res = dist.query(fit.mesh.points[vertices])
        tri = target.surface.triangles[res.face]
        return cls(vertices, res.face, barycentric(res.closest, tri))

    def positions(self, target: Target) -> np.ndarray:
        """(nb, 3): the anchored points on another frame's target (same connectivity)."""
        tri = target.surface.triangles[self.faces]
        return np.einsum("qi,qid->qd", self.bary, tri)


def follow_events(reference: FitResult, anchors: Anchors, target: Target, params: FitParams):
    """Fit ``target`` by carrying ``reference`` along the surface correspondence.

    Yields ``snap``, ``smooth`` and ``done`` events and returns the :class:`FitResult`, whose
    mesh has the reference's connectivity (tets, facets and facet tags unchanged).
    """
    clock = _Clock()
    dist = SurfaceDistance(target.surface)
    ref = reference.mesh
    xb = anchors.positions(target)
    offset = 0.0
    if params.snap.volume_match:
        bnd = BoundaryTopology.of(ref)
        if np.array_equal(bnd.vertices, anchors.vertices):
            xb, offset = bnd.match_volume(xb, target.volume)
    points, info = extend_snap(ref, anchors.vertices, xb, params)
    mesh = ref.with_points(points)
    # The boundary vertices of poor cells slide on their part of the frame's target (rim
    # vertices along their rim), as in the reference's own fit.
    slide = sliding_by_tags(target, points, reference.facets, reference.facet_tags, offset, dist)
    clock.lap("snap")
    q = mesh.quality()
    yield Event(
        "snap",
        f"followed the surface: min quality {q.min():.3f}",
        0.6,
        arrays={"points": mesh.points, "quality": q},
        meta={"mesh": "fine", "method": "correspondence", "volume_offset": offset, **info},
    )
    outcome = FlowOutcome(points, 0, "follows the reference by surface correspondence")
    result = yield from finish_events(
        mesh,
        target,
        dist,
        params,
        clock,
        outcome,
        [],
        {"follow": {"method": "correspondence", "volume_offset": offset, **info}},
        slide=slide,
    )
    # Same connectivity, same tags: the facets are the reference's by construction.
    result.facet_tags = reference.facet_tags
    return result
