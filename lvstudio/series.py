"""Fitting a whole cardiac cycle: one connectivity, one XDMF time series, the volume curve.

>>> import lvstudio
>>> res = lvstudio.fit_series(sorted(Path("assets/phantom").glob("heart_t*.off")),
...                           faces="...", output="cycle.xdmf")        # doctest: +SKIP
>>> res.ejection_fraction                                               # doctest: +SKIP

Frame 0 is fitted from the template; every later frame follows a reference by surface
correspondence (:mod:`lvstudio.engine.series`): the previous frame's fit (a chain, the default)
or frame 0's (``from_first=True``, whose frames are independent of each other and so run in
parallel). The series is written as it goes -- ``<stem>.xdmf``/``.h5`` with the topology once
and per frame the geometry, the displacement from frame 0 and the mesh velocity -- together
with ``<stem>.json`` (per-frame figures, volume curve, ejection fraction, parameters, input
hashes) and ``<stem>_volume.png``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .api import check_output, file_sha256, fit
from .engine.errors import InputError
from .engine.events import Event, run_to_end
from .engine.extract import extract_faces
from .engine.params import FitParams
from .engine.pipeline import FitResult
from .engine.series import (
    Anchors,
    check_same_connectivity,
    follow_events,
    follow_target,
    natural_sort,
)
from .engine.surface_io import read_surface
from .engine.target import Target, make_target


@dataclass
class SeriesResult:
    """What :func:`fit_series` made.

    Attributes
    ----------
    frames : the input files, in natural order.
    fits : one :class:`FitResult` per frame (same connectivity).
    targets : the capped targets (same faces in every frame).
    times : (T,) float64, frame times (frame indices unless given).
    report : JSON-ready per-frame figures, volume curve and ejection fraction.
    """

    frames: list[Path]
    fits: list[FitResult]
    targets: list[Target]
    times: np.ndarray
    report: dict = field(default_factory=dict)

    @property
    def volumes(self) -> np.ndarray:
        return np.array([f.mesh.volume for f in self.fits])

    @property
    def target_volumes(self) -> np.ndarray:
        return np.array([t.volume for t in self.targets])

    @property
    def ejection_fraction(self) -> float:
        v = self.volumes
        return float((v.max() - v.min()) / v.max())


def frame_targets(
    frames: Sequence[str | os.PathLike],
    faces: str | None = None,
    labels: Sequence[int] | None = None,
    one_based: bool = False,
) -> tuple[list[Path], list[Target]]:
    """Read every frame, check one connectivity, and make the targets with frame 0's caps."""
    paths = natural_sort(frames)
    if not paths:
        raise InputError("the series has no frames")
    first_surface = read_surface(paths[0])
    first = make_target(first_surface, faces=faces, labels=labels, one_based=one_based)
    targets = [first]
    for path in paths[1:]:
        targets.append(frame_target(first_surface, first, path, faces, labels, one_based))
    return paths, targets


def frame_target(
    first_surface, first: Target, path, faces=None, labels=None, one_based=False
) -> Target:
    """Frame ``path``'s target with frame 0's faces and caps (its surface must have frame 0's
    connectivity: an :class:`InputError` naming the frame otherwise)."""
    surface = read_surface(path)
    check_same_connectivity(first_surface, surface, str(path))
    wall = extract_faces(surface, faces=faces, labels=labels, one_based=one_based)
    return follow_target(first, wall.surface.points)


def follow(
    reference: FitResult,
    anchors: Anchors,
    target: Target,
    params: FitParams,
    name: str,
    allow_invalid: bool = False,
    on_event=None,
) -> FitResult:
    """One frame following ``reference`` by surface correspondence; a result with inverted
    cells is an :class:`InputError` naming the frame unless ``allow_invalid``."""
    res = run_to_end(follow_events(reference, anchors, target, params), on_event)
    if res.n_inverted and not allow_invalid:
        raise InputError(
            f"{name}: following the reference leaves {res.n_inverted} inverted cells; "
            "nothing written for it (earlier frames are kept)"
        )
    return res


def fit_series(
    frames: Sequence[str | os.PathLike],
    faces: str | None = None,
    *,
    labels: Sequence[int] | None = None,
    output: str | os.PathLike | None = None,
    params: FitParams | None = None,
    from_first: bool = False,
    times: Sequence[float] | None = None,
    on_event: Callable[[int, Event], None] | None = None,
    allow_invalid: bool = False,
) -> SeriesResult:
    """Fit every frame of a cycle with one connectivity (see the module docstring).

    Parameters
    ----------
    frames : the frame files (any order: they are sorted naturally, t9 before t10).
    faces, labels : the LV selection, the same in every frame.
    output : the ``.xdmf`` series to write (with its ``.h5``, ``.json`` and ``_volume.png``),
        frame by frame as they finish; ``None`` writes nothing.
    params : the parameters of frame 0's fit and of the followers' interior and optimisation.
    from_first : every frame follows frame 0 instead of the previous frame.
    times : frame times; default 0, 1, 2, ...
    on_event : called with ``(frame index, event)`` for every event of every frame.
    """
    from threadpoolctl import threadpool_limits

    params = params or FitParams()
    paths, targets = frame_targets(frames, faces, labels)
    t = np.arange(len(paths), dtype=float) if times is None else np.asarray(times, float)
    if len(t) != len(paths):
        raise InputError(f"{len(t)} times given for {len(paths)} frames")
    writer = _SeriesOutput(output, paths) if output is not None else None
    fits: list[FitResult] = []
    seconds: list[float] = []
    with threadpool_limits(limits=1, user_api="blas"):
        t0 = time.perf_counter()
        first = fit(
            targets[0],
            params=params,
            allow_invalid=allow_invalid,
            on_event=None if on_event is None else (lambda ev: on_event(0, ev)),
        )
        seconds.append(time.perf_counter() - t0)
        fits.append(first)
        if writer:
            writer.append(first, t[0])
        anchors = Anchors.of(first, targets[0])
        for k in range(1, len(paths)):
            t0 = time.perf_counter()
            ref = first if from_first else fits[-1]
            cb = None if on_event is None else (lambda ev, k=k: on_event(k, ev))
            res = follow(ref, anchors, targets[k], params, str(paths[k]), allow_invalid, cb)
            seconds.append(time.perf_counter() - t0)
            fits.append(res)
            if writer:
                writer.append(res, t[k])
    result = SeriesResult(paths, fits, targets, t)
    result.report = series_report(result, params, seconds, from_first)
    if writer:
        writer.close(result.report)
    return result


def fit_series_parallel(
    frames: Sequence[str | os.PathLike],
    faces: str | None = None,
    *,
    labels: Sequence[int] | None = None,
    output: str | os.PathLike,
    params: FitParams | None = None,
    workers: int = 2,
    times: Sequence[float] | None = None,
    on_frame: Callable[[dict], None] | None = None,
    allow_invalid: bool = False,
) -> SeriesResult:
    """:func:`fit_series` with ``from_first``, frames 1.. run in ``workers`` processes.

    Each frame is written as ``<stem>_frames/<name>.vtu`` (+ report) the moment it is done;
    the XDMF series is assembled from them at the end. The meshes are the in-process
    ``from_first`` ones, byte for byte: the same deterministic code on the same inputs.
    ``on_frame`` gets each frame's summary row as it finishes.
    """
    from .workers.batch import FitSettings, plan_batch
    from .workers.executors import LocalExecutor
    from .workers.series import SERIES_PRELOAD, iter_correspondence

    params = params or FitParams()
    paths, targets = frame_targets(frames, faces, labels)
    out = _SeriesOutput(output, paths)
    t = np.arange(len(paths), dtype=float) if times is None else np.asarray(times, float)
    plan = plan_batch(paths, out.path.with_name(out.path.stem + "_frames"))
    settings = FitSettings(
        params, faces=faces, labels=list(labels) if labels else None, allow_invalid=allow_invalid
    )
    rows = {}
    with LocalExecutor(workers, preload=SERIES_PRELOAD) as ex:
        for row in iter_correspondence(plan, settings, ex, "from-first", chunks=workers):
            rows[row["frame"]] = row
            if on_frame is not None:
                on_frame(row)
    bad = [r for r in rows.values() if r["status"] != "ok"]
    if bad:
        raise InputError(
            "; ".join(f"{r['frame']}: {r['error'] or r['status']}" for r in bad)
            + " (the frames that succeeded are in "
            + str(plan[0].output.parent)
            + ")"
        )
    fits = [load_fit(f.output) for f in plan]
    for fr, tk in zip(fits, t, strict=True):
        out.append(fr, tk)
    result = SeriesResult(paths, fits, targets, t)
    seconds = [rows[f.name]["time_s"] for f in plan]
    result.report = series_report(result, params, seconds, True)
    out.close(result.report)
    return result


def load_fit(path: str | os.PathLike) -> FitResult:
    """A fit written by :func:`lvstudio.api.write_fit` as ``.vtu`` (+ its ``.json`` report)."""
    import json

    import meshio

    from .engine.tetmesh import TetMesh

    path = Path(path)
    m = meshio.vtu.read(str(path))
    blocks = {c.type: i for i, c in enumerate(m.cells)}
    tets = m.cells[blocks["tetra"]].data.astype(np.int64)
    facets = m.cells[blocks["triangle"]].data.astype(np.int64)
    tags = np.asarray(m.cell_data["tag"][blocks["triangle"]], dtype=np.int32)
    quality = np.asarray(m.cell_data["quality"][blocks["tetra"]], dtype=np.float64)
    report = json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))
    markers = {int(k): v for k, v in report["target"]["markers"].items()}
    return FitResult(
        TetMesh(np.asarray(m.points, np.float64), tets),
        facets,
        tags,
        markers,
        np.asarray(m.point_data["fit_error"], np.float64),
        quality,
        report,
    )


def series_report(result: SeriesResult, params: FitParams, seconds, from_first: bool) -> dict:
    from lvstudio import __version__

    v, vt = result.volumes, result.target_volumes
    frames = []
    for k, (path, fr) in enumerate(zip(result.frames, result.fits, strict=True)):
        rep = fr.report
        frames.append(
            {
                "frame": k,
                "file": str(path),
                "sha256": file_sha256(path),
                "time_s": seconds[k],
                "volume": float(v[k]),
                "target_volume": float(vt[k]),
                "volume_rel_error": float((v[k] - vt[k]) / vt[k]),
                "min_quality": rep["quality"]["min"],
                "mean_quality": rep["quality"]["mean"],
                "min_dihedral_deg": rep["quality"]["min_dihedral_deg"],
                "inverted": rep["quality"]["inverted"],
                "fit_max_rel": rep["fit"]["max_rel"],
                "hausdorff_target_to_mesh_rel": rep["fit"]["hausdorff_target_to_mesh_rel"],
            }
        )
    ef_target = float((vt.max() - vt.min()) / vt.max())
    return {
        "version": __version__,
        "parameters": params.flat(),
        "reference": "frame 0" if from_first else "previous frame",
        "n_frames": len(result.frames),
        "n_points": result.fits[0].mesh.n_points,
        "n_tets": result.fits[0].mesh.n_tets,
        "ejection_fraction": result.ejection_fraction,
        "ejection_fraction_target": ef_target,
        "end_diastole_frame": int(np.argmax(v)),
        "end_systole_frame": int(np.argmin(v)),
        "frames": frames,
        "first_frame": result.fits[0].report,
    }


class _SeriesOutput:
    """The series on disk, appended frame by frame (a crash keeps the finished frames)."""

    def __init__(self, path: str | os.PathLike, inputs: Sequence[Path]):
        self.path = Path(path)
        if self.path.suffix.lower() != ".xdmf":
            raise InputError(f"{self.path}: a series is written as .xdmf")
        self.inputs = tuple(inputs)
        check_output(self.path, self.inputs)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError(f"{self.path}: cannot create its folder: {err.strerror}") from None
        self._writer = None

    def append(self, fr: FitResult, t: float) -> None:
        from .engine.xdmf_series import XdmfSeriesWriter

        if self._writer is None:
            self._writer = XdmfSeriesWriter(
                self.path,
                fr.mesh.tets,
                fr.facets,
                fr.facet_tags,
                fr.markers,
                forbid=self.inputs,
            )
        self._writer.append(
            t, fr.mesh.points, {"fit_error": fr.fit_error, "quality_min_vertex": _vertex_min(fr)}
        )

    def close(self, report: dict) -> None:
        from .engine.plots import plot_volume_curve
        from .engine.writers import write_report

        frames = report["frames"]
        write_report(self.path.with_suffix(".json"), report, forbid=self.inputs)
        plot_volume_curve(
            self.path.with_name(self.path.stem + "_volume.png"),
            [f["frame"] for f in frames],
            [f["volume"] for f in frames],
            target_volumes=[f["target_volume"] for f in frames],
            ef=report["ejection_fraction"],
            title=self.path.stem,
            forbid=self.inputs,
        )


def _vertex_min(fr: FitResult) -> np.ndarray:
    """(n,) the worst quality of the cells around each vertex (a point field for viewers)."""
    q = np.full(fr.mesh.n_points, np.inf)
    np.minimum.at(q, fr.mesh.tets.ravel(), np.repeat(fr.quality, 4))
    return q
