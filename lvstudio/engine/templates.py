"""Template tetrahedral meshes: the shipped unit balls, refined balls, and user meshes.

Built-in names (radius 1, centred at the origin):

- ``ball-3.8k``: 3,856 vertices (the thesis's ball had 3,827), shipped;
- ``ball-27.6k``: 27,579 vertices (the thesis's 27,593), shipped;
- ``ball-200k``: ~207k vertices, ``ball-27.6k`` refined by :func:`~.refine.refine_ball` on
  first use, then cached in memory and under ``$XDG_CACHE_HOME/lvstudio`` (~20 s once).

Aliases: ``3.8k``, ``27.6k``, ``200k`` and ``refined``. Any other argument is a path to a
tetrahedral mesh in a format meshio reads (``.vtu``, ``.msh``, ``.xdmf``, ``.mesh``, ``.xml``,
...) or a template ``.npz``. Shipped templates are ``.npz`` files with ``points (n, 3)
float64`` and ``tets (m, 4) int32`` (``scripts/make_templates.py`` makes them); they load in a
few milliseconds.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
from pathlib import Path

import meshio
import numpy as np

from .assets import asset_path
from .atomic import atomic_path
from .errors import InputError
from .refine import refine_ball
from .tetmesh import TetMesh, all_faces, unique_rows
from .tolerances import TOL

log = logging.getLogger(__name__)

#: Shipped template name -> file name in ``assets/templates``.
TEMPLATE_FILES = {"ball-3.8k": "ball-3.8k.npz", "ball-27.6k": "ball-27.6k.npz"}
#: Templates made on demand: name -> (source template, recipe version in the cache key).
REFINED = {"ball-200k": ("ball-27.6k", "refine_ball-1")}
ALIASES = {"3.8k": "ball-3.8k", "27.6k": "ball-27.6k", "200k": "ball-200k"}
ALIASES["refined"] = "ball-200k"
#: The template a fit may flow first and carry over (:func:`.locate.prolongation_matrix`):
#: the flow only brings the boundary near the target, which snapping then finishes.
COARSE = {"ball-27.6k": "ball-3.8k", "ball-200k": "ball-3.8k"}


def template_names() -> list[str]:
    """The built-in template names, smallest first."""
    return [*TEMPLATE_FILES, *REFINED]


def coarse_companion(name_or_path: str | os.PathLike) -> str | None:
    """The coarser built-in template to flow in place of ``name_or_path``, or ``None`` (the
    coarsest template and user meshes have none)."""
    key = str(name_or_path)
    return COARSE.get(ALIASES.get(key, key))


def load_template(name_or_path: str | os.PathLike) -> TetMesh:
    """A template mesh by built-in name or alias, or read from a file.

    Raises
    ------
    InputError
        If the file does not exist, cannot be read, holds no tetrahedra, or has degenerate or
        overlapping cells; the message names the file.
    """
    key = str(name_or_path)
    name = ALIASES.get(key, key)
    if name in TEMPLATE_FILES or name in REFINED:
        return _builtin(name)
    return read_tet_mesh(name_or_path)


def clear_cache() -> None:
    """Forget the templates loaded so far (the disk cache stays)."""
    _builtin.cache_clear()


@functools.cache
def _builtin(name: str) -> TetMesh:
    if name in TEMPLATE_FILES:
        return _read_npz(asset_path("templates", TEMPLATE_FILES[name]))
    source, recipe = REFINED[name]
    src_path = asset_path("templates", TEMPLATE_FILES[source])
    digest = hashlib.sha256(src_path.read_bytes() + recipe.encode()).hexdigest()[:16]
    cached = cache_dir() / f"{name}-{digest}.npz"
    if cached.is_file():
        try:
            return _read_npz(cached)
        except InputError as err:
            log.warning("ignoring a damaged cache file: %s", err)
    log.info("making %s from %s (cached afterwards in %s)", name, source, cached.parent)
    mesh = refine_ball(_builtin(source))
    try:
        cached.parent.mkdir(parents=True, exist_ok=True)
        save_template(mesh, cached)
    except (OSError, InputError) as err:
        log.warning("could not cache %s: %s", name, err)
    return mesh


def cache_dir() -> Path:
    """Where templates made on demand are kept: ``$XDG_CACHE_HOME/lvstudio`` or
    ``~/.cache/lvstudio``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "lvstudio"


def save_template(mesh: TetMesh, path: str | os.PathLike) -> None:
    """Write ``mesh`` as a compressed template ``.npz`` (``points`` float64, ``tets`` int32),
    atomically."""
    tets = mesh.tets.astype(np.int32 if mesh.n_points < 2**31 else np.int64)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, points=mesh.points, tets=tets)


def _read_npz(path: Path) -> TetMesh:
    try:
        with np.load(path) as data:
            return TetMesh(data["points"], data["tets"])
    except (OSError, KeyError, ValueError) as err:
        raise InputError(f"{path}: not a template mesh ({err})") from err


def read_tet_mesh(path: str | os.PathLike) -> TetMesh:
    """Read a user's tetrahedral mesh and make it a valid template.

    Keeps only the linear tetrahedra (``tetra`` cells), orients every cell positively and drops
    the vertices no cell uses.

    Raises
    ------
    InputError
        If the file is missing or unreadable, has no tetrahedra, has a degenerate cell, or has
        cells that overlap (fold over each other) or a face shared by more than two cells.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.suffix == ".npz":
        return _checked(_read_npz(path), path)
    read = _READERS.get(path.suffix.lower())
    if read is None:
        known = ", ".join(sorted(_READERS))
        raise InputError(f"{path}: unknown mesh format {path.suffix!r} (known: {known}, .npz)")
    try:
        m = read(str(path))
    except Exception as err:  # the readers raise anything from ReadError to KeyError
        raise InputError(f"{path}: cannot read a mesh ({type(err).__name__}: {err})") from err
    blocks = [c.data for c in m.cells if c.type == "tetra"]
    if not blocks:
        kinds = ", ".join(sorted({c.type for c in m.cells})) or "none"
        raise InputError(f"{path}: no tetrahedra (cell types: {kinds})")
    tets = np.concatenate(blocks).astype(np.int64)
    points = np.asarray(m.points, dtype=np.float64)
    if points.shape[1] != 3:
        raise InputError(f"{path}: points have {points.shape[1]} coordinates, expected 3")
    used, inverse = np.unique(tets, return_inverse=True)
    return _checked(TetMesh(points[used], inverse.reshape(-1, 4)), path)


# The formats' own readers: meshio.read() prints and calls sys.exit(1) on a file it cannot read.
_READERS = {
    ".vtu": meshio.vtu.read,
    ".vtk": meshio.vtk.read,
    ".msh": meshio.gmsh.read,
    ".xdmf": meshio.xdmf.read,
    ".xmf": meshio.xdmf.read,
    ".xml": meshio.dolfin.read,
    ".mesh": meshio.medit.read,
    ".meshb": meshio.medit.read,
    ".inp": meshio.abaqus.read,
    ".med": meshio.med.read,
    ".e": meshio.exodus.read,
    ".exo": meshio.exodus.read,
    ".ele": meshio.tetgen.read,
    ".node": meshio.tetgen.read,
    ".vol": meshio.netgen.read,
    ".su2": meshio.su2.read,
    ".ugrid": meshio.ugrid.read,
    ".avs": meshio.avsucd.read,
    ".f3grid": meshio.flac3d.read,
    ".bdf": meshio.nastran.read,
    ".nas": meshio.nastran.read,
}


def _checked(mesh: TetMesh, path: Path) -> TetMesh:
    """``mesh`` with every cell positive; InputError on degenerate or overlapping cells."""
    vol = mesh.signed_volumes
    floor = TOL.inverted * np.abs(vol).mean()
    bad = np.flatnonzero(np.abs(vol) <= floor)
    if len(bad):
        raise InputError(
            f"{path}: {len(bad)} degenerate cell(s), e.g. cell {bad[0]} "
            f"{mesh.tets[bad[0]].tolist()} has volume {vol[bad[0]]:.3g}"
        )
    tets = mesh.tets.copy()
    tets[vol < 0] = tets[vol < 0][:, [1, 0, 2, 3]]
    _check_manifold(tets, path)
    return TetMesh(mesh.points, tets)


def _check_manifold(tets: np.ndarray, path: Path) -> None:
    """Two positive cells sharing a face list it with opposite orientations, unless they lie on
    the same side of it, i.e. overlap."""
    faces = all_faces(tets)
    order = np.argsort(faces, axis=1)
    key = np.take_along_axis(faces, order, axis=1)
    # Parity of the sorting permutation: even and odd copies of a face have opposite normals.
    parity = (order[:, 0] > order[:, 1]) ^ (order[:, 0] > order[:, 2]) ^ (order[:, 1] > order[:, 2])
    _, inverse, counts = unique_rows(key, return_inverse=True, return_counts=True)
    if counts.max(initial=0) > 2:
        f = int(np.flatnonzero(counts[inverse] > 2)[0])
        raise InputError(f"{path}: face {key[f].tolist()} is shared by more than two cells")
    odd = np.bincount(inverse, parity, minlength=len(counts))
    same = (counts == 2) & (odd != 1)
    if same.any():
        cells = np.flatnonzero(same[inverse]) // 4
        raise InputError(
            f"{path}: cells {cells[0]} and {cells[1]} overlap (they lie on the same side of "
            f"their shared face {key[np.flatnonzero(same[inverse])[0]].tolist()}): the mesh "
            "folds over itself"
        )
