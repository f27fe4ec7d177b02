"""Qt-free work for the GUI: the fit a worker process runs, and the live selection report.

:func:`fit_frame` is what the window's Run starts in a worker (``"lvstudio.gui.jobs:fit_frame"``):
it reads its input from disk itself -- only a file name, the face ranges and the parameters
cross the process boundary -- and streams the pipeline's events, preceded by a ``target``
event with the capped surface. It runs the fit exactly as :func:`lvstudio.api.fit` does (the
same pipeline, one BLAS thread), so the GUI and the CLI give the same mesh.

:func:`selection_report` is what the Report dock shows; it runs in the GUI process for
selections up to :data:`IN_PROCESS_MAX_FACES` faces (measured ~0.1 s for the CT sample's
6.5k-face LV, see ``benchmarks/gui_selection.py``) and in a worker
(:func:`selection_report_file`) beyond.
"""

from __future__ import annotations

import time
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from lvstudio.engine.capping import CappedSurface, cap_holes
from lvstudio.engine.errors import InputError
from lvstudio.engine.events import Event
from lvstudio.engine.extract import extract_faces
from lvstudio.engine.params import FitParams
from lvstudio.engine.surface import Surface
from lvstudio.engine.topology import SurfaceReport, surface_report

#: Selections up to this many faces get their report and caps in the GUI process (~0.15 s);
#: bigger ones in a worker (:func:`selection_report_file`).
IN_PROCESS_MAX_FACES = 20_000


def target_event(target) -> Event:
    """The ``target`` stage event: the capped LV surface the fit aims at."""
    caps = ", ".join(f"{c.name} ({c.n_new_faces} faces)" for c in target.caps) or "none needed"
    return Event(
        "target",
        f"target: {target.surface.n_faces} faces, volume {target.volume:.6g}, caps: {caps}",
        0.02,
        arrays={
            "points": target.surface.points,
            "faces": target.surface.faces,
            "face_tags": target.surface.face_tags,
        },
        scalars={"target_volume": target.volume, "length_scale": target.length_scale},
        meta={"markers": {str(k): v for k, v in target.markers.items()}},
    )


def fit_frame(path: str, faces: str, params: FitParams) -> Generator[Event, None, object]:
    """Read ``path``, extract and cap ``faces``, fit; yields the pipeline's events.

    Returns the pipeline's :class:`~lvstudio.engine.pipeline.FitResult` (inverted cells are
    reported by the window, not raised: the user sees the mesh and decides).
    """
    from lvstudio.api import load_target
    from lvstudio.engine.pipeline import fit_events

    target = load_target(path, faces=faces)
    yield target_event(target)
    # As lvstudio.api.fit: one BLAS thread, so that the result repeats bit for bit.
    with threadpool_limits(limits=1, user_api="blas"):
        return (yield from fit_events(target, params))


@dataclass(frozen=True, eq=False)
class SelectionReport:
    """The extraction report of a selection and its capped preview (or why it has none)."""

    faces: str
    report: SurfaceReport
    capped: CappedSurface | None
    cap_error: str
    seconds: float

    def text(self) -> str:
        lines = [f"selection: {self.faces}", self.report.format(max_items=12)]
        if self.capped is not None:
            lines.append(f"capped: {len(self.capped.caps)} caps, volume {self.capped.volume:.6g}")
        elif self.cap_error:
            lines.append(f"capping: {self.cap_error}")
        return "\n".join(lines)


def selection_report(surface: Surface, faces: np.ndarray) -> SelectionReport:
    """Extract ``faces`` (file faces) of ``surface``, report it, and cap it if it is open."""
    t0 = time.perf_counter()
    ext = extract_faces(surface, faces=faces)
    report = surface_report(ext.surface)
    capped, cap_error = None, ""
    if report.n_boundary_loops:
        try:
            capped = cap_holes(ext.surface)
        except InputError as err:
            cap_error = str(err)
    return SelectionReport(ext.ranges, report, capped, cap_error, time.perf_counter() - t0)


def selection_report_file(path: str, faces: np.ndarray) -> SelectionReport:
    """:func:`selection_report` of a file's faces, read here (a worker's job)."""
    from lvstudio.engine.surface_io import read_surface

    return selection_report(read_surface(path), faces)
