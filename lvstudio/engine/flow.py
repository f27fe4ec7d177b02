"""The GVF flow: the template's boundary driven by the force field, the interior carried along.

Each step (default mode):

1. sample the force ``U`` at the boundary vertices' current positions (O(1) per point on the
   structured background) and keep its component along the boundary's vertex normal -- the
   tangential part only slides vertices along the surface and crowds them;
2. add a tangential relaxation of the boundary (its umbrella vector projected on the tangent
   plane) so that boundary vertices stay evenly spread while the surface moves;
3. scale the move so that no boundary vertex moves more than ``step`` boundary edge lengths, and
   never by more than the pseudo-time ``tau_max = sigma^2 / 2`` (for the normalised edge map,
   ``U ~ -(g / sigma^2) n`` near the target, so ``tau = sigma^2`` would close the gap in one
   step; half of it keeps the iteration monotone);
4. carry the boundary move into the interior with the quality-weighted extension
   (:mod:`lvstudio.engine.extension`) and accept the step only if no cell inverts -- otherwise
   halve it and retry.

The flow stops when the largest boundary move per step falls below ``move_tol`` edge lengths
(converged), the relative volume change per step below ``volume_tol`` (the thesis's criterion),
the mean fit error stagnates, no step can be taken without inverting a cell, or at the step
limit; the outcome says which.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ._arrays import frozen
from .extension import Extension
from .params import FlowParams
from .surface import face_cross
from .tetmesh import TetMesh, mean_ratio

#: Weight of the tangential relaxation per step (fraction of the tangential umbrella vector).
_TANGENTIAL = 0.25
#: A step is retried with half the size at most this many times before the flow gives up.
_MAX_HALVINGS = 8


@dataclass(frozen=True)
class BoundaryTopology:
    """The boundary of a tet mesh, as the flow needs it.

    Attributes
    ----------
    vertices : (nb,) int64, mesh indices of the boundary vertices (sorted).
    facets : (b, 3) int64, outward boundary triangles in *mesh* numbering.
    local : (b, 3) int64, the same triangles in boundary-local numbering (0..nb-1).
    umbrella : (nb, nb) sparse, row-normalised boundary-edge adjacency (``U @ x`` is the mean of
        each vertex's boundary neighbours).
    """

    vertices: np.ndarray
    facets: np.ndarray
    local: np.ndarray
    umbrella: sp.csr_matrix

    @classmethod
    def of(cls, mesh: TetMesh) -> BoundaryTopology:
        """``mesh``'s boundary (built once per connectivity: see :meth:`TetMesh.topology`)."""
        return mesh.topology("boundary", lambda _: cls._build(mesh.boundary_facets()))

    @classmethod
    def _build(cls, facets: np.ndarray) -> BoundaryTopology:
        vertices, local = np.unique(facets, return_inverse=True)
        local = local.reshape(-1, 3)
        nb = len(vertices)
        e = np.concatenate([local[:, [0, 1]], local[:, [1, 2]], local[:, [2, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        adj = sp.coo_matrix(
            (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
            shape=(nb, nb),
        ).tocsr()
        deg = np.asarray(adj.sum(axis=1)).ravel()
        umbrella = sp.diags(1.0 / deg) @ adj
        return cls(frozen(vertices), facets, frozen(local), umbrella.tocsr())

    def normals(self, xb: np.ndarray) -> np.ndarray:
        """(nb, 3) unit area-weighted vertex normals of the boundary at positions ``xb``."""
        c = face_cross(xb, self.local)
        n = np.zeros_like(xb)
        for k in range(3):
            for d in range(3):
                n[:, d] += np.bincount(self.local[:, k], c[:, d], minlength=len(xb))
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def enclosed_volume(self, xb: np.ndarray) -> float:
        """Volume enclosed by the boundary at positions ``xb`` (divergence theorem)."""
        t = xb[self.local] - xb.mean(axis=0)
        return float(np.einsum("ij,ij->", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0)

    def match_volume(self, xb: np.ndarray, volume: float) -> tuple[np.ndarray, float]:
        """``xb`` offset along its normals so that it encloses ``volume`` (one Newton step on
        ``V(xb + delta n) = volume``, ``dV/d delta`` = area), and the offset ``delta``."""
        delta = (volume - self.enclosed_volume(xb)) / self.area(xb)
        return xb + delta * self.normals(xb), float(delta)

    def area(self, xb: np.ndarray) -> float:
        return float(0.5 * np.linalg.norm(face_cross(xb, self.local), axis=1).sum())

    def mean_edge(self, xb: np.ndarray) -> float:
        """Mean boundary edge length at positions ``xb``."""
        t = xb[self.local]
        return float(np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2).mean())

    def tangential_relaxation(self, xb: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """(nb, 3) the umbrella vector of each boundary vertex with its normal part removed."""
        lap = self.umbrella @ xb - xb
        return lap - np.einsum("ij,ij->i", lap, normals)[:, None] * normals


@dataclass(frozen=True)
class FlowStep:
    """One accepted flow step: what a viewer and a plot need."""

    step: int
    points: np.ndarray  # (n, 3) the mesh's points after the step
    quality: np.ndarray  # (m,) signed mean ratio of every cell
    volume: float
    tau: float  # the pseudo-time step taken
    max_move: float  # largest boundary move, in boundary edge lengths
    retries: int  # how many times the step was halved
    fit_mean: float = float("nan")  # mean / max distance of boundary vertices to the target
    fit_max: float = float("nan")


@dataclass
class FlowOutcome:
    """How the flow ended."""

    points: np.ndarray
    steps: int
    reason: str
    history: list[dict] = field(default_factory=list)


def gvf_flow(
    mesh: TetMesh,
    force: Callable[[np.ndarray], np.ndarray],
    params: FlowParams,
    sigma: float,
    fit: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Generator[FlowStep, None, FlowOutcome]:
    """Flow ``mesh``'s boundary along ``force`` (``(q, 3) -> (q, 3)``, the sampled GVF).

    Parameters
    ----------
    mesh : the placed template.
    force : the force field, evaluated at arbitrary points.
    params : the flow parameters (``p``, ``step``, tolerances, ``max_steps``).
    sigma : the edge map's width in length units (sets the largest pseudo-time step).
    fit : optional ``(nb, 3) -> (nb,)`` distance of boundary points to the target, evaluated
        after every step for the fit-error history and the stagnation test.

    Yields a :class:`FlowStep` per accepted step; returns a :class:`FlowOutcome`.
    """
    bnd = BoundaryTopology.of(mesh)
    ext = Extension(mesh.tets, bnd.vertices, p=params.p, model=_extension_model(params))
    x = mesh.points.copy()
    volume = mesh.volume
    tau_max = 0.5 * sigma**2
    best_fit, best_x, best_step, since_best = np.inf, x, 0, 0
    if fit is not None:  # a well-placed template may already fit better than the flow can
        best_fit = float(fit(x[bnd.vertices]).mean())
    history: list[dict] = []
    for step in range(1, params.max_steps + 1):
        xb = x[bnd.vertices]
        h = bnd.mean_edge(xb)
        n = bnd.normals(xb)
        u = force(xb)
        un = np.einsum("ij,ij->i", u, n)[:, None] * n
        umax = float(np.linalg.norm(un, axis=1).max())
        if umax == 0.0:
            return FlowOutcome(x, step - 1, "no force on the boundary", history)
        tau = min(params.step * h / umax, tau_max)
        relax = _TANGENTIAL * bnd.tangential_relaxation(xb, n)
        retries = 0
        while True:
            db = tau * un + relax
            trial = x + ext.solve(x, db)
            q = mean_ratio(trial, mesh.tets)
            if q.min() > 0:
                break
            if retries == _MAX_HALVINGS:
                return FlowOutcome(x, step - 1, "every step size tried inverts a cell", history)
            tau, relax, retries = 0.5 * tau, 0.5 * relax, retries + 1
        max_move = float(np.linalg.norm(db, axis=1).max()) / h
        x = trial
        new_volume = float(TetMesh(x, mesh.tets).volume)
        dv = abs(new_volume - volume) / abs(new_volume)
        volume = new_volume
        fit_mean = fit_max = float("nan")
        if fit is not None:
            dist = fit(x[bnd.vertices])
            fit_mean, fit_max = float(dist.mean()), float(dist.max())
        st = FlowStep(step, x, q, volume, tau, max_move, retries, fit_mean, fit_max)
        history.append(_row(st))
        yield st
        if max_move < params.move_tol:
            return FlowOutcome(x, step, "converged: boundary moves below move_tol", history)
        if dv < params.volume_tol:
            return FlowOutcome(x, step, "relative volume change below volume_tol", history)
        if fit is not None:
            if fit_mean < best_fit * (1 - 1e-2):
                best_fit, best_x, best_step, since_best = fit_mean, x, step, 0
            else:
                since_best += 1
                if since_best >= params.stagnation:
                    # The GVF's equilibrium lies a little off the target (its smoothing pulls
                    # towards the concave side), so the flow can pass its best fit: keep that.
                    reason = f"fit error stagnated; kept step {best_step}, the best fit"
                    return FlowOutcome(best_x, step, reason, history)
    return FlowOutcome(x, params.max_steps, "step limit", history)


def _extension_model(params: FlowParams) -> str:
    return "elastic" if params.interior == "elastic" else "harmonic"


def _row(st: FlowStep) -> dict:
    q = st.quality
    return {
        "step": st.step,
        "volume": st.volume,
        "min_quality": float(q.min()),
        "mean_quality": float(q.mean()),
        "fit_mean": st.fit_mean,
        "fit_max": st.fit_max,
        "tau": st.tau,
        "max_move": st.max_move,
        "retries": st.retries,
    }
