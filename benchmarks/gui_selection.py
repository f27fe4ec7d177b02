"""Does the desktop application stay interactive? Open, highlight, pick, report, run.

Drives the real :class:`lvstudio.gui.window.MainWindow` (1600 x 1000) and times, per surface --
the bundled CT sample, a phantom frame, and a synthetic whole-heart-like surface of seven closed
parts with about 100k faces --

- **open**: read the file, list its parts, draw the whole heart (first frame on screen);
- **highlight**: a face range typed into the field until the heart view shows it (the range's
  faces recoloured, the view rendered and composited), over several ranges;
- **pick**: a double-click's ray cast, the part's selection and its highlight;
- **report**: the selection's extraction report and capped preview (computed in a thread up to
  20k faces, in a worker process beyond; the time is the computation's);

then (``--run``) the latency of a 10 ms Qt timer while a 3.8k-template fit of the CT sample's
LV runs in a worker: the longest wait is what a user feels as a stutter. Goals (issue #5):
open < 2 s for the bundled samples, highlight < 200 ms at 100k faces, timer latency < 100 ms.

Usage: ``python benchmarks/gui_selection.py [--repeat 8] [--run]``; without a display it runs
itself under ``xvfb-run``. Numbers depend on the machine's load (software OpenGL, 2 cores).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CT = ROOT / "assets" / "samples" / "wholeheart_ct.off"
PHANTOM = ROOT / "assets" / "phantom" / "heart_t00.off"
CT_LV = "13036-19553"


def synthetic_heart(path: Path, subdivisions: int = 5) -> Path:
    """Seven closed icospheres of 20,480 faces each (~143k faces), one contiguous range each."""
    import trimesh

    from lvstudio.engine.surface import Surface
    from lvstudio.engine.surface_io import write_surface

    rng = np.random.default_rng(5)
    pts, faces, comments = [], [], ["synthetic seven-part surface for benchmarks/gui_selection.py"]
    n_pts = n_faces = 0
    for k in range(7):
        s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0 + 0.3 * k)
        v = s.vertices * (1.0 + 0.2 * rng.random(3)) + rng.normal(0, 2.5, 3)
        pts.append(v)
        faces.append(s.faces + n_pts)
        comments.append(f"part {k + 1}: faces {n_faces}-{n_faces + len(s.faces) - 1}: part {k + 1}")
        n_pts += len(v)
        n_faces += len(s.faces)
    write_surface(path, Surface(np.concatenate(pts), np.concatenate(faces)), comments)
    return path


def shown(app, window) -> None:
    """Render what is queued and let Qt composite it onto the screen."""
    window.queue.flush()
    app.processEvents()


def time_file(app, window, path: Path, repeat: int) -> dict:
    from lvstudio.engine.ranges import format_ranges

    t0 = time.perf_counter()
    assert window.open_files([path])
    shown(app, window)
    row = {
        "surface": path.name,
        "faces": window.series.frame.n_faces,
        "open_s": time.perf_counter() - t0,
    }
    n = window.series.frame.n_faces
    rng = np.random.default_rng(0)
    panel = window.selection_panel
    highlight, report = [], []
    for size in np.geomspace(1000, n // 2, repeat).astype(int):
        start = int(rng.integers(0, n - size))
        text = format_ranges(np.arange(start, start + size))
        t = time.perf_counter()
        panel.field.setText(text)
        panel._typed(text)  # what a keystroke does (textEdited)
        shown(app, window)
        highlight.append(time.perf_counter() - t)
        window.report_timer.stop()
        window.update_report()  # in a thread (or a worker beyond 20k faces)
        while window.report_job is not None:
            app.processEvents()
            time.sleep(0.002)
        report.append(window.timings["report_s"])
    heart = window.heart
    w, h = heart.plotter.width(), heart.plotter.height()
    picks = []
    for _ in range(repeat):
        t = time.perf_counter()
        heart.pick(w / 2, h / 2)
        shown(app, window)
        picks.append(time.perf_counter() - t)
    return row | {
        "highlight_ms": 1e3 * float(np.median(highlight)),
        "highlight_max_ms": 1e3 * max(highlight),
        "pick_ms": 1e3 * float(np.median(picks)),
        "report_ms": 1e3 * float(np.median(report)),
        "report_max_ms": 1e3 * max(report),
    }


def time_run(app, window) -> dict:
    from PySide6 import QtCore

    assert window.open_files([CT])
    window.selection.set_text(CT_LV, window.series.frame.n_faces)
    window.parameters.set("template", "3.8k")
    shown(app, window)
    gaps, last = [], [time.perf_counter()]

    def probe():
        now = time.perf_counter()
        gaps.append(now - last[0])
        last[0] = now

    timer = QtCore.QTimer()
    timer.setInterval(10)
    timer.timeout.connect(probe)
    timer.start()
    t0 = time.perf_counter()
    window.start_fit()
    while window.busy:
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 10)
    timer.stop()
    g = 1e3 * np.array(gaps)
    return {
        "status": window.run.status,
        "fit_s": time.perf_counter() - t0,
        "steps": len(window.run.history),
        "timer_median_ms": float(np.median(g)),
        "timer_p99_ms": float(np.percentile(g, 99)),
        "timer_max_ms": float(g.max()),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=8, help="ranges and picks per surface")
    parser.add_argument("--run", action="store_true", help="also time a fit's timer latency")
    args = parser.parse_args()
    if not os.environ.get("DISPLAY") and shutil.which("xvfb-run"):
        cmd = ["xvfb-run", "-a", "-s", "-screen 0 1920x1200x24", sys.executable, *sys.argv]
        os.execvp(cmd[0], cmd)

    from PySide6 import QtCore

    from lvstudio.gui.app import application
    from lvstudio.gui.window import MainWindow
    from lvstudio.workers.tables import format_table

    app = application()
    with tempfile.TemporaryDirectory() as tmp:
        window = MainWindow(
            QtCore.QSettings(f"{tmp}/settings.ini", QtCore.QSettings.Format.IniFormat)
        )
        window.resize(1600, 1000)
        window.show()
        for _ in range(20):
            app.processEvents()
            time.sleep(0.02)
        files = [CT, PHANTOM, synthetic_heart(Path(tmp) / "synthetic_7x20k.off")]
        rows = [time_file(app, window, p, args.repeat) for p in files if p.exists()]
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        print(
            format_table(
                rows,
                [
                    ("surface", "surface", ""),
                    ("faces", "faces", "d"),
                    ("open s", "open_s", ".2f"),
                    ("highlight ms", "highlight_ms", ".0f"),
                    ("(max)", "highlight_max_ms", ".0f"),
                    ("pick ms", "pick_ms", ".0f"),
                    ("report ms", "report_ms", ".0f"),
                    ("(max)", "report_max_ms", ".0f"),
                ],
            )
        )
        if args.run:
            run = time_run(app, window)
            print(
                format_table(
                    [run],
                    [
                        ("fit", "status", ""),
                        ("wall s", "fit_s", ".1f"),
                        ("steps", "steps", "d"),
                        ("timer median ms", "timer_median_ms", ".1f"),
                        ("p99 ms", "timer_p99_ms", ".0f"),
                        ("max ms", "timer_max_ms", ".0f"),
                    ],
                )
            )
        window.shutdown()
        window.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
