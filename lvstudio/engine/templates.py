"""Template tetrahedral meshes: unit balls, prolate spheroids, refined templates, user meshes.

Built-in shapes (:data:`SHAPES`), all of the unit ball's volume 4/3 pi, centred at the origin:

- ``ball``: the unit ball;
- ``prolate1.5``, ``prolate2``, ``prolate2.5``, ``prolate3``: prolate spheroids of aspect ratio
  ``k`` = 1.5, 2, 2.5, 3, semi-axes ``(k, 1, 1) / k^(1/3)``, long axis along x.

A template placed on the target's inertia ellipsoid is stretched by the ratio of the two
ellipsoids' axes, and vertex moves cannot undo a uniform stretch: placed on the CT sample's LV
(inertia semi-axes 2.5 : 1.2 : 1), the 27.6k ball's mean quality drops from 0.91 to 0.67, the
2.5 spheroid's only to 0.90. :func:`choose_template` picks the shape for a target.

Each shape comes in three sizes, named ``<shape>-<size>``:

- ``-3.8k``: ~3.8k vertices (the ball: 3,856; the thesis's ball had 3,827), shipped;
- ``-27.6k``: ~27.6k vertices (the ball: 27,359; the thesis's 27,593), shipped. The spheroids'
  are graded (:data:`GRADED`): 1.3 times finer near the surface in a cap round each pole,
  where the placement puts the base with its orifices and the apex, so they have 31.6k-34.6k;
  the uniform ones' boundary edges (2.5 % of the length scale) were coarser than the ridge
  between the aortic and mitral rims (about 2 % in radius);
- ``-200k``: ~200k vertices, made from ``-27.6k`` on first use, then cached in memory and under
  ``$XDG_CACHE_HOME/lvstudio`` (tens of seconds, once).

The sizes are nested (:data:`NESTED`), but for the graded templates and their uniform 3.8k
companions (the flow's motion is carried over by the P1 weights of the graded template's
vertices in the companion's cells, saved with it): each is the red refinement
(:func:`refine_spheroid`) of the next smaller one, with the new boundary vertices put on the
analytic surface and then every vertex moved a little by the quality optimiser. The first
``n_coarse`` vertices of a refined template are the coarse vertices in order, vertex
``n_coarse + i`` is (up to those moves) the midpoint of coarse edge ``edge_parents[i]``, and
cell ``8 k + j`` lies in coarse cell ``k``: :func:`load_refinement`, :func:`prolongation`.

Aliases: ``3.8k``, ``27.6k``, ``200k`` and ``refined`` name the ball; a shape alone
(``prolate2.5``) its 27.6k template.

``auto``, ``auto-3.8k``, ``auto-27.6k`` and ``auto-200k`` (:data:`AUTO`) mean "the shape that
suits the target, in that size" (``auto`` = ``auto-27.6k``). :func:`load_template` cannot
resolve them, as it does not see the target: the pipeline first calls
:func:`resolve_template` (that is, :func:`choose_template` on the target's moments).

Any other argument is a path to a tetrahedral mesh in a format meshio reads (``.vtu``,
``.msh``, ``.xdmf``, ``.mesh``, ``.xml``, ...) or a template ``.npz``. Shipped templates are
``.npz`` files with ``points (n, 3) float64``, ``tets (m, 4) int32``, for a nested one
``edge_parents (n - n_coarse, 2) int32``, and what a fit would otherwise derive from them in
every process (:func:`template_facts`: boundary facets, moments, a graded template's companion
weights); ``scripts/make_templates.py`` makes them. They load in ~3 ms (3.8k) or ~25 ms
(27.6k).
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import logging
import os
from pathlib import Path

import meshio
import numpy as np
import scipy.sparse as sp

from ._arrays import frozen
from .assets import asset_path
from .atomic import atomic_path
from .errors import InputError, ParameterError
from .locate import p1_weights, weights_matrix
from .optimize import Projector, smooth_quality, untangle
from .placement import SolidMoments, mesh_moments
from .refine import Refinement, refine_uniform
from .tetmesh import TetMesh, all_faces, boundary_facets, unique_edges, unique_rows
from .tolerances import TOL

log = logging.getLogger(__name__)

#: Built-in shape -> aspect ratio ``k`` (long semi-axis over the two equal short ones).
SHAPES = {"ball": 1.0, "prolate1.5": 1.5, "prolate2": 2.0, "prolate2.5": 2.5, "prolate3": 3.0}
#: Template sizes, smallest first; each is the uniform refinement of the previous one.
SIZES = ("3.8k", "27.6k", "200k")
#: Shipped template name -> file name in ``assets/templates``.
TEMPLATE_FILES = {f"{s}-{z}": f"{s}-{z}.npz" for s in SHAPES for z in SIZES[:2]}
#: Templates made on demand: name -> (source template, recipe version in the cache key).
REFINED = {f"{s}-200k": (f"{s}-27.6k", "refine_spheroid-1") for s in SHAPES}
#: Shapes whose 27.6k template is graded: finer towards both ends of the long axis, where the
#: placement puts the base (the orifices) and the apex (``scripts/make_templates.py``).
GRADED = tuple(s for s in SHAPES if s != "ball")
#: Refined template -> the template it is the uniform refinement of. A graded template is not
#: nested in its uniform 3.8k companion (the flow's motion is carried over by the P1 weights of
#: its vertices in the companion's cells, saved with it: :func:`template_facts`).
NESTED = {
    f"{s}-{b}": f"{s}-{a}"
    for s in SHAPES
    for a, b in itertools.pairwise(SIZES)
    if not (s in GRADED and b == "27.6k")
}
#: The template a fit may flow first and carry over (:func:`prolongation`):
#: the flow only brings the boundary near the target, which snapping then finishes.
COARSE = {f"{s}-{z}": f"{s}-{SIZES[0]}" for s in SHAPES for z in SIZES[1:]}
ALIASES = {z: f"ball-{z}" for z in SIZES} | {"refined": "ball-200k"}
ALIASES |= {s: f"{s}-27.6k" for s in SHAPES}
#: Template names chosen from the target (:func:`resolve_template`) -> the size they stand for.
AUTO = {"auto": "27.6k"} | {f"auto-{z}": z for z in SIZES}
#: Targets whose inertia aspect ratio (:func:`aspect_ratio`) is below this get the ball. On
#: spheroidal targets the placed ball and 1.5 spheroid tie in mean quality at ~1.23, the log
#: midpoint sqrt(1.5) (``scripts/make_templates.py --stretch``: 0.8950 vs 0.8986 at 1.25); on
#: triaxial ones the ball keeps up longer, as it needs no long axis (the thesis's 0.8 : 0.7 : 0.6
#: ellipsoid, aspect 1.234: 0.8919 vs 0.8906), so the ball's band ends a little above.
BALL_MAX_ASPECT = 1.25


def template_names() -> list[str]:
    """The built-in template names: shape by shape (the ball first), smallest first."""
    return [f"{s}-{z}" for s in SHAPES for z in SIZES]


def semi_axes(shape: str) -> np.ndarray:
    """(3,) float64 semi-axes of a built-in shape, ``(k, 1, 1) / k^(1/3)``, longest first."""
    k = SHAPES[shape]
    return np.array([k, 1.0, 1.0]) / np.cbrt(k)


def spheroid_projector(axes) -> Projector:
    """The map of points ``(q, 3)`` onto the centred ellipsoid of semi-axes ``axes (3,)`` along
    the ray from its centre: exact to rounding, and the identity on the surface."""
    a = np.asarray(axes, dtype=np.float64)

    def project(p: np.ndarray) -> np.ndarray:
        u = p / a
        return p / np.sqrt(np.einsum("ij,ij->i", u, u))[:, None]

    return project


def refine_spheroid(mesh: TetMesh, axes, iterations: int = 5) -> Refinement:
    """Refine a meshed centred ellipsoid uniformly, keeping its boundary on the ellipsoid.

    Like :func:`.refine.refine_ball` for an ellipsoid of semi-axes ``axes (3,)`` along x, y, z:
    the boundary vertices are put on it radially, any cell this inverts is untangled, and
    ``iterations`` sweeps of the quality optimiser follow, boundary vertices sliding on it.

    Returns
    -------
    The :class:`.refine.Refinement` (``8 m`` cells) at the optimised positions; its vertex and
    cell numbering is :func:`.refine.refine_uniform`'s.
    """
    project = spheroid_projector(axes)
    ref = refine_uniform(mesh)
    points = ref.mesh.points.copy()
    bnd = ref.mesh.boundary_vertices()
    points[bnd] = project(points[bnd])
    fine = ref.mesh.with_points(points)
    free = np.ones(fine.n_points, dtype=bool)
    if np.any(fine.quality() <= 0):
        fine = untangle(fine, free, project=project)
    fine = smooth_quality(fine, free, iterations=iterations, project=project)
    return Refinement(fine, ref.edge_parents, ref.parent_cell)


def aspect_ratio(moments: SolidMoments) -> float:
    """``a1 / sqrt(a2 a3)`` of the inertia semi-axes ``a1 >= a2 >= a3``: 1 for a ball, ``k``
    for the spheroid of aspect ``k``."""
    a = moments.axes[0]
    return float(a[0] / np.sqrt(a[1] * a[2]))


def choose_template(moments: SolidMoments, size: str = "27.6k") -> str:
    """The built-in template of ``size`` whose shape suits a target of these ``moments``.

    The prolate spheroid whose aspect ratio is closest in log to the target's
    (:func:`aspect_ratio`), or the ball below :data:`BALL_MAX_ASPECT`.

    Raises
    ------
    ParameterError
        If ``size`` is not one of :data:`SIZES`.
    """
    if size not in SIZES:
        raise ParameterError(f"template size {size!r} is not one of {', '.join(SIZES)}")
    r = aspect_ratio(moments)
    if r < BALL_MAX_ASPECT:
        shape = "ball"
    else:
        shape = min((s for s in SHAPES if s != "ball"), key=lambda s: abs(np.log(r / SHAPES[s])))
    log.info("target aspect ratio %.3f: template %s-%s", r, shape, size)
    return f"{shape}-{size}"


def resolve_template(name_or_path: str | os.PathLike, moments: SolidMoments) -> str | os.PathLike:
    """``name_or_path`` with an :data:`AUTO` name replaced by :func:`choose_template`'s choice
    for a target of these ``moments``; anything else is returned unchanged."""
    size = AUTO.get(str(name_or_path))
    return name_or_path if size is None else choose_template(moments, size)


def coarse_companion(name_or_path: str | os.PathLike) -> str | None:
    """The coarser built-in template to flow in place of ``name_or_path``, or ``None`` (the
    coarsest templates and user meshes have none)."""
    return COARSE.get(_canonical(name_or_path))


def _canonical(name_or_path: str | os.PathLike) -> str:
    key = str(name_or_path)
    return ALIASES.get(key, key)


def load_template(name_or_path: str | os.PathLike) -> TetMesh:
    """A template mesh by built-in name or alias, or read from a file.

    Raises
    ------
    InputError
        If ``name_or_path`` is an :data:`AUTO` name (resolve it first), or the file does not
        exist, cannot be read, holds no tetrahedra, or has degenerate or overlapping cells; the
        message names the file.
    """
    if str(name_or_path) in AUTO:
        raise InputError(
            f"template {str(name_or_path)!r} is chosen from the target: resolve it with "
            "resolve_template(name, target.moments) before loading"
        )
    name = _canonical(name_or_path)
    if name in TEMPLATE_FILES or name in REFINED:
        return _builtin(name)
    return read_tet_mesh(name_or_path)


def load_refinement(name: str) -> tuple[str, Refinement]:
    """``(coarse_name, refinement)``: the built-in template ``name`` (or alias) as the uniform
    refinement of ``coarse_name`` (:data:`NESTED`). ``refinement.mesh`` is
    ``load_template(name)``; its ``edge_parents (n_fine - n_coarse, 2) int64`` and
    ``parent_cell (8 m_coarse,) int64`` are read-only.

    Raises
    ------
    InputError
        If ``name`` is not a refined built-in template.
    """
    key = _canonical(name)
    if key not in NESTED:
        raise InputError(
            f"template {str(name)!r} is not the refinement of a built-in template "
            f"(refined templates: {', '.join(NESTED)})"
        )
    return NESTED[key], _refinement(key)


def prolongation(fine: str, coarse: str | None = None) -> sp.csr_matrix:
    """``P (n_fine, n_coarse)``: coarse vertex values to the vertices of the built-in template
    ``fine``, down the chain of its refinements and its graded step to ``coarse`` (default:
    the coarse companion); rows sum to 1.

    A refinement takes a coarse vertex's value or the mean of a coarse edge's two: exact P1
    interpolation at the nominal (unoptimised) positions, which for the shipped templates
    differs from :func:`.locate.prolongation_matrix` at the moved positions by a fraction of
    the vertex moves times the field's gradient. A graded template, which is not nested in its
    companion, carries the P1 weights of its vertices in the companion's cells
    (:func:`save_template`): exact P1 interpolation at its positions.

    Raises
    ------
    InputError
        If ``coarse`` is not ``fine`` or down its chain (or, without ``coarse``, if ``fine``
        has no coarse companion).
    """
    name = _canonical(fine)
    target = _canonical(coarse) if coarse is not None else coarse_companion(name)
    if target is None:
        raise InputError(f"template {str(fine)!r} has no coarse companion")
    if not carried_from(name, target):
        raise InputError(f"template {str(fine)!r} is not carried from {target!r}")
    P = sp.identity(load_template(name).n_points, format="csr")
    while name != target:
        if name in NESTED:
            parent, ref = load_refinement(name)
            nc, ne = ref.n_coarse, len(ref.edge_parents)
            rows = np.concatenate([np.arange(nc), np.repeat(nc + np.arange(ne), 2)])
            cols = np.concatenate([np.arange(nc), ref.edge_parents.ravel()])
            vals = np.concatenate([np.ones(nc), np.full(2 * ne, 0.5)])
            step = sp.csr_matrix((vals, (rows, cols)), shape=(nc + ne, nc))
        else:
            parent = COARSE[name]
            step = weights_matrix(*_companion_weights(name), load_template(parent).n_points)
        P = P @ step
        name = parent
    return P.tocsr()


def carried_from(fine: str, coarse: str) -> bool:
    """Whether :func:`prolongation` carries values of the built-in template ``coarse`` to
    ``fine``: ``coarse`` is ``fine``, one of its ancestors in :data:`NESTED`, or the companion
    of a graded template in that chain."""
    name, target = _canonical(fine), _canonical(coarse)
    while name != target and (name in NESTED or name in _GRADED_STEP):
        name = NESTED.get(name) or COARSE[name]
    return name == target


def _companion_weights(name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (n, 4), weights (n, 4))``: the P1 weights of the graded template ``name``'s
    vertices in the cells of its coarse companion."""
    facts = _builtin_and_facts(name)[1]
    return facts["companion_vertices"], facts["companion_weights"]


def stored_moments(name_or_path: str | os.PathLike) -> SolidMoments | None:
    """:func:`.placement.mesh_moments` of a built-in template, as saved with it; ``None`` for
    a template read from a user's file."""
    name = _canonical(name_or_path)
    if name not in TEMPLATE_FILES and name not in REFINED:
        return None
    f = _builtin_and_facts(name)[1]
    return SolidMoments(float(f["volume"]), f["centroid"], f["covariance"], f["third_moment"])


def clear_cache() -> None:
    """Forget the templates loaded so far (the disk cache stays)."""
    _refinement.cache_clear()
    _builtin_and_facts.cache_clear()


def _builtin(name: str) -> TetMesh:
    return _builtin_and_facts(name)[0]


@functools.cache
def _builtin_and_facts(name: str) -> tuple[TetMesh, dict[str, np.ndarray]]:
    """A built-in template and its :func:`template_facts`, as saved with it; its boundary
    facets are the mesh's own (``TetMesh.boundary_facets`` does not derive them again)."""
    if name in TEMPLATE_FILES:
        mesh, facts = _read_npz(asset_path("templates", TEMPLATE_FILES[name]), facts=True)
    else:
        mesh, facts = _made_on_demand(name)
    mesh.topology("facets", lambda _: facts["facets"])
    return mesh, facts


def _made_on_demand(name: str) -> tuple[TetMesh, dict[str, np.ndarray]]:
    source, recipe = REFINED[name]
    src_path = asset_path("templates", TEMPLATE_FILES[source])
    digest = hashlib.sha256(src_path.read_bytes() + recipe.encode()).hexdigest()[:16]
    cached = cache_dir() / f"{name}-{digest}.npz"
    if cached.is_file():
        try:
            return _read_npz(cached, facts=True)
        except InputError as err:
            log.warning("ignoring a damaged cache file: %s", err)
    log.info("making %s from %s (cached afterwards in %s)", name, source, cached.parent)
    mesh = refine_spheroid(_builtin(source), semi_axes(source.rsplit("-", 1)[0])).mesh
    try:
        cached.parent.mkdir(parents=True, exist_ok=True)
        save_template(mesh, cached)
    except (OSError, InputError) as err:
        log.warning("could not cache %s: %s", name, err)
        return mesh, template_facts(mesh)
    return _read_npz(cached, facts=True)


@functools.cache
def _refinement(name: str) -> Refinement:
    fine, coarse = _builtin(name), _builtin(NESTED[name])
    if name in TEMPLATE_FILES:
        path = asset_path("templates", TEMPLATE_FILES[name])
        edges = np.asarray(_read_npz(path, "edge_parents"), dtype=np.int64)
        if len(edges) != fine.n_points - coarse.n_points or fine.n_tets != 8 * coarse.n_tets:
            raise InputError(f"{path}: not the uniform refinement of template {NESTED[name]}")
    else:
        # Made by refine_uniform, whose new vertices follow the sorted unique coarse edges.
        edges = unique_edges(coarse.tets)
    parent_cell = np.repeat(np.arange(coarse.n_tets), 8)
    return Refinement(fine, frozen(edges), frozen(parent_cell))


def cache_dir() -> Path:
    """Where templates made on demand are kept: ``$XDG_CACHE_HOME/lvstudio`` or
    ``~/.cache/lvstudio``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "lvstudio"


def save_template(
    mesh: TetMesh,
    path: str | os.PathLike,
    edge_parents: np.ndarray | None = None,
    companion: TetMesh | None = None,
) -> None:
    """Write ``mesh`` as a compressed template ``.npz`` (``points`` float64, ``tets`` int32,
    and ``edge_parents (e, 2)`` int32 if given) with its :func:`template_facts`, atomically."""
    itype = np.int32 if mesh.n_points < 2**31 else np.int64
    arrays = {"points": mesh.points, "tets": mesh.tets.astype(itype)}
    if edge_parents is not None:
        arrays["edge_parents"] = np.asarray(edge_parents).astype(itype)
    for key, value in template_facts(mesh, companion).items():
        arrays[key] = value.astype(itype) if value.dtype.kind == "i" else value
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)


#: What :func:`save_template` may keep beside a template's mesh (:func:`template_facts`).
_FACTS = ("facets", "volume", "centroid", "covariance", "third_moment")
_FACTS += ("companion_vertices", "companion_weights")
#: Graded templates: not nested in their coarse companion, they keep the P1 weights of their
#: vertices in its cells (``companion_vertices``, ``companion_weights``).
_GRADED_STEP = {f"{s}-27.6k" for s in GRADED}


def template_facts(mesh: TetMesh, companion: TetMesh | None = None) -> dict[str, np.ndarray]:
    """What a fit derives from a template alone, kept with it so that a fit need not derive it
    again in every process (0.6-0.9 s for a 27.6k template): its boundary facets, its
    :func:`.placement.mesh_moments` and, with a ``companion``, the P1 weights of its vertices
    in the companion's cells (:func:`.locate.p1_weights`)."""
    m = mesh_moments(mesh)
    facts = {
        "facets": boundary_facets(mesh.tets),
        "volume": np.float64(m.volume),
        "centroid": m.centroid,
        "covariance": m.covariance,
        "third_moment": m.third,
    }
    if companion is not None:
        facts["companion_vertices"], facts["companion_weights"] = p1_weights(companion, mesh.points)
    return facts


def _read_npz(path: Path, key: str | None = None, facts: bool = False):
    """The template mesh in ``path``, or only its array ``key``; with ``facts``, the mesh and
    the :func:`template_facts` saved with it (read-only, indices as int64), in one read."""
    try:
        with np.load(path) as data:
            if key is not None:
                return data[key]
            mesh = TetMesh(data["points"], data["tets"])
            saved = {k: data[k] for k in _FACTS if facts and k in data.files}
    except (OSError, KeyError, ValueError) as err:
        raise InputError(f"{path}: not a template mesh ({err})") from err
    if not facts:
        return mesh
    return mesh, {
        k: frozen(v.astype(np.int64) if v.dtype.kind == "i" else v) for k, v in saved.items()
    }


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
