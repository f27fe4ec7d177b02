"""Validation helpers for the frozen array dataclasses (points, faces, tets)."""

from __future__ import annotations

import numpy as np


def frozen(a: np.ndarray) -> np.ndarray:
    """Return ``a`` made read-only, so that a frozen dataclass really is immutable."""
    a = np.asarray(a)
    if a.flags.writeable:
        a = a.copy() if not a.flags.owndata else a
        a.setflags(write=False)
    return a


def ramp(counts: np.ndarray) -> np.ndarray:
    """(counts.sum(),) int64: ``0 .. c-1`` for each ``c`` in ``counts``, concatenated (with
    ``np.repeat(starts, counts)`` added: the indices of the runs ``starts[i] + 0 .. c-1``)."""
    return np.arange(counts.sum(), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)


def as_points(points, name: str = "points") -> np.ndarray:
    """``(n, 3) float64`` finite coordinates, read-only."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = int(np.flatnonzero(~np.isfinite(p).all(axis=1))[0])
        raise ValueError(f"{name}[{bad}] = {p[bad].tolist()} is not finite")
    return frozen(p)


def as_cells(cells, n_points: int, width: int, name: str) -> np.ndarray:
    """``(m, width) int64`` indices into ``n_points`` points, read-only."""
    c = np.ascontiguousarray(cells, dtype=np.int64)
    if c.ndim != 2 or c.shape[1] != width:
        if c.size == 0:
            c = c.reshape(0, width)
        else:
            raise ValueError(f"{name} must have shape (m, {width}), got {c.shape}")
    if c.size and (c.min() < 0 or c.max() >= n_points):
        bad = int(np.flatnonzero((c < 0).any(axis=1) | (c >= n_points).any(axis=1))[0])
        raise ValueError(f"{name}[{bad}] = {c[bad].tolist()} indexes outside the {n_points} points")
    return frozen(c)


def as_per_cell(values, n: int, dtype, name: str) -> np.ndarray | None:
    """``(n,)`` array of ``dtype`` (or ``None``), read-only."""
    if values is None:
        return None
    v = np.ascontiguousarray(values, dtype=dtype)
    if v.shape != (n,):
        raise ValueError(f"len({name}) = {v.shape}, but there are {n} cells")
    return frozen(v)
