"""Convergence and volume plots: PNGs of the requested size that draw exactly the data given,
made without pyplot or any GUI toolkit."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lvstudio.engine.plots import (
    ejection_fraction,
    history_figure,
    plot_history,
    plot_volume_curve,
    volume_curve_figure,
)

ROOT = Path(__file__).resolve().parents[1]
STEPS = 12


@pytest.fixture
def history():
    k = np.arange(STEPS)
    return {
        "step": k.tolist(),
        "volume": (1.4 - 0.4 * np.exp(-k / 3)).tolist(),
        "min_quality": (0.4 - 0.01 * k).tolist(),
        "mean_quality": (0.8 - 0.005 * k).tolist(),
        "fit_mean": (0.2 * 0.5**k).tolist(),
        "fit_max": (0.6 * 0.5**k).tolist(),
        "stage": ["gvf"] * 8 + ["snap"] * 4,
    }


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def lines(ax) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {
        ln.get_label(): (np.asarray(ln.get_xdata()), np.asarray(ln.get_ydata()))
        for ln in ax.get_lines()
    }


@pytest.mark.parametrize("size", [(900, 900), (641, 479)])
def test_history_png_has_the_requested_size(tmp_path, history, size):
    path = plot_history(tmp_path / "h.png", history, 1.4074, "ellipsoid", size=size)
    assert png_size(path) == size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.png"]  # no temp file left


def test_history_figure_draws_the_data_passed(history):
    fig = history_figure(history, target_volume=1.4074, title="ellipsoid")
    ax_v, ax_q, ax_f = fig.axes
    step = np.array(history["step"], float)
    v = lines(ax_v)
    np.testing.assert_array_equal(v["volume"][0], step)
    np.testing.assert_array_equal(v["volume"][1], history["volume"])
    np.testing.assert_array_equal(v["target volume"][1], [1.4074, 1.4074])
    q = lines(ax_q)
    for key in ("min_quality", "mean_quality"):
        np.testing.assert_array_equal(q[key][1], history[key])
    f = lines(ax_f)
    for key in ("fit_mean", "fit_max"):
        np.testing.assert_array_equal(f[key][1], history[key])
    assert ax_f.get_yscale() == "log"
    assert fig.get_suptitle() == "ellipsoid"
    # One dotted line per change of stage, on every panel, at the first step of the new stage.
    for ax in fig.axes:
        (boundary,) = [x for label, (x, _) in lines(ax).items() if label.startswith("_")]
        np.testing.assert_array_equal(boundary, [8, 8])
    assert [t.get_text() for t in ax_v.texts] == ["gvf", "snap"]


def test_history_without_fit_or_positive_errors_stays_linear(history):
    zero = dict(history, fit_mean=[0.0] * STEPS, fit_max=[0.0] * STEPS)
    assert history_figure(zero).axes[2].get_yscale() == "linear"
    bare = {k: history[k] for k in ("step", "volume", "min_quality", "mean_quality")}
    assert not history_figure(bare).axes[2].get_lines()


def test_history_errors_name_the_key(history):
    with pytest.raises(ValueError, match=r"lacks \['volume'\]"):
        history_figure({k: v for k, v in history.items() if k != "volume"})
    short = dict(history, fit_max=history["fit_max"][:-1])
    with pytest.raises(ValueError, match=r"history\['fit_max'\] has shape \(11,\)"):
        history_figure(short)


def test_volume_curve_shows_the_ejection_fraction(tmp_path):
    t = np.linspace(0.0, 0.8, 9)
    volumes = 100 - 50 * np.sin(np.pi * t / 0.8)  # EDV 100, ESV 50
    target = volumes + 1
    fig = volume_curve_figure(t, volumes, target, title="phantom")
    (ax,) = fig.axes
    assert ax.get_title() == f"phantom — EF 50.0 % (target {100 * 50 / 101:.1f} %)"
    np.testing.assert_array_equal(lines(ax)["mesh"][1], volumes)
    np.testing.assert_array_equal(lines(ax)["target"][1], target)
    assert ejection_fraction(volumes) == pytest.approx(0.5)
    path = plot_volume_curve(tmp_path / "v.png", t, volumes, ef=0.25, size=(500, 300))
    assert png_size(path) == (500, 300)
    assert volume_curve_figure(t, volumes, ef=0.25).axes[0].get_title() == "EF 25.0 %"


CHECK = """
import sys
import lvstudio.engine.plots as plots
plots.plot_history(sys.argv[1], {"step": [0, 1], "volume": [1, 2], "min_quality": [0.3, 0.2],
                                 "mean_quality": [0.7, 0.6]})
print(" ".join(sorted(sys.modules)))
"""


def test_plots_never_import_pyplot_or_a_gui_toolkit(tmp_path):
    # Even with the environment asking matplotlib for Qt, no toolkit is loaded.
    env = dict(os.environ, MPLBACKEND="QtAgg", QT_QPA_PLATFORM="offscreen")
    out = subprocess.run(
        [sys.executable, "-c", CHECK, str(tmp_path / "h.png")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    loaded = set(out.stdout.split())
    assert "matplotlib.figure" in loaded
    bad = sorted(
        m
        for m in loaded
        if m == "matplotlib.pyplot"
        or m.split(".")[0] in ("PySide6", "PyQt5", "PyQt6", "pyvista", "vtkmodules")
    )
    assert not bad
    assert png_size(tmp_path / "h.png") == (900, 900)
