"""The shipped templates (balls, prolate spheroids), their nesting, the automatic choice,
refined templates made on demand, and reading user meshes."""

from __future__ import annotations

import meshio
import numpy as np
import pytest

from lvstudio.engine import templates
from lvstudio.engine.assets import asset_path
from lvstudio.engine.errors import InputError, ParameterError
from lvstudio.engine.locate import prolongation_matrix
from lvstudio.engine.placement import SolidMoments, mesh_moments
from lvstudio.engine.refine import refine_uniform
from lvstudio.engine.surface_io import read_surface
from lvstudio.engine.target import make_target
from lvstudio.engine.templates import (
    SHAPES,
    choose_template,
    load_refinement,
    load_template,
    read_tet_mesh,
    resolve_template,
    save_template,
    semi_axes,
)
from lvstudio.engine.tetmesh import TetMesh, boundary_facets
from lvstudio.engine.validation import ellipsoid_target

SPHERE = 4.0 / 3.0 * np.pi
# size -> (vertex count range of the ball, of the spheroids (graded at 27.6k, so more
# vertices), min mean-ratio floor, min dihedral floor in degrees)
SIZE_FLOORS = {
    "3.8k": ((3600, 4100), (3600, 4100), 0.5, 15.0),
    "27.6k": ((26000, 28700), (30000, 36500), 0.5, 15.0),
}
SHIPPED = [f"{s}-{z}" for s in SHAPES for z in SIZE_FLOORS]
NESTED_FINE = [f"{s}-27.6k" for s in SHAPES if s not in templates.GRADED]


def shape_of(name):
    return name.rsplit("-", 1)[0]


def boundary_edges(m: TetMesh) -> np.ndarray:
    """(k, 2) the distinct edges of the boundary facets, each sorted."""
    f = m.boundary_facets()
    return np.unique(np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)


def radius(points, shape):
    """Normalised radius: 1 on the shape's analytic surface, < 1 inside."""
    u = points / semi_axes(shape)
    return np.sqrt(np.einsum("ij,ij->i", u, u))


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_counts_and_quality(name):
    ball, spheroid, q_floor, dih_floor = SIZE_FLOORS[name.rsplit("-", 1)[1]]
    lo, hi = ball if shape_of(name) == "ball" else spheroid
    m = load_template(name)
    assert lo <= m.n_points <= hi
    assert 4.5 * m.n_points < m.n_tets < 5.5 * m.n_points
    q = m.quality()
    assert q.min() >= q_floor
    assert q.mean() >= 0.88  # the fit must keep >= 0.8 after the deformation
    assert m.min_dihedral_degrees() >= dih_floor
    assert np.all(m.signed_volumes > 0)
    assert len(np.unique(m.tets)) == m.n_points  # no unused vertex


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_template_is_its_analytic_shape(name):
    shape = shape_of(name)
    m = load_template(name)
    b = m.boundary_vertices()
    np.testing.assert_allclose(radius(m.points[b], shape), 1.0, rtol=1e-14)
    inner = np.setdiff1d(np.arange(m.n_points), b)
    assert radius(m.points[inner], shape).max() < 1.0 - 0.01
    # Inscribed polyhedron: a little less than the solid (the thesis's 3.8k ball: 4.16916).
    assert 0.99 * SPHERE < m.volume < SPHERE
    mom = mesh_moments(m)
    np.testing.assert_allclose(mom.centroid, 0.0, atol=0.01)
    axes, directions = mom.axes
    np.testing.assert_allclose(axes, semi_axes(shape), rtol=0.01)
    if SHAPES[shape] > 1:
        assert abs(directions[0, 0]) > 0.9999  # the long axis is x
    # A closed, connected boundary surface of genus 0.
    assert len(b) - len(boundary_edges(m)) + len(m.boundary_facets()) == 2


@pytest.mark.parametrize("name", SHIPPED)
def test_27k_spheroids_are_finer_round_their_poles(name):
    """Graded towards both ends of the long axis (where the base and the apex go), by 1.3 in
    gmsh's size; the ball and the 3.8k templates are uniform."""
    shape = shape_of(name)
    m = load_template(name)
    e = boundary_edges(m)
    x = m.points[e].mean(axis=1)[:, 0]
    length = np.linalg.norm(np.diff(m.points[e], axis=1)[:, 0], axis=1)
    a = semi_axes(shape)[0]
    equator = length[np.abs(x) < 0.1].mean()
    for pole in (length[x > a - 0.4].mean(), length[x < 0.4 - a].mean()):
        if shape not in templates.GRADED or name.endswith("-3.8k"):
            assert pole / equator > 0.9
        else:
            assert pole / equator < 0.87


@pytest.mark.parametrize("shape", list(SHAPES))
def test_finer_template_is_closer_to_the_solid(shape):
    v = [load_template(f"{shape}-{z}").volume for z in SIZE_FLOORS]
    assert SPHERE - v[1] < 0.5 * (SPHERE - v[0])


def test_semi_axes_keep_the_unit_balls_volume():
    for shape, k in SHAPES.items():
        a = semi_axes(shape)
        assert np.prod(a) == pytest.approx(1.0, rel=1e-14)
        assert a[0] / a[1] == pytest.approx(k, rel=1e-14)
        assert a[1] == a[2]
    np.testing.assert_array_equal(semi_axes("ball"), 1.0)


# --- nesting -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NESTED_FINE)
def test_fine_template_is_the_refinement_of_its_coarse_one(name):
    coarse_name, ref = load_refinement(name)
    assert coarse_name == f"{shape_of(name)}-3.8k" == templates.coarse_companion(name)
    coarse, fine = load_template(coarse_name), load_template(name)
    assert ref.mesh is fine
    assert ref.n_coarse == coarse.n_points
    # Topology: exactly the red refinement of the coarse template, numbering included (fine
    # vertex i < n is coarse vertex i, n + j the midpoint of edge j, cell 8k + j in cell k).
    nominal = refine_uniform(coarse)
    np.testing.assert_array_equal(ref.edge_parents, coarse.edges)
    np.testing.assert_array_equal(ref.edge_parents, nominal.edge_parents)
    np.testing.assert_array_equal(fine.tets, nominal.mesh.tets)
    np.testing.assert_array_equal(ref.parent_cell, nominal.parent_cell)
    assert not ref.edge_parents.flags.writeable
    # Geometry: the optimiser moved every vertex by less than a quarter of its coarse edges...
    e = coarse.edges
    length = np.linalg.norm(np.diff(coarse.points[e], axis=1)[:, 0], axis=1)
    h = np.bincount(e.ravel(), np.repeat(length, 2)) / np.bincount(e.ravel())
    h = np.concatenate([h, length])
    moved = np.linalg.norm(fine.points - nominal.mesh.points, axis=1)
    assert np.all(moved < 0.25 * h)
    # ... so every fine cell lies in its parent cell: its centroid (nominally at barycentric
    # coordinates >= 1/8) within 5 %, its vertices within that quarter edge.
    x = coarse.points[coarse.tets][ref.parent_cell]  # (8m, 4, 3)
    J = np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1))
    y = fine.points[fine.tets] - x[:, :1]  # (8m, 4, 3): the four vertices, then the centroid
    y = np.concatenate([y, y.mean(axis=1, keepdims=True)], axis=1)
    lam = np.linalg.solve(J[:, None], y[..., None])[..., 0]
    bary = np.concatenate([1.0 - lam.sum(axis=2, keepdims=True), lam], axis=2)
    assert bary[:, 4].min() > -0.05
    assert bary[:, :4].min() > -0.35


@pytest.mark.parametrize("name", NESTED_FINE)
def test_prolongation_interpolates_at_the_nominal_positions(name):
    coarse_name, ref = load_refinement(name)
    coarse = load_template(coarse_name)
    P = templates.prolongation(name)
    assert P.shape == (ref.mesh.n_points, coarse.n_points)
    np.testing.assert_allclose(np.asarray(P.sum(axis=1)).ravel(), 1.0, rtol=1e-15)
    A = np.array([[1.0, -2.0, 0.5], [0.0, 1.0, 2.0], [3.0, 0.0, -1.0]])
    nominal = refine_uniform(coarse).mesh.points
    np.testing.assert_allclose(P @ (coarse.points @ A.T + 1), nominal @ A.T + 1, atol=1e-14)
    assert abs(templates.prolongation(name, coarse_name) - P).max() == 0
    assert templates.prolongation(coarse_name, coarse_name).nnz == coarse.n_points


@pytest.mark.parametrize("shape", templates.GRADED)
def test_a_graded_template_carries_the_p1_weights_of_its_vertices_in_its_companion(shape):
    fine, coarse = f"{shape}-27.6k", f"{shape}-3.8k"
    assert templates.coarse_companion(fine) == coarse  # flowed, then carried over
    with pytest.raises(InputError, match="is not the refinement"):
        load_refinement(fine)  # not nested in it
    P = templates.prolongation(fine)
    f, c = load_template(fine), load_template(coarse)
    assert abs(P - prolongation_matrix(c, f.points)).max() == 0
    A = np.array([[1.0, -2.0, 0.5], [0.0, 1.0, 2.0], [3.0, 0.0, -1.0]])
    np.testing.assert_allclose(P @ (c.points @ A.T + 1), f.points @ A.T + 1, atol=1e-13)
    assert templates.carried_from(f"{shape}-200k", coarse)
    assert templates.carried_from(f"{shape}-200k", fine)
    assert not templates.carried_from(coarse, fine)


@pytest.mark.parametrize("name", sorted(templates.TEMPLATE_FILES))
def test_the_facts_saved_with_a_template_are_what_this_version_derives(name):
    # They stand in for what a fit would derive (scripts/make_templates.py --facts).
    mesh = load_template(name)
    np.testing.assert_array_equal(mesh.boundary_facets(), boundary_facets(mesh.tets))
    stored, derived = templates.stored_moments(name), mesh_moments(mesh)
    assert stored.volume == pytest.approx(derived.volume, rel=1e-14)
    for key in ("centroid", "covariance", "third"):
        np.testing.assert_allclose(getattr(stored, key), getattr(derived, key), atol=1e-14)


def test_the_ball_sizes_are_nested():
    assert templates.carried_from("200k", "3.8k")
    assert templates.carried_from("ball-27.6k", "ball-27.6k")
    assert not templates.carried_from("ball-3.8k", "ball-27.6k")
    assert not templates.carried_from("ball-27.6k", "prolate2-3.8k")
    assert templates.stored_moments("mesh.vtu") is None  # a user's template has none


def test_refinement_errors():
    with pytest.raises(InputError, match=r"template '3\.8k' is not the refinement"):
        load_refinement("3.8k")
    with pytest.raises(InputError, match=r"'mesh\.vtu' is not the refinement"):
        load_refinement("mesh.vtu")
    with pytest.raises(InputError, match=r"'prolate2-27\.6k' is not carried from 'ball-3\.8k'"):
        templates.prolongation("prolate2-27.6k", "ball-3.8k")
    with pytest.raises(InputError, match=r"template '3\.8k' has no coarse companion"):
        templates.prolongation("3.8k")


def test_aliases_and_memory_cache():
    assert load_template("3.8k") is load_template("ball-3.8k")
    assert load_template("27.6k") is load_template("ball-27.6k")
    assert load_template("prolate2.5") is load_template("prolate2.5-27.6k")
    assert templates.ALIASES["200k"] == templates.ALIASES["refined"] == "ball-200k"
    names = templates.template_names()
    assert names[:3] == ["ball-3.8k", "ball-27.6k", "ball-200k"]
    assert set(names) == set(templates.TEMPLATE_FILES) | set(templates.REFINED)
    assert "prolate1.5-3.8k" in names
    assert "prolate3-200k" in names


def test_coarse_companions():
    assert templates.coarse_companion("ball-27.6k") == "ball-3.8k"
    assert templates.coarse_companion("27.6k") == "ball-3.8k"
    assert templates.coarse_companion("200k") == "ball-3.8k"
    assert templates.coarse_companion("prolate2-27.6k") == "prolate2-3.8k"
    assert templates.coarse_companion("prolate2.5") == "prolate2.5-3.8k"
    assert templates.coarse_companion("prolate3-200k") == "prolate3-3.8k"
    assert templates.coarse_companion("ball-3.8k") is None
    assert templates.coarse_companion("prolate1.5-3.8k") is None
    assert templates.coarse_companion("/some/user/mesh.vtu") is None


def moments_of_axes(axes, rotation=None):
    """The moments of a solid ellipsoid with these semi-axes, rotated."""
    rotation = np.eye(3) if rotation is None else rotation
    cov = rotation @ np.diag(np.square(axes) / 5.0) @ rotation.T
    return SolidMoments(4.0 / 3.0 * np.pi * float(np.prod(axes)), np.zeros(3), cov)


@pytest.fixture(scope="module")
def ct_target():
    ct = asset_path("samples", "wholeheart_ct.off")
    return make_target(read_surface(ct), faces="13036-19553")


def test_choose_template_on_the_ct_lv(ct_target):
    # Its inertia semi-axes are 2.5 : 1.2 : 1 (aspect a1 / sqrt(a2 a3) = 2.28).
    assert templates.aspect_ratio(ct_target.moments) == pytest.approx(2.28, abs=0.01)
    assert choose_template(ct_target.moments) == "prolate2.5-27.6k"
    assert choose_template(ct_target.moments, "3.8k") == "prolate2.5-3.8k"
    assert resolve_template("auto", ct_target.moments) == "prolate2.5-27.6k"
    assert resolve_template("auto-200k", ct_target.moments) == "prolate2.5-200k"


def test_choose_template_on_the_thesis_ellipsoid():
    target = ellipsoid_target(level=3)
    assert choose_template(target.moments) == "ball-27.6k"
    assert resolve_template("auto-3.8k", target.moments) == "ball-3.8k"


@pytest.mark.parametrize("name", SHIPPED)
def test_every_template_chooses_its_own_shape(name):
    m = load_template(name)
    size = name.rsplit("-", 1)[1]
    assert templates.aspect_ratio(mesh_moments(m)) == pytest.approx(
        SHAPES[shape_of(name)], rel=0.01
    )
    assert choose_template(mesh_moments(m), size) == name


@pytest.mark.parametrize(
    ("aspect", "shape"),
    [
        (1.12, "ball"),
        (1.24, "ball"),
        (1.26, "prolate1.5"),
        (1.72, "prolate1.5"),  # the log midpoints: sqrt(3) = 1.732,
        (1.74, "prolate2"),
        (2.22, "prolate2"),  # sqrt(5) = 2.236,
        (2.25, "prolate2.5"),
        (2.73, "prolate2.5"),  # sqrt(7.5) = 2.739
        (2.75, "prolate3"),
        (10.0, "prolate3"),
    ],
)
def test_choose_template_by_aspect_ratio(aspect, shape):
    c, s = np.cos(0.7), np.sin(0.7)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]]
    )
    # The middle and short axes enter through their product only: 3.3 * 3 / 1.1 = 3^2.
    moments = moments_of_axes([3.0 * aspect, 3.3, 3.0 / 1.1], rotation)
    assert templates.aspect_ratio(moments) == pytest.approx(aspect, rel=1e-12)
    assert choose_template(moments) == f"{shape}-27.6k"


def test_auto_names_need_the_target(tmp_path):
    for name in templates.AUTO:
        with pytest.raises(InputError, match=f"template '{name}' is chosen from the target"):
            load_template(name)
    moments = moments_of_axes([1.0, 1.0, 1.0])
    assert resolve_template("3.8k", moments) == "3.8k"
    path = tmp_path / "mesh.vtu"
    assert resolve_template(path, moments) is path
    with pytest.raises(ParameterError, match=r"template size '1k' is not one of 3\.8k, 27\.6k"):
        choose_template(moments, "1k")


# --- read-only arrays, on-demand templates ---------------------------------------------------


def test_templates_are_read_only():
    m = load_template("3.8k")
    with pytest.raises(ValueError, match="read-only"):
        m.points[0, 0] = 5.0


def test_refined_template_is_made_once_and_cached_on_disk(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setitem(templates.REFINED, "prolate2-test", ("prolate2-3.8k", "test-recipe"))
    monkeypatch.setitem(templates.NESTED, "prolate2-test", "prolate2-3.8k")
    made = []
    refine = templates.refine_spheroid

    def quick_refine(mesh, axes):  # one optimisation sweep is enough to test the caching
        made.append(1)
        return refine(mesh, axes, iterations=1)

    monkeypatch.setattr(templates, "refine_spheroid", quick_refine)
    templates.clear_cache()
    try:
        m = load_template("prolate2-test")
        files = list((tmp_path / "lvstudio").glob("prolate2-test-*.npz"))
        assert len(files) == 1
        assert not list((tmp_path / "lvstudio").glob(".*"))  # no temporary file left over
        coarse = load_template("prolate2-3.8k")
        assert m.n_tets == 8 * coarse.n_tets
        b = m.boundary_vertices()
        np.testing.assert_allclose(radius(m.points[b], "prolate2"), 1.0, rtol=1e-14)
        assert m.quality().min() > 0.5
        # Nested like the shipped ones: the relation comes from the coarse connectivity.
        _, ref = load_refinement("prolate2-test")
        np.testing.assert_array_equal(m.tets, refine_uniform(coarse).mesh.tets)
        np.testing.assert_array_equal(ref.edge_parents, coarse.edges)
        assert load_template("prolate2-test") is m  # from memory
        templates.clear_cache()
        again = load_template("prolate2-test")  # from the disk cache
        assert len(made) == 1
        np.testing.assert_array_equal(again.points, m.points)
        np.testing.assert_array_equal(again.tets, m.tets)
        np.testing.assert_array_equal(again.boundary_facets(), boundary_facets(m.tets))
        assert templates.stored_moments("prolate2-test").volume == pytest.approx(m.volume)
        # A damaged cache file is ignored and replaced.
        files[0].write_bytes(b"not a zip")
        templates.clear_cache()
        np.testing.assert_array_equal(load_template("prolate2-test").points, m.points)
        assert len(made) == 2
        templates.clear_cache()
        load_template("prolate2-test")
        assert len(made) == 2
    finally:
        templates.clear_cache()


def test_a_template_made_on_demand_has_its_facts_when_it_cannot_be_cached(
    tmp_path, monkeypatch, caplog
):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))  # no cache directory can be made there
    monkeypatch.setitem(templates.REFINED, "prolate2-test", ("prolate2-3.8k", "test-recipe"))
    monkeypatch.setitem(templates.NESTED, "prolate2-test", "prolate2-3.8k")
    refine = templates.refine_spheroid
    monkeypatch.setattr(templates, "refine_spheroid", lambda m, a: refine(m, a, iterations=1))
    templates.clear_cache()
    try:
        m = load_template("prolate2-test")
        moments = templates.stored_moments("prolate2-test")
    finally:
        templates.clear_cache()
    assert "could not cache prolate2-test" in caplog.text
    np.testing.assert_array_equal(m.boundary_facets(), boundary_facets(m.tets))
    np.testing.assert_allclose(moments.covariance, mesh_moments(m).covariance, atol=1e-14)


@pytest.mark.slow
def test_ball_200k(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    templates.clear_cache()
    try:
        m = load_template("200k")
        mid = load_template("27.6k")
        coarse = load_template("3.8k")
        P = templates.prolongation("200k")  # through ball-27.6k to the companion ball-3.8k
        _, ref = load_refinement("200k")
    finally:
        templates.clear_cache()
    assert 195_000 < m.n_points < 215_000
    q = m.quality()
    assert q.min() >= 0.5
    assert q.mean() >= 0.9
    b = m.boundary_vertices()
    np.testing.assert_allclose(np.linalg.norm(m.points[b], axis=1), 1.0, rtol=1e-14)
    np.testing.assert_array_equal(m.tets, refine_uniform(mid).mesh.tets)
    np.testing.assert_array_equal(ref.edge_parents, mid.edges)
    assert P.shape == (m.n_points, coarse.n_points)
    # Two levels of midpoints of the nominal positions: within two levels of moves.
    assert np.abs(P @ coarse.points - m.points).max() < 0.05


# --- user meshes -------------------------------------------------------------------------

CUBE = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=float,
)
# Five tetrahedra filling the cube, orientations mixed on purpose (cells 1 and 3 inverted).
FIVE = np.array([[0, 1, 3, 4], [2, 1, 3, 6], [1, 4, 5, 6], [4, 3, 6, 7], [1, 3, 4, 6]])


def test_five_tet_cube_fixture_is_mixed():
    vol = TetMesh(CUBE, FIVE).signed_volumes
    assert np.any(vol > 0)
    assert np.any(vol < 0)
    assert np.abs(vol).sum() == pytest.approx(1.0)


@pytest.mark.parametrize("ext", [".vtu", ".msh", ".mesh", ".xdmf"])
def test_read_user_mesh_fixes_orientation_and_drops_extras(tmp_path, ext):
    points = np.vstack([CUBE, [[5.0, 5.0, 5.0]]])  # vertex 8 is used by no tetrahedron
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    path = tmp_path / f"user{ext}"
    kw = {"file_format": "gmsh22", "binary": False} if ext == ".msh" else {}
    meshio.write(path, meshio.Mesh(points, [("triangle", tri), ("tetra", FIVE)]), **kw)
    m = read_tet_mesh(path)
    assert m.n_points == 8
    assert m.n_tets == 5
    assert np.all(m.signed_volumes > 0)
    assert m.volume == pytest.approx(1.0)
    np.testing.assert_allclose(m.points, CUBE)
    np.testing.assert_array_equal(np.sort(m.tets, axis=1), np.sort(FIVE, axis=1))
    assert load_template(path).n_tets == 5  # load_template reads paths too
    assert load_template(str(path)).n_tets == 5


def test_read_template_npz_round_trip(tmp_path):
    m = load_template("3.8k")
    path = tmp_path / "copy.npz"
    save_template(m, path)
    back = read_tet_mesh(path)
    np.testing.assert_array_equal(back.points, m.points)
    np.testing.assert_array_equal(back.tets, m.tets)


def write(tmp_path, points, cells, name="bad.vtu"):
    path = tmp_path / name
    meshio.write(path, meshio.Mesh(points, cells))
    return path


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"nope\.vtu: no such file"):
        load_template(tmp_path / "nope.vtu")
    with pytest.raises(InputError, match="no such file"):
        load_template("ball-1k")  # neither a template name nor a file


def test_mesh_without_tetrahedra(tmp_path):
    path = write(tmp_path, CUBE, [("triangle", np.array([[0, 1, 2]]))], "surface.vtu")
    with pytest.raises(InputError, match=r"surface\.vtu: no tetrahedra \(cell types: triangle\)"):
        read_tet_mesh(path)


def test_unreadable_file(tmp_path):
    path = tmp_path / "garbage.vtu"
    path.write_text("this is not a mesh")
    with pytest.raises(InputError, match=r"garbage\.vtu: cannot read a mesh"):
        read_tet_mesh(path)
    npz = tmp_path / "garbage.npz"
    np.savez(npz, nothing=np.zeros(3))
    with pytest.raises(InputError, match=r"garbage\.npz: not a template mesh"):
        read_tet_mesh(npz)
    odd = tmp_path / "mesh.foo"
    odd.write_text("")
    with pytest.raises(InputError, match=r"mesh\.foo: unknown mesh format '\.foo'"):
        read_tet_mesh(odd)


def test_degenerate_cell(tmp_path):
    tets = np.vstack([FIVE, [[0, 1, 2, 3]]])  # the bottom square: zero volume
    path = write(tmp_path, CUBE, [("tetra", tets)])
    with pytest.raises(InputError, match=r"bad\.vtu: 1 degenerate cell\(s\), e\.g\. cell 5"):
        read_tet_mesh(path)


def test_overlapping_cells(tmp_path):
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.1, 0.1, 0.1]], float)
    # Both cells lie on the origin's side of their shared face (1, 2, 3): they overlap.
    path = write(tmp_path, points, [("tetra", np.array([[0, 1, 2, 3], [4, 1, 2, 3]]))])
    with pytest.raises(InputError, match=r"bad\.vtu: cells 0 and 1 overlap"):
        read_tet_mesh(path)


def test_face_shared_by_three_cells(tmp_path):
    points = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1], [0.2, 0.2, 0.5]], float
    )
    tets = np.array([[0, 1, 2, 3], [0, 1, 2, 4], [0, 1, 2, 5]])
    path = write(tmp_path, points, [("tetra", tets)])
    with pytest.raises(InputError, match=r"face \[0, 1, 2\] is shared by more than two cells"):
        read_tet_mesh(path)
