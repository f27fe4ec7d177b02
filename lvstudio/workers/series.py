"""Warm-started series of frames over an executor: which frame starts from which fit.

Two ways to start a frame from an earlier frame's fit:

- :func:`iter_series`: a full fit (:func:`lvstudio.api.fit_file`) whose template is the
  earlier fit's mesh, used as it is; any series, one job per frame;
- :func:`iter_correspondence`: frames that share one surface connectivity follow frame 0's fit
  along the surface correspondence (:mod:`lvstudio.engine.series`, which
  :func:`lvstudio.series.fit_series` runs in one process), here in parallel chunks.

Frame 0 is fitted from the template; every frame gets the same connectivity. Modes:

- ``"chain"``: frame k from frame k-1 -- the smallest motions, but each frame waits for the
  previous one, so the series runs one frame at a time whatever the number of workers;
- ``"from-first"``: every frame from frame 0 -- larger motions, but all frames after the first
  run in parallel;
- ``"independent"``: every frame from the template (a plain batch).

Both yield each frame's summary row as soon as it is settled; the frames, the retries and the
summary rows are those of :mod:`lvstudio.workers.batch` (and :func:`iter_series` resumes).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import replace

from lvstudio.engine.params import from_dict

from . import graph
from .batch import FitSettings, Frame, iter_frames, summary_row
from .executors import Executor

MODES = ("chain", "from-first", "independent")

#: What a local executor's spare workers should import ahead for a series
#: (``LocalExecutor(preload=SERIES_PRELOAD)``): the engine, ~1 s per process otherwise paid on
#: the critical path.
SERIES_PRELOAD = ("lvstudio.workers.series", "lvstudio.api", "lvstudio.engine.series")


def chain_frames(frames: Sequence[Frame], mode: str, template: str | None = None) -> list[Frame]:
    """``frames`` (in time order) with the templates and dependencies of ``mode``.

    ``template`` is frame 0's (and, in ``"independent"`` mode, every frame's) template.
    """
    if mode not in MODES:
        raise ValueError(f"series mode {mode!r}; expected one of {', '.join(MODES)}")
    out = []
    for k, f in enumerate(frames):
        if k == 0 or mode == "independent":
            out.append(replace(f, template=template, deps=()))
            continue
        src = frames[k - 1] if mode == "chain" else frames[0]
        out.append(replace(f, template=str(src.output), deps=(src.name,)))
    return out


def iter_series(
    frames: Sequence[Frame],
    settings: FitSettings,
    executor: Executor,
    mode: str = "from-first",
    *,
    template: str | None = None,
    resume: bool = False,
    retries: int = 1,
) -> Iterator[dict]:
    """Fit a series; yield each frame's row as soon as it is settled (see the module doc).

    A frame whose source frame failed is ``"blocked"``.
    """
    yield from iter_frames(
        chain_frames(frames, mode, template), settings, executor, resume=resume, retries=retries
    )


# -- series by surface correspondence (lvstudio.series' engine) in parallel ------------------


def _record(input: str, output: str, report: dict, t0: float) -> dict:
    from lvstudio.api import file_sha256

    from .jobs import key_figures

    return {
        "input": str(input),
        "input_sha256": file_sha256(input),
        "output": str(output),
        "time_s": time.perf_counter() - t0,
        "figures": key_figures(report),
    }


def fit_reference(
    *,
    input: str,
    output: str,
    params: dict,
    faces: str | None = None,
    labels: list[int] | None = None,
    allow_invalid: bool = False,
) -> dict:
    """Job: fit frame 0 from the template and write it.

    Returns ``{"record": ..., "reference": (fit, target, anchors)}``: what every follower
    starts from (about 1.3 MB pickled for the 3.8k template).
    """
    from lvstudio.api import fit, load_target, write_fit
    from lvstudio.engine.series import Anchors

    t0 = time.perf_counter()
    target = load_target(input, faces=faces, labels=labels)
    res = fit(target, params=from_dict(params), allow_invalid=allow_invalid)
    write_fit(res, output, inputs=(input,), plot=False)
    return {
        "record": _record(input, output, res.report, t0),
        "reference": (res, target, Anchors.of(res, target)),
    }


def follow_frames(
    *,
    reference: tuple,
    first_input: str,
    frames: list[tuple[str, str]],
    params: dict,
    faces: str | None = None,
    labels: list[int] | None = None,
    allow_invalid: bool = False,
    chain: bool = False,
) -> list[dict]:
    """Job: fit ``frames`` (``(input, output)`` pairs, in time order) by following frame 0's
    fit along the surface correspondence -- each from frame 0's fit, or with ``chain`` each
    from the previous one -- writing each as soon as it is done; one record per frame."""
    from lvstudio.api import write_fit
    from lvstudio.engine.surface_io import read_surface
    from lvstudio.series import follow, frame_target

    first_fit, first_target, anchors = reference
    first_surface = read_surface(first_input)
    p = from_dict(params)
    ref = first_fit
    records = []
    for inp, out in frames:
        t0 = time.perf_counter()
        target = frame_target(first_surface, first_target, inp, faces, labels)
        res = follow(ref, anchors, target, p, str(inp), allow_invalid)
        write_fit(res, out, inputs=(inp,), plot=False)
        records.append(_record(inp, out, res.report, t0))
        if chain:
            ref = res
    return records


def deal(items: Sequence, parts: int) -> list[list]:
    """``items`` dealt round-robin into ``parts`` lists (item ``k`` to list ``k % parts``),
    whose lengths differ by at most one.

    Dealt rather than cut into runs: the frames far from frame 0 in the cycle (end-systole)
    take longest to follow, and contiguous runs put them all in one chunk (measured on the
    phantom: 62 s against 56 s of work for two chunks of 17 and 16 frames).
    """
    parts = max(1, min(parts, len(items)))
    return [list(items[k::parts]) for k in range(parts)]


def correspondence_jobs(
    frames: Sequence[Frame],
    settings: FitSettings,
    mode: str = "from-first",
    chunks: int = 2,
) -> list[tuple[graph.Job, list[Frame]]]:
    """The jobs of a series fitted by surface correspondence, each with the frames it fits.

    Frame 0's fit is one job; the later frames follow it in ``chunks`` jobs of frames dealt
    round-robin (:func:`deal`; "from-first": all after frame 0, in parallel), or in a single
    job ("chain": each frame follows the previous one, so there is nothing to run in
    parallel). A chunk runs in one process, which pays the start-up (~1 s of imports) and the
    reference's transfer once for all its frames. The frames must share one connectivity (a
    model-based segmentation, the phantom).
    """
    if mode not in ("chain", "from-first"):
        raise ValueError(f"series mode {mode!r}; expected chain or from-first")
    common = {
        "params": settings.params.to_dict(),
        "faces": settings.faces,
        "labels": settings.labels,
        "allow_invalid": settings.allow_invalid,
    }
    first = frames[0]
    ref = graph.Job(
        first.name,
        "lvstudio.workers.series:fit_reference",
        {"input": str(first.input), "output": str(first.output), **common},
    )
    plan = [(ref, [first])]
    groups = [list(frames[1:])] if mode == "chain" else deal(frames[1:], chunks)
    for group in groups:
        if not group:
            continue
        kw = {
            "first_input": str(first.input),
            "frames": [(str(f.input), str(f.output)) for f in group],
            "chain": mode == "chain",
            **common,
        }
        names = [f.name for f in group]
        if mode == "chain" and len(names) > 1:
            name = f"{names[0]}..{names[-1]}"
        else:
            name = ",".join(names if len(names) <= 2 else [*names[:2], "..", names[-1]])
        job = graph.Job(
            name,
            "lvstudio.workers.series:follow_frames",
            lambda deps, kw=kw: {**kw, "reference": deps[first.name]["reference"]},
            (first.name,),
        )
        plan.append((job, group))
    return plan


def iter_correspondence(
    frames: Sequence[Frame],
    settings: FitSettings,
    executor: Executor,
    mode: str = "from-first",
    *,
    chunks: int = 2,
    retries: int = 1,
) -> Iterator[dict]:
    """Run :func:`correspondence_jobs`; yield one summary row per frame as its job ends.

    Every frame is written the moment it is done, so a crash loses at most the frame in flight
    of each job; the rows of a failed or blocked job carry its error.
    """
    plan = correspondence_jobs(frames, settings, mode, chunks)
    members = {job.id: group for job, group in plan}
    for out in frames:
        out.output.parent.mkdir(parents=True, exist_ok=True)
    for res in graph.iter_graph([job for job, _ in plan], executor, retries=retries):
        group = members[res.id]
        if not res.succeeded:
            records = [None] * len(group)
        elif res.id == frames[0].name:
            records = [res.value["record"]]
        else:
            records = res.value
        for frame, rec in zip(group, records, strict=True):
            yield summary_row(frame, replace(res, value=rec))
