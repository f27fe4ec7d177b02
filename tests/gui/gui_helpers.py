"""Helpers of the GUI tests: the window, projecting onto a view's pixels, image references."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import pyvista as pv
from PySide6 import QtCore, QtWidgets

ROOT = Path(__file__).resolve().parents[2]
CT = ROOT / "assets" / "samples" / "wholeheart_ct.off"
LV = "13036-19553"
LV_FACES = np.arange(13036, 19554)
WINDOW_SIZE = (1600, 1000)
#: Size of a view's render window in the reference images (pixels).
VIEW_SIZE = (480, 360)
REFERENCES = Path(__file__).resolve().parent / "reference"
#: pytest-pyvista's thresholds for pyvista.compare_images (vtkImageDifference error).
IMAGE_ERROR = 500.0


def make_window(settings_path: Path):
    from lvstudio.gui.window import MainWindow

    settings = QtCore.QSettings(str(settings_path), QtCore.QSettings.Format.IniFormat)
    w = MainWindow(settings)
    w.resize(*WINDOW_SIZE)
    w.show()
    return w


def wait(seconds: float) -> None:
    """Spin the event loop for ``seconds``."""
    end = time.perf_counter() + seconds
    app = QtWidgets.QApplication.instance()
    while time.perf_counter() < end:
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 10)


def wait_until(condition, timeout: float) -> None:
    end = time.perf_counter() + timeout
    app = QtWidgets.QApplication.instance()
    while not condition():
        if time.perf_counter() > end:
            raise TimeoutError(f"condition not met within {timeout} s")
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 10)


def settle(window) -> None:
    """Let pending renders happen (the views render from a queue)."""
    wait_until(lambda: window.queue.idle, 10.0)
    window.queue.flush()


def fix_view_sizes(window) -> None:
    """Every view's render window at :data:`VIEW_SIZE` (independent of fonts and docks)."""
    for v in window.views:
        v.plotter.setFixedSize(*VIEW_SIZE)
    wait(0.2)
    for v in window.views:
        v.render_now()


def project(plotter, points: np.ndarray) -> np.ndarray:
    """(n, 2) float: the (column, row) pixel of world ``points`` in the plotter's image."""
    ren = plotter.renderer
    w, h = ren.GetRenderWindow().GetSize()
    m = ren.GetActiveCamera().GetCompositeProjectionTransformMatrix(w / h, -1, 1)
    M = np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])
    hom = np.c_[points, np.ones(len(points))] @ M.T
    ndc = hom[:, :2] / hom[:, 3:4]
    col = (ndc[:, 0] + 1) / 2 * w
    row = h - (ndc[:, 1] + 1) / 2 * h
    return np.stack([col, row], axis=1)


def pixels_at(image: np.ndarray, colrow: np.ndarray) -> np.ndarray:
    """(n, 3) uint8 colours of ``image (h, w, 3)`` at the pixels inside it (others dropped)."""
    h, w = image.shape[:2]
    c = np.floor(colrow).astype(int)
    inside = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
    c = c[inside]
    return image[c[:, 1], c[:, 0], :3]


def is_highlight(rgb: np.ndarray) -> np.ndarray:
    """The selection's red, however shaded, maybe seen through the translucent context.

    The background (blue-grey), the context (grey-beige) and the caps (cyan) never pass.
    """
    r, g, b = (rgb[..., i].astype(float) for i in range(3))
    return (r > 45) & (r > 1.3 * g) & (r > 1.3 * b)


def check_reference(image: np.ndarray, name: str, regenerate: bool) -> float:
    """Compare ``image`` with ``reference/<name>.png`` (or write it); returns the error."""
    path = REFERENCES / f"{name}.png"
    if regenerate or not path.exists():
        REFERENCES.mkdir(exist_ok=True)
        save_png(image, path)
        return 0.0
    ref = load_png(path)
    assert ref.shape == image.shape, f"{name}: image {image.shape} vs reference {ref.shape}"
    error = pv.compare_images(np.ascontiguousarray(image), ref)
    if error > IMAGE_ERROR:
        actual = Path(tempfile.gettempdir()) / f"lvstudio-gui-{name}.png"
        save_png(image, actual)
        raise AssertionError(
            f"{name}: image {actual} differs from {path} (error {error:.0f} > "
            f"{IMAGE_ERROR:.0f}); if the change is intended, run "
            "`pytest tests/gui --regenerate-references`"
        )
    return error


def save_png(image: np.ndarray, path: Path) -> None:
    from PySide6 import QtGui

    h, w = image.shape[:2]
    data = np.ascontiguousarray(image[..., :3])
    qimg = QtGui.QImage(data.data, w, h, 3 * w, QtGui.QImage.Format.Format_RGB888)
    assert qimg.save(str(path), "PNG"), path


def load_png(path: Path) -> np.ndarray:
    from PySide6 import QtGui

    qimg = QtGui.QImage(str(path)).convertToFormat(QtGui.QImage.Format.Format_RGB888)
    w, h = qimg.width(), qimg.height()
    buf = np.frombuffer(qimg.constBits(), dtype=np.uint8, count=qimg.sizeInBytes())
    return buf.reshape(h, qimg.bytesPerLine())[:, : 3 * w].reshape(h, w, 3).copy()
