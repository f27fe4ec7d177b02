"""What a worker process tells its consumer: small frozen messages, one class per kind.

A run produces, in order::

    Started  (Stage | Step | Warning)*  then exactly one of  Finished | Error | Cancelled

The consumer sees a *subsequence* of what the engine produced, in the engine's order: every
``Started``, ``Stage``, ``Warning`` and terminal message, and for each view -- a
``(stage, meta["mesh"])`` key -- at least the newest ``Step``; older steps of a view are dropped
while the consumer is busy (see :mod:`lvstudio.workers.mailbox`).

Import the module rather than the names (``messages.Warning``, ``messages.Error``): the class
names mirror the protocol and shadow builtins.

Array fields (``event.arrays``, arrays inside a result) arrive as read-only numpy arrays backed
by shared memory that the consumer owns (see :mod:`lvstudio.workers.shm`); copy one before
changing it.
"""

from __future__ import annotations

import pickle
import signal as _signal
import traceback as _traceback
from dataclasses import dataclass
from typing import Any

from lvstudio.engine.events import Event


@dataclass(frozen=True)
class Started:
    """The worker is running and about to import its target.

    Attributes
    ----------
    pid : the worker's process id.
    target : the ``"module:function"`` it runs.
    time : ``time.time()`` in the worker when it started (seconds since the epoch).
    """

    pid: int
    target: str
    time: float


@dataclass(frozen=True)
class Stage:
    """A stage result (an :class:`~lvstudio.engine.events.Event` with ``step is None``)."""

    event: Event


@dataclass(frozen=True)
class Step:
    """A deformation step (an event with ``step`` set); older steps of a view may be dropped."""

    event: Event

    @property
    def key(self) -> tuple[str, Any]:
        """The view this step updates: ``(stage, meta.get("mesh"))``."""
        return step_key(self.event)


@dataclass(frozen=True)
class Warning:  # the protocol's name; import the module, not the class
    """Something the user should know; never dropped.

    Attributes
    ----------
    message : one human line.
    category : ``"event"`` (an event with ``level="warning"``, kept in ``event``), a
        :mod:`warnings` category name, or ``"log:<logger>"`` for a logged warning.
    event : the event, for ``category == "event"``.
    """

    message: str
    category: str
    event: Event | None = None


@dataclass(frozen=True)
class Error:
    """The run failed: an exception in the worker, or the worker died.

    Attributes
    ----------
    type : qualified exception type (``"ValueError"``, ``"lvstudio.engine.errors.FitError"``),
        or ``"WorkerDied"`` when the process ended without saying why.
    message : the exception's message, or how the process died (exit code / signal).
    traceback : the worker's formatted traceback ("" when the process died).
    user_error : the exception is an :class:`~lvstudio.engine.errors.LVStudioError` (a problem
        with the input or the parameters, not a bug; retrying will not help).
    exitcode : the process's exit code (negative: killed by that signal), if it died.
    exception : the exception object itself when it could be pickled, else ``None``.
    """

    type: str
    message: str
    traceback: str = ""
    user_error: bool = False
    exitcode: int | None = None
    exception: BaseException | None = None

    @property
    def signal(self) -> int | None:
        """The signal that killed the worker, if one did."""
        return -self.exitcode if self.exitcode is not None and self.exitcode < 0 else None

    @classmethod
    def from_exception(cls, exc: BaseException) -> Error:
        from lvstudio.engine.errors import LVStudioError

        kind = type(exc)
        name = (
            kind.__qualname__
            if kind.__module__ == "builtins"
            else (f"{kind.__module__}.{kind.__qualname__}")
        )
        try:
            pickle.loads(pickle.dumps(exc))
            keep = exc
        except Exception:  # any unpicklable exception is sent as text only
            keep = None
        return cls(
            type=name,
            message=str(exc),
            traceback="".join(_traceback.format_exception(exc)),
            user_error=isinstance(exc, LVStudioError),
            exception=keep,
        )

    @classmethod
    def died(cls, pid: int, exitcode: int | None) -> Error:
        return cls(type="WorkerDied", message=death_message(pid, exitcode), exitcode=exitcode)


@dataclass(frozen=True)
class Finished:
    """The run returned ``result``.

    Attributes
    ----------
    result : the generator's return value (or the function's, for a plain function).
    elapsed : wall time of the run inside the worker, seconds (import excluded).
    cpu : CPU time of the engine thread during the run, seconds (the engine's own work plus
        copying arrays into shared memory; not the sender's).
    n_events : events the engine yielded.
    n_dropped : steps dropped because a newer step of the same view was pending.
    """

    result: Any
    elapsed: float
    cpu: float = 0.0
    n_events: int = 0
    n_dropped: int = 0


@dataclass(frozen=True)
class Cancelled:
    """The run was cancelled.

    Attributes
    ----------
    forced : the worker did not stop between two events in time and was terminated/killed.
    exitcode : the process's exit code when ``forced``.
    """

    forced: bool = False
    exitcode: int | None = None


Message = Started | Stage | Step | Warning | Error | Finished | Cancelled
TERMINAL = (Finished, Error, Cancelled)


def is_terminal(msg: Message) -> bool:
    """True for the last message of a run (``Finished``, ``Error`` or ``Cancelled``)."""
    return isinstance(msg, TERMINAL)


def step_key(event: Event) -> tuple[str, Any]:
    return (event.stage, event.meta.get("mesh"))


def from_event(event: Event) -> Stage | Step | Warning:
    """The message an engine event travels as."""
    if event.level == "warning":
        return Warning(event.message, "event", event)
    if event.step is not None:
        return Step(event)
    return Stage(event)


def death_message(pid: int, exitcode: int | None) -> str:
    """How a worker process ended, in words (``exitcode`` as :attr:`Process.exitcode`)."""
    if exitcode is None:
        return f"worker process {pid} stopped answering"
    if exitcode < 0:
        try:
            name = _signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        why = ""
        if -exitcode == _signal.SIGKILL:
            why = " (out of memory -- the kernel's OOM killer -- or killed by a user)"
        return f"worker process {pid} was killed by {name}{why}"
    return f"worker process {pid} exited with code {exitcode} before sending a result"
