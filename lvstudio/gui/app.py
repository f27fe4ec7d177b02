"""Starting the application: the Qt application object, its theme, and ``lvstudio gui``."""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from PySide6 import QtCore, QtGui, QtWidgets

from lvstudio.engine.errors import LVStudioError
from lvstudio.engine.params import FitParams

from .window import MainWindow

log = logging.getLogger(__name__)

#: Window size used for screenshots unless one is given (pixels).
SCREENSHOT_SIZE = (1600, 1000)


def dark_palette() -> QtGui.QPalette:
    """A dark Fusion palette (napari-like), so the 3D views do not glare."""
    p = QtGui.QPalette()
    R = QtGui.QPalette.ColorRole
    colours = {
        R.Window: "#262b33",
        R.WindowText: "#dfe3e8",
        R.Base: "#1d2128",
        R.AlternateBase: "#252a32",
        R.ToolTipBase: "#30363f",
        R.ToolTipText: "#e8ebee",
        R.Text: "#dfe3e8",
        R.Button: "#313741",
        R.ButtonText: "#dfe3e8",
        R.BrightText: "#ff6b57",
        R.Highlight: "#3d7bd9",
        R.HighlightedText: "#ffffff",
        R.Link: "#6aa9ff",
        R.PlaceholderText: "#7c8591",
    }
    for role, colour in colours.items():
        p.setColor(role, QtGui.QColor(colour))
    disabled = QtGui.QPalette.ColorGroup.Disabled
    for role in (R.WindowText, R.Text, R.ButtonText):
        p.setColor(disabled, role, QtGui.QColor("#6b737e"))
    return p


def application(argv: Sequence[str] | None = None) -> QtWidgets.QApplication:
    """The running ``QApplication`` (made and themed on first use)."""
    app = QtWidgets.QApplication.instance()
    if app is None:
        app = QtWidgets.QApplication(list(argv or sys.argv[:1]))
    app.setApplicationName("LV Studio")
    app.setOrganizationName("LV Studio")
    app.setStyle("Fusion")
    app.setPalette(dark_palette())
    return app


class ScreenshotTrigger(QtCore.QObject):
    """Saves the window as PNG once a run reaches a point, then quits (``--screenshot``).

    ``when`` is ``"open"`` (after the files are shown), ``"flow:N"`` (after N flow steps, the
    run still going) or ``"done"`` (the run finished).
    """

    def __init__(self, window: MainWindow, path: Path, when: str):
        super().__init__(window)
        self.window, self.path, self.when = window, Path(path), when
        self.saved = False
        window.run.changed.connect(self._check)

    def due(self) -> bool:
        run = self.window.run
        if self.when == "open":
            return self.window.series.frame is not None
        ended = run.status in ("finished", "failed", "cancelled")
        if self.when == "done":
            return ended
        if self.when.startswith("flow:"):
            return len(run.history) >= int(self.when.split(":", 1)[1]) or ended
        raise LVStudioError(f"--screenshot-at {self.when!r}: expected open, flow:N or done")

    def _check(self, *_):
        if not self.saved and self.due():
            self.saved = True
            # Let the views draw the state that made it due before grabbing the window.
            QtCore.QTimer.singleShot(400, self._save)

    def start(self) -> None:
        self._check()

    def _save(self) -> None:
        self.window.save_window_image(self.path)
        log.info("saved %s", self.path)
        self.window.cancel()
        QtCore.QTimer.singleShot(200, self.window.close)


def _initial_selection(frame, faces, labels, one_based: bool):
    """The file faces named by ``--faces`` or ``--labels`` (``InputError`` naming the value)."""
    from lvstudio.engine.extract import extract_faces

    return extract_faces(
        frame.surface, faces=faces, labels=labels, one_based=one_based
    ).source_faces


def main(
    files: Sequence[str | Path] = (),
    faces: str | None = None,
    labels: Sequence[int] | None = None,
    one_based: bool = False,
    params: FitParams | None = None,
    run: bool = False,
    screenshot: str | Path | None = None,
    screenshot_at: str = "open",
    size: tuple[int, int] | None = None,
) -> int:
    """Start LV Studio (``lvstudio gui``); returns the exit status."""
    app = application()
    window = MainWindow()
    window.resize(*(size or (SCREENSHOT_SIZE if screenshot else (1500, 950))))
    window.show()
    ok = window.open_files(files) if files else True
    frame = window.series.frame
    if ok and frame is not None and (faces or labels):
        try:
            window.selection.set(_initial_selection(frame, faces, labels, one_based))
        except LVStudioError as err:
            window.show_error("Selection", str(err))
    if params is not None:
        window.parameters.replace(params, "command line")
    trigger = ScreenshotTrigger(window, Path(screenshot), screenshot_at) if screenshot else None
    if run:
        QtCore.QTimer.singleShot(0, window.start_fit)
    if trigger is not None:
        QtCore.QTimer.singleShot(0, trigger.start)
    status = app.exec()
    # A screenshot run is automation: an error shown in the window is a failure.
    return 1 if screenshot and window.last_error and not status else status
