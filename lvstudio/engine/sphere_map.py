"""A fold-free correspondence between the template's boundary and the target, through a sphere.

The template's boundary is a sphere already (the template is a ball, or a spheroid mapped to
one); the target LV is a closed genus-0 surface. Giving the target an embedding on the unit
sphere -- a position ``s_v`` for each target vertex such that no spherical triangle is flipped
-- makes the map *template vertex -> target* a composition of two bijections: locate the
template vertex's sphere point in the target's spherical triangulation, and take the same
barycentric combination of the target triangle's corners. Unlike a closest-point snap it cannot
fold the boundary, and every part of the target is covered.

The target's embedding is induced by a *proxy*: a surface near the target whose vertices have
sphere positions -- the placed template (whose boundary is the inertia ellipsoid), or the
template after the GVF flow, which follows the target into its concavities. Each target vertex
takes the sphere position of its closest point on the proxy; the few triangles that flip
(where the closest-point map folds) are repaired by Laplacian smoothing on the sphere.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from .distance import SurfaceDistance
from .surface import Surface, barycentric

log = logging.getLogger(__name__)

#: A spherical triangle whose orientation is below this fraction of the mean is flat.
_FLAT = 1e-9
#: Barycentric coordinates down to minus this count as inside a spherical triangle.
_INSIDE = 1e-9
#: Area equalisation stops once its energy is within this factor of the minimum (a few per
#: cent of area distortion is far below what the relaxation on the target evens out anyway).
_GOOD_ENOUGH = 1.02
#: Candidate triangles tested per located point before widening the search.
_CANDIDATES = 12


def unit(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` scaled to unit length."""
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def orientation(s: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(k,) ``det[s_a, s_b, s_c]``: positive for triangles that keep their orientation on the
    sphere (outward-oriented surface), negative for flipped ones."""
    a, b, c = s[faces[:, 0]], s[faces[:, 1]], s[faces[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c))


def induced_embedding(
    points: np.ndarray, proxy_x: np.ndarray, proxy_s: np.ndarray, proxy_faces: np.ndarray
) -> np.ndarray:
    """(n, 3) unit vectors: each of ``points`` gets the sphere position of its closest point on
    the proxy surface ``(proxy_x (p, 3), proxy_faces)``, whose vertices sit at ``proxy_s``."""
    res = SurfaceDistance(Surface(proxy_x, proxy_faces)).query(points)
    tri = proxy_faces[res.face]
    bary = barycentric(res.closest, proxy_x[tri])
    return unit(np.einsum("qi,qid->qd", bary, proxy_s[tri]))


def adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """(n, n) row-normalised vertex adjacency of a triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(float)
    return (sp.diags(1.0 / np.maximum(np.asarray(A.sum(axis=1)).ravel(), 1)) @ A).tocsr()


def _flipped(s: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(k,) triangles flipped or flattened on the sphere: a triangle's orientation down to
    :data:`_FLAT` of the mean counts as flat, so round-off cannot decide whether it is kept."""
    o = orientation(s, faces)
    return o <= _FLAT * np.abs(o).mean()


def untangle_on_sphere(
    s: np.ndarray, faces: np.ndarray, fixed: np.ndarray | None = None, max_rounds: int = 200
) -> tuple[np.ndarray, int]:
    """Remove flipped triangles of a spherical embedding by local Laplacian smoothing.

    The vertices of flipped triangles, grown by one ring every few rounds that leave flips
    behind, move to the normalised mean of their neighbours (Alexa's spherical smoothing,
    restricted to where it is needed). ``fixed`` (bool (n,)) vertices do not move.

    Returns the repaired embedding and the number of triangles still flipped (0 on success).
    """
    s = s.copy()
    n = len(s)
    avg = adjacency(faces, n)
    grow = avg.astype(bool)
    keep = np.zeros(n, bool) if fixed is None else fixed
    region = np.zeros(n, bool)
    flipped = _flipped(s, faces)
    for rnd in range(max_rounds):
        if not flipped.any():
            return s, 0
        region[faces[flipped].ravel()] = True
        if rnd % 5 == 4:
            region |= np.asarray(grow @ region).astype(bool)
        move = region & ~keep
        for _ in range(5):
            s[move] = unit(avg[move] @ s)
        flipped = _flipped(s, faces)
    log.warning("spherical embedding keeps %d flipped triangles", int(flipped.sum()))
    return s, int(flipped.sum())


@dataclass
class SphereLocator:
    """Point location in a spherical triangulation (no flipped triangles).

    ``locate(u)`` returns the triangle of ``faces`` whose spherical image contains each unit
    vector of ``u (q, 3)`` and the barycentric coordinates of the ray through ``u`` in the
    (planar) chord triangle -- the coordinates with which the target's corners are combined.
    """

    s: np.ndarray
    faces: np.ndarray

    def __post_init__(self):
        self._tree = cKDTree(unit(self.s[self.faces].mean(axis=1)))

    def locate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = unit(np.asarray(u, float))
        face = np.full(len(u), -1, dtype=np.int64)
        bary = np.zeros((len(u), 3))
        todo = np.arange(len(u))
        k = _CANDIDATES
        while len(todo):
            k = min(k, len(self.faces))
            _, cand = self._tree.query(u[todo], k=k)
            cand = cand.reshape(len(todo), k)
            b = self._ray_bary(u[todo], cand)  # (t, k, 3)
            score = b.min(axis=2)
            best = np.argmax(score, axis=1)
            ok = score[np.arange(len(todo)), best] >= -_INSIDE
            if k >= len(self.faces):
                ok[:] = True  # the best there is (only for degenerate inputs)
            idx = todo[ok]
            face[idx] = cand[ok, best[ok]]
            bb = np.clip(b[ok, best[ok]], 0.0, None)
            bary[idx] = bb / bb.sum(axis=1, keepdims=True)
            todo = todo[~ok]
            k *= 4
        return face, bary

    def _ray_bary(self, u: np.ndarray, cand: np.ndarray) -> np.ndarray:
        """(t, k, 3) barycentric coordinates of the ray ``t u`` in each candidate's chord
        triangle (``-1`` where the ray runs away from the triangle)."""
        tri = self.s[self.faces[cand]]  # (t, k, 3, 3)
        a, b, c = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
        d = u[:, None, :]
        # Solve a + beta (b - a) + gamma (c - a) = t d by Cramer's rule on [b-a, c-a, -d].
        e1, e2 = b - a, c - a
        pvec = np.cross(d, e2)
        det = np.einsum("tki,tki->tk", e1, pvec)
        tvec = -a
        with np.errstate(divide="ignore", invalid="ignore"):
            beta = np.einsum("tki,tki->tk", tvec, pvec) / det
            qvec = np.cross(tvec, e1)
            gamma = np.einsum("tki,tki->tk", d * np.ones_like(a), qvec) / det
            tt = np.einsum("tki,tki->tk", e2, qvec) / det
        out = np.stack([1 - beta - gamma, beta, gamma], axis=2)
        bad = ~np.isfinite(out).all(axis=2) | (tt <= 0)
        out[bad] = -1.0
        return out


def map_to_target(
    u: np.ndarray, locator: SphereLocator, target_points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions on the target of sphere points ``u (q, 3)``: ``(x (q, 3), face, bary)``."""
    face, bary = locator.locate(u)
    x = np.einsum("qi,qid->qd", bary, target_points[locator.faces[face]])
    return x, face, bary


def spherical_areas(s: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(k,) areas of the chord triangles of a spherical embedding (signed by orientation)."""
    a, b, c = s[faces[:, 0]], s[faces[:, 1]], s[faces[:, 2]]
    return 0.5 * np.einsum("ij,ij->i", np.cross(b - a, c - a), unit(a + b + c))


def equalise_areas(
    s: np.ndarray,
    faces: np.ndarray,
    areas: np.ndarray,
    iterations: int = 300,
    fixed: np.ndarray | None = None,
) -> np.ndarray:
    """Move a spherical embedding towards one whose triangle areas are proportional to
    ``areas (k,)``, never flipping a triangle.

    Gradient descent on the symmetric area distortion ``E = sum_t (a_t + A_t^2 / a_t)``
    (``a_t`` the embedded, ``A_t`` the wanted areas, scaled to the same total), minimal exactly
    at ``a_t = A_t`` and infinite as a triangle degenerates, so the descent pushes squeezed
    triangles open instead of stalling at them: an area-preserving (authalic) parametrisation,
    so that template vertices spread evenly on their sphere spread evenly on the target.
    Steps that would flip a triangle or raise ``E`` are halved.
    """
    s = s.copy()
    A = areas / areas.sum() * spherical_areas(s, faces).sum()
    keep = np.zeros(len(s), bool) if fixed is None else fixed
    corners = [(0, 1, 2), (1, 2, 0), (2, 0, 1)]

    def energy(x):
        a = spherical_areas(x, faces)
        if (a <= 0).any():
            return np.inf, a
        return float((a + A * A / a).sum()), a

    e, a = energy(s)
    e_min = 2.0 * float(A.sum())  # the energy of a perfectly area-preserving embedding
    if not np.isfinite(e) or e < _GOOD_ENOUGH * e_min:
        return s
    # Sobolev (H1) gradient: smoothing the L2 gradient with (I + tau L)^-1 turns the local,
    # diffusion-slow descent into long-range moves (tau ~ the mesh's squared diameter in
    # vertex hops), ~10x fewer iterations for the same distortion.
    n = len(s)
    L = sp.identity(n, format="csc") - adjacency(faces, n)
    smooth = spla.splu((sp.identity(n, format="csc") + 0.25 * np.sqrt(n) * L).tocsc())
    step = None
    for _ in range(iterations):
        if e < _GOOD_ENOUGH * e_min:
            break
        w = 1.0 - (A / a) ** 2
        nrm = unit(s[faces].sum(axis=1))
        g = np.zeros_like(s)
        for i, j, k in corners:
            d = 0.5 * np.cross(nrm, s[faces[:, k]] - s[faces[:, j]]) * w[:, None]
            for c in range(3):
                g[:, c] += np.bincount(faces[:, i], d[:, c], minlength=len(s))
        g -= np.einsum("ij,ij->i", g, s)[:, None] * s  # tangential part
        g = smooth.solve(g)
        g -= np.einsum("ij,ij->i", g, s)[:, None] * s
        g[keep] = 0.0
        if step is None:
            step = 0.1 * np.sqrt(A.mean()) / max(float(np.abs(g).max()), 1e-300)
        while step > 1e-14:
            trial = unit(s - step * g)
            e_new, a_new = energy(trial)
            if e_new < e:
                s, e, a = trial, e_new, a_new
                step *= 1.2
                break
            step *= 0.5
        else:
            break
    return s
