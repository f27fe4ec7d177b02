"""Thesis mode (lvstudio.engine.thesis): Algorithm 2 of the thesis run as written.

The behaviours asserted are the ones the design notes predict for the algorithm taken
literally, as they were measured here on the thesis's ellipsoid: the force is zero on the
boundary, the thesis's pseudo-time step leaves it too weak to move anything, the mesh moves
under the smoother's own stress, and the volume-change stop ends the run far from the target.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from lvstudio.api import fit
from lvstudio.engine import templates
from lvstudio.engine.distance import SurfaceDistance
from lvstudio.engine.edgemap import edge_map
from lvstudio.engine.elastic_smoother import MIN_STEPS
from lvstudio.engine.errors import FitError, ParameterError
from lvstudio.engine.events import STAGES, run_to_end
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.gvf import solve_gvf
from lvstudio.engine.params import FitParams, load_preset
from lvstudio.engine.pipeline import check_valid
from lvstudio.engine.placement import mesh_moments
from lvstudio.engine.tetmesh import TetMesh
from lvstudio.engine.thesis import PseudoTimeGVF, local_averaging, thesis_events
from lvstudio.engine.validation import ellipsoid_target

SHORT = 6  # iterations of the short runs


def run(target, params, template=None):
    """Events and result of a thesis-mode run (BLAS on one thread, as the API runs it)."""
    events = []
    with threadpool_limits(limits=1, user_api="blas"):
        result = run_to_end(thesis_events(target, params, template), events.append)
    return events, result


@pytest.fixture(scope="module")
def target():
    return ellipsoid_target(5)


@pytest.fixture(scope="module")
def preset():
    return load_preset("thesis")


@pytest.fixture(scope="module")
def small_target():
    """A coarser triangulation of the same ellipsoid, for the short runs."""
    return ellipsoid_target(4)


@pytest.fixture(scope="module")
def short(small_target, preset):
    return run(small_target, preset.with_overrides({"max_steps": SHORT}))


def ball_fields(alpha=0.2, sigma=0.5):
    """The 3.8k ball, its boundary, and the thesis's edge map of the ellipsoid on it."""
    mesh = templates.load_template("3.8k")
    g = SurfaceDistance(ellipsoid_target(4).surface).query(mesh.points).distance
    return mesh, mesh.boundary_vertices(), edge_map(g, sigma, normalise=False)


# -- the preset --------------------------------------------------------------------------------


def test_preset_gives_the_thesis_values_in_absolute_units(target, preset):
    L = target.length_scale
    assert preset.mode == "thesis"
    assert preset.template == "3.8k"
    assert preset.placement.method == "none"
    assert not preset.snap.enabled
    assert not preset.edge.normalise
    assert preset.edge.sigma * L == pytest.approx(0.5, rel=1e-3)
    assert preset.gvf.dt * L**2 == pytest.approx(1e-4, rel=1e-3)
    assert (preset.gvf.alpha, preset.flow.volume_tol, preset.flow.p) == (0.2, 1e-4, 2.0)
    assert preset.smooth.iterations == 5
    assert preset.with_overrides({"p": "0"}).flow.p == 0.0


# -- the pieces --------------------------------------------------------------------------------


def test_gvf_step_is_one_backward_euler_step_of_eq_2_39():
    mesh, bnd, f = ball_fields()
    dt = 1e-4
    U = PseudoTimeGVF(0.2, dt, bnd).step(mesh, f, np.zeros((mesh.n_points, 3)))
    ref = solve_gvf(mesh, f, 0.2, fixed_boundary=bnd, method="pseudo-time", dt=dt, max_steps=1)
    assert ref.stats.steps == 1
    np.testing.assert_allclose(U, ref.U, atol=1e-6 * np.abs(ref.U).max())
    assert np.all(U[bnd] == 0.0)
    assert np.abs(U).max() > 0


def test_gvf_steps_from_the_previous_u_reach_the_steady_gvf():
    mesh, bnd, f = ball_fields()
    steady = solve_gvf(mesh, f, 0.2, fixed_boundary=bnd).U
    gvf = PseudoTimeGVF(0.2, 50.0, bnd)
    U = np.zeros((mesh.n_points, 3))
    changes = []
    for _ in range(30):
        new = gvf.step(mesh, f, U)
        changes.append(np.abs(new - U).max())
        U = new
    assert all(b <= a for a, b in itertools.pairwise(changes[1:]))
    np.testing.assert_allclose(U, steady, atol=1e-5 * np.abs(steady).max())


def test_gvf_step_rejects_bad_parameters():
    with pytest.raises(ParameterError, match="alpha"):
        PseudoTimeGVF(0.0, 1e-4, np.array([0]))
    with pytest.raises(ParameterError, match="dt"):
        PseudoTimeGVF(0.2, -1.0, np.array([0]))


def kuhn_grid(n=6) -> TetMesh:
    return BoxGrid(np.zeros(3), 1.0 / n, (n, n, n)).mesh


def test_local_averaging_keeps_a_regular_grid_and_its_boundary():
    mesh = kuhn_grid()
    out = local_averaging(mesh, 5)
    # Every interior vertex of the Kuhn grid is the centroid of its 14 neighbours.
    np.testing.assert_allclose(out.points, mesh.points, atol=1e-14)
    rng = np.random.default_rng(1)
    interior = np.ones(mesh.n_points, dtype=bool)
    interior[mesh.boundary_vertices()] = False
    noisy = mesh.with_points(
        mesh.points + 0.02 * rng.standard_normal(mesh.points.shape) * interior[:, None]
    )
    errors = [np.abs(local_averaging(noisy, k).points - mesh.points).max() for k in range(4)]
    assert all(b < a for a, b in itertools.pairwise(errors))
    np.testing.assert_array_equal(
        local_averaging(noisy, 5).points[~interior], mesh.points[~interior]
    )
    np.testing.assert_array_equal(local_averaging(noisy, 0).points, noisy.points)
    with pytest.raises(ParameterError, match="passes"):
        local_averaging(mesh, -1)


def test_local_averaging_moves_a_vertex_to_its_neighbours_centroid():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.1, 0.1, 0.1]], float)
    mesh = TetMesh(pts, [[0, 1, 2, 4], [0, 1, 4, 3], [0, 4, 2, 3], [4, 1, 2, 3]])
    free = np.array([False, False, False, False, True])
    out = local_averaging(mesh, 1, free)
    np.testing.assert_allclose(out.points[4], pts[:4].mean(axis=0))


# -- a short run -------------------------------------------------------------------------------


def test_short_run_yields_one_flow_event_per_iteration_and_the_stage_events(short):
    events, result = short
    stages = [e.stage for e in events]
    assert stages == [
        "placement",
        "distance",
        "edge_map",
        "gvf",
        *["flow"] * SHORT,
        "smooth",
        "done",
    ]
    assert all(s in STAGES for s in stages)
    flow = [e for e in events if e.stage == "flow"]
    assert [e.step for e in flow] == list(range(1, SHORT + 1))
    progress = [e.progress for e in events]
    assert progress == sorted(progress)
    assert progress[-1] == 1.0
    for e in flow:
        assert {"volume", "min_quality", "mean_quality", "fit_mean", "fit_max", "tau"} <= set(
            e.scalars
        )
        assert e.scalars["tau"] > 0
        assert e.arrays["quality"].shape == (result.mesh.n_tets,)
    rep = result.report
    assert rep["flow"] == {"steps": SHORT, "stopped_because": "step limit"}
    assert [row["stage"] for row in result.history] == ["flow"] * SHORT + ["smooth"]
    assert {"min", "mean", "inverted"} <= set(rep["quality"])
    assert rep["thesis"]["laplacian"]["passes"] == 5
    assert "snap" not in rep


def test_the_force_is_exactly_zero_on_the_boundary(short):
    events, result = short
    bnd = np.unique(result.facets)
    for e in events:
        if e.stage in ("gvf", "flow"):
            U = e.arrays["U"]
            assert np.all(U[bnd] == 0.0)
            assert np.abs(U).max() > 0
    assert result.report["thesis"]["force_boundary_max"] == 0.0


def test_the_boundary_barely_moves_and_the_fit_error_stays(short, small_target, preset):
    events, result = short
    L = small_target.length_scale
    x0 = events[0].arrays["points"]
    bnd = np.unique(result.facets)
    gap = SurfaceDistance(small_target.surface).query(x0[bnd]).distance
    th = result.report["thesis"]
    # The boundary has to move ~0.2 L to reach the ellipsoid; in the first iterations it moves
    # a small fraction of that, and the fit error barely falls.
    assert th["displacement"]["boundary_max"] < 0.1 * gap.mean()
    assert result.report["fit"]["mean"] > 0.9 * gap.mean()
    assert result.report["fit"]["mean_rel"] > 0.15
    assert gap.mean() / L > 0.15
    # after N iterations the GVF has advanced N dt in pseudo-time, no more
    assert th["gvf_pseudo_time"] == pytest.approx(SHORT * preset.gvf.dt * L**2)


def test_the_thesis_force_is_too_weak_to_move_the_mesh(short, small_target, preset):
    """With the thesis's pseudo-time step the motion is the smoother's own: dividing the force
    by 50 (a 50x smaller GVF step) leaves the iterates practically where they were."""
    events, _ = short
    weak, _ = run(
        small_target, preset.with_overrides({"max_steps": SHORT, "gvf.dt": preset.gvf.dt / 50})
    )
    x0 = events[0].arrays["points"]
    last = [e for e in events if e.stage == "flow"][-1].arrays["points"]
    last_weak = [e for e in weak if e.stage == "flow"][-1].arrays["points"]
    moved = np.abs(last - x0).max()
    assert moved > 0
    assert np.abs(last - last_weak).max() < 1e-2 * moved
    # U carries over from one iteration to the next and grows by one small pseudo-time step
    # each time (a steady or restarted GVF would keep it flat)
    force = np.array([e.scalars["force_max"] for e in events if e.stage == "flow"])
    np.testing.assert_allclose(force / force[0], np.arange(1, SHORT + 1), rtol=0.05)


def test_the_eikonal_option_solves_the_distance_on_the_template(small_target, preset):
    events, result = run(
        small_target, preset.with_overrides({"max_steps": 1, "distance.method": "eikonal"})
    )
    g = next(e for e in events if e.stage == "distance").arrays["g"]
    x0 = events[0].arrays["points"]
    exact = SurfaceDistance(small_target.surface).query(x0).distance
    L = small_target.length_scale
    assert result.report["flow"]["steps"] == 1
    assert np.abs(g - exact).mean() < 0.05 * L
    assert np.abs(g - exact).max() < 0.25 * L
    assert not np.array_equal(g, exact)


def test_an_inverted_mesh_is_reported_not_raised(preset):
    """Thesis mode returns a mesh with inverted cells; check_valid decides about it."""
    target = ellipsoid_target(3)
    mesh = templates.load_template("3.8k")
    interior = np.setdiff1d(np.arange(mesh.n_points), mesh.boundary_vertices())
    a = int(interior[0])
    b = int(mesh.edges[(mesh.edges[:, 0] == a) & np.isin(mesh.edges[:, 1], interior)][0, 1])
    pts = mesh.points.copy()
    pts[[a, b]] = pts[[b, a]]  # cells holding both vertices flip
    tangled = mesh.with_points(pts)
    assert (tangled.quality() <= 0).any()
    params = preset.with_overrides({"max_steps": 3, "smooth.iterations": 0})
    _, result = run(target, params, template=tangled)
    assert result.n_inverted > 0
    assert result.report["quality"]["inverted"] == result.n_inverted
    assert result.report["thesis"]["valid"] is False
    assert result.report["flow"]["steps"] == 3
    with pytest.raises(FitError, match="inverted cells"):
        check_valid(result)
    check_valid(result, allow_invalid=True)


# -- the whole case ----------------------------------------------------------------------------


def semi_axes(mesh: TetMesh) -> np.ndarray:
    return mesh_moments(mesh).axes[0]


@pytest.mark.slow
def test_thesis_mode_stops_on_volume_far_from_the_target_and_default_beats_it(target, preset):
    thesis = fit(target, params=preset, allow_invalid=True)
    default = fit(
        target,
        params=FitParams().with_overrides({"template": "3.8k", "placement.method": "none"}),
    )
    rt, rd = thesis.report, default.report
    # the volume-change stop fires long before the step limit, with the fit error still large
    assert rt["flow"]["stopped_because"] == "relative volume change below volume_tol"
    assert MIN_STEPS < rt["flow"]["steps"] < preset.flow.max_steps
    assert rt["fit"]["mean"] > 10 * rd["fit"]["mean"]
    for key in ("max", "hausdorff_mesh_to_target", "hausdorff_target_to_mesh"):
        assert rt["fit"][key] > 5 * rd["fit"][key], key
    assert abs(rt["volume"]["rel_error"]) > 10 * abs(rd["volume"]["rel_error"])
    assert rd["quality"]["inverted"] <= rt["quality"]["inverted"]
    # The thesis mode's mesh shrank but stayed a ball: its quality is the ball's, and its
    # shape is not the ellipsoid's (semi-axes 0.8 : 0.6), which the default mode's is.
    ax_t, ax_d = semi_axes(thesis.mesh), semi_axes(default.mesh)
    assert ax_t[0] / ax_t[-1] < 1.1
    assert ax_d[0] / ax_d[-1] == pytest.approx(0.8 / 0.6, rel=0.02)
    assert rt["volume"]["mesh"] < 0.5 * templates.load_template("3.8k").volume
