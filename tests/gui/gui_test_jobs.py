"""Worker targets for the GUI tests (imported by worker processes; no Qt here)."""

from __future__ import annotations

import os

from lvstudio.gui.jobs import fit_frame


def crash_during_fit(path: str, faces: str, params, after_steps: int = 2):
    """The real fit, until the worker process dies abruptly after ``after_steps`` flow steps."""
    for ev in fit_frame(path, faces, params):
        yield ev
        if ev.stage == "flow" and (ev.step or 0) >= after_steps:
            os._exit(3)
