"""The pipeline's events: what a consumer (progress bar, worker, GUI) sees, and cancelling."""

from __future__ import annotations

import numpy as np
import pytest

from lvstudio.engine.events import STAGES, Event, run_to_end
from lvstudio.engine.params import resolve
from lvstudio.engine.pipeline import fit_events

#: What the default pipeline yields, in order (the extraction stage "target" happens before it).
PIPELINE = ("placement", "background", "distance", "edge_map", "gvf", "flow", "snap", "smooth")


def test_unknown_stage_is_refused():
    with pytest.raises(ValueError, match="'meshing'"):
        Event("meshing", "what")


def test_run_to_end_passes_every_event_and_returns_the_result():
    def gen():
        yield Event("placement", "a", 0.1)
        yield Event("done", "b", 1.0)
        return 42

    seen = []
    assert run_to_end(gen(), seen.append) == 42
    assert [e.message for e in seen] == ["a", "b"]
    assert run_to_end(gen()) == 42  # no consumer


def _stage_sequence(events) -> list[str]:
    out: list[str] = []
    for e in events:
        if not out or out[-1] != e.stage:
            out.append(e.stage)
    return out


def test_stages_come_once_each_in_pipeline_order(ct_fit):
    assert _stage_sequence(ct_fit.events) == [*PIPELINE, "done"]
    assert [s for s in STAGES if s in PIPELINE] == list(PIPELINE)


def test_progress_rises_to_one(ct_fit):
    progress = np.array([e.progress for e in ct_fit.events])
    assert ((progress >= 0) & (progress <= 1)).all()
    assert (np.diff(progress) >= 0).all()
    assert ct_fit.events[-1].stage == "done"
    assert progress[-1] == 1.0


def test_one_flow_event_per_step_with_what_a_plot_needs(ct_fit):
    flow = [e for e in ct_fit.events if e.stage == "flow"]
    report = ct_fit.result.report
    assert [e.step for e in flow] == list(range(1, report["flow"]["steps"] + 1))
    placed = next(e for e in ct_fit.events if e.stage == "placement")
    n, m = len(placed.arrays["points"]), len(placed.arrays["tets"])
    for e in flow:
        assert {"volume", "min_quality", "mean_quality", "fit_mean", "fit_max", "tau"} <= set(
            e.scalars
        )
        assert e.arrays["points"].shape == (n, 3)
        assert e.arrays["quality"].shape == (m,)
        assert e.scalars["min_quality"] == pytest.approx(e.arrays["quality"].min())
        assert e.scalars["min_quality"] > 0  # a flow step never inverts a cell
        assert e.scalars["tau"] > 0
    # The history the plot is drawn from has a row for every flow step.
    assert [r["step"] for r in ct_fit.result.history if r["stage"] == "flow"] == [
        e.step for e in flow
    ]


def test_background_fields_have_one_value_per_grid_vertex(ct_fit):
    by_stage = {e.stage: e for e in ct_fit.events}
    meta = by_stage["background"].meta
    n_bg = int(np.prod(np.asarray(meta["shape"]) + 1))
    assert meta["h"] > 0
    g = by_stage["distance"].arrays["g"]
    f = by_stage["edge_map"].arrays["f"]
    U = by_stage["gvf"].arrays["U"]
    assert g.shape == f.shape == (n_bg,)
    assert U.shape == (n_bg, 3)
    assert (g >= 0).all()
    # Normalised edge map (the default): peak 1, largest where the distance is smallest.
    assert f.max() <= 1.0 + 1e-12
    assert f[np.argmin(g)] == f.max()
    assert np.isfinite(U).all()


def test_done_event_carries_the_result(ct_fit):
    done = ct_fit.events[-1]
    res = ct_fit.result
    np.testing.assert_array_equal(done.arrays["points"], res.mesh.points)
    np.testing.assert_array_equal(done.arrays["facet_tags"], res.facet_tags)
    np.testing.assert_array_equal(done.arrays["fit_error"], res.fit_error)
    assert done.scalars["inverted"] == res.report["quality"]["inverted"]
    assert done.scalars["volume"] == res.report["volume"]["mesh"]


def test_closing_the_generator_cancels_the_fit(phantom_target, quick):
    gen = fit_events(phantom_target, resolve(None, quick))
    seen = []
    for ev in gen:
        seen.append(ev.stage)
        if ev.stage == "gvf":
            gen.close()  # what a worker does when the user cancels
    assert seen == ["placement", "background", "distance", "edge_map", "gvf"]
    with pytest.raises(StopIteration):
        next(gen)


def test_the_smooth_event_has_the_cells_and_facets_of_the_result(phantom_fit):
    smooth = next(e for e in phantom_fit.events if e.stage == "smooth")
    res = phantom_fit.result
    np.testing.assert_array_equal(smooth.arrays["tets"], res.mesh.tets)
    np.testing.assert_array_equal(smooth.arrays["facets"], res.facets)
    assert smooth.arrays["quality"].shape == (res.mesh.n_tets,)
    assert len(res.facet_tags) == len(res.facets)
