"""Run jobs with dependencies over an executor: as parallel as the dependencies allow.

A batch is a graph without edges; a warm-started series is a chain (frame k needs frame k-1)
or a star (every frame needs frame 0). :func:`run_graph` submits every job whose dependencies
have succeeded, retries a job that failed for a reason other than a user error (a crash, a
killed worker, an unexpected exception) up to ``retries`` times, marks the dependents of a job
that failed for good as ``"blocked"``, and reports each job the moment it is settled.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from . import messages
from .executors import Executor, JobFuture

log = logging.getLogger(__name__)

#: Statuses of a settled job.
OK, CACHED, FAILED, BLOCKED, INTERRUPTED = "ok", "cached", "failed", "blocked", "interrupted"


@dataclass(frozen=True)
class Job:
    """One node of the graph.

    Attributes
    ----------
    id : unique name (a frame name).
    target : ``"module:function"`` to run.
    kwargs : its keyword arguments, or a function that makes them when the job is submitted
        (after its dependencies are done), given ``{dependency id: its return value}``.
    deps : ids of the jobs that must succeed first.
    """

    id: str
    target: str
    kwargs: dict[str, Any] | Callable[[dict[str, Any]], dict[str, Any]] = field(
        default_factory=dict
    )
    deps: tuple[str, ...] = ()


@dataclass(frozen=True)
class JobResult:
    """How a job was settled.

    Attributes
    ----------
    id : the job.
    status : ``"ok"``, ``"cached"`` (nothing to do, e.g. on resume), ``"failed"``,
        ``"blocked"`` (a dependency failed) or ``"interrupted"``.
    value : the job's return value (``ok``) or what ``skip`` returned (``cached``).
    error : the last attempt's error (``failed``), or why it is blocked.
    attempts : how many times it ran.
    elapsed : seconds of its last attempt.
    """

    id: str
    status: str
    value: Any = None
    error: messages.Error | None = None
    attempts: int = 0
    elapsed: float = 0.0

    @property
    def succeeded(self) -> bool:
        return self.status in (OK, CACHED)


def check_graph(jobs: list[Job]) -> None:
    """Raise ``ValueError`` for duplicate ids, unknown dependencies or a cycle."""
    ids = [j.id for j in jobs]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"duplicate job ids: {', '.join(dup)}")
    known = set(ids)
    for j in jobs:
        missing = [d for d in j.deps if d not in known]
        if missing:
            raise ValueError(f"job {j.id} depends on unknown job(s) {', '.join(missing)}")
    done: set[str] = set()
    left = list(jobs)
    while left:
        ready = [j for j in left if all(d in done for d in j.deps)]
        if not ready:
            raise ValueError(f"dependency cycle among {', '.join(j.id for j in left)}")
        done.update(j.id for j in ready)
        left = [j for j in left if j.id not in done]


def iter_graph(
    jobs: list[Job],
    executor: Executor,
    *,
    retries: int = 1,
    skip: Callable[[Job], Any] | None = None,
    on_start: Callable[[Job, int], None] | None = None,
    stop: threading.Event | None = None,
) -> Iterator[JobResult]:
    """Run ``jobs`` respecting their dependencies; yield each job's result as it is settled.

    Parameters
    ----------
    jobs : the graph (checked by :func:`check_graph`); ready jobs are submitted in list order.
    executor : where they run.
    retries : extra attempts for a job that failed for a reason other than a user error.
    skip : ``skip(job)`` is asked when a job becomes ready; a non-``None`` answer settles it as
        ``"cached"`` with that value and it does not run (resume).
    on_start : called with ``(job, attempt)`` at each submission (1 for the first).
    stop : once set, the run stops as on ``KeyboardInterrupt`` (checked every 0.2 s): a
        signal handler that sets it stops the run at a clean point.

    On ``KeyboardInterrupt`` the running jobs are cancelled, every unsettled job is yielded as
    ``"interrupted"`` (a job found finished is yielded as such), and the interrupt propagates.
    Closing the iterator early cancels the running jobs.
    """
    check_graph(jobs)
    by_id = {j.id: j for j in jobs}
    settled: set[str] = set()
    values: dict[str, Any] = {}  # return values of the jobs that succeeded
    waiting = [j.id for j in jobs]
    running: dict[JobFuture, tuple[Job, int]] = {}

    def submit(job: Job, attempt: int) -> None:
        kw = job.kwargs
        kwargs = kw({d: values[d] for d in job.deps}) if callable(kw) else kw
        if on_start is not None:
            on_start(job, attempt)
        running[executor.submit(job.target, kwargs, name=job.id)] = (job, attempt)

    def release() -> Iterator[JobResult]:
        """Settle or submit every waiting job whose dependencies are settled."""
        progress = True
        while progress:
            progress = False
            for jid in list(waiting):
                job = by_id[jid]
                if not all(d in settled for d in job.deps):
                    continue
                waiting.remove(jid)
                progress = True
                bad = [d for d in job.deps if d not in values]
                cached = None if bad or skip is None else skip(job)
                if bad:
                    why = messages.Error("Blocked", f"{jid} needs {', '.join(bad)}, which failed")
                    yield JobResult(jid, BLOCKED, error=why)
                elif cached is not None:
                    yield JobResult(jid, CACHED, cached)
                else:
                    submit(job, 1)

    def settle(res: JobResult) -> JobResult:
        settled.add(res.id)
        if res.succeeded:
            values[res.id] = res.value
        return res

    try:
        for res in release():
            yield settle(res)
        while running:
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            for fut in executor.wait(list(running), None if stop is None else 0.2):
                job, attempt = running.pop(fut)
                out = fut.outcome()
                if out.status == "ok":
                    yield settle(JobResult(job.id, OK, out.value, None, attempt, out.elapsed))
                    continue
                err = out.error or messages.Error("Cancelled", f"{job.id} was cancelled")
                if attempt <= retries and not err.user_error and out.status == "error":
                    log.warning("%s failed (%s: %s); retrying", job.id, err.type, err.message)
                    submit(job, attempt + 1)
                    continue
                yield settle(JobResult(job.id, FAILED, None, err, attempt, out.elapsed))
            for res in release():
                yield settle(res)
    except KeyboardInterrupt:
        t = time.perf_counter()
        finished = set(executor.wait(list(running), timeout=0))  # done but not yet read
        stopped = list(running.items())
        running.clear()
        for fut, (job, attempt) in stopped:
            out = fut.outcome() if fut in finished else None
            if out is not None and out.status == "ok":
                yield JobResult(job.id, OK, out.value, None, attempt, out.elapsed)
                continue
            fut.cancel()
            yield JobResult(job.id, INTERRUPTED, attempts=attempt)
        log.info(
            "interrupted: %d running jobs stopped in %.2f s", len(stopped), time.perf_counter() - t
        )
        for jid in waiting:
            yield JobResult(jid, INTERRUPTED)
        raise
    finally:
        for fut in running:
            fut.cancel()


def run_graph(
    jobs: list[Job],
    executor: Executor,
    *,
    retries: int = 1,
    skip: Callable[[Job], Any] | None = None,
    on_result: Callable[[JobResult], None] | None = None,
    on_start: Callable[[Job, int], None] | None = None,
    stop: threading.Event | None = None,
) -> dict[str, JobResult]:
    """:func:`iter_graph` to the end; the result of every job, by id.

    ``on_result`` is called with each result as soon as its job is settled (also with the
    ``"interrupted"`` ones before a ``KeyboardInterrupt`` propagates).
    """
    results: dict[str, JobResult] = {}
    for res in iter_graph(jobs, executor, retries=retries, skip=skip, on_start=on_start, stop=stop):
        results[res.id] = res
        if on_result is not None:
            on_result(res)
    return results
