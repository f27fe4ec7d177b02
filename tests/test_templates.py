"""The shipped template balls, refined templates made on demand, and reading user meshes."""

from __future__ import annotations

import meshio
import numpy as np
import pytest

from lvstudio.engine import templates
from lvstudio.engine.errors import InputError
from lvstudio.engine.refine import refine_ball
from lvstudio.engine.templates import load_template, read_tet_mesh, save_template
from lvstudio.engine.tetmesh import TetMesh

SPHERE = 4.0 / 3.0 * np.pi

# name -> (vertex count range, min mean-ratio floor, min dihedral floor in degrees)
SHIPPED = {
    "ball-3.8k": ((3600, 4100), 0.4, 15.0),
    "ball-27.6k": ((26500, 28700), 0.4, 15.0),
}


@pytest.mark.parametrize("name", list(SHIPPED))
def test_shipped_ball_counts_and_quality(name):
    (lo, hi), q_floor, dih_floor = SHIPPED[name]
    m = load_template(name)
    assert lo <= m.n_points <= hi
    assert 4.5 * m.n_points < m.n_tets < 5.5 * m.n_points
    q = m.quality()
    assert q.min() >= q_floor
    assert q.mean() >= 0.88  # the fit must keep >= 0.8 after the deformation
    assert m.min_dihedral_degrees() >= dih_floor
    assert np.all(m.signed_volumes > 0)
    assert len(np.unique(m.tets)) == m.n_points  # no unused vertex


@pytest.mark.parametrize("name", list(SHIPPED))
def test_shipped_ball_is_the_unit_ball(name):
    m = load_template(name)
    b = m.boundary_vertices()
    np.testing.assert_allclose(np.linalg.norm(m.points[b], axis=1), 1.0, rtol=1e-15)
    inner = np.setdiff1d(np.arange(m.n_points), b)
    assert np.linalg.norm(m.points[inner], axis=1).max() < 1.0 - 0.01
    # Inscribed polyhedron: a little less than the ball (the thesis's 3.8k ball: 4.16916).
    assert 0.99 * SPHERE < m.volume < SPHERE
    np.testing.assert_allclose(m.points.mean(axis=0), 0.0, atol=0.01)
    # A closed, connected boundary surface of genus 0.
    f = m.boundary_facets()
    e = np.unique(np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)
    assert len(b) - len(e) + len(f) == 2


def test_finer_template_is_closer_to_the_sphere():
    v = [load_template(n).volume for n in SHIPPED]
    assert SPHERE - v[1] < 0.5 * (SPHERE - v[0])


def test_aliases_and_memory_cache():
    assert load_template("3.8k") is load_template("ball-3.8k")
    assert load_template("27.6k") is load_template("ball-27.6k")
    assert templates.ALIASES["200k"] == templates.ALIASES["refined"] == "ball-200k"
    assert templates.template_names() == ["ball-3.8k", "ball-27.6k", "ball-200k"]


def test_coarse_companions():
    assert templates.coarse_companion("ball-27.6k") == "ball-3.8k"
    assert templates.coarse_companion("27.6k") == "ball-3.8k"
    assert templates.coarse_companion("200k") == "ball-3.8k"
    assert templates.coarse_companion("ball-3.8k") is None
    assert templates.coarse_companion("/some/user/mesh.vtu") is None


def test_templates_are_read_only():
    m = load_template("3.8k")
    with pytest.raises(ValueError, match="read-only"):
        m.points[0, 0] = 5.0


def test_refined_template_is_made_once_and_cached_on_disk(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setitem(templates.REFINED, "ball-test", ("ball-3.8k", "test-recipe"))
    made = []

    def quick_refine(mesh):  # one optimisation sweep is enough to test the caching
        made.append(1)
        return refine_ball(mesh, iterations=1)

    monkeypatch.setattr(templates, "refine_ball", quick_refine)
    templates.clear_cache()
    try:
        m = load_template("ball-test")
        files = list((tmp_path / "lvstudio").glob("ball-test-*.npz"))
        assert len(files) == 1
        assert not list((tmp_path / "lvstudio").glob(".*"))  # no temporary file left over
        coarse = load_template("ball-3.8k")
        assert m.n_tets == 8 * coarse.n_tets
        b = m.boundary_vertices()
        np.testing.assert_allclose(np.linalg.norm(m.points[b], axis=1), 1.0, rtol=1e-14)
        assert load_template("ball-test") is m  # from memory
        templates.clear_cache()
        again = load_template("ball-test")  # from the disk cache
        assert len(made) == 1
        np.testing.assert_array_equal(again.points, m.points)
        np.testing.assert_array_equal(again.tets, m.tets)
        # A damaged cache file is ignored and replaced.
        files[0].write_bytes(b"not a zip")
        templates.clear_cache()
        np.testing.assert_array_equal(load_template("ball-test").points, m.points)
        assert len(made) == 2
        templates.clear_cache()
        load_template("ball-test")
        assert len(made) == 2
    finally:
        templates.clear_cache()


@pytest.mark.slow
def test_ball_200k(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    templates.clear_cache()
    try:
        m = load_template("200k")
    finally:
        templates.clear_cache()
    assert 195_000 < m.n_points < 215_000
    q = m.quality()
    assert q.min() >= 0.4
    assert q.mean() >= 0.9
    b = m.boundary_vertices()
    np.testing.assert_allclose(np.linalg.norm(m.points[b], axis=1), 1.0, rtol=1e-14)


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
