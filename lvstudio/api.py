"""The Python API: what the CLI does, callable from scripts and notebooks.

>>> import lvstudio
>>> result = lvstudio.fit("assets/samples/wholeheart_ct.off", faces="13036-19553",
...                       overrides={"template": "3.8k"})          # doctest: +SKIP
>>> result.report["quality"]["min"], result.mesh.n_points            # doctest: +SKIP
>>> lvstudio.write_fit(result, "lv.vtu")                              # doctest: +SKIP

Units are the input file's (millimetres for patient data); every length parameter is given
relative to the target's length scale ``L`` (its volume-equivalent diameter), so the defaults
serve any unit. Arrays follow one layout: ``points (n, 3) float64``, ``tets (m, 4) int64``.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import os
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from threadpoolctl import threadpool_limits

from .engine.errors import InputError
from .engine.events import Event, run_to_end
from .engine.params import FitParams, resolve
from .engine.pipeline import FitResult, check_valid, fit_events
from .engine.surface import Surface
from .engine.surface_io import read_surface
from .engine.target import Target, make_target
from .engine.tetmesh import TetMesh

__all__ = [
    "FitParams",
    "FitResult",
    "Target",
    "check_output",
    "file_sha256",
    "fit",
    "fit_file",
    "load_target",
    "output_paths",
    "read_surface",
    "write_fit",
]


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex), recorded in every report."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _import_in_background(*modules: str) -> None:
    """Start importing ``modules`` on a thread of their own.

    The fit's array work releases the GIL for most of its time, so on a second core the
    import of what is only needed once the fit is done (matplotlib, for the plot: 0.3 s)
    runs during the fit instead of after it. An import that fails here is left for the
    caller's own import of the module to report.
    """

    def run():
        for name in modules:
            with contextlib.suppress(Exception):
                importlib.import_module(name)

    threading.Thread(target=run, name="lvstudio-imports").start()


def load_target(
    source: str | os.PathLike | Surface,
    faces: str | Sequence[int] | None = None,
    labels: Sequence[int] | None = None,
    one_based: bool = False,
) -> Target:
    """Read a surface file (or take a :class:`Surface`), extract the LV by face ranges or
    labels, cap its orifices and tag it: the target of a fit."""
    surface = source if isinstance(source, Surface) else read_surface(source)
    return make_target(surface, faces=faces, labels=labels, one_based=one_based)


def fit(
    target: Target | str | os.PathLike,
    faces: str | Sequence[int] | None = None,
    *,
    labels: Sequence[int] | None = None,
    params: FitParams | None = None,
    preset: str | os.PathLike | None = None,
    overrides: dict | None = None,
    template: TetMesh | None = None,
    on_event: Callable[[Event], None] | None = None,
    allow_invalid: bool = False,
) -> FitResult:
    """Fit a template to one frame's LV.

    Parameters
    ----------
    target : a :class:`Target`, or a surface file (then ``faces``/``labels`` select the LV).
    params : the parameters; or ``preset`` (a TOML file or a shipped preset's name) and
        ``overrides`` (``{"sigma": 0.1, "flow.p": 2}``) on top of the defaults.
    template : a mesh to start from as it is (e.g. a previous frame's fit), instead of
        ``params.template`` placed on the target.
    on_event : called with every :class:`~lvstudio.engine.events.Event` of the run.
    allow_invalid : return a mesh with inverted cells instead of raising ``FitError``.

    Returns
    -------
    FitResult with the mesh (file units), boundary facets and tags, fit-error map, per-cell
    quality, the report and the per-step history.
    """
    if not isinstance(target, Target):
        path = Path(target)
        target = load_target(path, faces=faces, labels=labels)
    if params is None:
        params = resolve(preset, overrides)
    # BLAS threads off for the fit: the engine's vectors are short (10^4-10^5), and with
    # threaded OpenBLAS every dot product pays a thread wake-up that on a busy 2-core machine
    # costs 100x the arithmetic; LV Studio runs frames in parallel with processes instead. One
    # thread also fixes the order of every reduction, so results repeat bit for bit.
    with threadpool_limits(limits=1, user_api="blas"):
        result = run_to_end(fit_events(target, params, template), on_event)
    check_valid(result, allow_invalid)
    return result


def check_output(path: str | os.PathLike, inputs: Sequence[str | os.PathLike] = ()) -> Path:
    """Fail before any work if ``path`` cannot be written: unknown format, an input file, or
    no writable folder to create it in. Returns it as a :class:`Path`."""
    from .engine.writers import format_of

    path = Path(path)
    for f in inputs:
        if Path(f).resolve() == path.resolve():
            raise InputError(f"{path}: the output would overwrite the input file")
    format_of(path)
    folder = path.parent.resolve()
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK):
        raise InputError(f"{path}: cannot create it ({folder} is not a writable folder)")
    return path


def output_paths(mesh_path: str | os.PathLike) -> dict[str, Path]:
    """Where :func:`write_fit` puts the report and the plot for a mesh path."""
    p = Path(mesh_path)
    return {"mesh": p, "report": p.with_suffix(".json"), "plot": p.with_suffix(".png")}


def write_fit(
    result: FitResult,
    path: str | os.PathLike,
    *,
    inputs: Sequence[str | os.PathLike] = (),
    extra_report: dict | None = None,
    gmsh_version: str | None = None,
    plot: bool = True,
) -> list[Path]:
    """Write the mesh (format by extension, with tags), its JSON report and its plot.

    Every file is written atomically; ``inputs`` are never overwritten. Returns the paths
    written.
    """
    from .engine.writers import write_report, write_volume_mesh

    where = output_paths(check_output(path, inputs))
    try:
        where["mesh"].parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{path}: cannot create its folder: {err.strerror}") from None
    forbid = tuple(inputs)
    written = write_volume_mesh(
        where["mesh"],
        result.mesh,
        result.facets,
        result.facet_tags,
        result.markers,
        point_data={"fit_error": result.fit_error},
        cell_data={"quality": result.quality},
        forbid=forbid,
        gmsh_version=gmsh_version,
    )
    report = dict(result.report)
    if extra_report:
        report |= extra_report
    report["outputs"] = [str(p) for p in written]
    written.append(write_report(where["report"], report, forbid=forbid))
    if plot and result.history:
        from .engine.plots import plot_history

        cols = {k: [row[k] for row in result.history] for k in result.history[0]}
        written.append(
            plot_history(
                where["plot"],
                cols,
                target_volume=result.report["volume"]["target"],
                title=Path(path).stem,
                forbid=forbid,
            )
        )
    return written


def fit_file(
    input_path: str | os.PathLike,
    output_path: str | os.PathLike,
    faces: str | Sequence[int] | None = None,
    labels: Sequence[int] | None = None,
    params: FitParams | None = None,
    template: TetMesh | None = None,
    allow_invalid: bool = False,
    on_event: Callable[[Event], None] | None = None,
    gmsh_version: str | None = None,
    one_based: bool = False,
) -> dict:
    """Read, extract, cap, fit and write one frame; returns the report that was written.

    The report records the input's SHA-256, the selection, every parameter and the version,
    so that a later run can tell whether this output is up to date (``--resume``).
    """
    check_output(output_path, (input_path,))  # imports the writers
    _import_in_background(f"{__package__}.engine.plots")
    params = params or FitParams()
    result = fit(
        load_target(input_path, faces=faces, labels=labels, one_based=one_based),
        params=params,
        template=template,
        on_event=on_event,
        allow_invalid=allow_invalid,
    )
    extra = {
        "input": {
            "path": str(input_path),
            "sha256": file_sha256(input_path),
            "faces": faces if isinstance(faces, str) else None,
        }
    }
    written = write_fit(
        result, output_path, inputs=(input_path,), extra_report=extra, gmsh_version=gmsh_version
    )
    report = dict(result.report) | extra
    report["outputs"] = [str(p) for p in written]
    return report
