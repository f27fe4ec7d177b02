"""Where jobs run: local worker processes, or a dask.distributed cluster.

An :class:`Executor` takes a job -- ``"module:function"`` plus keyword arguments, see
:mod:`lvstudio.workers.targets` -- and returns a :class:`JobFuture`; a job that fails in any way
(an exception, a crash, a killed process) resolves to a :class:`JobOutcome` with
``status="error"``, never an exception in the caller. The two implementations:

- :class:`LocalExecutor` runs each job in its own worker process
  (:mod:`lvstudio.workers.process`), at most ``workers`` at a time: a job that crashes or
  leaks takes nothing else with it, and every job starts from a fresh interpreter, so results
  do not depend on which jobs shared a process. Spawning a process and importing the engine
  take ~1 s, so the executor keeps ``workers`` spare processes started ahead, with the jobs'
  modules imported: a job starts at once, and the start-up of the next ones overlaps the work.
- :class:`DaskExecutor` submits to a running ``distributed`` scheduler
  (``Client("tcp://host:8786")``). On a cluster, start the scheduler and workers with
  ``dask scheduler`` / ``dask worker``, or with dask-jobqueue (``SLURMCluster``,
  ``PBSCluster``; pass its ``scheduler_address``); LV Studio must be installed on the workers.
  Dask's nanny restarts a worker that dies and reschedules its task; after
  ``distributed.scheduler.allowed-failures`` deaths the job fails with ``KilledWorker``.

Both run the job's function the same way (:func:`lvstudio.workers.targets.call`) with one BLAS
thread per job (dask's nanny sets ``OMP_NUM_THREADS=1`` etc. by default), so the same job
gives the same bytes on either.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import wait as wait_connections
from typing import Any, Protocol

from lvstudio.engine.errors import InputError

from . import messages
from .process import Spare, WorkerHandle, spawn_worker

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class JobOutcome:
    """How a job ended.

    Attributes
    ----------
    status : ``"ok"``, ``"error"`` or ``"cancelled"``.
    value : the job's return value (``"ok"``).
    error : what went wrong (``"error"``): exception type, message, traceback, or how the
        process died.
    elapsed : seconds from the job's start (local) or submission (dask) to its end.
    """

    status: str
    value: Any = None
    error: messages.Error | None = None
    elapsed: float = 0.0


class JobFuture(Protocol):
    def done(self) -> bool: ...

    def outcome(self) -> JobOutcome:
        """The outcome; only once :meth:`done`."""
        ...

    def cancel(self) -> None: ...


class Executor(Protocol):
    """What :func:`lvstudio.workers.graph.run_graph` needs from a place to run jobs."""

    def submit(self, target: str, kwargs: dict[str, Any], name: str = "") -> JobFuture: ...

    def wait(self, futures: list[JobFuture], timeout: float | None = None) -> list[JobFuture]:
        """The done ones among ``futures``, waiting until at least one is (or ``timeout``)."""
        ...

    def describe(self) -> str: ...

    def close(self) -> None: ...


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not Linux
        return max(os.cpu_count() or 1, 1)


# -- local worker processes ----------------------------------------------------------------


class _LocalFuture:
    def __init__(self, target: str, kwargs: dict[str, Any], name: str, timeout: float | None):
        self.target, self.kwargs, self.name, self.timeout = target, kwargs, name, timeout
        self.handle: WorkerHandle | None = None
        self.started = 0.0
        self._outcome: JobOutcome | None = None

    @property
    def pid(self) -> int | None:
        """The worker process running the job (``None`` while it waits for a slot)."""
        return None if self.handle is None else self.handle.pid

    def done(self) -> bool:
        return self._outcome is not None

    def outcome(self) -> JobOutcome:
        if self._outcome is None:
            raise RuntimeError(f"job {self.name or self.target} is not done")
        return self._outcome

    def cancel(self) -> None:
        if self._outcome is not None:
            return
        if self.handle is not None:
            self.handle.cancel(wait=True)
        self._outcome = JobOutcome("cancelled", elapsed=self._elapsed())

    def _elapsed(self) -> float:
        return time.perf_counter() - self.started if self.started else 0.0

    def _resolve(self, msg: messages.Message) -> None:
        t = self._elapsed()
        if isinstance(msg, messages.Finished):
            self._outcome = JobOutcome("ok", msg.result, elapsed=t)
        elif isinstance(msg, messages.Error):
            self._outcome = JobOutcome("error", error=msg, elapsed=t)
        else:
            self._outcome = JobOutcome("cancelled", elapsed=t)

    def _check_timeout(self) -> None:
        if self.timeout is not None and self.handle is not None and self._elapsed() > self.timeout:
            self.handle.cancel(wait=True)
            self._outcome = JobOutcome(
                "error",
                error=messages.Error(
                    "TimeoutError",
                    f"job {self.name or self.target} ran longer than {self.timeout:g} s "
                    f"and was stopped (worker {self.handle.pid})",
                ),
                elapsed=self._elapsed(),
            )


class LocalExecutor:
    """Each job in its own worker process, at most ``workers`` at once.

    Parameters
    ----------
    workers : processes at once (default: :func:`available_cores`).
    threads : BLAS/OpenMP threads per process (default 1; ``None`` inherits).
    timeout : seconds a job may run before it is stopped and fails (``None``: no limit).
    preload : modules the spare processes import while they wait (the jobs' heavy imports).
    """

    def __init__(
        self,
        workers: int | None = None,
        threads: int | None = 1,
        timeout: float | None = None,
        preload: tuple[str, ...] = (),
    ):
        self.workers = workers or available_cores()
        if self.workers < 1:
            raise InputError(f"--workers {self.workers}: expected at least 1")
        self.threads = threads
        self.timeout = timeout
        self.preload = tuple(preload)
        self._pending: deque[_LocalFuture] = deque()
        self._running: list[_LocalFuture] = []
        self._spares: deque[Spare] = deque()
        self._top_up()

    def describe(self) -> str:
        return f"local: {self.workers} worker process{'es' if self.workers > 1 else ''}"

    def submit(self, target: str, kwargs: dict[str, Any], name: str = "") -> _LocalFuture:
        fut = _LocalFuture(target, kwargs, name, self.timeout)
        self._pending.append(fut)
        self._fill()
        return fut

    def wait(self, futures, timeout: float | None = None) -> list[_LocalFuture]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            done = [f for f in futures if f.done()]
            if done:
                return done
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return []
            self._pump(left)

    def close(self) -> None:
        """Cancel everything still pending or running; stop the spare processes."""
        for fut in list(self._pending) + self._running:
            fut.cancel()
        self._pending.clear()
        self._running.clear()
        while self._spares:
            self._spares.popleft().close()

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _fill(self) -> None:
        self._running = [f for f in self._running if not f.done()]
        while self._pending and len(self._running) < self.workers:
            fut = self._pending.popleft()
            if fut.done():  # cancelled while waiting
                continue
            fut.started = time.perf_counter()
            fut.handle = self._spare().run(fut.target, fut.kwargs)
            self._running.append(fut)
        self._top_up()

    def _spawn(self) -> Spare:
        return spawn_worker(preload=self.preload, threads=self.threads)

    def _spare(self) -> Spare:
        while self._spares:
            spare = self._spares.popleft()
            if spare.alive:
                return spare
            spare.close()
        return self._spawn()

    def _top_up(self) -> None:
        while len(self._spares) < self.workers:
            self._spares.append(self._spawn())

    def _pump(self, timeout: float | None) -> None:
        """Wait up to ``timeout`` for any running job to say something; settle what ended."""
        if not self._running:
            self._fill()
            if not self._running:
                return
        limits = [f.timeout - f._elapsed() for f in self._running if f.timeout is not None]
        if limits:
            timeout = max(min(limits + ([timeout] if timeout is not None else [])), 0.0)
        for fut in self._running:  # a handle that ended while its message was being read
            if fut.handle.done and not fut.done():
                fut._resolve(fut.handle.join())
        conns = {f.handle.connection: f for f in self._running if not f.done()}
        for conn in wait_connections(list(conns), timeout) if conns else ():
            fut = conns[conn]
            while (msg := fut.handle.poll(0)) is not None:
                if messages.is_terminal(msg):
                    fut._resolve(msg)
                    break
        for fut in self._running:
            if not fut.done():
                fut._check_timeout()
        self._fill()


# -- dask.distributed ----------------------------------------------------------------------


class _DaskFuture:
    def __init__(self, fut, name: str):
        self._fut = fut
        self.name = name
        self._t0 = time.perf_counter()
        self._outcome: JobOutcome | None = None

    def done(self) -> bool:
        return self._outcome is not None or self._fut.done()

    def cancel(self) -> None:
        self._fut.cancel()

    def outcome(self) -> JobOutcome:
        if self._outcome is None:
            self._outcome = self._read()
        return self._outcome

    def _read(self) -> JobOutcome:
        t = time.perf_counter() - self._t0
        status = self._fut.status
        if status == "finished":
            return JobOutcome("ok", self._fut.result(), elapsed=t)
        if status == "cancelled":
            return JobOutcome("cancelled", elapsed=t)
        exc = self._fut.exception()
        err = messages.Error.from_exception(exc)
        tb = self._fut.traceback()
        if tb is not None:
            import traceback

            err = messages.Error(
                err.type,
                err.message,
                "".join(traceback.format_exception(type(exc), exc, tb)),
                err.user_error,
                None,
                err.exception,
            )
        if type(exc).__name__ == "KilledWorker":
            err = messages.Error(
                "KilledWorker",
                f"job {self.name}: its dask worker died every time it ran it (crash, SIGKILL or "
                f"out of memory): {exc}",
            )
        return JobOutcome("error", error=err, elapsed=t)


class DaskExecutor:
    """Jobs on a dask.distributed scheduler at ``address`` (``"tcp://host:8786"``)."""

    def __init__(self, address: str, timeout: float = 30.0):
        try:
            from distributed import Client
        except ImportError:
            raise InputError(
                f"--scheduler {address}: dask.distributed is not installed "
                "(pip install 'lvstudio[cluster]')"
            ) from None
        try:
            self.client = Client(address, timeout=timeout, set_as_default=False)
        except OSError as e:
            raise InputError(f"--scheduler {address}: cannot connect: {e}") from None
        self.address = address
        self._settled = threading.Event()

    def describe(self) -> str:
        n = sum(self.client.nthreads().values())
        return f"dask.distributed at {self.address}: {n} worker thread{'s' if n != 1 else ''}"

    def submit(self, target: str, kwargs: dict[str, Any], name: str = "") -> _DaskFuture:
        from .targets import call

        key = f"lvstudio-{name or target}-{uuid.uuid4().hex[:8]}"
        fut = self.client.submit(call, target, kwargs, key=key, pure=False)
        fut.add_done_callback(lambda _: self._settled.set())  # runs on the client's thread
        return _DaskFuture(fut, name)

    def wait(self, futures, timeout: float | None = None) -> list[_DaskFuture]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            done = [f for f in futures if f.done()]
            left = None if deadline is None else deadline - time.monotonic()
            if done or not futures or (left is not None and left <= 0):
                return done
            self._settled.wait(left)
            self._settled.clear()  # then look again: nothing that settles from now is missed

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_executor(
    workers: int | None = None,
    scheduler: str | None = None,
    timeout: float | None = None,
    preload: tuple[str, ...] = (),
) -> LocalExecutor | DaskExecutor:
    """The executor the CLI options ask for: dask if ``scheduler`` is given, else local."""
    if scheduler:
        if timeout is not None:
            log.warning("--timeout applies to local workers only; ignored with --scheduler")
        return DaskExecutor(scheduler)
    return LocalExecutor(workers, timeout=timeout, preload=preload)
