"""Convergence and volume plots as PNG files, without pyplot and without a GUI backend.

Figures are built on :class:`matplotlib.figure.Figure` and drawn by the Agg canvas; pyplot is
never imported (it would pick a backend, possibly Qt, from the environment). The functions that
build a figure are public so that tests and the GUI can inspect exactly what is drawn.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .atomic import atomic_path

HISTORY_KEYS = ("step", "volume", "min_quality", "mean_quality")
FIT_KEYS = ("fit_mean", "fit_max")


#: Figure margins in pixels (left, right, bottom, top): room for the tick labels, the axis
#: labels and the title at the default font size. Fixed margins instead of matplotlib's
#: constrained layout, whose solver took half of every fit's plotting time (0.2 of 0.4 s).
_MARGINS_PX = (84, 20, 50, 44)


def _figure(size: tuple[int, int], dpi: int) -> Figure:
    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    left, right, bottom, top = _MARGINS_PX
    w, h = size
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path, forbid: tuple[str | Path, ...]) -> Path:
    with atomic_path(path, forbid=forbid) as tmp:
        fig.savefig(tmp, format="png", dpi=fig.dpi)
    return Path(path)


def _series(history: Mapping[str, Sequence], key: str, n: int) -> np.ndarray:
    v = np.asarray(history[key], dtype=np.float64)
    if v.shape != (n,):
        raise ValueError(f"len(history['step']) = {n}, but history[{key!r}] has shape {v.shape}")
    return v


def history_figure(
    history: Mapping[str, Sequence],
    target_volume: float | None = None,
    title: str = "",
    *,
    size: tuple[int, int] = (900, 900),
    dpi: int = 100,
) -> Figure:
    """The convergence of a fit in three panels sharing the step axis (thesis figs. 4.3-4.7).

    Parameters
    ----------
    history : per-step lists: ``step``, ``volume``, ``min_quality``, ``mean_quality`` and,
        optionally, ``fit_mean``/``fit_max`` (length units) and ``stage`` (the stage name of
        each step; a dotted line marks each change of stage).
    target_volume : drawn as a horizontal line on the volume panel.
    title : the figure's title.
    size : (width, height) in pixels.

    Returns
    -------
    A figure whose axes are volume, quality, fit error (log scale); every line has a label
    (``volume``, ``target volume``, ``min_quality``, ``mean_quality``, ``fit_mean``,
    ``fit_max``).
    """
    if missing := [k for k in HISTORY_KEYS if k not in history]:
        raise ValueError(f"history lacks {missing}; it has {sorted(history)}")
    step = np.asarray(history["step"], dtype=np.float64)
    n = len(step)
    fig = _figure(size, dpi)
    ax_v, ax_q, ax_f = fig.subplots(3, 1, sharex=True)
    ax_v.plot(step, _series(history, "volume", n), "o-", ms=3, label="volume")
    if target_volume is not None:
        ax_v.axhline(target_volume, color="k", ls="--", lw=1, label="target volume")
    ax_v.set_ylabel("volume")
    for key, style in (("min_quality", "v-"), ("mean_quality", "o-")):
        ax_q.plot(step, _series(history, key, n), style, ms=3, label=key)
    ax_q.set_ylabel("mean-ratio quality")
    fits = {k: _series(history, k, n) for k in FIT_KEYS if k in history}
    for key, v in fits.items():
        ax_f.plot(step, v, "o-", ms=3, label=key)
    # A log axis over no positive value makes matplotlib warn; keep it linear then.
    if any(np.any(v > 0) for v in fits.values()):
        ax_f.set_yscale("log")
    ax_f.set_ylabel("fit error")
    ax_f.set_xlabel("step")
    if "stage" in history:
        _stage_lines((ax_v, ax_q, ax_f), step, list(history["stage"]))
    for ax in (ax_v, ax_q, ax_f):
        ax.grid(True, alpha=0.3)
        if ax.get_lines():
            ax.legend(loc="best", fontsize="small")
    fig.suptitle(title)
    return fig


def _stage_lines(axes, step: np.ndarray, stages: list[str]) -> None:
    """A dotted line where the stage changes, each stage's name where it starts."""
    if len(stages) != len(step):
        raise ValueError(f"len(history['step']) = {len(step)}, but len(stage) = {len(stages)}")
    starts = [i for i in range(len(stages)) if i == 0 or stages[i] != stages[i - 1]]
    for i in starts:
        if i:
            for ax in axes:
                ax.axvline(step[i], color="0.5", ls=":", lw=1)
        axes[0].annotate(
            stages[i],
            (step[i], 0.03),
            xycoords=("data", "axes fraction"),
            xytext=(3, 0),
            textcoords="offset points",
            fontsize="x-small",
            color="0.3",
        )


def plot_history(
    path: str | Path,
    history: Mapping[str, Sequence],
    target_volume: float | None = None,
    title: str = "",
    *,
    size: tuple[int, int] = (900, 900),
    dpi: int = 100,
    forbid: tuple[str | Path, ...] = (),
) -> Path:
    """Write :func:`history_figure` as a PNG of ``size`` pixels to ``path``, atomically."""
    return _save(history_figure(history, target_volume, title, size=size, dpi=dpi), path, forbid)


def ejection_fraction(volumes: Sequence[float]) -> float:
    """``(EDV - ESV) / EDV`` with EDV the largest and ESV the smallest volume of the cycle."""
    v = np.asarray(volumes, dtype=np.float64)
    return float((v.max() - v.min()) / v.max())


def volume_curve_figure(
    times: Sequence[float],
    volumes: Sequence[float],
    target_volumes: Sequence[float] | None = None,
    ef: float | None = None,
    title: str = "",
    *,
    size: tuple[int, int] = (900, 500),
    dpi: int = 100,
) -> Figure:
    """The volume of each frame of a series, with the ejection fraction in the title.

    Parameters
    ----------
    times, volumes : (T,) the frames' times and mesh volumes.
    target_volumes : (T,) the target surfaces' volumes, drawn dashed (label ``target``).
    ef : the ejection fraction; computed from ``volumes`` when omitted.
    """
    t = np.asarray(times, dtype=np.float64)
    v = np.asarray(volumes, dtype=np.float64)
    if v.shape != t.shape:
        raise ValueError(f"len(times) = {len(t)}, but len(volumes) = {len(v)}")
    ef = ejection_fraction(v) if ef is None else ef
    label = f"EF {100 * ef:.1f} %"
    fig = _figure(size, dpi)
    ax = fig.subplots()
    ax.plot(t, v, "o-", ms=4, label="mesh")
    if target_volumes is not None:
        tv = np.asarray(target_volumes, dtype=np.float64)
        if tv.shape != t.shape:
            raise ValueError(f"len(times) = {len(t)}, but len(target_volumes) = {len(tv)}")
        ax.plot(t, tv, "k--", lw=1, label="target")
        label += f" (target {100 * ejection_fraction(tv):.1f} %)"
    ax.set_xlabel("time")
    ax.set_ylabel("volume")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(f"{title} — {label}" if title else label)
    return fig


def plot_volume_curve(
    path: str | Path,
    times: Sequence[float],
    volumes: Sequence[float],
    target_volumes: Sequence[float] | None = None,
    ef: float | None = None,
    title: str = "",
    *,
    size: tuple[int, int] = (900, 500),
    dpi: int = 100,
    forbid: tuple[str | Path, ...] = (),
) -> Path:
    """Write :func:`volume_curve_figure` as a PNG of ``size`` pixels to ``path``, atomically."""
    fig = volume_curve_figure(times, volumes, target_volumes, ef, title, size=size, dpi=dpi)
    return _save(fig, path, forbid)
