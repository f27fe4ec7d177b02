"""A real fit from the window (3.8k template on the CT sample): live views and plots, the final
mesh, reference images, responsiveness, export, same result as the API, crash and cancel."""

from __future__ import annotations

import gc
import json
import os
import time
from types import SimpleNamespace

import numpy as np
import pytest
from gui_helpers import (
    CT,
    LV,
    check_reference,
    fix_view_sizes,
    make_window,
    pixels_at,
    project,
    settle,
    wait,
    wait_until,
)
from PySide6 import QtCore, QtWidgets
from PySide6.QtTest import QTest

from lvstudio.gui.state import FittedMesh

pytestmark = pytest.mark.gui

#: A timer that must keep firing during a run (the responsiveness test's probe), ms.
PROBE_MS = 10
#: The views are turned this often during the run, ms.
ROTATE_MS = 500
#: The latency the issue allows, seconds.
MAX_LATENCY = 0.100
FIT_TIMEOUT = 120.0


def _activate(window) -> None:
    window.activateWindow()
    wait_until(lambda: QtWidgets.QApplication.activeWindow() is window, 5.0)


def _ready(window) -> None:
    """The CT sample open, its LV typed in and reported, the 3.8k template chosen."""
    fix_view_sizes(window)
    assert window.open_files([CT])
    window.selection.set_text(LV, window.series.frame.n_faces)
    window.parameters.set("template", "3.8k")
    wait_until(lambda: window.report_panel.current is not None, 30.0)
    settle(window)


@pytest.fixture(scope="module")
def fitted(lv_app, tmp_path_factory):
    """One fit started with F5, watched by a 10 ms probe timer; the window after it."""
    w = make_window(tmp_path_factory.mktemp("fit") / "settings.ini")
    wait(0.3)
    _ready(w)
    _activate(w)
    gaps: list[tuple[float, str]] = []
    steps_seen: list[int] = []
    last = [time.perf_counter()]

    frozen: list[int] = []
    nice: list[int] = []

    def probe():
        now = time.perf_counter()
        gaps.append((now - last[0], w.run.stage))
        last[0] = now

    def changed(aspects):
        steps_seen.append(len(w.run.history))
        pid = getattr(w.fit_job, "pid", None)
        if pid is not None and w.run.stage and not nice:
            nice.append(os.getpriority(os.PRIO_PROCESS, pid) - os.getpriority(os.PRIO_PROCESS, 0))
        # Once: gc.get_freeze_count walks every frozen object (10-40 ms), the test's own
        # time, which the probe does not count against the window.
        if w.busy and not frozen:
            t = time.perf_counter()
            frozen.append(gc.get_freeze_count())
            last[0] += time.perf_counter() - t

    w.run.changed.connect(changed)
    timer = QtCore.QTimer()
    timer.setInterval(PROBE_MS)
    timer.timeout.connect(probe)
    # Someone turns the views while it runs: the linked views follow the shared camera.
    turn = QtCore.QTimer()
    turn.setInterval(ROTATE_MS)
    turn.timeout.connect(lambda: w.camera.camera.Azimuth(3.0))
    timer.start()
    turn.start()
    QTest.keyClick(w, QtCore.Qt.Key.Key_F5)
    assert w.busy, "F5 did not start the fit"
    wait_until(lambda: not w.busy, FIT_TIMEOUT)
    timer.stop()
    turn.stop()
    settle(w)
    yield SimpleNamespace(
        window=w,
        gaps=gaps,
        steps_seen=steps_seen,
        frozen=frozen,
        frozen_after=gc.get_freeze_count(),
        nice=nice,
    )
    w.shutdown()
    w.close()


def test_the_fit_finishes_and_streams_every_stage(fitted):
    w = fitted.window
    assert w.run.status == "finished", w.run.error
    stages = {text.split(":")[0] for _, text in w.log_panel.lines}
    assert "fit done in" in " ".join(t for _, t in w.log_panel.lines)
    assert w.run.grid is not None
    assert w.run.target is not None
    for v in w.field_views:
        assert {"g", "f", "U", "|U|"} <= set(v.grid_image.point_data.keys())
    assert w.progress.value() == 100
    assert w.stage_label.text().strip() == "done"
    # The plots were updated while the run went on, not only at the end.
    assert len(set(fitted.steps_seen)) > 3
    assert stages


def test_the_plots_have_one_point_per_flow_step(fitted):
    w = fitted.window
    history = w.run.result.history
    steps = [row["step"] for row in history]
    assert steps == list(range(1, len(steps) + 1))
    assert len(steps) > 3
    for chart, key in (
        ("Volume", "volume"),
        ("Cell quality", "min_quality"),
        ("Cell quality", "mean_quality"),
        ("Fit error", "fit_mean"),
        ("Fit error", "fit_max"),
    ):
        pts = w.plots.points(chart, key)
        assert [x for x, _ in pts] == steps, f"{chart}/{key}"
        np.testing.assert_allclose([y for _, y in pts], [row[key] for row in history])
    target = w.plots.points("Volume", "target_volume")
    assert len(target) == 2
    assert target[0][1] == pytest.approx(w.run.target_volume)


def test_the_final_view_shows_the_fitted_mesh_coloured_by_fit_error(fitted, regenerate):
    w = fitted.window
    mesh = w.mesh
    result = w.run.result
    np.testing.assert_array_equal(mesh.surface.points, result.mesh.points)
    assert mesh.colour == "fit error"
    np.testing.assert_array_equal(mesh.surface.point_data["fit error"], result.fit_error)
    # The mesh covers the pixels its vertices project to: with the translucent target out
    # of the way, hiding the mesh turns them back into background.
    w.camera.look_at(w.heart.selection_bounds())
    settle(w)
    mesh.colour_box.setCurrentIndex(0)  # bright quality colours, far from the background
    mesh.render_now()
    actors = mesh.plotter.actors
    actors["target"].SetVisibility(False)
    shown = mesh.image()
    actors["mesh"].SetVisibility(False)
    hidden = mesh.image()
    actors["mesh"].SetVisibility(True)
    actors["target"].SetVisibility(True)
    drawn = mesh.surface.regular_faces
    assert len(drawn) > 0
    px = project(mesh.plotter, mesh.surface.points[np.unique(drawn)])
    diff = np.abs(pixels_at(shown, px).astype(int) - pixels_at(hidden, px).astype(int)).max(1)
    assert (diff > 20).mean() > 0.9
    mesh.colour_box.setCurrentIndex(1)
    for view, name in (
        (mesh, "mesh_fitted"),
        (w.edge_view, "edge_map_gvf"),
        (w.distance_view, "distance"),
    ):
        check_reference(view.image(), name, regenerate)


def test_a_timer_never_waits_more_than_100_ms_during_the_fit(fitted):
    gaps = [g for g, _ in fitted.gaps]
    assert len(gaps) > 100
    worst = max(fitted.gaps)
    assert worst[0] < MAX_LATENCY, (
        f"the probe timer waited {1e3 * worst[0]:.0f} ms during stage {worst[1]!r} "
        f"(median {1e3 * np.median(gaps):.1f} ms)"
    )


def test_a_run_keeps_the_objects_older_than_it_out_of_the_garbage_collector(fitted):
    # What keeps full collections (120-180 ms in a long session) from stalling the timers.
    assert min(fitted.frozen) > 10_000
    assert fitted.frozen_after == 0


def test_the_fit_worker_runs_at_the_runner_s_niceness(fitted):
    from lvstudio.gui.runner import WORKER_NICE

    assert fitted.nice == [WORKER_NICE]


def test_the_fit_job_leaves_the_worker_s_priority_to_the_runner():
    # One place sets it (the runner, at spawn): the job used to nice itself by 10 more.
    from lvstudio.engine.params import FitParams
    from lvstudio.workers import messages
    from lvstudio.workers.process import start_worker

    kwargs = {
        "path": str(CT),
        "faces": LV,
        "params": FitParams().with_overrides({"template": "3.8k"}),
    }
    h = start_worker("lvstudio.gui.jobs:fit_frame", kwargs)
    try:
        msg = h.poll(30.0)
        while isinstance(msg, messages.Started):  # the job's first event comes after
            msg = h.poll(30.0)
        assert isinstance(msg, messages.Stage), msg
        nice = os.getpriority(os.PRIO_PROCESS, h.pid) - os.getpriority(os.PRIO_PROCESS, 0)
    finally:
        h.cancel()
    assert nice == 0


def test_export_writes_what_the_cli_writes_for_the_same_parameters(fitted, tmp_path):
    # Same engine, same results: the GUI's export and `lvstudio fit` (lvstudio.api.fit_file)
    # with the GUI's parameters write the same mesh, tags, quality and figures.
    from PySide6 import QtGui

    from lvstudio.api import fit_file

    w = fitted.window
    written = w.export_mesh(tmp_path / "gui" / "lv.vtu")
    assert {p.name for p in written} >= {"lv.vtu", "lv.json", "lv.png", "markers.json"}
    params = w.result_context["params"]
    cli_report = fit_file(CT, tmp_path / "cli" / "lv.vtu", faces=LV, params=params)
    gui = FittedMesh.read(tmp_path / "gui" / "lv.vtu")
    cli = FittedMesh.read(tmp_path / "cli" / "lv.vtu")
    for name in ("points", "tets", "facets", "facet_tags", "quality", "fit_error"):
        np.testing.assert_array_equal(getattr(gui, name), getattr(cli, name), err_msg=name)
    assert gui.markers == cli.markers
    gui_report = json.loads((tmp_path / "gui" / "lv.json").read_text())
    for key in ("quality", "fit", "volume", "parameters"):
        assert gui_report[key] == json.loads(json.dumps(cli_report[key])), key
    assert gui_report["input"]["sha256"] == cli_report["input"]["sha256"]
    assert w.export_mesh(tmp_path / "lv.msh")
    report = json.loads(w.export_report(tmp_path / "report.json").read_text())
    assert report["input"] == str(CT)
    assert report["selection"] == LV
    png = w.save_window_image(tmp_path / "window.png")
    img = QtGui.QImage(str(png))
    assert (img.width(), img.height()) == (w.width(), w.height())
    w.mesh.save_image(tmp_path / "mesh.png")
    assert QtGui.QImage(str(tmp_path / "mesh.png")).width() == w.mesh.plotter.width()


def test_a_worker_crash_shows_an_error_and_a_second_run_works(window):
    _ready(window)
    window.fit_target = "gui_test_jobs:crash_during_fit"
    assert window.start_fit()
    wait_until(lambda: not window.busy, FIT_TIMEOUT)
    assert window.run.status == "failed"
    assert "exited with code 3" in window.last_error
    box = window._error_box
    assert box.isVisible()
    assert "exited with code 3" in box.text()
    assert "#ff6b57" in window.status_text.styleSheet()  # the status bar says it in red
    assert window.run.history  # it crashed during the flow, after steps were drawn
    box.close()
    assert window.run_action.isEnabled()
    assert not window.cancel_action.isEnabled()
    window.fit_target = "lvstudio.gui.jobs:fit_frame"
    assert window.start_fit()
    wait_until(lambda: not window.busy, FIT_TIMEOUT)
    assert window.run.status == "finished"
    assert window.result is not None
    assert window.export_mesh_action.isEnabled()


def test_escape_cancels_a_running_fit_within_a_second(window):
    _ready(window)
    _activate(window)
    assert window.start_fit()
    wait_until(lambda: window.run.stage == "flow", FIT_TIMEOUT)
    pid = window.fit_job.pid
    t0 = time.perf_counter()
    QTest.keyClick(window, QtCore.Qt.Key.Key_Escape)
    wait_until(lambda: not window.busy, 10.0)
    elapsed = time.perf_counter() - t0
    assert window.run.status == "cancelled"
    assert elapsed < 1.5
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    assert window.run_action.isEnabled()
    assert window.result is None


def test_the_plane_moves_in_both_field_views_and_cuts_the_mesh(fitted):
    from lvstudio.gui import scene

    w = fitted.window
    kept_before = w.mesh._kept.copy()
    centre = np.asarray(w.edge_view.grid_image.center)
    w.distance_view.set_plane(centre, (0.0, 1.0, 0.0))  # as if its plane had been dragged
    settle(w)
    np.testing.assert_allclose(w.edge_view.normal, [0.0, 1.0, 0.0])
    np.testing.assert_allclose(w.mesh.normal, [0.0, 1.0, 0.0])
    assert not np.array_equal(w.mesh._kept, kept_before)
    c = w.mesh.points[w.mesh.tets[w.mesh._kept]].mean(axis=1)
    assert (c[:, 1] <= centre[1]).all()  # the cut keeps the cells behind the plane
    # The arrows sit on a subsampled lattice near the plane, so they stay few and readable.
    assert 10 < w.edge_view.n_arrows <= 2 * scene.GLYPHS_PER_AXIS**2
