"""P1 (continuous, piecewise linear) finite elements on tetrahedral meshes.

Assembly is vectorised over all cells at once: each form computes its ``(m, 4, 4)`` (or
``(m, 12, 12)``) local matrices with einsums and sums them into a sparse matrix in one call, the
way scikit-fem's ``BilinearForm`` does. Forms read like their weak forms:

===========================  ========================================================
``stiffness(basis, w)``      ``(w grad u, grad v)``
``mass(basis, w)``           ``(w u, v)``; ``lumped=True`` gives the row-sum diagonal
``elasticity(basis, lam, mu)``  ``(2 mu eps(u) : eps(v) + lam div u div v)``
``load_p0/p1(basis, f)``     ``(f, v)`` for cellwise or vertexwise data ``f``
===========================  ========================================================

Coefficients ``w``, ``lam``, ``mu`` are per cell (P0), shape ``(m,)``, or scalars.
Vector-valued P1 fields are stored as ``(n, 3)`` arrays; the elasticity form uses the
interleaved unknown ordering ``3 * vertex + component``.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .tetmesh import TetMesh, barycentric_gradients, unique_rows


@dataclass(frozen=True, eq=False)
class P1Basis:
    """The P1 basis of a mesh: what every form needs, computed once.

    Attributes
    ----------
    mesh : the mesh.
    grads : (m, 4, 3) float64, gradients of the four basis functions of each cell.
    volumes : (m,) float64, absolute cell volumes (the quadrature weight of P1 forms).
    """

    mesh: TetMesh
    grads: np.ndarray
    volumes: np.ndarray

    @classmethod
    def of(cls, mesh: TetMesh) -> P1Basis:
        grads, vol = barycentric_gradients(mesh.points, mesh.tets)
        return cls(mesh, grads, np.abs(vol))

    @property
    def n(self) -> int:
        return self.mesh.n_points


def _cellwise(w, m: int) -> np.ndarray:
    w = np.asarray(w, dtype=np.float64)
    return np.broadcast_to(w, (m,)) if w.ndim == 0 else w


class _Pattern:
    """The CSR sparsity of a connectivity, and where each local entry lands in it.

    Assembling into a known pattern is one ``bincount`` instead of a COO sort, which matters
    when the same connectivity is assembled every deformation step. The pattern is symmetric,
    so it is built from the cells' distinct dof pairs (6 per tetrahedron, not 16 entries):
    ~3x less to sort.
    """

    def __init__(self, dofs: np.ndarray, n: int):
        m, k = dofs.shape
        ia, ib = np.triu_indices(k, 1)
        a, b = dofs[:, ia].ravel(), dofs[:, ib].ravel()
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        pairs, pair_of = unique_rows((lo * n + hi)[:, None], return_inverse=True)
        pairs, pair_of = pairs[:, 0], pair_of.ravel()  # pair_of: (m * k(k-1)/2,) into pairs
        is_off = pairs // n != pairs % n  # a cell that repeats a dof adds to the diagonal
        off = pairs[is_off]
        used = np.flatnonzero(np.bincount(dofs.ravel(), minlength=n))
        # Every entry of the pattern: the (lo, hi) pairs, their mirrors, the diagonal; its
        # slot is its rank in row-major order.
        keys = np.concatenate([off, (off % n) * n + off // n, used * (n + 1)])
        order = np.argsort(keys, kind="stable")
        rank = np.zeros(len(keys), dtype=np.int64)
        rank[order] = np.arange(len(keys))
        diag = np.zeros(n, dtype=np.int64)
        diag[used] = rank[2 * len(off) :]
        upper = diag[pairs // n]  # the slots of (lo, hi) and of (hi, lo)
        lower = upper.copy()
        upper[is_off] = rank[: len(off)]
        lower[is_off] = rank[len(off) : 2 * len(off)]
        slot = np.zeros((m, k, k), dtype=np.int64)
        slot[:, np.arange(k), np.arange(k)] = diag[dofs]
        pair_of = pair_of.reshape(m, -1)
        a_is_lo = (a <= b).reshape(m, -1)
        slot[:, ia, ib] = np.where(a_is_lo, upper[pair_of], lower[pair_of])
        slot[:, ib, ia] = np.where(a_is_lo, lower[pair_of], upper[pair_of])
        self.slot = slot.ravel()
        sk = keys[order]
        self.indptr = np.searchsorted(sk // n, np.arange(n + 1)).astype(np.int64)
        self.indices = (sk % n).astype(np.int64)
        self.n = n

    def matrix(self, local: np.ndarray) -> sp.csr_matrix:
        data = np.bincount(self.slot, local.ravel(), minlength=len(self.indices))
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))


_PATTERNS: dict[tuple[int, int, int], tuple[weakref.ref, _Pattern]] = {}


def _pattern(dofs: np.ndarray, n: int) -> _Pattern:
    """The pattern of ``dofs``, cached for read-only arrays (keyed by the array object:
    meshes made with ``TetMesh.with_points`` share their read-only ``tets`` array and so
    their pattern). Every assembly goes through a pattern, cached or not, so that a matrix
    is summed in the same order, to the last bit, the first time and every time after."""
    key = (id(dofs), n, dofs.shape[1])
    hit = _PATTERNS.get(key)
    if hit is not None and hit[0]() is dofs:
        return hit[1]
    pat = _Pattern(dofs, n)
    if not dofs.flags.writeable:  # a mutable array could change under the cache
        for k in [k for k, (ref, _) in _PATTERNS.items() if ref() is None]:
            del _PATTERNS[k]
        _PATTERNS[key] = (weakref.ref(dofs), pat)
    return pat


def assemble(tets: np.ndarray, local: np.ndarray, n: int) -> sp.csr_matrix:
    """Sum local matrices ``local (m, k, k)`` of the cells ``tets (m, k)`` into ``(n, n)``."""
    return _pattern(tets, n).matrix(local)


def assemble_vector(tets: np.ndarray, local: np.ndarray, n: int) -> np.ndarray:
    """Sum local vectors ``local (m, 4)`` or ``(m, 4, c)`` of the cells into ``(n,)``/``(n, c)``."""
    idx = tets.ravel()
    flat = local.reshape(len(idx), -1)
    out = np.stack([np.bincount(idx, flat[:, c], minlength=n) for c in range(flat.shape[1])], 1)
    return out.reshape((n, *local.shape[2:]))


def stiffness(basis: P1Basis, w=1.0) -> sp.csr_matrix:
    """``K_ij = sum_K w_K |K| grad phi_i . grad phi_j``."""
    wv = _cellwise(w, len(basis.volumes)) * basis.volumes
    G = basis.grads
    local = (G * wv[:, None, None]) @ G.transpose(0, 2, 1)  # batched matmul beats einsum 2x
    return assemble(basis.mesh.tets, local, basis.n)


_P1_MASS = (np.ones((4, 4)) + np.eye(4)) / 20.0


def mass(basis: P1Basis, w=1.0, lumped: bool = False):
    """Consistent P1 mass ``M_ij = sum_K w_K int_K phi_i phi_j`` (exact for P0 ``w``).

    With ``lumped=True`` returns the ``(n,)`` diagonal of row sums, ``sum_K w_K |K| / 4``.
    """
    wv = _cellwise(w, len(basis.volumes)) * basis.volumes
    if lumped:
        return assemble_vector(basis.mesh.tets, np.repeat(wv[:, None] / 4.0, 4, axis=1), basis.n)
    local = wv[:, None, None] * _P1_MASS
    return assemble(basis.mesh.tets, local, basis.n)


def load_p0(basis: P1Basis, f: np.ndarray) -> np.ndarray:
    """Load vector ``b_i = int f phi_i`` for cellwise-constant ``f (m,)`` or ``(m, c)``."""
    f = np.asarray(f, dtype=np.float64)
    local = np.repeat((f * _expand(basis.volumes / 4.0, f))[:, None], 4, axis=1)
    return assemble_vector(basis.mesh.tets, local, basis.n)


def load_p1(basis: P1Basis, f: np.ndarray) -> np.ndarray:
    """Load vector ``b_i = int f phi_i`` for P1 ``f (n,)`` or ``(n, c)``, integrated exactly."""
    fv = np.asarray(f, dtype=np.float64)[basis.mesh.tets]  # (m, 4, ...)
    local = np.einsum("ij,kj...->ki...", _P1_MASS, fv) * _expand(basis.volumes, fv[:, 0])[:, None]
    return assemble_vector(basis.mesh.tets, local, basis.n)


def _expand(v: np.ndarray, like: np.ndarray) -> np.ndarray:
    return v.reshape(v.shape + (1,) * (like.ndim - 1))


def gradient_p0(basis: P1Basis, u: np.ndarray) -> np.ndarray:
    """Cellwise gradient of a P1 field ``u (n,)``: ``(m, 3)``; of ``u (n, c)``: ``(m, c, 3)``."""
    uv = u[basis.mesh.tets]
    if u.ndim == 1:
        return np.einsum("kid,ki->kd", basis.grads, uv)
    return np.einsum("kid,kic->kcd", basis.grads, uv)


def gradient_p1(basis: P1Basis, u: np.ndarray) -> np.ndarray:
    """Recovered vertex gradient: the volume-weighted average of the cell gradients around
    each vertex (the lumped-mass L2 projection of the P0 gradient). ``(n, 3)`` for ``u (n,)``."""
    g = gradient_p0(basis, u)
    return project_p0(basis, g)


def project_p0(basis: P1Basis, values: np.ndarray) -> np.ndarray:
    """Lumped L2 projection of cell values ``(m, ...)`` onto P1: ``(n, ...)``."""
    num = load_p0(basis, values)
    den = mass(basis, lumped=True)
    return num / _expand(den, num)


def elasticity(basis: P1Basis, lam=0.0, mu=1.0) -> sp.csr_matrix:
    """Linear elasticity ``(2 mu eps(u) : eps(v) + lam div u div v)``, ``(3n, 3n)``.

    Unknowns are interleaved, ``3 * vertex + component``. ``lam`` and ``mu`` are Lamé
    coefficients per cell ``(m,)`` or scalars; the thesis's ``E = 1, nu = 0`` is
    ``lam = 0, mu = 1/2``.
    """
    m = len(basis.volumes)
    lw = _cellwise(lam, m) * basis.volumes
    mw = _cellwise(mu, m) * basis.volumes
    G = basis.grads
    # local[k, i, a, j, b] = mu (G_i.G_j d_ab + G_ib G_ja) + lam G_ia G_jb
    gg = np.einsum("kid,kjd->kij", G, G)
    local = (
        np.einsum("k,kij,ab->kiajb", mw, gg, np.eye(3))
        + np.einsum("k,kib,kja->kiajb", mw, G, G)
        + np.einsum("k,kia,kjb->kiajb", lw, G, G)
    ).reshape(m, 12, 12)
    return assemble(_vector_dofs(basis.mesh.tets), local, 3 * basis.n)


def _vector_dofs(tets: np.ndarray) -> np.ndarray:
    """(m, 12) interleaved vector unknowns of every cell, cached per connectivity."""
    hit = _VECTOR_DOFS.get(id(tets))
    if hit is not None and hit[0]() is tets:
        return hit[1]
    dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(len(tets), 12)
    dofs.setflags(write=False)
    if not tets.flags.writeable:
        _VECTOR_DOFS[id(tets)] = (weakref.ref(tets), dofs)
    return dofs


_VECTOR_DOFS: dict[int, tuple[weakref.ref, np.ndarray]] = {}


def condense(A: sp.spmatrix, b: np.ndarray, fixed: np.ndarray, values: np.ndarray):
    """Eliminate Dirichlet unknowns: ``A x = b`` with ``x[fixed] = values``.

    Returns ``(A_II, b_I, free)`` where ``free`` indexes the remaining unknowns and
    ``b_I = b[free] - A[free, fixed] values``; ``b`` and ``values`` may have trailing columns.
    Solve ``A_II x_I = b_I`` and scatter with :func:`expand`.
    """
    n = A.shape[0]
    mask = np.ones(n, dtype=bool)
    mask[fixed] = False
    free = np.flatnonzero(mask)
    A = A.tocsr()
    A_II = A[free][:, free]
    b_I = b[free] - A[free][:, fixed] @ values
    return A_II, b_I, free


def expand(x_free: np.ndarray, free: np.ndarray, fixed: np.ndarray, values: np.ndarray):
    """Scatter free and fixed values into one full vector (or ``(n, c)`` array)."""
    n = len(free) + len(fixed)
    x = np.zeros((n, *x_free.shape[1:]))
    x[free] = x_free
    x[fixed] = values
    return x
