"""The main window without a fit: open, select the LV (type, pick, list), report, parameters."""

from __future__ import annotations

import shutil
from types import SimpleNamespace

import numpy as np
import pytest
from gui_helpers import (
    CT,
    LV,
    LV_FACES,
    check_reference,
    fix_view_sizes,
    is_highlight,
    pixels_at,
    project,
    settle,
    wait,
)
from PySide6 import QtCore, QtGui, QtWidgets
from PySide6.QtTest import QTest

from lvstudio.engine.assets import presets
from lvstudio.engine.params import field_specs, load_preset
from lvstudio.engine.ranges import parse_ranges

pytestmark = pytest.mark.gui

BAD_OFF = "OFF\n3 1 0\n0 0 0\n1 0 0\nx 1 0\n3 0 1 2\n"


def _centroids(window, file_faces):
    s = window.series.frame.surface
    mask = np.isin(s.face_source, file_faces)
    return s.points[s.faces[mask]].mean(axis=1)


def _open_ct(window):
    fix_view_sizes(window)
    assert window.open_files([CT])
    settle(window)


def test_typing_the_lv_range_highlights_it_where_the_lv_projects(window, qtbot, regenerate):
    _open_ct(window)
    heart = window.heart
    lv_px = project(heart.plotter, _centroids(window, LV_FACES))
    before = pixels_at(heart.image(), lv_px)
    assert is_highlight(before).mean() < 0.01  # nothing is red before the selection

    field = window.selection_panel.field
    field.setFocus()
    qtbot.keyClicks(field, LV)
    settle(window)
    assert window.selection_panel.valid
    np.testing.assert_array_equal(window.selection.faces, LV_FACES)
    image = heart.image()
    at_lv = is_highlight(pixels_at(image, lv_px))
    # Some centroids of the far side project onto the silhouette's rim, where the shading
    # under several translucent layers is too dark to tell: 0.92 is what this view shows.
    assert at_lv.mean() > 0.85, f"only {at_lv.mean():.0%} of the LV's projected centroids are red"
    # Where only other parts project (away from the LV's silhouette), nothing is red.
    h, w = image.shape[:2]
    silhouette = np.zeros((h, w), dtype=bool)
    c = np.floor(lv_px).astype(int)
    for dr in range(-4, 5):
        for dc in range(-4, 5):
            silhouette[np.clip(c[:, 1] + dr, 0, h - 1), np.clip(c[:, 0] + dc, 0, w - 1)] = True
    rv = np.floor(project(heart.plotter, _centroids(window, np.arange(26072, 32590)))).astype(int)
    inside = (rv[:, 0] >= 0) & (rv[:, 0] < w) & (rv[:, 1] >= 0) & (rv[:, 1] < h)
    rv = rv[inside]
    away = rv[~silhouette[rv[:, 1], rv[:, 0]]]
    assert len(away) > 100
    assert is_highlight(image[away[:, 1], away[:, 0]]).mean() < 0.02
    check_reference(image, "heart_lv_selected", regenerate)
    # The extraction report follows (debounced): one closed component with its volume.
    qtbot.waitUntil(lambda: window.report_panel.current is not None, timeout=5000)
    rep = window.report_panel.current.report
    assert rep.n_components == 1
    assert rep.closed
    assert rep.volume > 0
    assert "1</b> component" in window.report_panel.summary.text()


def test_an_invalid_range_gets_a_red_border_and_the_parsers_message(window, qtbot):
    _open_ct(window)
    field = window.selection_panel.field
    field.setFocus()
    qtbot.keyClicks(field, "0-99")
    assert window.selection.text == "0-99"
    qtbot.keyClicks(field, "999")  # 0-99999: past the end of the file
    panel = window.selection_panel
    assert not panel.valid
    assert "2px solid" in field.styleSheet()
    with pytest.raises(Exception, match="out of range") as err:
        parse_ranges("0-99999", window.series.frame.n_faces)
    assert panel.message.text() == str(err.value)
    assert window.selection.text == "0-9999"  # the last valid state of the edit stays
    field.clear()
    qtbot.keyClicks(field, "0-3071,11616-11687")
    assert panel.valid
    assert window.selection.text == "0-3071,11616-11687"
    qtbot.keyClicks(field, ",3000-3100")
    assert not panel.valid
    assert "overlap" in panel.message.text()


def test_double_click_selects_the_part_under_the_cursor_then_the_one_behind(window):
    _open_ct(window)
    heart = window.heart
    frame = window.series.frame
    px = project(heart.plotter, _centroids(window, LV_FACES[::50]))
    h = heart.plotter.height()
    # A pixel whose ray crosses the myocardium and then the LV cavity.
    for col, row in np.floor(px).astype(int):
        hits = heart.hits(col, h - row)  # as the click at pixel (col, row) will cast it
        parts = [int(frame.component[t]) for t in hits]
        order = list(dict.fromkeys(parts))
        lv_comp = int(frame.component[np.flatnonzero(frame.surface.face_source == 13036)[0]])
        if len(order) >= 2 and order[1] == lv_comp:
            break
    else:
        pytest.fail("no LV pixel behind another part")
    pos = QtCore.QPoint(col, row)
    QTest.mouseDClick(heart.plotter, QtCore.Qt.MouseButton.LeftButton, pos=pos)
    first = frame.component_faces(hits[0])
    np.testing.assert_array_equal(window.selection.faces, first)
    # Two double-clicks in quick succession would make Qt see a third one in between.
    QTest.qWait(QtWidgets.QApplication.doubleClickInterval() + 100)
    QTest.mouseDClick(heart.plotter, QtCore.Qt.MouseButton.LeftButton, pos=pos)
    np.testing.assert_array_equal(window.selection.faces, LV_FACES)
    # Shift adds the part under the cursor, Ctrl removes it; undo brings it back.
    for mods in (
        QtCore.Qt.KeyboardModifier.ShiftModifier,
        QtCore.Qt.KeyboardModifier.ControlModifier,
    ):
        heart._last_click = None  # a fresh click: the front part again
        QTest.qWait(QtWidgets.QApplication.doubleClickInterval() + 100)
        QTest.mouseDClick(heart.plotter, QtCore.Qt.MouseButton.LeftButton, mods, pos)
        if mods == QtCore.Qt.KeyboardModifier.ShiftModifier:
            np.testing.assert_array_equal(window.selection.faces, np.union1d(first, LV_FACES))
    np.testing.assert_array_equal(window.selection.faces, LV_FACES)
    window.selection.undo()
    np.testing.assert_array_equal(window.selection.faces, np.union1d(first, LV_FACES))


def test_parts_list_selects_with_one_click_and_the_shortcuts_undo_redo(window, qtbot):
    _open_ct(window)
    tree = window.selection_panel.parts
    assert tree.topLevelItemCount() == 7
    lv_item = next(
        tree.topLevelItem(i)
        for i in range(7)
        if tree.topLevelItem(i).text(0) == "LV blood pool (endocardium)"
    )
    assert lv_item.font(0).bold()  # the file's LV cavity is marked
    rect = tree.visualItemRect(lv_item)
    qtbot.mouseClick(tree.viewport(), QtCore.Qt.MouseButton.LeftButton, pos=rect.center())
    assert window.selection.text == LV
    assert window.selection_panel.field.text() == LV
    window.selection_panel.select_part("aorta")
    assert window.selection.text == "32590-39107"
    assert window.undo_action.shortcut().toString() == "Ctrl+Z"
    assert window.redo_action.shortcut().toString() == "Ctrl+Shift+Z"
    with qtbot.waitActive(window):  # shortcuts need the active window
        window.activateWindow()
    tree.setFocus()
    QTest.keyClick(tree, QtCore.Qt.Key.Key_Z, QtCore.Qt.KeyboardModifier.ControlModifier)
    assert window.selection.text == LV
    QTest.keyClick(
        tree,
        QtCore.Qt.Key.Key_Z,
        QtCore.Qt.KeyboardModifier.ControlModifier | QtCore.Qt.KeyboardModifier.ShiftModifier,
    )
    assert window.selection.text == "32590-39107"


def test_an_open_selection_previews_its_caps_in_their_own_colour(window, qtbot):
    _open_ct(window)
    # The LV cavity without some of its faces is open: the report counts the loops and the
    # capped preview adds cap triangles, drawn by the heart view's cap actor.
    window.selection.set(np.arange(13036, 19000))
    qtbot.waitUntil(lambda: window.report_panel.current is not None, timeout=5000)
    rep = window.report_panel.current
    assert rep.report.n_boundary_loops >= 1
    assert rep.capped is not None
    assert window.report_panel.caps.rowCount() == len(rep.capped.caps)
    assert window.heart._caps.n_cells == sum(c.n_new_faces for c in rep.capped.caps)
    assert "open loops" in window.report_panel.summary.text()


def test_a_big_selection_is_reported_by_a_worker(window, qtbot):
    _open_ct(window)
    window.selection.set(np.arange(window.series.frame.n_faces))  # 45,626 faces: too many here
    qtbot.waitUntil(lambda: window.report_job is not None, timeout=5000)
    assert "computing the report of 45626 faces" in window.report_panel.summary.text()
    qtbot.waitUntil(lambda: window.report_panel.current is not None, timeout=30000)
    rep = window.report_panel.current.report
    assert rep.n_components == 7
    assert rep.closed


def test_a_bad_file_shows_the_readers_message_and_the_app_stays_usable(window, tmp_path):
    _open_ct(window)
    bad = tmp_path / "bad.off"
    bad.write_text(BAD_OFF)
    assert not window.open_files([bad])
    box = window._error_box
    assert box is not None
    assert box.isVisible()
    assert "bad.off" in box.text()
    assert "line 5" in box.text()
    assert window.series.frame.path == CT  # the open model stays
    box.close()
    window.selection.set_text(LV, window.series.frame.n_faces)
    assert window.run_action.isEnabled()
    assert window.open_files([CT])


def test_recent_files_and_drag_and_drop_open_files(window, tmp_path):
    copy = tmp_path / "heart_copy.off"
    shutil.copy(CT, copy)
    assert window.open_files([CT])
    assert window.open_files([copy])
    recent = [a.text() for a in window.recent_menu.actions()]
    assert recent[:2] == ["heart_copy.off", "wholeheart_ct.off"]
    window.recent_menu.actions()[1].trigger()
    assert window.series.frame.path == CT
    mime = QtCore.QMimeData()
    mime.setUrls([QtCore.QUrl.fromLocalFile(str(copy))])
    pos = QtCore.QPointF(200, 200)
    accepted = []
    enter = SimpleNamespace(mimeData=lambda: mime, acceptProposedAction=lambda: accepted.append(1))
    window.dragEnterEvent(enter)
    assert accepted
    drop = QtGui.QDropEvent(
        pos,
        QtCore.Qt.DropAction.CopyAction,
        mime,
        QtCore.Qt.MouseButton.LeftButton,
        QtCore.Qt.KeyboardModifier.NoModifier,
    )
    window.dropEvent(drop)
    assert window.series.frame.path == copy


def test_frames_open_as_a_series_in_natural_order_with_a_slider(window, tmp_path):
    paths = []
    for k in (10, 2, 1):
        paths.append(tmp_path / f"heart_t{k}.off")
        shutil.copy(CT, paths[-1])
    (tmp_path / "heart_t3.off").write_text(BAD_OFF)
    paths.append(tmp_path / "heart_t3.off")
    assert window.open_files(paths)
    names = [window.frames_list.item(i).text() for i in range(window.frames_list.count())]
    assert names == ["heart_t1.off", "heart_t2.off", "heart_t3.off", "heart_t10.off"]
    slider = window.frame_slider
    assert slider.isEnabled()
    assert slider.maximum() == 3
    window.selection.set_text(LV, window.series.frame.n_faces)
    slider.setValue(1)
    assert window.series.index == 1
    assert "2/4" in window.frame_label.text()
    slider.setValue(2)  # the bad frame: a dialog, and the frame before stays
    assert "line 5" in window.last_error
    assert window.series.index == 1
    assert slider.value() == 1
    window._error_box.close()
    window.frames_list.setCurrentRow(3)
    assert window.series.frame.path.name == "heart_t10.off"
    assert window.selection.text == LV  # same connectivity: the selection carries over
    assert window.heart.mask.sum() == LV_FACES.size


def test_the_parameter_panel_has_a_bounded_editor_per_field(window, qtbot):
    panel = window.parameter_panel
    specs = field_specs()
    assert set(panel.editors) == set(specs)
    for key, spec in specs.items():
        ed, meta = panel.editors[key], spec.metadata
        assert meta["help"] in ed.toolTip()
        if meta.get("choices"):
            assert isinstance(ed, QtWidgets.QComboBox)
            assert [ed.itemText(i) for i in range(ed.count())] == list(meta["choices"])
        elif isinstance(spec.default, bool):
            assert isinstance(ed, QtWidgets.QCheckBox)
        elif isinstance(spec.default, int | float) and meta.get("min") is not None:
            assert isinstance(ed, QtWidgets.QAbstractSpinBox)
            assert ed.minimum() == pytest.approx(meta["min"])
            assert ed.maximum() == pytest.approx(min(meta["max"], 2**31 - 1))
    # Out-of-range text is refused at entry: the value stays inside the range.
    sigma = panel.editors["edge.sigma"]
    sigma.lineEdit().selectAll()
    qtbot.keyClicks(sigma.lineEdit(), "1e5")
    QTest.keyClick(sigma.lineEdit(), QtCore.Qt.Key.Key_Return)
    assert 1e-3 <= window.parameters.get("edge.sigma") <= 10.0
    sigma.setValue(0.25)
    assert window.parameters.get("edge.sigma") == 0.25
    assert panel.labels["edge.sigma"].font().bold()  # differs from the default
    panel.editors["gvf.method"].setCurrentText("pseudo-time")
    assert window.parameters.get("gvf.method") == "pseudo-time"


def test_presets_save_load_and_the_shipped_ones_are_listed(window, tmp_path):
    panel = window.parameter_panel
    listed = [panel.preset_box.itemText(i) for i in range(panel.preset_box.count())]
    assert listed == ["defaults", *presets()]
    panel.editors["edge.sigma"].setValue(0.07)
    panel.editors["template"].setCurrentText("3.8k")
    panel.editors["template"].lineEdit().editingFinished.emit()
    path = tmp_path / "mine.toml"
    panel.save(path)
    assert load_preset(path) == window.parameters.params
    window.parameters.reset()
    assert window.parameters.get("edge.sigma") == 0.1
    panel.load(path)
    assert window.parameters.get("edge.sigma") == 0.07
    assert window.parameters.get("template") == "3.8k"
    assert panel.editors["edge.sigma"].value() == 0.07
    (tmp_path / "broken.toml").write_text("[edge]\nsigma = 'a lot'\n")
    panel.load(tmp_path / "broken.toml")
    assert "edge.sigma" in window.last_error
    wait(0.1)


def test_a_closed_window_ignores_updates_still_queued_for_its_views(window):
    # A run's last message can recolour the mesh view just before the window closes; the
    # closed plotter has dropped its scalar bars, so rendering it then raised in whatever
    # event loop ran next (another window's, in CI).
    points = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    tets = np.array([[0, 1, 2, 3]])
    window.mesh.set_mesh(points, tets, np.ones(1))
    window.mesh.set_fit_error(np.zeros(4))
    settle(window)
    assert window.mesh.colour == "fit error"
    window.mesh.set_fit_error(np.full(4, 0.5))  # queued, not rendered yet
    assert not window.queue.idle
    window.shutdown()
    window.mesh.set_fit_error(np.ones(4))  # a message that arrives after the close
    wait(0.2)
    assert window.queue.idle


def test_the_queue_shows_a_rendered_frame_only_after_the_timers_due_meanwhile(window):
    # A render and the composition of its frame ran back to back, and under load a timer
    # waited for both (up to 140 ms); the queue now shows the frame from a later pass.
    settle(window)
    view, order = window.heart, []
    render_now, enable = view.render_now, view.plotter.setUpdatesEnabled

    def slow_render():
        QtCore.QTimer.singleShot(0, lambda: order.append("timer"))  # due during the render
        render_now()
        order.append("render")

    def set_updates_enabled(on):
        if on:
            order.append("shown")
        enable(on)

    view.render_now = slow_render
    view.plotter.setUpdatesEnabled = set_updates_enabled
    view.request_render()
    wait(0.2)
    assert window.queue.idle
    assert order == ["render", "timer", "shown"]
    assert view.plotter.updatesEnabled()
