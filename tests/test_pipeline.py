"""One frame's fit end to end: the issue-3 floors on the thesis's ellipsoid, valid and correctly
tagged meshes of the CT and phantom LVs, and invariance to units, translation and rotation.

Fits use the 3.8k-class templates (about 6 s each); the shared ones are in ``conftest.py``.
"""

from __future__ import annotations

import meshio
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from lvstudio.api import fit
from lvstudio.engine.distance import SurfaceDistance
from lvstudio.engine.surface import WALL, Surface
from lvstudio.engine.surface_io import read_surface
from lvstudio.engine.target import make_target
from lvstudio.engine.tetmesh import TetMesh, boundary_facets, mean_ratio
from lvstudio.engine.validation import VOLUME, distance_to_ellipsoid, ellipsoid_target

FITS = ["ct_fit", "phantom_fit"]
#: The thesis ellipsoid's length scale, the volume-equivalent diameter.
L_ELLIPSOID = (6 * VOLUME / np.pi) ** (1 / 3)


def facet_normals(points: np.ndarray, facets: np.ndarray) -> np.ndarray:
    t = points[facets]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def rows(a: np.ndarray) -> set:
    return {tuple(r) for r in np.sort(a, axis=1).tolist()}


# -- issue 3: the thesis's validation case at 3.8k ----------------------------------------------


@pytest.fixture(scope="module")
def ellipsoid_mesh(ellipsoid_validation) -> TetMesh:
    run, folder = ellipsoid_validation
    assert run.code == 0, run.stderr
    m = meshio.read(folder / "ellipsoid.vtu")
    return TetMesh(m.points, m.get_cells_type("tetra"))


def test_ellipsoid_boundary_is_on_the_analytic_ellipsoid(ellipsoid_mesh):
    bv = np.unique(boundary_facets(ellipsoid_mesh.tets))
    d = distance_to_ellipsoid(ellipsoid_mesh.points[bv])
    assert d.max() <= 1e-3 * L_ELLIPSOID


def test_ellipsoid_target_is_covered(ellipsoid_mesh):
    surface = Surface(ellipsoid_mesh.points, boundary_facets(ellipsoid_mesh.tets))
    target = ellipsoid_target(6).surface
    probe = np.concatenate([target.points, target.triangles.mean(axis=1)])
    assert SurfaceDistance(surface).query(probe).distance.max() <= 5e-3 * L_ELLIPSOID


def test_ellipsoid_volume_and_quality_meet_the_floors(ellipsoid_mesh, ellipsoid_validation):
    assert ellipsoid_mesh.volume == pytest.approx(VOLUME, rel=3e-3)
    q = mean_ratio(ellipsoid_mesh.points, ellipsoid_mesh.tets)
    assert (q > 0).all()
    assert q.min() >= 0.3
    assert q.mean() >= 0.8
    run, _ = ellipsoid_validation
    assert "inverted 0" in run.stdout


# -- issues 7 and 8: valid, tagged meshes of real-shaped ventricles ---------------------------


@pytest.mark.parametrize("name", FITS)
def test_fit_has_no_inverted_cell(request, name):
    res = request.getfixturevalue(name).result
    q = mean_ratio(res.mesh.points, res.mesh.tets)
    np.testing.assert_array_equal(res.quality, q)
    assert res.n_inverted == res.report["quality"]["inverted"] == int((q <= 0).sum())
    assert res.n_inverted == 0


@pytest.mark.parametrize("name", FITS)
def test_facets_are_the_outward_boundary(request, name):
    res = request.getfixturevalue(name).result
    assert rows(res.facets) == rows(res.mesh.boundary_facets())
    assert res.facet_tags.shape == (len(res.facets),)
    # Outward: the divergence theorem over the facets gives the mesh's own volume.
    t = res.mesh.points[res.facets]
    enclosed = np.einsum("ij,ij->", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0
    assert enclosed == pytest.approx(res.mesh.volume, rel=1e-10)


@pytest.mark.parametrize("name", FITS)
def test_no_boundary_facet_is_folded_against_the_target(request, name):
    # The boundary map's relaxation and coverage pulls undo their moves around any facet they
    # turn over (test_boundary_map); this checks the whole fit's output.
    rec = request.getfixturevalue(name)
    res, surf = rec.result, rec.target.surface
    # The target's normal at the point nearest each facet's centre; where that point is on an
    # edge (a crease the facet bridges), the edge's pseudo-normal, not either face's.
    n = SurfaceDistance(surf).normals(res.mesh.points[res.facets].mean(axis=1))
    dots = np.einsum("ij,ij->i", facet_normals(res.mesh.points, res.facets), n)
    assert (dots > 0).all(), f"{int((dots <= 0).sum())} facets face against the target"


@pytest.mark.parametrize("name", FITS)
def test_every_cap_facet_lies_on_its_cap(request, name):
    rec = request.getfixturevalue(name)
    res, target = rec.result, rec.target
    assert res.markers == target.markers
    assert set(np.unique(res.facet_tags)) == set(target.markers)  # every tag is used
    caps = res.facet_tags > WALL
    centroids = res.mesh.points[res.facets[caps]].mean(axis=1)
    near = SurfaceDistance(target.surface).query(centroids).face
    np.testing.assert_array_equal(target.surface.face_tags[near], res.facet_tags[caps])


@pytest.mark.parametrize("name", FITS)
def test_volume_and_boundary_fit(request, name):
    rec = request.getfixturevalue(name)
    res, target = rec.result, rec.target
    rep = res.report
    # Issue 8's floor: enclosed volume within 0.5 % of the capped target's.
    assert res.mesh.volume == pytest.approx(target.volume, rel=5e-3)
    assert rep["volume"]["mesh"] == pytest.approx(res.mesh.volume, rel=1e-12)
    assert rep["volume"]["target"] == pytest.approx(target.volume, rel=1e-12)
    # Boundary vertices sit on the target up to the reported volume-matching offset along
    # their normals, which is a small part of an edge.
    bv = np.unique(res.facets)
    d = SurfaceDistance(target.surface).query(res.mesh.points[bv]).distance
    offset = abs(rep["snap"]["volume_offset"])
    assert d.max() <= 1.01 * offset + 1e-9 * target.length_scale
    edges = res.mesh.points[res.facets] - res.mesh.points[np.roll(res.facets, 1, axis=1)]
    assert offset < 0.1 * np.linalg.norm(edges, axis=2).mean()
    # The fit-error map: that distance on the boundary, NaN inside.
    np.testing.assert_allclose(res.fit_error[bv], d, rtol=1e-12, atol=0)
    inside = np.setdiff1d(np.arange(res.mesh.n_points), bv)
    assert np.isnan(res.fit_error[inside]).all()
    assert rep["fit"]["max"] == pytest.approx(d.max(), rel=1e-12)


@pytest.mark.parametrize("name", FITS)
def test_report_figures_are_consistent(request, name):
    rec = request.getfixturevalue(name)
    rep, res = rec.result.report, rec.result
    L = rec.target.length_scale
    f, q = rep["fit"], rep["quality"]
    assert f["length_scale"] == pytest.approx(L)
    for key in ("mean", "max", "hausdorff_mesh_to_target", "hausdorff_target_to_mesh"):
        assert f[f"{key}_rel"] == pytest.approx(f[key] / L)
    assert f["hausdorff_mesh_to_target"] >= f["max"]  # it samples the vertices too
    assert q["min"] <= q["p1"] <= q["mean"]
    assert q["min"] == pytest.approx(res.quality.min())
    assert q["p1"] == pytest.approx(np.percentile(res.quality, 1))
    assert 0 < q["min_dihedral_deg"] < 70.53  # below the regular tetrahedron's
    assert rep["mesh"] == {
        "n_points": res.mesh.n_points,
        "n_tets": res.mesh.n_tets,
        "n_facets": len(res.facets),
    }


# -- units and placement ----------------------------------------------------------------------


def _transformed_fit(rec, transform, overrides) -> object:
    """The fit of the same selection of the same file with its points mapped by
    ``transform`` (inverted cells allowed, so that tests can report them)."""
    source = read_surface(rec.target.surface.path)
    target = make_target(source.replace(points=transform(source.points)), rec.target.selection)
    assert target.surface.n_faces == rec.target.surface.n_faces
    return fit(target, overrides=overrides, allow_invalid=True)


@pytest.mark.slow  # one more fit each, ~5 s
@pytest.mark.parametrize("name", ["phantom_fit", "ct_fit"])
def test_units_the_same_lv_scaled_by_1000_gives_the_mesh_scaled_by_1000(request, name, quick):
    rec = request.getfixturevalue(name)
    base = rec.result
    big = _transformed_fit(rec, lambda x: 1000.0 * x, quick)
    np.testing.assert_array_equal(big.mesh.tets, base.mesh.tets)
    np.testing.assert_array_equal(big.facet_tags, base.facet_tags)
    scale = 1000.0 * rec.target.length_scale
    np.testing.assert_allclose(
        big.mesh.points, 1000.0 * base.mesh.points, rtol=0, atol=1e-6 * scale
    )
    for key in ("min", "mean", "p1", "min_dihedral_deg"):
        assert big.report["quality"][key] == pytest.approx(base.report["quality"][key], rel=1e-6)
    for key in ("max_rel", "hausdorff_target_to_mesh_rel", "hausdorff_mesh_to_target_rel"):
        assert big.report["fit"][key] == pytest.approx(base.report["fit"][key], rel=1e-4)
    assert big.report["flow"] == base.report["flow"]


ROTATION = Rotation.from_euler("xyz", [30, -50, 70], degrees=True).as_matrix()


@pytest.fixture(scope="module")
def rotated(request, quick):
    """``(recorded fit, fit of the same LV rotated about its centroid and moved by 3 L, the
    motion)``; ``request.param`` names the recorded fit."""
    rec = request.getfixturevalue(request.param)
    c = rec.target.moments.centroid
    shift = np.array([3.0, -2.0, 1.0]) * rec.target.length_scale

    def move(x):
        return (x - c) @ ROTATION.T + c + shift

    return rec, _transformed_fit(rec, move, quick), move


@pytest.mark.parametrize("rotated", FITS, indirect=True)
def test_rotated_target_gives_the_same_fit_quality(rotated):
    rec, moved, _ = rotated
    a, b = rec.result.report, moved.report
    assert moved.n_inverted == 0
    assert b["quality"]["mean"] == pytest.approx(a["quality"]["mean"], abs=0.01)
    assert b["quality"]["p1"] == pytest.approx(a["quality"]["p1"], abs=0.05)
    assert b["volume"]["rel_error"] == pytest.approx(a["volume"]["rel_error"], abs=1e-3)
    for key in ("max_rel", "hausdorff_target_to_mesh_rel", "hausdorff_mesh_to_target_rel"):
        lo, hi = sorted([a["fit"][key], b["fit"][key]])
        # The chordal Hausdorff of a 3.8k mesh on a sharp-rimmed LV is decided by where single
        # vertices land, which the axis-aligned background grid moves: measured 1.5 vs 2.3 %
        # of L for the CT LV and its rotated copy.
        assert lo >= 0.6 * hi, key


@pytest.mark.parametrize("rotated", ["ct_fit", "phantom_fit"], indirect=True)
def test_rotated_target_gives_the_same_worst_cell(rotated):
    rec, moved, _ = rotated
    # The worst cell sits next to a rim whatever the orientation; the last optimisation pass
    # works on the worst cells until their minimum stops rising (it stopped at 0.064 vs 0.043
    # for the phantom frame and its rotated copy before it did).
    lo, hi = sorted([rec.result.report["quality"]["min"], moved.report["quality"]["min"]])
    assert lo >= 0.75 * hi


@pytest.mark.parametrize("rotated", ["ct_fit", "phantom_fit"], indirect=True)
def test_rotated_target_gives_the_rotated_mesh(rotated):
    rec, moved, move = rotated
    L = rec.target.length_scale
    # The flips and contractions of the two fits need not be the same, so their vertices are
    # compared as sets: each one's distance to the nearest of the other mesh's.
    a, b = moved.mesh.points, move(rec.result.mesh.points)
    d = np.concatenate([cKDTree(a).query(b)[0], cKDTree(b).query(a)[0]])
    # The background grid stays axis-aligned, so the rotated fit is not exact: most vertices
    # must follow closely, all but a few within a tenth of L.
    assert abs(len(a) - len(b)) <= 0.01 * len(a)
    assert np.median(d) <= 1e-2 * L
    assert np.percentile(d, 99) <= 0.1 * L


def tag_areas(res) -> dict[int, float]:
    f = res.mesh.points[res.facets]
    a = 0.5 * np.linalg.norm(np.cross(f[:, 1] - f[:, 0], f[:, 2] - f[:, 0]), axis=1)
    return {int(t): float(a[res.facet_tags == t].sum()) for t in np.unique(res.facet_tags)}


def test_flips_raise_the_worst_cell_and_keep_the_boundary_and_its_regions(phantom_fit, quick):
    res = phantom_fit.result
    assert sum(f["flips"] for f in res.report["flips"]) > 0
    plain = fit(phantom_fit.target, overrides=quick | {"smooth.flips": False})
    assert plain.report["flips"] == []
    assert res.mesh.n_tets != plain.mesh.n_tets or (res.mesh.tets != plain.mesh.tets).any()
    assert res.quality.min() > plain.quality.min()
    # As many vertices on the boundary (a contraction merges interior ones only), the
    # regions the same area.
    assert len(np.unique(res.facets)) == len(np.unique(plain.facets))
    assert res.mesh.n_points == plain.mesh.n_points - res.report["flips"][0]["contractions"] - (
        res.report["flips"][1]["contractions"] if len(res.report["flips"]) > 1 else 0
    )
    for tag, area in tag_areas(plain).items():
        assert tag_areas(res)[tag] == pytest.approx(area, rel=1e-3)
