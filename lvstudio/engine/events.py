"""What the fitting pipeline tells its consumer: one small event per stage and per step.

The pipeline is a generator (napari/superqt style): it yields an :class:`Event` after each stage
and each deformation step and *returns* its result, so a consumer -- the CLI's progress bar, a
worker process streaming to the GUI, a test -- sees everything while it happens and can stop the
run between two events by closing the generator. The engine never prints.

An event carries

- ``arrays``: what a viewer draws (the background field on the grid, the template's current
  points and cell qualities, ...), as numpy arrays;
- ``scalars``: what a plot draws (volume, min/mean quality, fit error, step size), as floats;
- ``meta``: small JSON-able facts (grid shape and spacing, why a loop stopped, ...).
"""

from __future__ import annotations

from collections.abc import Generator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, TypeVar

import numpy as np

#: The stages, in pipeline order.
STAGES = (
    "target",  # extraction and capping of the LV surface
    "placement",  # template placed on the target
    "background",  # the background grid
    "distance",  # g on the background
    "edge_map",  # f on the background
    "gvf",  # U on the background
    "flow",  # one event per deformation step
    "snap",  # boundary on the target, interior relaxed
    "smooth",  # quality optimisation
    "done",  # the final mesh and report
)

_EMPTY: Mapping = MappingProxyType({})


@dataclass(frozen=True, eq=False)
class Event:
    """One stage result or one step of the fit.

    Attributes
    ----------
    stage : one of :data:`STAGES`.
    step : the deformation step (``flow``), or ``None`` for stage events.
    message : one human line (what the status bar shows).
    progress : overall progress estimate in [0, 1].
    arrays : name -> numpy array (shapes documented per stage in :mod:`lvstudio.engine.pipeline`).
    scalars : name -> float.
    meta : name -> small JSON-able value.
    level : ``"info"`` or ``"warning"``.
    """

    stage: str
    message: str
    progress: float = 0.0
    step: int | None = None
    arrays: Mapping[str, np.ndarray] = field(default_factory=lambda: _EMPTY)
    scalars: Mapping[str, float] = field(default_factory=lambda: _EMPTY)
    meta: Mapping[str, Any] = field(default_factory=lambda: _EMPTY)
    level: str = "info"

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ValueError(f"stage = {self.stage!r}, expected one of {STAGES}")


R = TypeVar("R")


def run_to_end(gen: Generator[Event, None, R], on_event=None) -> R:
    """Exhaust a pipeline generator, passing each event to ``on_event``, and return its result."""
    while True:
        try:
            ev = next(gen)
        except StopIteration as stop:
            return stop.value
        if on_event is not None:
            on_event(ev)
