"""LV Studio's main window: docks, toolbar, menus, status bar, and the run loop.

The window owns the Qt-free models (:mod:`.state`), wires the panels and views to them, and
polls the worker handles (:mod:`.runner`) from a ``QTimer``: every message is applied to the
:class:`~lvstudio.gui.state.RunModel`, whose change notifications redraw the views. Nothing
here computes a field: the fit, the sweep and the series run in worker processes.
"""

from __future__ import annotations

import gc
import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from lvstudio import __version__
from lvstudio.engine.atomic import atomic_path
from lvstudio.engine.errors import LVStudioError
from lvstudio.engine.tetmesh import TetMesh
from lvstudio.engine.writers import FORMATS, write_report, write_volume_mesh

from . import runner, scene
from .jobs import IN_PROCESS_MAX_FACES, selection_report
from .parameter_panel import ParameterPanel
from .plots import RunPlots
from .progress import ProgressBar
from .report_panel import LogPanel, ReportPanel
from .selection_panel import SelectionPanel
from .state import FittedMesh, Frame, Parameters, RunModel, Selection, Series
from .sweep_panel import SweepPanel, grid_of
from .views import CameraLink, FieldView, HeartView, MeshView, RenderQueue, configure_pyvista

log = logging.getLogger(__name__)

#: The job a fit runs (``"module:function"``, see :mod:`lvstudio.gui.jobs`).
FIT_TARGET = "lvstudio.gui.jobs:fit_frame"
#: The job that reports on a selection too big for the GUI process.
REPORT_TARGET = "lvstudio.gui.jobs:selection_report_file"
#: Worker poll period, ms.
POLL_MS = 30
#: Wait after the last selection change before the report and caps are recomputed, ms.
REPORT_DELAY_MS = 200
#: The plots, log and status bar follow a run at most this often, ms.
UI_REFRESH_MS = 300
#: Recent file sets remembered.
MAX_RECENT = 10
SURFACE_FILTER = "Surface models (*.off *.vtp *.vtk *.vtu *.stl *.ply *.obj);;All files (*)"
MESH_FILTER = ";;".join(
    f"{name} (*{ext})"
    for ext, name in [
        (".vtu", "VTK unstructured grid"),
        (".xdmf", "XDMF (dolfinx)"),
        (".msh", "Gmsh"),
        (".xml", "DOLFIN XML"),
        (".mesh", "Medit"),
        (".inp", "Abaqus"),
    ]
    if ext in FORMATS
)


class MainWindow(QtWidgets.QMainWindow):
    """The LV Studio window (see the module docstring).

    Parameters
    ----------
    settings : where recent files and the window layout are kept (a ``QSettings``; tests
        give a temporary one).
    """

    def __init__(self, settings: QtCore.QSettings | None = None, parent=None):
        super().__init__(parent)
        configure_pyvista()
        self.settings = settings or QtCore.QSettings("LV Studio", "LV Studio")
        self.setWindowTitle("LV Studio")
        self.setAcceptDrops(True)
        self.setDockNestingEnabled(True)
        # Side docks run the full height; the plots dock sits under the views only.
        self.setCorner(
            QtCore.Qt.Corner.BottomLeftCorner, QtCore.Qt.DockWidgetArea.LeftDockWidgetArea
        )
        self.setCorner(
            QtCore.Qt.Corner.BottomRightCorner, QtCore.Qt.DockWidgetArea.RightDockWidgetArea
        )
        self.fit_target = FIT_TARGET
        #: the worker the next fit runs in, started once a selection is reported (idle time)
        self._spare = None

        self.series = Series()
        self.selection = Selection()
        self.parameters = Parameters()
        self.run = RunModel()
        self.fit_job: runner.Run | None = None
        self.report_job: runner.Run | runner.ThreadRun | None = None
        self._report_for: tuple = (None, np.zeros(0, dtype=np.int64))
        self.result: FittedMesh | None = None
        self.result_context: dict[str, Any] = {}
        self._pending_context: dict[str, Any] = {}
        self.batch: runner.BatchTask | None = None
        self.batch_kind = ""
        self.batch_total = 0
        self.batch_rows: dict[str, dict] = {}
        self.sweep_context: dict[str, Any] = {}
        self.series_context: dict[str, Any] = {}
        self.series_outputs: dict[int, str] = {}
        self._log_shown = 0
        self._first_frame = False
        self._field_shown: dict[str, int] = {}
        self.timings: dict[str, float] = {}
        self.last_error = ""
        self._error_box: QtWidgets.QMessageBox | None = None
        self._shut = False
        self._frozen = False  # objects frozen out of the garbage collector for a run

        self.queue = RenderQueue(self)
        self._build_views()
        self._build_docks()
        self._build_actions()
        self._build_menus()
        self._build_toolbars()
        self._build_status()
        self._connect()

        self.poll_timer = QtCore.QTimer(self)
        self.poll_timer.setInterval(POLL_MS)
        self.poll_timer.timeout.connect(self.poll)
        self.report_timer = QtCore.QTimer(self)
        self.report_timer.setSingleShot(True)
        self.report_timer.setInterval(REPORT_DELAY_MS)
        self.report_timer.timeout.connect(self.update_report)
        self._ui_pending: set[str] = set()
        self.ui_timer = QtCore.QTimer(self)
        self.ui_timer.setSingleShot(True)
        self.ui_timer.setInterval(UI_REFRESH_MS)
        self.ui_timer.timeout.connect(self._refresh_ui)
        self._update_actions()
        self._update_recent_menu()
        state = self.settings.value("window_state")
        if state is not None:
            self.restoreState(state)

    # -- construction ---------------------------------------------------------------------

    def _build_views(self) -> None:
        self.heart = HeartView(self.queue)
        self.distance_view = FieldView(self.queue, "Distance", "g", arrows=False)
        self.edge_view = FieldView(self.queue, "Edge map + GVF", "f", arrows=True)
        self.field_views = [self.distance_view, self.edge_view]
        self.mesh = MeshView(self.queue)
        self.views = [self.heart, self.mesh, self.distance_view, self.edge_view]
        self.camera = CameraLink(self.views)
        grid = QtWidgets.QSplitter(QtCore.Qt.Orientation.Vertical)
        for row in ((self.heart, self.mesh), (self.distance_view, self.edge_view)):
            split = QtWidgets.QSplitter(QtCore.Qt.Orientation.Horizontal)
            for v in row:
                split.addWidget(v)
            split.setChildrenCollapsible(False)
            split.setSizes([1000, 1000])
            grid.addWidget(split)
        grid.setChildrenCollapsible(False)
        grid.setSizes([1000, 1000])
        self.setCentralWidget(grid)
        self.plots = RunPlots()

    def _dock(self, title: str, widget: QtWidgets.QWidget, area) -> QtWidgets.QDockWidget:
        dock = QtWidgets.QDockWidget(title, self)
        dock.setObjectName(f"dock_{title.lower()}")
        dock.setWidget(widget)
        self.addDockWidget(area, dock)
        return dock

    def _build_docks(self) -> None:
        left = QtCore.Qt.DockWidgetArea.LeftDockWidgetArea
        right = QtCore.Qt.DockWidgetArea.RightDockWidgetArea
        self.selection_panel = SelectionPanel(self.selection)
        self.report_panel = ReportPanel()
        self.frames_list = QtWidgets.QListWidget()
        self.frames_list.setObjectName("frames")
        self.parameter_panel = ParameterPanel(self.parameters)
        self.sweep_panel = SweepPanel()
        self.log_panel = LogPanel()
        self.plots_dock = self._dock(
            "Plots", self.plots, QtCore.Qt.DockWidgetArea.BottomDockWidgetArea
        )
        self.selection_dock = self._dock("Selection", self.selection_panel, left)
        self.report_dock = self._dock("Report", self.report_panel, left)
        self.frames_dock = self._dock("Frames", self.frames_list, left)
        self.splitDockWidget(self.selection_dock, self.report_dock, QtCore.Qt.Orientation.Vertical)
        self.tabifyDockWidget(self.selection_dock, self.frames_dock)
        self.selection_dock.raise_()
        self.parameter_dock = self._dock("Parameters", self.parameter_panel, right)
        self.sweep_dock = self._dock("Sweep", self.sweep_panel, right)
        self.log_dock = self._dock("Log", self.log_panel, right)
        self.tabifyDockWidget(self.parameter_dock, self.sweep_dock)
        self.tabifyDockWidget(self.sweep_dock, self.log_dock)
        self.parameter_dock.raise_()

    def _action(self, text: str, slot, shortcut=None, tip: str = "", icon=None) -> QtGui.QAction:
        act = QtGui.QAction(text, self)
        if icon is not None:
            act.setIcon(self.style().standardIcon(icon))
        if shortcut is not None:
            act.setShortcut(QtGui.QKeySequence(shortcut))
            act.setShortcutContext(QtCore.Qt.ShortcutContext.WindowShortcut)
        if tip:
            act.setStatusTip(tip)
            act.setToolTip(f"{tip} ({act.shortcut().toString()})" if shortcut else tip)
        act.triggered.connect(lambda *_: slot())
        return act

    def _build_actions(self) -> None:
        sp = QtWidgets.QStyle.StandardPixmap
        K = QtGui.QKeySequence.StandardKey
        self.open_action = self._action(
            "&Open…",
            self.open_dialog,
            K.Open,
            "Open one surface, or several frames as a series",
            sp.SP_DialogOpenButton,
        )
        self.export_mesh_action = self._action(
            "Export volume &mesh…",
            self.export_mesh_dialog,
            "Ctrl+E",
            "Write the fitted mesh with its facet tags",
            sp.SP_DialogSaveButton,
        )
        self.export_report_action = self._action(
            "Export &report…", self.export_report_dialog, None, "Write the fit report as JSON"
        )
        self.export_series_action = self._action(
            "Export &series…",
            self.export_series_dialog,
            None,
            "Write the fitted frames as one XDMF time series",
        )
        self.screenshot_action = self._action(
            "Save window &image…",
            self.screenshot_dialog,
            "Ctrl+Shift+S",
            "Save a screenshot of the whole window",
        )
        self.quit_action = self._action("&Quit", self.close, K.Quit, "Quit LV Studio")
        self.undo_action = self._action(
            "&Undo selection",
            self.selection.undo,
            "Ctrl+Z",
            "Undo the last selection change",
            sp.SP_ArrowBack,
        )
        self.redo_action = self._action(
            "&Redo selection",
            self.selection.redo,
            "Ctrl+Shift+Z",
            "Redo the selection change",
            sp.SP_ArrowForward,
        )
        self.select_lv_action = self._action(
            "Select the &LV part", self.select_lv, None, "Select the part the file names LV cavity"
        )
        self.clear_action = self._action(
            "&Clear selection", lambda: self.selection.set([]), None, "Select nothing"
        )
        self.run_action = self._action(
            "&Run fit", self.start_fit, "F5", "Fit the template to the selected LV", sp.SP_MediaPlay
        )
        self.cancel_action = self._action(
            "&Cancel", self.cancel, "Esc", "Stop the running fit or sweep", sp.SP_MediaStop
        )
        self.sweep_action = self._action(
            "Run &sweep",
            self.sweep_panel.request_run,
            "Shift+F5",
            "Fit every combination of the Sweep dock's values",
        )
        self.series_action = self._action(
            "Fit &all frames", self.start_series, "Ctrl+F5", "Fit every frame of the series"
        )
        self.reset_view_action = self._action(
            "&Reset view", self.reset_view, "Ctrl+R", "Show the whole model", sp.SP_BrowserReload
        )
        self.zoom_action = self._action(
            "&Zoom to selection",
            self.zoom_to_selection,
            "Ctrl+L",
            "Centre the views on the selected faces",
        )
        self.about_action = self._action("&About LV Studio", self.about, None, "")
        self.shortcuts_action = self._action("&Keyboard shortcuts", self.show_shortcuts, "F1", "")

    def _build_menus(self) -> None:
        bar = self.menuBar()
        m = bar.addMenu("&File")
        m.addAction(self.open_action)
        self.recent_menu = m.addMenu("Open &recent")
        m.addSeparator()
        for a in (
            self.export_mesh_action,
            self.export_report_action,
            self.export_series_action,
            self.screenshot_action,
        ):
            m.addAction(a)
        self.view_image_menu = m.addMenu("Save &view image")
        for v in self.views:
            self.view_image_menu.addAction(
                self._action(v.title, lambda v=v: self.view_screenshot_dialog(v), None, "")
            )
        m.addSeparator()
        m.addAction(self.quit_action)
        m = bar.addMenu("&Edit")
        for a in (self.undo_action, self.redo_action, self.select_lv_action, self.clear_action):
            m.addAction(a)
        m = bar.addMenu("&Parameters")
        m.addAction(self._action("&Load preset…", self.parameter_panel._load_dialog, None, ""))
        m.addAction(self._action("&Save preset…", self.parameter_panel._save_dialog, None, ""))
        m.addAction(self._action("&Reset to defaults", self.parameters.reset, None, ""))
        m = bar.addMenu("&Run")
        for a in (self.run_action, self.cancel_action, self.sweep_action, self.series_action):
            m.addAction(a)
        m = bar.addMenu("&View")
        m.addAction(self.reset_view_action)
        m.addAction(self.zoom_action)
        m.addSeparator()
        for d in (
            self.selection_dock,
            self.frames_dock,
            self.report_dock,
            self.parameter_dock,
            self.sweep_dock,
            self.log_dock,
        ):
            m.addAction(d.toggleViewAction())
        m = bar.addMenu("&Help")
        m.addAction(self.shortcuts_action)
        m.addAction(self.about_action)

    def _build_toolbars(self) -> None:
        tb = self.addToolBar("Main")
        tb.setObjectName("toolbar_main")
        tb.setToolButtonStyle(QtCore.Qt.ToolButtonStyle.ToolButtonTextBesideIcon)
        for a in (
            self.open_action,
            self.export_mesh_action,
            None,
            self.undo_action,
            self.redo_action,
            None,
            self.run_action,
            self.cancel_action,
            self.sweep_action,
            None,
            self.reset_view_action,
            self.zoom_action,
        ):
            tb.addSeparator() if a is None else tb.addAction(a)
        short = {
            self.export_mesh_action: "Export",
            self.undo_action: "Undo",
            self.redo_action: "Redo",
            self.run_action: "Run",
            self.sweep_action: "Sweep",
            self.reset_view_action: "Reset",
            self.zoom_action: "Zoom to LV",
        }
        for action, text in short.items():
            action.setIconText(text)
        frames = self.addToolBar("Frames")
        frames.setObjectName("toolbar_frames")
        frames.addWidget(QtWidgets.QLabel(" Frame "))
        self.frame_slider = QtWidgets.QSlider(QtCore.Qt.Orientation.Horizontal)
        self.frame_slider.setObjectName("frame_slider")
        self.frame_slider.setMinimumWidth(160)
        self.frame_slider.setEnabled(False)
        self.frame_slider.setToolTip("The series' frames, in natural order")
        frames.addWidget(self.frame_slider)
        self.frame_label = QtWidgets.QLabel("  no file  ")
        frames.addWidget(self.frame_label)

    def _build_status(self) -> None:
        sb = self.statusBar()
        self.status_text = QtWidgets.QLabel("Ready")
        self.stage_label = QtWidgets.QLabel("")
        self.stage_label.setObjectName("stage")
        self.progress = ProgressBar()
        self.progress.setObjectName("progress")
        self.progress.setFixedWidth(220)
        sb.addWidget(self.status_text, 1)
        sb.addPermanentWidget(self.stage_label)
        sb.addPermanentWidget(self.progress)

    def _connect(self) -> None:
        self.series.frame_changed.connect(self._frame_changed)
        self.series.opened.connect(self._series_opened)
        self.selection.changed.connect(self._selection_changed)
        self.run.changed.connect(self._run_changed)
        self.heart.picked.connect(self._picked)
        for a, b in (self.field_views, self.field_views[::-1]):
            a.plane_changed.connect(lambda o, n, b=b: b.set_plane(o, n, emit=False))
            a.plane_changed.connect(self.mesh.set_clip)
        self.selection_panel.zoom_requested.connect(self.zoom_to_selection)
        self.parameter_panel.error.connect(lambda t: self.show_error("Parameter", t))
        self.parameter_panel.saved.connect(lambda p: self.notify(f"parameters saved to {p}"))
        self.parameters.changed.connect(lambda *_: self._update_actions())
        self.sweep_panel.run_requested.connect(self.start_sweep)
        self.sweep_panel.row_chosen.connect(self.show_sweep_result)
        self.sweep_panel.use_requested.connect(self.use_sweep_parameters)
        self.sweep_panel.error.connect(lambda t: self.show_error("Sweep", t))
        self.frame_slider.valueChanged.connect(self.set_frame)
        self.frames_list.currentRowChanged.connect(lambda r: self.set_frame(r) if r >= 0 else None)
        for v in self.views:
            v.screenshot_requested.connect(self.view_screenshot_dialog)

    # -- messages to the user --------------------------------------------------------------

    def notify(self, text: str, level: str = "info") -> None:
        """A line in the status bar and the log."""
        colour = {"error": "#ff6b57", "warning": "#f0b429"}.get(level, "")
        self.status_text.setStyleSheet(f"color: {colour};" if colour else "")
        self.status_text.setText(text)
        self.log_panel.add(level, text)

    def show_error(self, title: str, text: str, details: str = "") -> None:
        """Report a problem without blocking: status bar, log, and a window-modal dialog."""
        self.last_error = text
        self.notify(f"{title}: {text}", "error")
        if self._error_box is not None:
            self._error_box.close()
        box = QtWidgets.QMessageBox(
            QtWidgets.QMessageBox.Icon.Critical,
            f"LV Studio — {title}",
            text,
            QtWidgets.QMessageBox.StandardButton.Ok,
            self,
        )
        box.setObjectName("error_box")
        if details:
            box.setDetailedText(details)
        box.open()
        self._error_box = box

    # -- files ----------------------------------------------------------------------------

    def open_dialog(self) -> None:
        start = self.settings.value("last_folder", str(Path.cwd()))
        paths, _ = QtWidgets.QFileDialog.getOpenFileNames(
            self, "Open surface(s) — several files open as one series", start, SURFACE_FILTER
        )
        if paths:
            self.open_files(paths)

    def open_files(self, paths) -> bool:
        """Open ``paths`` as a series; a bad file shows the reader's message, nothing changes."""
        t0 = time.perf_counter()
        self.setCursor(QtCore.Qt.CursorShape.WaitCursor)
        try:
            frame = self.series.open([Path(p) for p in paths])
        except (LVStudioError, OSError) as err:
            self.show_error("Cannot open", str(err))
            return False
        finally:
            self.unsetCursor()
        self.queue.flush()
        self.timings["open_s"] = time.perf_counter() - t0
        self.settings.setValue("last_folder", str(frame.path.parent))
        self._remember(list(self.series.paths))
        n = len(self.series)
        what = frame.path.name if n == 1 else f"{n} frames ({frame.path.name} …)"
        self.notify(
            f"opened {what}: {frame.surface.n_faces} faces, {len(frame.parts)} parts "
            f"in {self.timings['open_s']:.2f} s"
        )
        return True

    def _remember(self, paths: list[Path]) -> None:
        entry = json.dumps([str(p) for p in paths])
        recent = [r for r in self._recent() if r != entry]
        self.settings.setValue("recent", [entry, *recent][:MAX_RECENT])
        self._update_recent_menu()

    def _recent(self) -> list[str]:
        value = self.settings.value("recent", [])
        return [value] if isinstance(value, str) else list(value or [])

    def _update_recent_menu(self) -> None:
        self.recent_menu.clear()
        for entry in self._recent():
            try:
                paths = json.loads(entry)
            except json.JSONDecodeError:
                continue
            text = Path(paths[0]).name + (f"  (+{len(paths) - 1} frames)" if len(paths) > 1 else "")
            act = self.recent_menu.addAction(text)
            act.setToolTip(paths[0])
            act.triggered.connect(lambda *_, p=paths: self.open_files(p))
        self.recent_menu.setEnabled(bool(self.recent_menu.actions()))

    def dragEnterEvent(self, event: QtGui.QDragEnterEvent) -> None:  # noqa: N802 (Qt's name)
        if event.mimeData().hasUrls() and any(u.isLocalFile() for u in event.mimeData().urls()):
            event.acceptProposedAction()

    def dropEvent(self, event: QtGui.QDropEvent) -> None:  # noqa: N802
        paths = [u.toLocalFile() for u in event.mimeData().urls() if u.isLocalFile()]
        if paths:
            event.acceptProposedAction()
            self.open_files(paths)

    def _series_opened(self, paths: list[Path]) -> None:
        self.series_outputs = {}
        self.frames_list.blockSignals(True)
        self.frames_list.clear()
        self.frames_list.addItems([p.name for p in paths])
        self.frames_list.blockSignals(False)
        self.frame_slider.blockSignals(True)
        self.frame_slider.setRange(0, max(len(paths) - 1, 0))
        self.frame_slider.setValue(0)
        self.frame_slider.setEnabled(len(paths) > 1)
        self.frame_slider.blockSignals(False)
        self._first_frame = True

    def set_frame(self, index: int) -> None:
        if not self.series.paths or index == self.series.index:
            return
        try:
            self.series.set_index(index)
        except (LVStudioError, OSError) as err:
            self.show_error("Cannot read frame", str(err))
            self._sync_frame_widgets(self.series.index)

    def _sync_frame_widgets(self, index: int) -> None:
        for w, setter in ((self.frame_slider, "setValue"), (self.frames_list, "setCurrentRow")):
            w.blockSignals(True)
            getattr(w, setter)(index)
            w.blockSignals(False)

    def _frame_changed(self, index: int, frame: Frame) -> None:
        first = self._first_frame
        self._first_frame = False
        s = frame.surface
        self.heart.set_surface(s.points, s.faces, frame.component, keep_camera=not first)
        self.selection_panel.set_frame(frame)
        self._sync_frame_widgets(index)
        n = len(self.series)
        self.frame_label.setText(f"  {index + 1}/{n}  {frame.path.name}  ")
        self.setWindowTitle(f"LV Studio — {frame.path.name}")
        if not self.selection.valid_for(frame.n_faces):
            self.selection.set([])
        self._selection_changed(self.selection.faces)
        if first:
            self.reset_view()
        if index in self.series_outputs:
            self._show_series_frame(index)

    # -- selection ------------------------------------------------------------------------

    def _selection_changed(self, faces: np.ndarray) -> None:
        frame = self.series.frame
        self._update_actions()
        if frame is None:
            return
        s = frame.surface
        self.heart.show_selection(scene.face_mask(s.face_source, frame.n_faces, faces))
        self.heart.show_caps(None, None)
        self.report_panel.clear(
            "computing the report…" if faces.size else "Select faces to see what they extract to."
        )
        if faces.size:
            self.report_timer.start()
        else:
            self.report_timer.stop()

    def update_report(self) -> None:
        """The selection's extraction report and capped preview, computed off the GUI thread.

        Up to :data:`~lvstudio.gui.jobs.IN_PROCESS_MAX_FACES` faces in a thread of this
        process (about 0.1 s for the CT sample's LV), beyond that in a worker process; the
        answer is shown if the selection has not changed meanwhile.
        """
        frame = self.series.frame
        faces = self.selection.faces
        if frame is None or faces.size == 0:
            return
        if self.report_job is not None:
            self.report_job.cancel()  # its answer would be stale; never wait for it
        if faces.size > IN_PROCESS_MAX_FACES:
            self.report_panel.clear(f"computing the report of {faces.size} faces…")
            self.report_job = runner.start(REPORT_TARGET, {"path": str(frame.path), "faces": faces})
        else:
            self.report_job = runner.start_thread(
                selection_report, {"surface": frame.surface, "faces": faces}
            )
        self._report_for = (frame.path, faces)
        self.poll_timer.start()

    def _show_selection_report(self, rep) -> None:
        self.timings["report_s"] = rep.seconds
        self.report_panel.show_report(rep)
        if rep.capped is not None:
            closed = rep.capped.surface
            caps = closed.faces[closed.face_tags > 0]
            self.heart.show_caps(closed.points, caps)

    def _poll_report(self) -> None:
        for msg in self.report_job.messages():
            frame = self.series.frame
            current = (
                frame is not None
                and frame.path == self._report_for[0]
                and np.array_equal(self.selection.faces, self._report_for[1])
            )
            if msg.kind == "finished" and current:
                self._show_selection_report(msg.result)
                self._prepare_worker()
            elif msg.kind == "error" and current:
                self.report_panel.clear(msg.text)
        if self.report_job is not None and self.report_job.done:
            self.report_job = None

    def _picked(self, triangle: int, mode: str) -> None:
        frame = self.series.frame
        if frame is None:
            return
        faces = frame.component_faces(triangle)
        {"replace": self.selection.set, "add": self.selection.add, "remove": self.selection.remove}[
            mode
        ](faces)
        self.notify(
            f"picked file face {int(frame.surface.face_source[triangle])}: "
            f"{faces.size} faces of its part ({mode})"
        )

    def select_lv(self) -> None:
        frame = self.series.frame
        part = frame.lv_part() if frame is not None else None
        if part is None:
            self.show_error(
                "Select LV",
                "no part of this file is named as the LV cavity; type its face ranges or pick it",
            )
            return
        self.selection.set(part.faces)

    # -- camera ---------------------------------------------------------------------------

    def reset_view(self) -> None:
        frame = self.series.frame
        if frame is None:
            return
        b = frame.surface.bounds
        self.camera.look_at([b[0, 0], b[1, 0], b[0, 1], b[1, 1], b[0, 2], b[1, 2]])

    def zoom_to_selection(self) -> None:
        bounds = self.heart.selection_bounds()
        if bounds is not None:
            self.camera.look_at(bounds)

    # -- fitting --------------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        return (self.fit_job is not None and not self.fit_job.done) or (
            self.batch is not None and not self.batch.done
        )

    def _can_fit(self) -> str:
        """Why a fit cannot start now ('' if it can)."""
        if self.busy:
            return "a run is in progress"
        if self.series.frame is None:
            return "open a surface first"
        if self.selection.faces.size == 0:
            return "select the LV faces first"
        return ""

    def start_fit(self) -> bool:
        """Fit the current frame's selection with the current parameters, in a worker."""
        why = self._can_fit()
        if why:
            self.notify(f"cannot run: {why}", "warning")
            return False
        frame = self.series.frame
        self.run.reset()
        self._log_shown = 0
        self._field_shown = {}
        self.plots.clear()
        for v in self.field_views:
            v.clear()
        self.mesh.clear()
        self._set_result(None, {})
        context = {
            "input": str(frame.path),
            "selection": self.selection.text,
            "params": self.parameters.params,
        }
        self.run.status = "running"
        self.run.message = "starting the worker…"
        spare, self._spare = self._spare, None
        self.fit_job = runner.start(
            self.fit_target,
            {"path": context["input"], "faces": context["selection"], "params": context["params"]},
            spare,
        )
        self._pending_context = context
        self.zoom_to_selection()
        self.notify(f"fit started on {frame.path.name}, faces {self.selection.text}")
        self._watch_run()
        self._update_actions()
        self._show_status()
        return True

    def cancel(self) -> None:
        """Stop the running fit, sweep or series (Esc)."""
        if self.fit_job is not None and not self.fit_job.done:
            self.fit_job.cancel()
            self.notify("cancelling the fit…", "warning")
        if self.batch is not None and not self.batch.done:
            self.batch.cancel()
            self.notify(f"cancelling the {self.batch_kind}…", "warning")

    def _watch_run(self) -> None:
        """Poll a run that was just started, with the objects alive now frozen out of the
        garbage collector until no run is left (see :meth:`poll`).

        A full collection walks every object of the process: 120-180 ms measured in a window
        with VTK, Qt and a few runs behind it, long enough to stall the timers that keep the
        views live. Frozen (``gc.freeze``), the old objects are not walked, so a collection
        during the run only sees the run's own; they go back to the collector when it ends.
        """
        gc.freeze()
        self._frozen = True
        self.poll_timer.start()

    def _thaw(self) -> None:
        """Give the objects :meth:`_watch_run` froze back to the garbage collector (a flag
        says whether it did: ``gc.get_freeze_count()`` would walk every frozen object)."""
        if self._frozen:
            gc.unfreeze()
            self._frozen = False

    def poll(self) -> None:
        """Read every worker's new messages (the poll timer's slot)."""
        if self.report_job is not None:
            self._poll_report()
        if self.fit_job is not None and not self.fit_job.done:
            msgs = self.fit_job.messages()
            if msgs:
                self.run.apply(msgs)
        if self.batch is not None and not self.batch.done:
            self._poll_batch()
        if not self.busy:
            self._thaw()
        if not self.busy and self.report_job is None:
            self.poll_timer.stop()
            self._update_actions()

    def _run_changed(self, aspects: set[str]) -> None:
        run = self.run
        if "target" in aspects and run.target is not None:
            t = run.target
            for v in self.field_views:
                v.set_target(t["points"], t["faces"])
            self.mesh.set_target(t["points"], t["faces"])
        if "grid" in aspects and run.grid is not None:
            g = run.grid
            for v in self.field_views:
                v.set_grid(g["origin"], g["h"], g["shape"])  # their plane then cuts the mesh
        if "field" in aspects:
            for name, values in run.fields.items():
                if self._field_shown.get(name) != id(values):
                    self._field_shown[name] = id(values)
                    for v in self.field_views:
                        v.set_field(name, values)
        if "mesh" in aspects and run.mesh is not None:
            m = run.mesh
            self.mesh.set_mesh(m.points, m.tets, m.quality)
            for v in self.field_views:
                v.set_template(m.points, m.facets)
        # The 2D widgets (plots, log, status bar) follow at most every UI_REFRESH_MS: each of
        # their repaints recomposes the whole window, 3D views included.
        self._ui_pending |= aspects
        ended = run.status in ("finished", "failed", "cancelled")
        if ended:
            self.ui_timer.stop()
            self._refresh_ui()
        elif not self.ui_timer.isActive():
            self.ui_timer.start()

    def _refresh_ui(self) -> None:
        run, aspects = self.run, self._ui_pending
        self._ui_pending = set()
        if "history" in aspects:
            self.plots.set_history(run.history, run.target_volume)
        elif "step" in aspects:
            self.plots.update_from(run.history, run.target_volume)
        if "done" in aspects and run.fit_error is not None:
            self.mesh.set_fit_error(run.fit_error)
        if "log" in aspects:
            for level, text in run.log[self._log_shown :]:
                self.log_panel.add(level, text)
            self._log_shown = len(run.log)
        if "status" in aspects:
            self._show_status()
            self._run_status_changed()

    def _set_progress(self, percent: int) -> None:
        self.progress.setValue(percent)

    def _show_status(self) -> None:
        run = self.run
        self._set_progress(round(100 * run.progress))
        self.stage_label.setText(f" {run.stage} " if run.stage else "")
        if run.running:
            self.status_text.setStyleSheet("")
            self.status_text.setText(run.message)

    def _run_status_changed(self) -> None:
        run = self.run
        if not run.running:
            self._prepare_worker()  # for the next run, while this one's result is looked at
        if run.status == "finished" and self.result is None:
            if not hasattr(run.result, "mesh"):
                self.show_error(
                    "Fit", f"the worker returned {type(run.result).__name__}, not a fit result"
                )
                self._update_actions()
                return
            fitted = FittedMesh.from_result(run.result)
            self._set_result(fitted, self._pending_context)
            q, fit = fitted.report["quality"], fitted.report["fit"]
            self.timings["fit_s"] = time.perf_counter() - self.fit_job.started_at
            self.notify(
                f"fit done in {self.timings['fit_s']:.1f} s: {len(run.history)} steps, "
                f"min quality {q['min']:.3f}, fit max {fit['max_rel']:.2e} L, "
                f"{q['inverted']} inverted"
            )
            if q["inverted"]:
                self.notify(
                    f"the mesh has {q['inverted']} inverted cells: `lvstudio fit` would not "
                    "write it without --allow-invalid; try other parameters",
                    "warning",
                )
            self.show_fitted(fitted)
        elif run.status == "failed":
            self.show_error("Fit failed", run.error, run.traceback)
            self._set_progress(0)
        elif run.status == "cancelled":
            self.notify("fit cancelled", "warning")
            self._set_progress(0)
        self._update_actions()

    def _set_result(self, fitted: FittedMesh | None, context: dict) -> None:
        self.result, self.result_context = fitted, dict(context)
        self._update_actions()

    def show_fitted(self, fitted: FittedMesh) -> None:
        """Draw a fitted mesh (coloured by fit error when known) in the mesh view."""
        self.mesh.set_mesh(fitted.points, fitted.tets, fitted.quality)
        self.mesh.set_fit_error(fitted.fit_error)
        for v in self.field_views:
            v.set_template(fitted.points, fitted.facets)

    # -- sweeps and series ----------------------------------------------------------------

    def _workdir(self, kind: str) -> Path:
        root = Path(
            QtCore.QStandardPaths.writableLocation(
                QtCore.QStandardPaths.StandardLocation.CacheLocation
            )
            or tempfile.gettempdir()
        )
        root.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}-", dir=root))

    def start_sweep(self, items: list[str]) -> bool:
        """Fit the current selection at every point of a grid (``["sigma=0.05,0.1", ...]``)."""
        why = self._can_fit()
        if why:
            self.notify(f"cannot sweep: {why}", "warning")
            return False
        try:
            axes, points = grid_of(items)
        except LVStudioError as err:
            self.show_error("Sweep", str(err))
            return False
        frame = self.series.frame
        workdir = self._workdir("sweep")
        self.sweep_context = {
            "input": str(frame.path),
            "selection": self.selection.text,
            "workdir": workdir,
            "result": None,
        }
        self.sweep_panel.start(axes, points)
        self.sweep_dock.raise_()
        self.batch_kind, self.batch_total, self.batch_rows = "sweep", len(points), {}
        self.batch = runner.start_sweep(
            str(frame.path), items, self.parameters.params, self.selection.text, str(workdir)
        )
        self.notify(
            f"sweep of {len(points)} fits started in {workdir} ({runner.PARALLEL_FITS} at a time)"
        )
        self._watch_run()
        self._update_actions()
        self._show_batch_progress()
        return True

    def start_series(self) -> bool:
        """Fit every frame of the series (each from the template), in workers."""
        why = self._can_fit()
        if why:
            self.notify(f"cannot fit the series: {why}", "warning")
            return False
        if len(self.series) < 2:
            self.notify("the series has one frame: use Run fit", "warning")
            return False
        workdir = self._workdir("series")
        self.series_outputs = {}
        self.series_context = {
            "selection": self.selection.text,
            "params": self.parameters.params,
            "workdir": workdir,
        }
        self.batch_kind, self.batch_total, self.batch_rows = "series", len(self.series), {}
        self.batch = runner.start_series(
            [str(p) for p in self.series.paths],
            self.parameters.params,
            self.selection.text,
            str(workdir),
        )
        for i in range(self.frames_list.count()):
            self.frames_list.item(i).setText(f"{self.series.paths[i].name}  [queued]")
        self.notify(
            f"fitting {len(self.series)} frames in {workdir} ({runner.PARALLEL_FITS} at a time)"
        )
        self._watch_run()
        self._update_actions()
        self._show_batch_progress()
        return True

    def _show_batch_progress(self) -> None:
        done = len(self.batch_rows)
        self._set_progress(round(100 * done / max(self.batch_total, 1)))
        self.stage_label.setText(f" {self.batch_kind} {done}/{self.batch_total} ")

    def _poll_batch(self) -> None:
        for kind, value in self.batch.messages():
            if kind == "row":
                self._batch_row(value)
            elif kind == "finished":
                self._batch_finished(value)
            elif kind == "cancelled":
                self.notify(f"{self.batch_kind} cancelled", "warning")
            elif kind == "error":
                self.show_error(self.batch_kind.capitalize(), value)
        self._show_batch_progress()
        if self.batch.done:
            self._update_actions()

    def _batch_row(self, row: dict) -> None:
        name = row.get("point", row.get("frame"))
        self.batch_rows[name] = row
        ok = row["status"] in ("ok", "skipped")
        if not ok:
            self.log_panel.add(
                "error", f"{self.batch_kind} {name}: {row['status']} {row.get('error') or ''}"
            )
        if self.batch_kind == "sweep":
            self.sweep_panel.update_row(row)
            return
        index = next((i for i, p in enumerate(self.series.paths) if str(p) == row["input"]), None)
        if index is None:
            return
        self.frames_list.item(index).setText(f"{self.series.paths[index].name}  [{row['status']}]")
        if ok:
            self.series_outputs[index] = row["output"]
            if index == self.series.index:
                self._show_series_frame(index)

    def _batch_finished(self, value) -> None:
        bad = [r for r in self.batch_rows.values() if r["status"] not in ("ok", "skipped")]
        if self.batch_kind == "sweep":
            self.sweep_context["result"] = value
            self.sweep_panel.finish(value.rows)
            best = value.best
            tail = f"; best: {best['point']}" if best else ""
        else:
            tail = ""
        self.notify(
            f"{self.batch_kind} finished in {time.perf_counter() - self.batch.started_at:.1f} s: "
            f"{self.batch_total - len(bad)} done, {len(bad)} failed{tail}",
            "warning" if bad else "info",
        )

    def _show_series_frame(self, index: int) -> None:
        try:
            fitted = FittedMesh.read(self.series_outputs[index])
        except (LVStudioError, OSError) as err:
            self.show_error("Series", str(err))
            return
        self.show_fitted(fitted)
        self._set_result(
            fitted,
            {"input": str(self.series.paths[index]), "selection": self.series_context["selection"]},
        )

    def show_sweep_result(self, name: str) -> None:
        """Show a sweep point's mesh (a click on its row) and make it the exported result."""
        row = self.batch_rows.get(name) if self.batch_kind == "sweep" else None
        if row is None or row["status"] not in ("ok", "skipped"):
            self.notify(
                f"sweep point {name}: {row['status'] if row else 'not done yet'}", "warning"
            )
            return
        try:
            fitted = FittedMesh.read(row["output"])
        except (LVStudioError, OSError) as err:
            self.show_error("Sweep", str(err))
            return
        self.show_fitted(fitted)
        self._set_result(
            fitted,
            {
                "input": self.sweep_context["input"],
                "selection": self.sweep_context["selection"],
                "point": name,
                "output": row["output"],
            },
        )
        self.notify(
            f"showing sweep point {name}: min quality {row.get('min_quality')}, "
            f"fit max {row.get('fit_max_rel')} L"
        )

    def use_sweep_parameters(self, name: str) -> None:
        result = self.sweep_context.get("result") if self.batch_kind == "sweep" else None
        if result is not None and name in result.params:
            self.parameters.replace(result.params[name], f"sweep point {name}")

    # -- export ---------------------------------------------------------------------------

    def _save_path(self, title: str, name: str, filters: str) -> str:
        folder = self.settings.value("export_folder", str(Path.cwd()))
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self, title, str(Path(folder) / name), filters
        )
        if path:
            self.settings.setValue("export_folder", str(Path(path).parent))
        return path

    def _stem(self) -> str:
        return Path(self.result_context.get("input", "lv")).stem + "_lv"

    def export_mesh_dialog(self) -> None:
        path = self._save_path("Export volume mesh", self._stem() + ".vtu", MESH_FILTER)
        if path:
            self.export_mesh(path)

    def export_mesh(self, path) -> list[Path]:
        """Write the current result's mesh (format by extension, with its facet tags).

        A fit run here is written by :func:`lvstudio.api.write_fit`, as ``lvstudio fit`` writes
        it: the mesh, its JSON report and its convergence plot. A mesh shown from a sweep or a
        series (read back from its file) is written by ``write_volume_mesh``.
        """
        from lvstudio.api import file_sha256, write_fit

        r = self.result
        source = self.result_context.get("input", "")
        try:
            if r.result is not None:
                extra = {
                    "input": {
                        "path": source,
                        "sha256": file_sha256(source),
                        "faces": self.result_context.get("selection"),
                    }
                }
                written = write_fit(r.result, path, inputs=(source,), extra_report=extra)
            else:
                written = write_volume_mesh(
                    path,
                    TetMesh(r.points, r.tets),
                    r.facets,
                    r.facet_tags,
                    r.markers,
                    point_data={} if r.fit_error is None else {"fit_error": r.fit_error},
                    cell_data={} if r.quality is None else {"quality": r.quality},
                    forbid=(source,),
                )
        except LVStudioError as err:
            self.show_error("Export", str(err))
            return []
        self.notify("wrote " + ", ".join(str(p) for p in written))
        return written

    def report_document(self) -> dict:
        """The fit report plus where it came from (what Export report writes)."""
        ctx = self.result_context
        doc = {
            "input": ctx.get("input"),
            "selection": ctx.get("selection"),
            "lvstudio": __version__,
        }
        if self.result.report is not None:
            doc |= self.result.report
        elif "point" in ctx:
            doc["sweep_point"] = self.batch_rows.get(ctx["point"], {})
        return doc

    def export_report_dialog(self) -> None:
        path = self._save_path("Export report", self._stem() + "_report.json", "JSON (*.json)")
        if path:
            self.export_report(path)

    def export_report(self, path) -> Path | None:
        try:
            out = write_report(
                path, self.report_document(), forbid=(self.result_context.get("input", ""),)
            )
        except LVStudioError as err:
            self.show_error("Export", str(err))
            return None
        self.notify(f"wrote {out}")
        return out

    def export_series_dialog(self) -> None:
        path = self._save_path("Export series", self._stem() + "_series.xdmf", "XDMF (*.xdmf)")
        if path:
            self.export_series(path)

    def export_series(self, path) -> list[Path]:
        """Write every fitted frame as one XDMF time series (frame k at time k)."""
        from lvstudio.engine.xdmf_series import write_xdmf_series

        order = sorted(self.series_outputs)
        try:
            meshes = [FittedMesh.read(self.series_outputs[k]) for k in order]
            first = meshes[0]
            written = write_xdmf_series(
                path,
                first.tets,
                first.facets,
                first.facet_tags,
                [m.points for m in meshes],
                [float(k) for k in order],
                {"fit_error": [m.fit_error for m in meshes]}
                if first.fit_error is not None
                else None,
                first.markers,
                forbid=tuple(str(p) for p in self.series.paths),
            )
        except (LVStudioError, ValueError, OSError) as err:
            self.show_error("Export", str(err))
            return []
        self.notify("wrote " + ", ".join(str(p) for p in written))
        return written

    def screenshot_dialog(self) -> None:
        path = self._save_path("Save window image", "lvstudio.png", "PNG image (*.png)")
        if path:
            self.save_window_image(path)

    def save_window_image(self, path) -> Path:
        """Write the whole window as PNG, atomically (after pending renders)."""
        self.queue.flush()
        for v in self.views:
            v.render_now()
        image = self.grab()
        with atomic_path(path) as tmp:
            if not image.save(str(tmp), "PNG"):
                raise LVStudioError(f"{path}: cannot write the image")
        self.notify(f"saved {path}")
        return Path(path)

    def view_screenshot_dialog(self, view) -> None:
        name = f"{view.title.lower()}.png"
        path = self._save_path(f"Save {view.title} view", name, "PNG image (*.png)")
        if path:
            view.save_image(path)
            self.notify(f"saved {path}")

    # -- misc -----------------------------------------------------------------------------

    def _update_actions(self) -> None:
        busy = self.busy
        has_frame = self.series.frame is not None
        self.run_action.setEnabled(not busy and has_frame and self.selection.faces.size > 0)
        self.sweep_action.setEnabled(self.run_action.isEnabled())
        self.sweep_panel.run_button.setEnabled(self.run_action.isEnabled())
        self.series_action.setEnabled(self.run_action.isEnabled() and len(self.series) > 1)
        self.cancel_action.setEnabled(busy)
        has_result = self.result is not None
        self.export_mesh_action.setEnabled(has_result)
        self.export_report_action.setEnabled(has_result)
        self.export_series_action.setEnabled(
            not busy and len(self.series) > 1 and len(self.series_outputs) == len(self.series)
        )
        self.undo_action.setEnabled(self.selection.can_undo)
        self.redo_action.setEnabled(self.selection.can_redo)

    def about(self) -> None:
        QtWidgets.QMessageBox.about(
            self,
            "About LV Studio",
            f"<b>LV Studio {__version__}</b><p>Tagged tetrahedral left-ventricle meshes from "
            "whole-heart surface models, by GVF-driven template deformation.</p>",
        )

    def show_shortcuts(self) -> None:
        rows = [
            (a.text().replace("&", ""), a.shortcut().toString())
            for a in self.findChildren(QtGui.QAction)
            if not a.shortcut().isEmpty()
        ]
        text = (
            "<table>"
            + "".join(f"<tr><td>{n}</td><td><b>{k}</b></td></tr>" for n, k in sorted(rows))
            + "</table>"
        )
        box = QtWidgets.QMessageBox(
            QtWidgets.QMessageBox.Icon.Information,
            "Keyboard shortcuts",
            text,
            QtWidgets.QMessageBox.StandardButton.Ok,
            self,
        )
        box.open()

    def showEvent(self, event: QtGui.QShowEvent) -> None:  # noqa: N802 (Qt's name)
        super().showEvent(event)
        if not self._shown_once:
            self._shown_once = True
            width = self.width()
            self.resizeDocks(
                [self.selection_dock, self.parameter_dock],
                [max(360, width // 5), max(360, width // 5)],
                QtCore.Qt.Orientation.Horizontal,
            )
            self.resizeDocks(
                [self.selection_dock, self.report_dock], [3, 2], QtCore.Qt.Orientation.Vertical
            )
            self.resizeDocks(
                [self.plots_dock], [max(220, self.height() // 4)], QtCore.Qt.Orientation.Vertical
            )

    _shown_once = False

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802 (Qt's name)
        self.settings.setValue("window_state", self.saveState())
        self.shutdown()
        super().closeEvent(event)

    def _prepare_worker(self) -> None:
        """Start the next fit's worker now, while the window is idle, unless one is ready."""
        if not self._shut and (self._spare is None or not self._spare.alive):
            self._spare = runner.spare_worker()

    def shutdown(self) -> None:
        """Stop the workers and timers and release the render windows (once)."""
        if self._shut:
            return
        self._shut = True
        self._thaw()
        if self._spare is not None:
            self._spare.close()
        self.poll_timer.stop()
        self.report_timer.stop()
        self.ui_timer.stop()
        if self.fit_job is not None:
            self.fit_job.close()
        if self.report_job is not None:
            self.report_job.close()
        if self.batch is not None:
            self.batch.close()
        self.queue.stop()
        for v in self.views:
            v.shutdown()
