"""The structured background domain: a box of cubes, each split into six Kuhn tetrahedra.

The background carries the distance ``g``, the edge map ``f`` and the GVF ``U`` (thesis ch. 5/6:
embed the target in one fixed domain so that the force exists everywhere). Its structure makes
point location O(1): the cube is ``floor((x - origin) / h)`` and the Kuhn tetrahedron within it
is given by the order of the local coordinates, whose sorted differences are the barycentric
coordinates. No search tree is needed however far the template moves.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .tetmesh import TetMesh, signed_volumes

# The six permutations of the axes; Kuhn tetrahedron p has vertices
# 0, e[p0], e[p0] + e[p1], (1, 1, 1) of the unit cube.
_PERMS = np.array(list(itertools.permutations(range(3))))
# For a local point u with u[p0] >= u[p1] >= u[p2], the permutation's index in _PERMS.
_PERM_INDEX = {tuple(p): i for i, p in enumerate(_PERMS)}


def _kuhn_corners() -> np.ndarray:
    """(6, 4, 3) int: the cube-corner offsets of the six tetrahedra's vertices."""
    out = np.zeros((6, 4, 3), dtype=np.int64)
    for t, p in enumerate(_PERMS):
        out[t, 1, p[0]] = 1
        out[t, 2, [p[0], p[1]]] = 1
        out[t, 3] = 1
    return out


_CORNERS = _kuhn_corners()


@dataclass(frozen=True, eq=False)
class BoxGrid:
    """A box ``origin + h * [0, nx] x [0, ny] x [0, nz]`` of Kuhn-split cubes.

    Attributes
    ----------
    origin : (3,) float64, the low corner, in the geometry's length unit.
    h : float, the cube edge length.
    shape : (3,) int, cubes along x, y, z.
    """

    origin: np.ndarray
    h: float
    shape: tuple[int, int, int]

    @classmethod
    def around(cls, lo: np.ndarray, hi: np.ndarray, h: float, margin: float = 0.0) -> BoxGrid:
        """The smallest grid of spacing ``h`` covering ``[lo - margin, hi + margin]``, centred."""
        lo = np.asarray(lo, float) - margin
        hi = np.asarray(hi, float) + margin
        shape = np.maximum(np.ceil((hi - lo) / h - 1e-9).astype(int), 1)
        origin = 0.5 * (lo + hi) - 0.5 * h * shape
        return cls(origin, float(h), tuple(int(s) for s in shape))

    @property
    def point_shape(self) -> tuple[int, int, int]:
        return tuple(s + 1 for s in self.shape)

    @property
    def n_points(self) -> int:
        return int(np.prod(self.point_shape))

    @property
    def n_tets(self) -> int:
        return 6 * int(np.prod(self.shape))

    def _vertex_index(self, ijk: np.ndarray) -> np.ndarray:
        _, ny, nz = self.point_shape
        return (ijk[..., 0] * ny + ijk[..., 1]) * nz + ijk[..., 2]

    @cached_property
    def mesh(self) -> TetMesh:
        """The grid as a :class:`TetMesh` (cells numbered ``6 * cube + kuhn``)."""
        axes = [self.origin[d] + self.h * np.arange(self.point_shape[d]) for d in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        cubes = np.stack(
            np.meshgrid(*[np.arange(s) for s in self.shape], indexing="ij"), axis=-1
        ).reshape(-1, 1, 1, 3)
        tets = self._vertex_index(cubes + _CORNERS[None]).reshape(-1, 4)
        # Odd permutations give left-handed tetrahedra: swap two vertices to orient them.
        neg = signed_volumes(pts, tets) < 0
        tets[neg] = tets[neg][:, [0, 2, 1, 3]]
        return TetMesh(pts, tets)

    @cached_property
    def is_boundary_point(self) -> np.ndarray:
        """(n_points,) bool: vertices on the outer faces of the box."""
        ijk = np.stack(
            np.meshgrid(*[np.arange(s) for s in self.point_shape], indexing="ij"), axis=-1
        ).reshape(-1, 3)
        return ((ijk == 0) | (ijk == np.array(self.shape))).any(axis=1)

    def locate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The containing cell of each point.

        Parameters
        ----------
        x : (q, 3) float64, query points; points outside the box are clamped onto it.

        Returns
        -------
        cells : (q,) int64, cell indices into ``mesh.tets``.
        vertices : (q, 4) int64, the cell's vertices, in the order of ``bary``.
        bary : (q, 4) float64, barycentric coordinates (non-negative, summing to 1).
        """
        s = (np.asarray(x, float) - self.origin) / self.h
        hi = np.array(self.shape)
        s = np.clip(s, 0.0, hi)
        cube = np.minimum(np.floor(s).astype(np.int64), hi - 1)
        u = s - cube
        order = np.argsort(-u, axis=1, kind="stable")  # u[p0] >= u[p1] >= u[p2]
        us = np.take_along_axis(u, order, axis=1)
        bary = np.stack([1 - us[:, 0], us[:, 0] - us[:, 1], us[:, 1] - us[:, 2], us[:, 2]], 1)
        kuhn = _perm_index(order)
        verts = self._vertex_index(cube[:, None, :] + _CORNERS[kuhn])
        flat = (cube[:, 0] * self.shape[1] + cube[:, 1]) * self.shape[2] + cube[:, 2]
        return 6 * flat + kuhn, verts, bary

    def interpolate(self, values: np.ndarray, x: np.ndarray) -> np.ndarray:
        """P1 interpolation of vertex ``values (n_points[, c])`` at points ``x (q, 3)``."""
        _, verts, bary = self.locate(x)
        v = values[verts]
        return np.einsum("qi,qi...->q...", bary, v)


def _perm_index(order: np.ndarray) -> np.ndarray:
    """Index into ``_PERMS`` of each row of ``order (q, 3)``."""
    code = order[:, 0] * 9 + order[:, 1] * 3 + order[:, 2]
    lut = np.full(27, -1, dtype=np.int64)
    for p, i in _PERM_INDEX.items():
        lut[p[0] * 9 + p[1] * 3 + p[2]] = i
    return lut[code]
