"""Placing the template on the target: solid moments, length scale, and the placing map.

The target's *inertia ellipsoid* -- the solid ellipsoid with the target's volume-weighted
centroid and second moments -- is computed exactly from the closed surface (signed tetrahedra
against the centroid, divergence theorem). Its semi-axes are ``sqrt(5 lambda_i)`` for the
eigenvalues ``lambda_i`` of the covariance; for an ellipsoidal target it *is* the target.

``L``, the target's length scale that makes every parameter scale-free, is the
volume-equivalent diameter ``(6 V / pi)^(1/3)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .surface import Surface
from .tetmesh import TetMesh


@dataclass(frozen=True)
class SolidMoments:
    """Volume, centroid and covariance of the solid a closed surface bounds.

    Attributes
    ----------
    volume : float, in cubed length units.
    centroid : (3,) float64.
    covariance : (3, 3) float64, ``int (x - c)(x - c)^T dV / V``.
    """

    volume: float
    centroid: np.ndarray
    covariance: np.ndarray
    #: (3, 3, 3) ``int (x - c)^(x3) dV``, the third moment, which orients the principal axes
    #: the same way for a rotated copy of the solid
    third: np.ndarray | None = None

    @property
    def length_scale(self) -> float:
        """The volume-equivalent diameter ``(6 V / pi)^(1/3)``."""
        return float((6.0 * abs(self.volume) / np.pi) ** (1.0 / 3.0))

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """``(semi_axes (3,), directions (3, 3))`` of the inertia ellipsoid, longest first;
        ``directions[:, i]`` is the unit axis of ``semi_axes[i]``, a right-handed frame."""
        w, v = np.linalg.eigh(self.covariance)
        order = np.argsort(w)[::-1]
        w, v = w[order], v[:, order]
        # Signs that follow the solid, not the coordinate frame: each axis points to the side
        # the solid leans towards (positive third moment), so a rotated target gets rotated
        # axes; only a symmetric direction falls back to the largest-component rule.
        scale = np.sqrt(np.maximum(w, 1e-300)) ** 3 * abs(self.volume)
        for i in range(3):
            u = v[:, i]
            m3 = 0.0 if self.third is None else np.einsum("ijk,i,j,k->", self.third, u, u, u)
            if abs(m3) > 1e-6 * scale[i]:
                v[:, i] *= np.sign(m3)
            else:
                v[:, i] *= np.sign(v[np.argmax(np.abs(v[:, i])), i])
        if np.linalg.det(v) < 0:
            v[:, 2] = -v[:, 2]
        return np.sqrt(5.0 * np.maximum(w, 0.0)), v


def solid_moments(surface: Surface) -> SolidMoments:
    """Exact moments of the solid bounded by a closed, outward-oriented ``surface``."""
    origin = surface.points.mean(axis=0)
    t = surface.triangles - origin  # (k, 3, 3): tetrahedra (origin, a, b, c)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    volume = vol6.sum() / 6.0
    # First moment of tetrahedron (0, a, b, c): vol * (a + b + c) / 4.
    centroid = (vol6[:, None] * (a + b + c)).sum(axis=0) / 24.0 / volume
    # Second moment of (0, a, b, c): vol/20 * (sum_i x_i x_i^T + (sum_i x_i)(sum_i x_i)^T).
    s = a + b + c
    m2 = np.einsum("k,ki,kj->ij", vol6, s, s)
    for x in (a, b, c):
        m2 += np.einsum("k,ki,kj->ij", vol6, x, x)
    second = m2 / 120.0  # vol6/6 * 1/20
    cov = second / volume - np.outer(centroid, centroid)

    corners = [np.broadcast_to(-centroid, a.shape), a - centroid, b - centroid, c - centroid]
    third = _third_moment(vol6 / 6.0, corners)
    return SolidMoments(float(volume), centroid + origin, cov, third)


def mesh_moments(mesh: TetMesh) -> SolidMoments:
    """The same moments for a tetrahedral mesh (sum over its cells)."""
    x = [mesh.points[mesh.tets[:, v]] for v in range(4)]  # corner by corner, contiguous
    vol = mesh.signed_volumes
    volume = vol.sum()
    centroid = (vol @ sum(x)) / 4.0 / volume
    d = [xv - centroid for xv in x]
    s = sum(d)
    m2 = (vol[:, None] * s).T @ s + sum((vol[:, None] * dv).T @ dv for dv in d)
    return SolidMoments(float(volume), centroid, m2 / 20.0 / volume, _third_moment(vol, d))


def _third_moment(vol: np.ndarray, corners: list[np.ndarray]) -> np.ndarray:
    """(3, 3, 3) ``sum int x (x) x (x) x dV`` over tetrahedra of volumes ``vol (m,)`` and
    corners ``corners`` (four ``(m, 3)`` arrays): simplex monomial integration,
    ``int_T (u . x)^3 = V/20 h3`` with h3 the complete homogeneous cubic of the corners,
    ``(s1^3 + 3 s1 s2 + 2 s3) / 6``, polarised into a tensor."""
    # Each sum over cells is a (3, m) @ (m, 9) product: BLAS, where four-operand einsums over
    # the 27.6k template's 140k cells took 0.25 s.
    s1 = sum(corners)
    ws1 = (vol[:, None] * s1).T
    t = (ws1 @ _outer(s1)).reshape(3, 3, 3)
    mixed = (ws1 @ sum(_outer(dv) for dv in corners)).reshape(3, 3, 3)
    t += mixed + mixed.transpose(1, 0, 2) + mixed.transpose(1, 2, 0)
    for dv in corners:
        t += 2.0 * ((vol[:, None] * dv).T @ _outer(dv)).reshape(3, 3, 3)
    return t / 120.0


def _outer(x: np.ndarray) -> np.ndarray:
    """(m, 9) the row-wise outer products of ``x (m, 3)`` with itself, flattened."""
    return (x[:, :, None] * x[:, None, :]).reshape(len(x), 9)


def placing_map(
    template: SolidMoments, target: SolidMoments, method: str, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """The affine map ``x -> A x + b`` that places the template on the target.

    ``"inertia"`` maps the template's inertia ellipsoid onto the target's (centroids, principal
    axes and semi-axes); ``"none"`` is the identity (the thesis's validation keeps the unit ball
    where it is). ``scale`` multiplies the placed size about the target's centroid.

    Returns ``(A (3, 3), b (3,))``.
    """
    if method == "none":
        return np.eye(3) * scale, np.zeros(3)
    if method != "inertia":
        raise ValueError(f"placement method {method!r} is not an affine placement")
    sa_t, ax_t = template.axes
    sa, ax = target.axes
    A = ax @ np.diag(scale * sa / sa_t) @ ax_t.T
    return A, target.centroid - A @ template.centroid


def apply_map(points: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``points (n, 3)`` mapped by ``x -> A x + b``."""
    return points @ A.T + b
