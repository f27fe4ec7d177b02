"""The one place where the GUI starts work elsewhere and reads what comes back (no Qt here).

- :func:`start` runs ``"module:function"`` in a worker process
  (:func:`lvstudio.workers.process.start_worker`) and returns a :class:`Run`, whose
  :meth:`Run.messages` never blocks: the window's ``QTimer`` calls it and applies what it gets
  to a :class:`~lvstudio.gui.state.RunModel`.
- :func:`start_sweep` and :func:`start_series` run :func:`lvstudio.workers.sweep.run_sweep` and
  :func:`lvstudio.workers.batch.run_frames` -- whose fits run in worker processes, two at a
  time -- from a coordinating thread that only waits on those processes, and return a
  :class:`BatchTask` read the same way (one row per finished point or frame).

Messages are normalised to :class:`Message` (``kind`` = ``started``, ``stage``, ``step``,
``warning``, ``error``, ``finished``, ``cancelled``), so the views depend on the shape of the
messages, not on the worker module's classes. Arrays are copied out of the workers' shared
memory as they arrive: the views keep them.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from lvstudio.engine.events import Event
from lvstudio.workers import messages
from lvstudio.workers.executors import LocalExecutor
from lvstudio.workers.process import Spare, spawn_worker, start_worker

log = logging.getLogger(__name__)

#: Messages read per :meth:`Run.messages` call at most (the rest wait for the next poll).
MAX_BATCH = 64
#: How long the reader thread waits for a message before checking for cancel/stop, seconds.
READ_TIMEOUT_S = 0.05
#: Fits a sweep or a series runs at once (this machine has two cores).
PARALLEL_FITS = 2
#: How often the coordinating thread of a batch checks for a cancel request, seconds.
CANCEL_CHECK_S = 0.1

#: Niceness added to the GUI's fit workers, the lowest priority there is: with fewer cores
#: than busy processes the interface -- whose 3D renders take up to ~70 ms of software GL
#: here -- gets the CPU first (the fit loses little: it yields only then).
WORKER_NICE = 19
#: What a spare fit worker imports while it waits (Qt-free: see lvstudio.gui.jobs).
FIT_PRELOAD = ("lvstudio.gui.jobs",)


@dataclass(frozen=True)
class Message:
    """One message from a worker, in the GUI's terms (see the module docstring)."""

    kind: str
    event: Event | None = None
    result: Any = None
    text: str = ""
    traceback: str = ""

    @property
    def terminal(self) -> bool:
        return self.kind in ("finished", "error", "cancelled")


def _owned(ev: Event) -> Event:
    return replace(ev, arrays={k: np.array(v) for k, v in ev.arrays.items()})


def normalise(msg: messages.Message) -> Message:
    """A worker message as a :class:`Message`."""
    if isinstance(msg, messages.Started):
        return Message("started")
    if isinstance(msg, messages.Step):
        return Message("step", event=_owned(msg.event))
    if isinstance(msg, messages.Stage):
        return Message("stage", event=_owned(msg.event))
    if isinstance(msg, messages.Warning):
        ev = msg.event if msg.event is not None else None
        return Message("warning", event=None if ev is None else _owned(ev), text=msg.message)
    if isinstance(msg, messages.Finished):
        return Message("finished", result=msg.result)
    if isinstance(msg, messages.Error):
        text = msg.message if msg.user_error else f"{msg.type}: {msg.message}"
        return Message("error", text=text, traceback=msg.traceback)
    return Message("cancelled")


class Run:
    """A worker process running one target; read it with :meth:`messages` (non-blocking).

    A reader thread owns the worker handle: it starts the process (a ``spawn`` of this big
    process takes a while), receives and unpickles the messages (mapping their shared-memory
    arrays), escalates a cancel and reaps the process at the end, so that none of that ever
    blocks the GUI thread.
    """

    def __init__(self, target: str, kwargs: dict[str, Any], spare: Spare | None = None):
        self.target = target
        self._spare = spare
        self.started_at = time.perf_counter()
        self.pid: int | None = None
        self._handle = None
        self._queue: queue.Queue[Message] = queue.Queue()
        self._cancel = threading.Event()
        self._stop = threading.Event()
        self.done = False
        self._reader = threading.Thread(
            target=self._read, args=(kwargs,), name="lvstudio-reader", daemon=True
        )
        self._reader.start()

    def _read(self, kwargs: dict[str, Any]) -> None:
        try:
            if self._spare is not None and self._spare.alive:
                self._handle = self._spare.run(self.target, kwargs)
            else:
                if self._spare is not None:  # died while it waited: reap it
                    self._spare.close()
                self._handle = start_worker(self.target, kwargs, nice=WORKER_NICE)
        except Exception as err:  # e.g. arguments that cannot be pickled
            self._queue.put(Message("error", text=f"cannot start the worker: {err}"))
            return
        self.pid = self._handle.pid
        cancelled = False
        while not self._stop.is_set():
            if self._cancel.is_set() and not cancelled:
                cancelled = True
                self._handle.cancel(wait=False)
            msg = self._handle.poll(READ_TIMEOUT_S)
            if msg is None:
                if self._handle.done:
                    return
                continue
            out = normalise(msg)
            self._queue.put(out)
            if out.terminal:
                return

    def messages(self) -> list[Message]:
        """The messages that arrived since the last call (at most :data:`MAX_BATCH`)."""
        out: list[Message] = []
        while not self.done and len(out) < MAX_BATCH:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                break
            self.done = out[-1].terminal
        return out

    def cancel(self) -> None:
        """Ask the worker to stop; the run ends with ``cancelled`` within about a second."""
        self._cancel.set()

    def close(self) -> None:
        """Stop the worker now and release it (when the window closes)."""
        self._stop.set()
        self._reader.join(5.0)
        if self._handle is not None:
            self._handle.close()
        self.done = True


def start(target: str, kwargs: dict[str, Any], spare: Spare | None = None) -> Run:
    """Run ``target(**kwargs)`` in a worker process (``spare``, if it is still alive)."""
    log.debug("starting worker %s", target)
    return Run(target, kwargs, spare)


def spare_worker() -> Spare:
    """A fit worker started ahead of time: spawning it and importing the engine take ~1 s of
    CPU, which a run started on it does not spend while the views are being drawn."""
    return spawn_worker(preload=FIT_PRELOAD, nice=WORKER_NICE)


class ThreadRun:
    """``fn(**kwargs)`` in a thread of this process, read like a :class:`Run`.

    For light work on data the GUI already holds (a selection's report): no process to start
    and nothing to pickle, and the GUI thread only waits for the interpreter lock, which numpy
    releases in its heavy loops. A closed run's result is dropped; the thread cannot be killed
    and finishes on its own.
    """

    def __init__(self, fn: Callable[..., Any], kwargs: dict[str, Any]):
        self.started_at = time.perf_counter()
        self._queue: queue.Queue[Message] = queue.Queue()
        self.done = False
        self._thread = threading.Thread(
            target=self._main, args=(fn, kwargs), name="lvstudio-light", daemon=True
        )
        self._thread.start()

    def _main(self, fn, kwargs) -> None:
        try:
            self._queue.put(Message("finished", result=fn(**kwargs)))
        except Exception as err:  # reported to the user, the GUI carries on
            self._queue.put(Message("error", text=str(err)))

    def messages(self) -> list[Message]:
        if self.done:
            return []
        try:
            msg = self._queue.get_nowait()
        except queue.Empty:
            return []
        self.done = True
        return [msg]

    def cancel(self) -> None:
        self.done = True

    close = cancel


def start_thread(fn: Callable[..., Any], kwargs: dict[str, Any]) -> ThreadRun:
    """Run ``fn(**kwargs)`` in a thread (see :class:`ThreadRun`)."""
    return ThreadRun(fn, kwargs)


# -- batches: a sweep, a series ----------------------------------------------------------


class _CancellableExecutor(LocalExecutor):
    """A local executor whose waits end in ``KeyboardInterrupt`` once cancel is requested.

    The workers' batch functions treat an interrupt as "cancel what is running, report the
    rest as interrupted", which is exactly what the GUI's Cancel asks for.
    """

    def __init__(self, cancel: threading.Event, workers: int):
        super().__init__(workers=workers)
        self._cancel = cancel

    def wait(self, futures, timeout: float | None = None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._cancel.is_set():
                raise KeyboardInterrupt
            step = CANCEL_CHECK_S
            if deadline is not None:
                step = min(step, max(deadline - time.monotonic(), 0.0))
            done = super().wait(futures, step)
            if done or (deadline is not None and time.monotonic() >= deadline):
                return done


class BatchTask:
    """A batch function run in a coordinating thread; rows and the end are polled.

    :meth:`messages` returns ``("row", row)`` for every settled point/frame, then one
    ``("finished", value)``, ``("cancelled", None)`` or ``("error", text)``.
    """

    def __init__(self, fn: Callable[..., Any], kwargs: dict[str, Any]):
        self._queue: queue.Queue = queue.Queue()
        self._cancel = threading.Event()
        self.executor = _CancellableExecutor(self._cancel, PARALLEL_FITS)
        self.done = False
        self.started_at = time.perf_counter()
        self._thread = threading.Thread(
            target=self._main, args=(fn, kwargs), name="lvstudio-batch", daemon=True
        )
        self._thread.start()

    def _main(self, fn, kwargs) -> None:
        try:
            value = fn(
                executor=self.executor, on_row=lambda r: self._queue.put(("row", r)), **kwargs
            )
            self._queue.put(("finished", value))
        except KeyboardInterrupt:
            self._queue.put(("cancelled", None))
        except Exception as err:
            self._queue.put(("error", f"{type(err).__name__}: {err}"))
        finally:
            self.executor.close()

    def messages(self) -> list[tuple[str, Any]]:
        out = []
        while not self.done:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            out.append(item)
            self.done = item[0] in ("finished", "cancelled", "error")
        return out

    def cancel(self) -> None:
        self._cancel.set()

    def close(self) -> None:
        self._cancel.set()
        self._thread.join(5.0)
        self.done = True


def _sweep(executor, on_row, input, grid, base, faces, workdir):
    from lvstudio.workers.batch import FitSettings
    from lvstudio.workers.sweep import parse_grid, run_sweep

    axes, fixed = parse_grid(grid)
    return run_sweep(
        input,
        axes,
        base.with_overrides(fixed),
        FitSettings(faces=faces),
        executor,
        workdir,
        on_row=on_row,
    )


def _series(executor, on_row, inputs, params, faces, workdir):
    from lvstudio.workers.batch import FitSettings, plan_batch, run_frames

    frames = plan_batch(inputs, Path(workdir))
    return run_frames(frames, FitSettings(params=params, faces=faces), executor, on_row=on_row)


def start_sweep(input: str, grid: list[str], base, faces: str, workdir: str) -> BatchTask:
    """Fit ``input`` at every point of ``grid`` (``["sigma=0.05,0.1", ...]``) into ``workdir``.

    Finishes with the ranked :class:`~lvstudio.workers.sweep.SweepResult`.
    """
    return BatchTask(
        _sweep, {"input": input, "grid": grid, "base": base, "faces": faces, "workdir": workdir}
    )


def start_series(inputs: list[str], params, faces: str, workdir: str) -> BatchTask:
    """Fit every frame of a series (each from the template) into ``workdir``; rows per frame."""
    return BatchTask(
        _series, {"inputs": inputs, "params": params, "faces": faces, "workdir": workdir}
    )
