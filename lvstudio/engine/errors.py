"""The exceptions LV Studio raises for problems a user can act on.

Everything a user can cause -- a malformed file, a face range outside the file, a parameter out
of range, a fit that cannot produce a valid mesh -- raises a subclass of :class:`LVStudioError`
whose message names the file, line or value at fault. The CLI prints that message on one line
and exits with status 1; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class LVStudioError(Exception):
    """Base class of the errors a user can act on."""


class InputError(LVStudioError, ValueError):
    """An input file or value is unusable; the message says which and why."""


class OffFormatError(InputError):
    """A malformed OFF file.

    Parameters
    ----------
    path : the file (or ``"<bytes>"`` for in-memory data).
    line : 1-based line number of the offending token, or ``None`` if the problem is the file
        as a whole (empty, truncated).
    message : what was expected and what was found.
    """

    def __init__(self, path: str | Path, line: int | None, message: str):
        self.path = str(path)
        self.line = line
        self.message = message
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")

    def __reduce__(self):
        # Keep the structured fields when the error crosses a process boundary.
        return (type(self), (self.path, self.line, self.message))


class ParameterError(LVStudioError, ValueError):
    """A parameter has an unknown name or a value outside its range."""


class FitError(LVStudioError):
    """The fit could not produce a mesh that meets the validity requirements."""


class CancelledError(LVStudioError):
    """The run was cancelled by the user."""
