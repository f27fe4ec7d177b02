"""Many frames or patients, fitted in parallel, each written the moment it is done.

:func:`run_frames` turns :class:`Frame` s into :func:`~lvstudio.workers.jobs.fit_frame` jobs
and runs them with :func:`~lvstudio.workers.graph.run_graph` over an executor (local worker
processes or dask.distributed, :mod:`lvstudio.workers.executors`). Each job writes its own
outputs atomically, so a crash or Ctrl-C loses only the frames in flight; with ``resume`` a
frame whose output is current (:func:`~lvstudio.workers.jobs.is_current`) is not run again; a
frame that fails for a reason other than a user error is retried (once by default), then
reported with its error while the others carry on. The summary lists every frame with its
status, attempts, time and key figures, and is written to ``OUTDIR/summary.json``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from lvstudio import __version__
from lvstudio.engine.atomic import write_json
from lvstudio.engine.errors import InputError
from lvstudio.engine.params import FitParams

from . import graph
from .executors import Executor
from .jobs import DEFAULT_FIT, file_sha256, is_current, job_key, key_figures
from .tables import format_table

log = logging.getLogger(__name__)

SUMMARY_FILE = "summary.json"

#: The summary table's columns.
COLUMNS = [
    ("frame", "frame", ""),
    ("status", "status", ""),
    ("tries", "attempts", "d"),
    ("time s", "time_s", ".1f"),
    ("inverted", "inverted", "d"),
    ("min q", "min_quality", ".3f"),
    ("fit max/L", "fit_max_rel", ".2e"),
    ("vol err", "volume_rel_error", "+.2%"),
    ("error", "error", ""),
]


@dataclass(frozen=True)
class Frame:
    """One fit to run: ``input`` -> ``output``, starting from the tetrahedral mesh file
    ``template`` as it is (``None``: from the parameters' template, placed on the target).

    ``deps`` names frames that must be done first (a warm start from their output);
    ``params``, if given, replaces the run's parameters for this frame (a sweep point).
    """

    name: str
    input: Path
    output: Path
    template: str | None = None
    deps: tuple[str, ...] = ()
    params: FitParams | None = None


@dataclass(frozen=True)
class FitSettings:
    """What every frame of a run shares."""

    params: FitParams = field(default_factory=FitParams)
    faces: str | None = None
    labels: list[int] | None = None
    allow_invalid: bool = False
    fit: str = DEFAULT_FIT


def frame_names(inputs: Sequence[Path]) -> list[str]:
    """One output name per input: the file stem, or the path from the inputs' common folder
    with ``/`` as ``_`` where stems repeat (``p01/heart.off`` -> ``p01_heart``)."""
    inputs = [Path(p).resolve() for p in inputs]
    stems = [p.stem for p in inputs]
    if len(set(stems)) == len(stems):
        return stems
    common = Path(os.path.commonpath([str(p.parent) for p in inputs]))
    names = ["_".join(p.relative_to(common).with_suffix("").parts) for p in inputs]
    if len(set(names)) != len(names):
        dup = sorted({str(p) for p, n in zip(inputs, names, strict=True) if names.count(n) > 1})
        raise InputError(f"the same input is given twice: {', '.join(dup)}")
    return names


def plan_batch(
    inputs: Sequence[str | Path], outdir: str | Path, fmt: str = "vtu", template: str | None = None
) -> list[Frame]:
    """Independent frames, ``OUTDIR/<name>.<fmt>``; checks every input exists."""
    paths = [Path(p) for p in inputs]
    for p in paths:
        if not p.is_file():
            raise InputError(f"{p}: no such input file")
    outdir = Path(outdir)
    return [
        Frame(name, p, outdir / f"{name}.{fmt}")
        for name, p in zip(frame_names(paths), paths, strict=True)
    ]


def iter_frames(
    frames: Sequence[Frame],
    settings: FitSettings,
    executor: Executor,
    *,
    resume: bool = False,
    retries: int = 1,
    stop: threading.Event | None = None,
) -> Iterator[dict]:
    """Fit ``frames``; yield each frame's summary row as soon as the frame is settled.

    On ``KeyboardInterrupt`` (or once ``stop`` is set) the frames in flight are cancelled and
    yielded as ``"interrupted"`` before the interrupt propagates.
    """
    by_name = {f.name: f for f in frames}
    prepared: dict[str, dict] = {}

    def prepare(frame: Frame) -> dict:
        # Evaluated when the frame becomes ready: a warm-start template is a file by then.
        if frame.name not in prepared:
            params = frame.params or settings.params
            prepared[frame.name] = {
                "input": str(frame.input),
                "output": str(frame.output),
                "params": params.to_dict(),
                "input_sha256": file_sha256(frame.input),
                "key": job_key(
                    params,
                    template=frame.template,
                    faces=settings.faces,
                    labels=settings.labels,
                    allow_invalid=settings.allow_invalid,
                    fmt=frame.output.suffix.lstrip("."),
                    fit=settings.fit,
                ),
                "faces": settings.faces,
                "labels": settings.labels,
                "template": frame.template,
                "allow_invalid": settings.allow_invalid,
                "fit": settings.fit,
            }
        return prepared[frame.name]

    def skip(job: graph.Job):
        if not resume:
            return None
        kw = prepare(by_name[job.id])
        return is_current(kw["output"], kw["input_sha256"], kw["key"])

    jobs = [
        graph.Job(f.name, "lvstudio.workers.jobs:fit_frame", (lambda _, f=f: prepare(f)), f.deps)
        for f in frames
    ]
    for f in frames:
        f.output.parent.mkdir(parents=True, exist_ok=True)
    for res in graph.iter_graph(jobs, executor, retries=retries, skip=skip, stop=stop):
        yield summary_row(by_name[res.id], res)


def run_frames(
    frames: Sequence[Frame],
    settings: FitSettings,
    executor: Executor,
    *,
    resume: bool = False,
    retries: int = 1,
    on_row: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
) -> list[dict]:
    """:func:`iter_frames` to the end; one row per frame, in ``frames`` order.

    ``on_row`` gets each row as soon as its frame is settled (the ``"interrupted"`` ones too,
    before a ``KeyboardInterrupt`` propagates).
    """
    rows: dict[str, dict] = {}
    for row in iter_frames(frames, settings, executor, resume=resume, retries=retries, stop=stop):
        rows[row["frame"]] = row
        if on_row is not None:
            on_row(row)
    return [rows[f.name] for f in frames]


def summary_row(frame: Frame, res: graph.JobResult) -> dict:
    """A frame's line of the summary: name, paths, status, attempts, time, figures, error."""
    status = {graph.CACHED: "skipped"}.get(res.status, res.status)
    rec = res.value if isinstance(res.value, dict) else {}
    row = {
        "frame": frame.name,
        "input": str(frame.input),
        "output": str(frame.output),
        "status": status,
        "attempts": res.attempts,
        "time_s": rec.get("time_s", res.elapsed if res.attempts else None),
    }
    row.update(rec.get("figures") or key_figures({}))
    err = res.error
    row["error"] = None if err is None else f"{err.type.rsplit('.', 1)[-1]}: {err.message}"
    return row


def failed(rows: Sequence[dict]) -> list[dict]:
    """The rows of frames that did not end with a current output."""
    return [r for r in rows if r["status"] not in ("ok", "skipped")]


class Progress:
    """A tqdm bar on stderr: frames done, failures, time left (silent when not a terminal)."""

    def __init__(self, total: int, desc: str, enabled: bool | None = None):
        from tqdm import tqdm

        self.bar = tqdm(
            total=total,
            desc=desc,
            unit="frame",
            file=sys.stderr,
            disable=(not sys.stderr.isatty()) if enabled is None else not enabled,
            dynamic_ncols=True,
        )
        self.failures = 0

    def __call__(self, row: dict) -> None:
        if row["status"] not in ("ok", "skipped"):
            self.failures += 1
            self.bar.set_postfix_str(f"{self.failures} failed", refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def run_batch(
    frames: Sequence[Frame],
    outdir: str | Path,
    settings: FitSettings,
    executor: Executor,
    *,
    resume: bool = False,
    retries: int = 1,
    progress: bool | None = None,
    command: str = "batch",
) -> tuple[list[dict], Path]:
    """:func:`run_frames` with a progress bar, then ``OUTDIR/summary.json``; (rows, path).

    The summary is written also when the run is interrupted (frames in flight then read
    ``"interrupted"``) before the interrupt propagates.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    started = datetime.now(UTC).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    bar = Progress(len(frames), command, progress)
    done: dict[str, dict] = {}

    def on_row(row: dict) -> None:
        done[row["frame"]] = row
        bar(row)

    stop = threading.Event()
    try:
        with stop_on_sigint(stop):
            rows = run_frames(
                frames, settings, executor, resume=resume, retries=retries, on_row=on_row, stop=stop
            )
    except KeyboardInterrupt:
        rows = [done.get(f.name) or _row_interrupted(f) for f in frames]
        write_summary(outdir, rows, settings, executor, started, time.perf_counter() - t0, command)
        raise
    finally:
        bar.close()
    path = write_summary(
        outdir, rows, settings, executor, started, time.perf_counter() - t0, command
    )
    return rows, path


@contextlib.contextmanager
def stop_on_sigint(stop: threading.Event):
    """While inside, a first Ctrl-C sets ``stop`` (the run then stops at a clean point); a
    second one interrupts at once. Only in the main thread (where signals are handled)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        log.warning("interrupted: stopping the frames in flight (Ctrl-C again to abort)")
        stop.set()

    old = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _row_interrupted(frame: Frame) -> dict:
    return summary_row(frame, graph.JobResult(frame.name, graph.INTERRUPTED))


def write_summary(
    outdir: Path,
    rows: Sequence[dict],
    settings: FitSettings,
    executor: Executor,
    started: str,
    wall: float,
    command: str,
) -> Path:
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    doc = {
        "lvstudio": __version__,
        "command": command,
        "started": started,
        "wall_s": wall,
        "executor": executor.describe(),
        "faces": settings.faces,
        "labels": settings.labels,
        "fit": settings.fit,
        "parameters": settings.params.flat(),
        "counts": counts,
        "frames": list(rows),
    }
    path = Path(outdir) / SUMMARY_FILE
    write_json(path, doc)
    return path


def format_summary(rows: Sequence[dict]) -> str:
    """The summary as a text table, with a count line."""
    n_bad = len(failed(rows))
    tail = f"{len(rows) - n_bad} of {len(rows)} frames done"
    if n_bad:
        tail += f", {n_bad} failed"
    shown = [dict(r, error=(r["error"] or "")[:70]) for r in rows]
    return format_table(shown, COLUMNS) + "\n" + tail
