"""The worker process's side of :mod:`lvstudio.workers.process`: run one job, stream it.

Imported by every worker before its run, so it imports only numpy (through the transport) and
the lean parts of LV Studio; the job's own module is imported when the job arrives (or ahead,
``preload``). The threads and the protocol are described in :mod:`lvstudio.workers.process`.
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import threading
import time
import traceback
import warnings
from multiprocessing.connection import Connection

from . import messages, shm, targets, transport
from .mailbox import Mailbox

log = logging.getLogger(__name__)

#: Consumer -> worker: "I read one message" (one more credit) and "stop".
ACK = b"a"
CANCEL = b"c"
#: Exit code of a worker that found its consumer gone.
EXIT_ORPHANED = 70


class Terminated(BaseException):
    """SIGTERM during the run: the consumer stopped waiting for a cooperative stop.

    Raised in the engine (main) thread, so the run unwinds -- ``finally`` blocks run and
    :func:`~lvstudio.engine.atomic.atomic_path` removes its temporary file -- before the worker
    says ``Cancelled(forced=True)`` and exits. Code that never returns to Python (or ignores the
    signal) is killed with SIGKILL instead.
    """


def _terminated(signum, frame):
    raise Terminated


def worker_main(conn: Connection, opts: dict) -> None:
    """Entry point of the worker process: preload, wait for the run, run it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if opts["nice"]:
        os.nice(opts["nice"])
    for name in opts["preload"]:
        try:
            importlib.import_module(name)
        except Exception:  # the run will report it if it needs the module
            log.debug("preloading %s failed", name, exc_info=True)
    try:
        target, kwargs = transport.unpack(conn.recv_bytes())
    except (EOFError, OSError):  # a spare closed unused, or its consumer died
        os._exit(0)
    writer = shm.SegmentWriter(opts["token"]) if opts["shm"] and shm.available() else None
    _Worker(conn, writer, opts["window"]).run(target, kwargs)


class _Worker:
    def __init__(self, conn: Connection, writer: shm.SegmentWriter | None, window: int):
        self.conn = conn
        self.writer = writer
        self.box = Mailbox(window, on_drop=_release)
        self.cancel = threading.Event()
        self.sent_all = False
        self.sender = threading.Thread(target=self._send, name="lvstudio-sender", daemon=True)

    def run(self, target: str, kwargs: dict) -> None:
        threading.Thread(target=self._listen, name="lvstudio-listener", daemon=True).start()
        self.sender.start()
        self.put(messages.Started(os.getpid(), target, time.time()))
        self._capture_warnings()
        signal.signal(signal.SIGTERM, _terminated)
        self._execute(target, kwargs)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        self.box.close()
        self.sender.join()
        self.sent_all = True

    def put(self, msg: messages.Message, key=None) -> None:
        # A step is packed by the sender if and when it is sent: most steps of a fast run are
        # dropped unsent, and the copy into shared memory then happens off the engine thread.
        # Anything else is packed now, a snapshot however the engine goes on.
        self.box.put(msg if key is not None else self._pack(msg), key)

    def _pack(self, msg: messages.Message) -> transport.Packed:
        try:
            return transport.pack(msg, self.writer)
        except Exception as e:  # an unpicklable result or event must not hang the consumer
            text = f"cannot send the {type(msg).__name__} message: {type(e).__name__}: {e}"
            if messages.is_terminal(msg):
                return transport.pack(messages.Error(type(e).__qualname__, text))
            return transport.pack(messages.Warning(text, "transport"))

    def _execute(self, target: str, kwargs: dict) -> None:
        n = 0
        try:
            fn = targets.resolve(target)  # the import is not the run's time
            t0, c0 = time.perf_counter(), time.thread_time()
            out = fn(**kwargs)
            if targets.is_generator(out):
                while True:
                    if self.cancel.is_set():
                        out.close()
                        self.put(messages.Cancelled())
                        return
                    try:
                        ev = next(out)
                    except StopIteration as stop:
                        result = stop.value
                        break
                    n += 1
                    msg = messages.from_event(ev)
                    self.put(msg, msg.key if isinstance(msg, messages.Step) else None)
            else:
                result = out
            elapsed, cpu = time.perf_counter() - t0, time.thread_time() - c0
            self.put(messages.Finished(result, elapsed, cpu, n, self.box.dropped))
        except Terminated:
            self.put(messages.Cancelled(forced=True))
        except BaseException as e:  # everything reaches the consumer
            # Free the failed frames' locals first: after a MemoryError they hold the memory
            # that formatting the traceback needs.
            traceback.clear_frames(e.__traceback__)
            self.put(messages.Error.from_exception(e))

    def _send(self) -> None:
        while (item := self.box.take()) is not None:
            packed = item if isinstance(item, transport.Packed) else self._pack(item)
            try:
                self.conn.send_bytes(packed.data)
            except OSError:  # the consumer is gone
                transport.discard(packed)
                self.box.drop_all()
                return

    def _listen(self) -> None:
        while True:
            try:
                data = self.conn.recv_bytes()
            except (EOFError, OSError):
                # The consumer died or closed the handle: nobody will read what is pending.
                self.box.drop_all()
                if self.writer is not None:
                    self.writer.sweep()
                os._exit(0 if self.sent_all else EXIT_ORPHANED)
            if data == ACK:
                self.box.add_credit()
            elif data == CANCEL:
                self.cancel.set()

    def _capture_warnings(self) -> None:
        put = self.put

        def show(message, category, filename, lineno, file=None, line=None):
            put(messages.Warning(f"{message} ({filename}:{lineno})", category.__name__))

        warnings.showwarning = show
        logging.getLogger().addHandler(_Forward(put))


def _release(item) -> None:
    """A dropped mailbox item: a packed message owns segments, a pending step none yet."""
    if isinstance(item, transport.Packed):
        transport.discard(item)


class _Forward(logging.Handler):
    """Logged warnings and errors of the worker become ``Warning`` messages."""

    def __init__(self, put):
        super().__init__(logging.WARNING)
        self._put = put

    def emit(self, record: logging.LogRecord) -> None:
        self._put(messages.Warning(record.getMessage(), f"log:{record.name}"))
