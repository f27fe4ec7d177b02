"""Parameter sweeps: the Cartesian grid of parameter values, fitted in parallel and ranked.

``--set sigma=0.05,0.1,0.2 --set p=0,2`` is a 3 x 2 grid (the first key varies slowest); a key
given one value is a fixed override. Every point is one frame of
:func:`lvstudio.workers.batch.run_frames` (same input, its own parameters), so a sweep runs on
the same executors as a batch. Points are ranked by a criterion of :data:`CRITERIA`; the
default puts valid meshes (no inverted cell) first, then the smaller of the larger relative
Hausdorff distance (the worse of mesh->target and target->mesh), then the higher minimum
quality. Failed points come last. Everything here is Qt-free; the GUI's "Run sweep" uses it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lvstudio.engine.atomic import write_json, write_text
from lvstudio.engine.errors import InputError, ParameterError
from lvstudio.engine.params import FitParams, coerce, field_spec, resolve_key, to_toml

from .batch import FitSettings, Frame, run_frames
from .executors import Executor
from .tables import format_table, write_csv


@dataclass(frozen=True)
class Axis:
    """One varied parameter: its full key (``edge.sigma``) and its values, validated."""

    key: str
    values: tuple[Any, ...]

    @property
    def short(self) -> str:
        return self.key.split(".")[-1]


def parse_grid(items: Sequence[str]) -> tuple[list[Axis], dict[str, Any]]:
    """``["sigma=0.05,0.1", "p=2"]`` -> (axes with several values, fixed single values).

    Keys may be bare names where unambiguous; every value is checked against the parameter's
    type and range (:class:`ParameterError` names the key and the value).
    """
    axes: list[Axis] = []
    fixed: dict[str, Any] = {}
    seen: set[str] = set()
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name.strip() or not text.strip():
            raise ParameterError(f"--set {item!r}: expected key=value[,value...]")
        key = resolve_key(name.strip())
        if key in seen:
            raise ParameterError(f"--set {item!r}: {key} is given twice")
        seen.add(key)
        spec = field_spec(key)
        values = tuple(coerce(key, spec, v.strip()) for v in text.split(","))
        if len(set(values)) != len(values):
            raise ParameterError(f"--set {item!r}: a value is repeated")
        if len(values) == 1:
            fixed[key] = values[0]
        else:
            axes.append(Axis(key, values))
    return axes, fixed


def grid_points(axes: Sequence[Axis]) -> list[dict[str, Any]]:
    """Every combination of the axes' values, as ``{key: value}``, first axis slowest."""
    return [
        dict(zip([a.key for a in axes], combo, strict=True))
        for combo in itertools.product(*(a.values for a in axes))
    ]


def _num(x) -> float:
    return math.inf if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _worst_hausdorff(r: dict) -> float:
    return max(_num(r.get("hausdorff_m2t_rel")), _num(r.get("hausdorff_t2m_rel")))


def _invalid(r: dict) -> int:
    return 0 if r.get("inverted") == 0 else 1


#: name -> (what it means, sort key of an ok row; smaller is better).
CRITERIA: dict[str, tuple[str, Callable[[dict], tuple]]] = {
    "hausdorff": (
        "valid first, then the larger relative Hausdorff distance, then -min quality",
        lambda r: (_invalid(r), _worst_hausdorff(r), -_num(r.get("min_quality"))),
    ),
    "fit-max": (
        "valid first, then the largest boundary fit error / L, then -min quality",
        lambda r: (_invalid(r), _num(r.get("fit_max_rel")), -_num(r.get("min_quality"))),
    ),
    "fit-mean": (
        "valid first, then the mean boundary fit error / L, then -min quality",
        lambda r: (_invalid(r), _num(r.get("fit_mean_rel")), -_num(r.get("min_quality"))),
    ),
    "quality": (
        "valid first, then -min quality, then the larger relative Hausdorff distance",
        lambda r: (_invalid(r), -_num(r.get("min_quality")), _worst_hausdorff(r)),
    ),
    "volume": (
        "valid first, then |volume error|, then the larger relative Hausdorff distance",
        lambda r: (_invalid(r), abs(_num(r.get("volume_rel_error"))), _worst_hausdorff(r)),
    ),
}
DEFAULT_CRITERION = "hausdorff"


def rank(rows: Sequence[dict], criterion: str = DEFAULT_CRITERION) -> list[dict]:
    """``rows`` best first by ``criterion``, each with its ``rank`` (1 = best); failed last."""
    if criterion not in CRITERIA:
        raise ParameterError(f"--rank-by {criterion!r}; expected one of {', '.join(CRITERIA)}")
    key = CRITERIA[criterion][1]

    def order(ir):
        i, r = ir
        ok = r["status"] in ("ok", "skipped")
        return (0, key(r), i) if ok else (1, (), i)

    ranked = sorted(enumerate(rows), key=order)
    return [dict(r, rank=n + 1) for n, (_, r) in enumerate(ranked)]


FIGURE_COLUMNS = [
    ("fit mean/L", "fit_mean_rel", ".2e"),
    ("fit max/L", "fit_max_rel", ".2e"),
    ("H m->t/L", "hausdorff_m2t_rel", ".2e"),
    ("H t->m/L", "hausdorff_t2m_rel", ".2e"),
    ("vol err", "volume_rel_error", "+.2%"),
    ("min q", "min_quality", ".3f"),
    ("mean q", "mean_quality", ".3f"),
    ("inverted", "inverted", "d"),
    ("time s", "time_s", ".1f"),
]


def columns(axes: Sequence[Axis]) -> list[tuple[str, str, str]]:
    """Rank, the varied parameters, the figures, status."""
    return (
        [("rank", "rank", "d")]
        + [(a.short, a.key, "g") for a in axes]
        + FIGURE_COLUMNS
        + [("status", "status", "")]
    )


@dataclass(frozen=True)
class SweepResult:
    """Ranked rows (best first), the axes, and each point's parameters by point name."""

    rows: list[dict]
    axes: list[Axis]
    criterion: str
    params: dict[str, FitParams]

    @property
    def best(self) -> dict | None:
        """The best row, if it succeeded."""
        if self.rows and self.rows[0]["status"] in ("ok", "skipped"):
            return self.rows[0]
        return None

    def table(self) -> str:
        return format_table(self.rows, columns(self.axes))


def plan_sweep(
    input: str | Path, axes: Sequence[Axis], base: FitParams, workdir: str | Path
) -> tuple[list[Frame], dict[str, dict[str, Any]]]:
    """One frame per grid point (``workdir/points/pNNN.vtu``) and each point's varied values.

    ``base`` holds the preset and the fixed overrides. For a caller that streams the rows
    itself (:func:`lvstudio.workers.batch.iter_frames`, e.g. from a GUI thread), then
    :func:`label_rows` and :func:`rank`.
    """
    if not Path(input).is_file():
        raise InputError(f"{input}: no such input file")
    points = grid_points(axes)
    width = max(3, len(str(len(points) - 1)))
    names = [f"p{i:0{width}d}" for i in range(len(points))]
    folder = Path(workdir) / "points"
    frames = [
        Frame(n, Path(input), folder / f"{n}.vtu", params=base.with_overrides(pt))
        for n, pt in zip(names, points, strict=True)
    ]
    return frames, dict(zip(names, points, strict=True))


def label_rows(rows: Sequence[dict], points: dict[str, dict[str, Any]]) -> list[dict]:
    """Summary rows with ``point`` and the point's varied values added."""
    return [dict(r, point=r["frame"], **points[r["frame"]]) for r in rows]


def run_sweep(
    input: str | Path,
    axes: Sequence[Axis],
    base: FitParams,
    settings: FitSettings,
    executor: Executor,
    workdir: str | Path,
    *,
    criterion: str = DEFAULT_CRITERION,
    retries: int = 1,
    on_row: Callable[[dict], None] | None = None,
) -> SweepResult:
    """Fit ``input`` at every grid point (meshes in ``workdir/points``) and rank the points.

    ``base`` holds the preset and the fixed overrides; ``settings.params`` is ignored.
    """
    if criterion not in CRITERIA:
        raise ParameterError(f"--rank-by {criterion!r}; expected one of {', '.join(CRITERIA)}")
    frames, points = plan_sweep(input, axes, base, workdir)
    rows = run_frames(frames, settings, executor, retries=retries, on_row=on_row)
    params = {f.name: f.params for f in frames}
    return SweepResult(rank(label_rows(rows, points), criterion), list(axes), criterion, params)


def write_tables(result: SweepResult, outdir: str | Path) -> tuple[Path, Path]:
    """``sweep.csv`` (the table's columns at full precision) and ``sweep.json`` in ``outdir``."""
    outdir = Path(outdir)
    keys = ["rank", "point"] + [a.key for a in result.axes] + [k for _, k, _ in FIGURE_COLUMNS]
    keys += ["status", "attempts", "error", "output"]
    csv_path, json_path = outdir / "sweep.csv", outdir / "sweep.json"
    write_csv(csv_path, result.rows, keys)
    write_json(
        json_path,
        {
            "criterion": result.criterion,
            "criterion_means": CRITERIA[result.criterion][0],
            "axes": {a.key: list(a.values) for a in result.axes},
            "rows": result.rows,
            "parameters": {name: p.flat() for name, p in result.params.items()},
        },
    )
    return csv_path, json_path


def write_best(result: SweepResult, path: str | Path, source: str = "") -> FitParams:
    """Write the best point's parameters as a TOML preset; return them.

    Raises :class:`ParameterError` if no point succeeded.
    """
    best = result.best
    if best is None:
        raise ParameterError(f"{path}: no sweep point succeeded; no preset written")
    params = result.params[best["point"]]
    varied = ", ".join(f"{a.key} = {best[a.key]}" for a in result.axes)
    what = f"best of a {len(result.rows)}-point sweep" + (f" on {source}" if source else "")
    write_text(path, to_toml(params, f"{what} by {result.criterion}: {varied}"))
    return params
