"""Run an engine generator in a worker process; stream its messages; cancel; survive its death.

::

    handle = start_worker("lvstudio.engine.pipeline:fit_events", {"target": t, "params": p})
    for msg in handle.messages():          # a plain loop (CLI), blocking
        ...
    msg = handle.poll()                     # or non-blocking, from a Qt timer; None if nothing
    handle.cancel()                         # stopped and reaped within 1 s
    handle.close()

The worker is a ``spawn`` process whose entry point (:mod:`lvstudio.workers.child`) imports
only numpy and the lean parts of LV Studio; the target module is imported in the worker. Three
threads run there:

- the **engine** (main thread) drives the generator and puts each message into a
  :class:`~lvstudio.workers.mailbox.Mailbox`; it never waits for the consumer. Stage results,
  warnings and the result are packed at once (large arrays copied into shared memory: a
  snapshot); a step is packed only if and when it is sent, by the sender, so the engine must
  not modify a step's arrays after yielding them (the pipeline makes new arrays every step);
- the **sender** takes messages out of the mailbox when the consumer has credit, packs pending
  steps, and writes them to the pipe; the consumer acknowledges each message it reads, so a slow
  consumer receives the newest step of each view instead of a backlog;
- the **listener** reads acknowledgements and the cancel request from the pipe; when the pipe
  reaches end-of-file (the consumer's process died or closed the handle) it releases every
  pending segment and ends the worker at once, so a worker never outlives its consumer.

Spawn replays the caller's main module's top-level imports in every worker (``lvstudio`` and
``python -m lvstudio`` keep theirs lean; a script should keep heavy imports inside
``main()``). :func:`spawn_worker` starts a worker ahead of its run, with the run's modules
imported, so that the run starts at once.

Cancel is cooperative first -- the engine checks a flag between two events and closes the
generator (its ``finally`` blocks run) -- then ``SIGTERM`` after :data:`COOPERATIVE_S`, then
``SIGKILL`` after :data:`TERMINATE_S` more. A worker that dies in any way (exception,
``os._exit``, a signal, the OOM killer) ends its run with an :class:`~messages.Error` that says
how; the caller never hangs on it. Workers ignore ``SIGINT``: on Ctrl-C the caller decides.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import threading
import time
import traceback
from collections.abc import Iterator
from multiprocessing.connection import Connection
from typing import Any

from lvstudio.engine.errors import CancelledError, LVStudioError

from . import messages, shm, transport
from .child import ACK, CANCEL, worker_main

log = logging.getLogger(__name__)

#: Seconds a cancelled worker gets to stop between two events before it is sent SIGTERM.
COOPERATIVE_S = 0.4
#: Seconds after SIGTERM before SIGKILL.
TERMINATE_S = 0.25
#: Seconds a worker that has sent its last message gets to exit before it is terminated.
EXIT_S = 0.3
#: The thread-count variables of the numerical libraries, which ``threads`` sets.
THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "IGL_NUM_THREADS",  # libigl's distance queries of 10k points or more
)
#: glibc's allocator in a worker keeps freed memory for reuse rather than unmapping or
#: trimming it. A deformation step allocates and frees the same few megabytes of numpy
#: temporaries every step; with glibc's adaptive thresholds they were often returned to the
#: OS and faulted back in, which cost 10-15 % of the engine's time once a consumer held a few
#: arrays (the slow-consumer test, tonight). Set from the start: the same settings made
#: with ``mallopt`` once the worker had started did not help.
KEEP_FREED_MEMORY = {
    "MALLOC_MMAP_THRESHOLD_": str(32 * 2**20),
    "MALLOC_TRIM_THRESHOLD_": str(256 * 2**20),
}
_env_lock = threading.Lock()
_swept = False


class WorkerError(LVStudioError):
    """A worker's run failed; ``error`` is its :class:`~messages.Error` message."""

    def __init__(self, error: messages.Error):
        self.error = error
        detail = f"\n{error.traceback}" if error.traceback else ""
        super().__init__(f"{error.type}: {error.message}{detail}")


def start_worker(
    target: str,
    kwargs: dict[str, Any] | None = None,
    *,
    window: int = 2,
    shared_memory: bool = True,
    threads: int | None = None,
    nice: int = 0,
) -> WorkerHandle:
    """Start a worker process running ``target(**kwargs)``.

    Parameters
    ----------
    target : ``"package.module:function"``; the function returns an engine generator (its
        events are streamed, its return value is the result) or a plain result.
    kwargs : picklable keyword arguments (large arrays in them travel through shared memory).
    window : messages the consumer may have unread before the worker holds back (and
        coalesces) further steps; 1 gives the freshest view, 2 overlaps transfer and drawing.
    shared_memory : move large arrays through ``/dev/shm`` (see :mod:`lvstudio.workers.shm`);
        ``False`` sends them inside the pickle.
    threads : BLAS/OpenMP threads of the worker (``OMP_NUM_THREADS`` etc.), ``None`` to inherit.
        Batches use 1: one process per core, and results that do not depend on the thread count.
    nice : added to the worker's scheduling niceness; an interactive caller (the GUI) gives its
        workers a lower priority so that the interface gets the CPU it needs when there are
        fewer cores than busy processes.
    """
    spare = spawn_worker(window=window, shared_memory=shared_memory, threads=threads, nice=nice)
    return spare.run(target, kwargs)


def spawn_worker(
    *,
    preload: tuple[str, ...] = (),
    window: int = 2,
    shared_memory: bool = True,
    threads: int | None = None,
    nice: int = 0,
) -> Spare:
    """Start a worker process that imports ``preload`` and then waits for its run.

    Spawning and importing the engine take ~1 s; a spare started ahead of time (while another
    run computes, or while the GUI is idle) starts its run at once. A spare runs one run and
    exits, like any worker. Options as for :func:`start_worker`.
    """
    global _swept
    if not _swept:  # segments left by processes killed together with their consumer
        _swept = True
        shm.sweep_stale()
    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe(duplex=True)
    opts = {
        "window": window,
        "shm": shared_memory,
        "token": shm.new_token(),
        "preload": tuple(preload),
        "nice": int(nice),
    }
    proc = ctx.Process(
        target=worker_main, args=(child_conn, opts), name="lvstudio-worker", daemon=True
    )
    with _spawn_env(threads):
        proc.start()
    child_conn.close()  # the worker's end lives in the worker only: its death is our EOF
    return Spare(proc, parent_conn, opts)


class Spare:
    """A worker process waiting for its run; :meth:`run` it once, or :meth:`close` it."""

    def __init__(self, process, conn: Connection, opts: dict):
        self._process = process
        self._conn = conn
        self._opts = opts
        self.pid: int = process.pid
        self._used = False

    @property
    def alive(self) -> bool:
        return not self._used and self._process.is_alive()

    def run(self, target: str, kwargs: dict[str, Any] | None = None) -> WorkerHandle:
        """Hand the worker its run; returns the run's handle (this spare is then used up)."""
        if self._used:
            raise RuntimeError(f"worker {self.pid} already has its run")
        self._used = True
        token = self._opts["token"]
        writer = shm.SegmentWriter(token) if self._opts["shm"] and shm.available() else None
        packed = transport.pack((target, dict(kwargs or {})), writer)
        handle = WorkerHandle(self._process, self._conn, token, target)
        try:
            self._conn.send_bytes(packed.data)  # the worker unlinks the segments on receipt
        except OSError:  # it died waiting: the handle reports how
            transport.discard(packed)
        return handle

    def close(self) -> None:
        """Stop an unused spare (idempotent)."""
        if self._used:
            return
        self._used = True
        self._conn.close()  # end-of-file: the worker exits by itself
        self._process.join(EXIT_S)
        if self._process.exitcode is None:
            self._process.kill()
            self._process.join()
        shm.sweep(self.pid, self._opts["token"])
        self._process.close()


@contextlib.contextmanager
def _spawn_env(threads: int | None):
    """The environment a worker starts with: :data:`KEEP_FREED_MEMORY`, and ``threads``
    threads for the numerical libraries (``None``: as this process)."""
    env = dict(KEEP_FREED_MEMORY)
    if threads is not None:
        env |= {k: str(threads) for k in THREAD_VARS}
    with _env_lock:
        saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        try:
            yield
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


class WorkerHandle:
    """The consumer's side of one worker process (not thread-safe: use it from one thread).

    Attributes
    ----------
    pid : the worker's process id.
    target : what it runs.
    """

    def __init__(self, process, conn: Connection, token: str, target: str):
        self._process = process
        self._conn = conn
        self._token = token
        self.pid: int = process.pid
        self.target = target
        self._terminal: messages.Message | None = None
        self._delivered = False
        self._cancel_at: float | None = None
        self._escalated = 0
        self._exitcode: int | None = None

    # -- state ------------------------------------------------------------------------------

    @property
    def alive(self) -> bool:
        """The worker process is running."""
        return self._terminal is None and self._process.is_alive()

    @property
    def done(self) -> bool:
        """The run's last message is known (the process has been reaped)."""
        return self._terminal is not None

    @property
    def exitcode(self) -> int | None:
        """The process's exit code once reaped (negative: the signal that killed it)."""
        return self._exitcode if self._terminal is not None else self._process.exitcode

    @property
    def connection(self) -> Connection | None:
        """The pipe, for :func:`multiprocessing.connection.wait`; ``None`` once done."""
        return None if self._terminal is not None else self._conn

    # -- reading ----------------------------------------------------------------------------

    def poll(self, timeout: float | None = 0.0) -> messages.Message | None:
        """The next message, waiting up to ``timeout`` seconds (``None``: until there is one).

        Returns ``None`` if nothing arrived in time, and always after the last message.
        """
        if self._delivered:
            return None
        if self._terminal is not None:
            self._delivered = True
            return self._terminal
        msg = self._receive(timeout)
        if msg is not None and messages.is_terminal(msg):
            self._delivered = True
        return msg

    def messages(self) -> Iterator[messages.Message]:
        """Every message to the end of the run, the last one included (blocking)."""
        while (msg := self.poll(None)) is not None:
            yield msg

    def join(self, timeout: float | None = None) -> messages.Message | None:
        """Wait for the run's last message (intermediate ones are discarded) and return it.

        Returns ``None`` if ``timeout`` seconds pass first.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while self._terminal is None:
            left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            if self._receive(left) is None and deadline is not None and left == 0.0:
                return None
        self._delivered = True
        return self._terminal

    def result(self) -> Any:
        """The run's result; raises what went wrong otherwise.

        A user error (:class:`LVStudioError`) raised in the worker is raised again as itself;
        any other failure as :class:`WorkerError`; a cancelled run as ``CancelledError``.
        """
        msg = self.join()
        if isinstance(msg, messages.Finished):
            return msg.result
        if isinstance(msg, messages.Cancelled):
            raise CancelledError(f"worker {self.pid} ({self.target}) was cancelled")
        assert isinstance(msg, messages.Error)
        if msg.user_error and msg.exception is not None:
            raise msg.exception
        raise WorkerError(msg)

    # -- stopping ---------------------------------------------------------------------------

    def cancel(self, wait: bool = True) -> None:
        """Stop the run: cooperatively, then SIGTERM, then SIGKILL.

        With ``wait`` (default) return once the process is gone (within about
        ``COOPERATIVE_S + TERMINATE_S``); pending messages are discarded and the last one
        (``Cancelled``, or ``Finished``/``Error`` if the run ended first) is what
        :meth:`poll` returns next. Without ``wait`` the request is sent and the escalation
        happens during later :meth:`poll` calls (for a GUI timer).
        """
        if self._terminal is not None:
            return
        if self._cancel_at is None:
            self._cancel_at = time.monotonic()
            with contextlib.suppress(OSError):
                self._conn.send_bytes(CANCEL)
        while wait and self._terminal is None:
            self._receive(None)

    def close(self) -> None:
        """Cancel the run if it is still going and release everything (idempotent)."""
        self.cancel(wait=True)

    def __enter__(self) -> WorkerHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------

    def _receive(self, timeout: float | None) -> messages.Message | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = self._escalate()
            if deadline is not None:
                left = max(deadline - time.monotonic(), 0.0)
                wait = left if wait is None else min(wait, left)
            if self._conn.poll(wait):
                try:
                    data = self._conn.recv_bytes()
                except (EOFError, OSError):
                    return self._ended()
                with contextlib.suppress(OSError):
                    self._conn.send_bytes(ACK)
                try:
                    msg = transport.unpack(data)
                except Exception as e:  # a class the consumer cannot import, a broken pipe
                    msg = messages.Error(
                        type(e).__qualname__,
                        f"cannot read a message from worker {self.pid}: {e}",
                        traceback.format_exc(),
                    )
                if messages.is_terminal(msg):
                    msg = self._settle(msg)
                return msg
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def _escalate(self) -> float | None:
        """Terminate/kill a cancelled worker that is late; seconds to the next deadline."""
        if self._cancel_at is None or self._terminal is not None:
            return None
        t = time.monotonic() - self._cancel_at
        if self._escalated == 0 and t >= COOPERATIVE_S:
            log.info("worker %d did not stop in %.2f s: SIGTERM", self.pid, COOPERATIVE_S)
            self._process.terminate()
            self._escalated = 1
        if self._escalated == 1 and t >= COOPERATIVE_S + TERMINATE_S:
            log.info("worker %d ignored SIGTERM: SIGKILL", self.pid)
            self._process.kill()
            self._escalated = 2
        if self._escalated == 2:
            return 0.05
        return (COOPERATIVE_S + (TERMINATE_S if self._escalated else 0.0)) - t

    def _ended(self) -> messages.Message:
        """The pipe hit end-of-file without a last message: the worker died."""
        self._settle(None)
        if self._cancel_at is not None:
            msg: messages.Message = messages.Cancelled(forced=True, exitcode=self._exitcode)
        else:
            msg = messages.Error.died(self.pid, self._exitcode)
            log.warning("%s", msg.message)
        self._terminal = msg
        return msg

    def _settle(self, msg: messages.Message | None) -> messages.Message | None:
        """Reap the process, sweep what it could not hand over, close the pipe; ``msg`` with
        the exit code filled in where it matters."""
        p = self._process
        p.join(EXIT_S)
        if p.exitcode is None:
            p.terminate()
            p.join(TERMINATE_S)
        if p.exitcode is None:
            p.kill()
            p.join()
        self._exitcode = p.exitcode
        shm.sweep(self.pid, self._token)
        shm.sweep(os.getpid(), self._token)  # the run's arguments, if it never took them
        self._conn.close()
        p.close()
        if isinstance(msg, messages.Cancelled) and msg.forced:  # terminated, said so, exited
            msg = messages.Cancelled(forced=True, exitcode=self._exitcode)
        self._terminal = msg
        return msg
