"""Run sweep (lvstudio.workers.sweep) and Fit all frames from the window, on the 3.8k template."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from gui_helpers import CT, LV, settle, wait_until
from PySide6 import QtCore

from lvstudio.engine.xdmf_series import read_xdmf_series
from lvstudio.gui.state import FittedMesh

pytestmark = [pytest.mark.gui, pytest.mark.slow]

BATCH_TIMEOUT = 240.0


def test_a_sweep_fills_a_sortable_table_and_a_row_shows_its_mesh(window):
    assert window.open_files([CT])
    window.selection.set_text(LV, window.series.frame.n_faces)
    window.parameters.set("template", "3.8k")
    panel = window.sweep_panel
    panel.axes.item(0, 1).setText("0.08, 0.12")
    assert panel.count.text() == "2 fits"
    panel.axes.item(0, 1).setText("0.08, 99")  # outside sigma's range: refused, named
    assert "edge.sigma" in panel.count.text()
    panel.axes.item(0, 1).setText("0.08:0.12:2")  # start:stop:n
    assert panel.items() == ["edge.sigma=0.08,0.12"]
    panel.run_button.click()
    assert window.busy
    wait_until(lambda: not window.busy, BATCH_TIMEOUT)
    assert [r["status"] for r in window.batch_rows.values()] == ["ok", "ok"]
    result = window.sweep_context["result"]
    model = panel.proxy
    horizontal = QtCore.Qt.Orientation.Horizontal
    headers = [panel.model.headerData(c, horizontal) for c in range(panel.model.columnCount())]
    assert headers[:2] == ["rank", "sigma"]
    # Sorted by rank (the workers' criterion), then by sigma on request.
    assert [model.index(r, 0).data() for r in range(2)] == ["1", "2"]
    panel.table.sortByColumn(1, QtCore.Qt.SortOrder.AscendingOrder)
    sigmas = [float(model.index(r, 1).data()) for r in range(2)]
    assert sigmas == [0.08, 0.12]
    name = panel.click_row(1)
    row = next(r for r in result.rows if r["point"] == name)
    assert row["edge.sigma"] == 0.12
    shown = FittedMesh.read(row["output"])
    settle(window)
    np.testing.assert_array_equal(window.mesh.points, shown.points)
    assert window.result.source == row["output"]
    panel.use_button.click()
    assert window.parameters.get("edge.sigma") == 0.12


def test_fit_all_frames_then_export_the_series(window, tmp_path):
    # Two frames of one connectivity (copies of the CT sample, so that both fits are valid).
    frames = [tmp_path / f"heart_t{k:02d}.off" for k in (0, 1)]
    for f in frames:
        shutil.copy(CT, f)
    assert window.open_files(frames)
    window.selection.set_text(LV, window.series.frame.n_faces)
    window.parameters.set("template", "3.8k")
    assert window.start_series()
    wait_until(lambda: not window.busy, BATCH_TIMEOUT)
    statuses = [r["status"] for r in window.batch_rows.values()]
    assert statuses == ["ok", "ok"], window.batch_rows
    assert "[ok]" in window.frames_list.item(1).text()
    assert window.export_series_action.isEnabled()
    window.set_frame(1)
    settle(window)
    second = FittedMesh.read(window.series_outputs[1])
    np.testing.assert_array_equal(window.mesh.points, second.points)
    written = window.export_series(tmp_path / "lv_series.xdmf")
    assert tmp_path / "lv_series.xdmf" in written
    tets, points, times, _ = read_xdmf_series(tmp_path / "lv_series.xdmf")
    np.testing.assert_array_equal(tets, second.tets)  # one connectivity for the series
    np.testing.assert_array_equal(times, [0.0, 1.0])
    np.testing.assert_array_equal(points[1], second.points)
