"""Flips: each kind replaces poor cells by better ones on the same vertices, fills the same
region, keeps the boundary's tags and rims, and never lowers the minimum quality."""

from __future__ import annotations

import numpy as np
import pytest

from lvstudio.engine.flips import flip_poor_cells
from lvstudio.engine.templates import load_template
from lvstudio.engine.tetmesh import TetMesh, boundary_facets, unique_edges


def ring(n: int, z: float = 0.0, radius: float = 1.0, phase: float = 90.0) -> np.ndarray:
    t = np.radians(phase + 360.0 * np.arange(n) / n)
    return np.column_stack([radius * np.cos(t), radius * np.sin(t), np.full(n, z)])


def keyed(facets: np.ndarray, tags: np.ndarray) -> dict:
    return {tuple(sorted(f)): int(t) for f, t in zip(facets.tolist(), tags, strict=True)}


def tagged(mesh: TetMesh, tag_of) -> np.ndarray:
    """Tags of ``mesh``'s boundary facets: ``tag_of(centroid (3,))``."""
    return np.array([tag_of(c) for c in mesh.points[mesh.boundary_facets()].mean(axis=1)])


def flat(c):
    return int(abs(c[2]) < 1e-12)


def test_a_long_edge_with_three_cells_round_it_becomes_two_cells():
    # Edge ab (length 2.4) with the ring c0 c1 c2 round it (circumradius 1): three thin cells.
    pts = np.vstack([[0, 0, 1.2], [0, 0, -1.2], ring(3)])
    mesh = TetMesh(pts, [[0, 1, 3, 2], [0, 1, 4, 3], [0, 1, 2, 4]])
    out, _, info = flip_poor_cells(mesh, np.zeros(len(mesh.boundary_facets()), int), 1.0)
    assert (info.edges, info.faces) == (1, 0)
    assert out.n_tets == 2
    assert not any({0, 1} <= set(t) for t in out.tets.tolist())
    assert out.quality().min() > 0.9 > 0.67 > mesh.quality().max()
    assert out.volume == pytest.approx(mesh.volume, rel=1e-12)


def test_two_flat_cells_on_a_face_become_three_round_their_apexes():
    pts = np.vstack([[0, 0, 0.3], [0, 0, -0.3], ring(3)])
    d, e, p, q, r = range(5)
    mesh = TetMesh(pts, [[p, q, r, d], [r, q, p, e]])
    out, _, info = flip_poor_cells(mesh, np.zeros(6, int), 1.0)
    assert (info.edges, info.faces) == (0, 1)
    assert out.n_tets == 3
    assert all({d, e} <= set(t) for t in out.tets.tolist())
    assert out.quality().min() > 0.63 > 0.53 > mesh.quality().max()
    assert out.volume == pytest.approx(mesh.volume, rel=1e-12)


def rhombus(lift: float = 0.0) -> TetMesh:
    """Two cells on a long boundary edge ab: the flat rhombus a c0 b c1 (its c1 corner raised
    by ``lift``) under the apex d."""
    pts = np.array([[-1, 0, 0], [1, 0, 0], [0, -0.3, 0], [0, 0.3, lift], [0, 0, 0.5]], float)
    a, b, c0, c1, d = range(5)
    return TetMesh(pts, [[a, b, d, c0], [a, b, c1, d]])


def test_a_long_boundary_edge_on_a_flat_stretch_is_swapped_for_the_short_diagonal():
    mesh = rhombus()
    tags = tagged(mesh, flat)
    out, new_tags, info = flip_poor_cells(mesh, tags, 1.0)
    assert info.boundary_edges == 1
    assert {0, 1} not in [set(e) for e in unique_edges(out.tets).tolist()]
    bottom = {f for f, t in keyed(out.boundary_facets(), new_tags).items() if t == 1}
    assert bottom == {(0, 2, 3), (1, 2, 3)}
    assert out.quality().min() > mesh.quality().max()
    assert out.volume == pytest.approx(mesh.volume, rel=1e-12)


def test_a_flat_cell_on_the_boundary_is_taken_off():
    # A sliver lying on two cells: its boundary edge ab has no other cell round it.
    pts = np.array([[-1, 0, 0.02], [1, 0, 0.02], [0, -0.3, 0], [0, 0.3, 0], [0, 0, -0.5]])
    cells = np.array([[0, 1, 2, 3], [0, 2, 3, 4], [1, 2, 3, 4]])
    flip = TetMesh(pts, cells.copy()).signed_volumes < 0
    cells[flip] = cells[flip][:, [1, 0, 2, 3]]
    mesh = TetMesh(pts, cells)
    out, new_tags, info = flip_poor_cells(mesh, tagged(mesh, lambda c: int(c[2] > -0.01)), 0.1)
    assert info.boundary_edges == 1
    assert out.n_tets == 2
    top = {f for f, t in keyed(out.boundary_facets(), new_tags).items() if t == 1}
    assert top == {(0, 2, 3), (1, 2, 3)}
    assert out.volume == pytest.approx(mesh.volume - abs(mesh.signed_volumes[0]), rel=1e-12)


@pytest.mark.parametrize("why", ["crease", "rim"])
def test_a_boundary_edge_at_a_crease_or_a_rim_stays(why):
    mesh = rhombus(lift=0.1 if why == "crease" else 0.0)  # 18 degrees
    if why == "crease":
        tags = np.ones(len(mesh.boundary_facets()), int)
    else:
        tags = tagged(mesh, lambda c: int(abs(c[2]) < 1e-12) * (1 + int(c[1] > 0)))
    out, new_tags, _ = flip_poor_cells(mesh, tags, 1.0)
    assert keyed(out.boundary_facets(), new_tags) == keyed(mesh.boundary_facets(), tags)


def euler_characteristic(tets: np.ndarray) -> int:
    faces = np.sort(
        np.concatenate(
            [tets[:, [1, 2, 3]], tets[:, [0, 2, 3]], tets[:, [0, 1, 3]], tets[:, [0, 1, 2]]]
        ),
        axis=1,
    )
    n_faces = len(np.unique(faces, axis=0))
    return len(np.unique(tets)) - len(unique_edges(tets)) + n_faces - len(tets)


@pytest.fixture(scope="module")
def shaken() -> TetMesh:
    """The 3.8k ball with its interior vertices moved at random: many poor cells."""
    ball = load_template("ball-3.8k")
    rng = np.random.default_rng(3)
    inner = np.setdiff1d(np.arange(ball.n_points), ball.boundary_vertices())
    pts = ball.points.copy()
    h = np.linalg.norm(np.diff(ball.points[unique_edges(ball.tets)], axis=1), axis=2).mean()
    for _ in range(20):
        trial = pts.copy()
        trial[inner] += rng.normal(scale=0.05 * h, size=(len(inner), 3))
        if (ball.with_points(trial).quality() > 0).all():
            pts = trial
    return ball.with_points(pts)


def test_flipping_a_shaken_ball_keeps_a_valid_ball_and_raises_its_worst_cells(shaken):
    tags = tagged(shaken, lambda c: int(c[2] > 0))
    out, new_tags, info = flip_poor_cells(shaken, tags, 0.4)
    q0, q1 = shaken.quality(), out.quality()
    assert info.flips > 10
    assert q1.min() > q0.min()
    assert info.min_after == pytest.approx(q1.min())
    assert (q1 < 0.4).sum() < (q0 < 0.4).sum()
    # The same vertices fill the same ball: every vertex is used, every face has one cell on
    # each side or is on the boundary (and the boundary is closed), and it is still a ball.
    # Contractions leave their merged-away vertices unused, and only interior ones.
    unused = np.setdiff1d(np.arange(shaken.n_points), out.tets)
    assert len(unused) == info.contractions
    assert not np.isin(unused, shaken.boundary_vertices()).any()
    small = out.compacted()
    assert small.n_points == shaken.n_points - info.contractions
    assert small.volume == pytest.approx(out.volume, rel=1e-12)
    assert euler_characteristic(small.tets) == 1
    assert len(boundary_facets(out.tets)) == len(shaken.boundary_facets())
    assert out.volume == pytest.approx(shaken.volume, rel=1e-3)
    # The boundary's regions keep their area.
    for t in (0, 1):
        assert area(out, new_tags == t) == pytest.approx(area(shaken, tags == t), rel=1e-3)


def area(mesh: TetMesh, which: np.ndarray) -> float:
    f = mesh.points[mesh.boundary_facets()[which]]
    return 0.5 * np.linalg.norm(np.cross(f[:, 1] - f[:, 0], f[:, 2] - f[:, 0]), axis=1).sum()


def test_an_interior_vertex_crowding_a_neighbour_is_merged_into_it():
    ball = load_template("ball-3.8k")
    inner = np.setdiff1d(np.arange(ball.n_points), ball.boundary_vertices())
    edges = unique_edges(ball.tets)
    u, v = edges[np.isin(edges, inner).all(axis=1)][0]
    pts = ball.points.copy()
    pts[v] = pts[u] + 0.05 * (pts[v] - pts[u])
    crowded = ball.with_points(pts)
    out, _, info = flip_poor_cells(crowded, np.zeros(len(ball.boundary_facets()), int), 0.3)
    assert info.contractions >= 1
    assert not np.isin([u, v], out.tets).all()
    assert out.quality().min() > 2 * crowded.quality().min()
    assert out.volume == pytest.approx(ball.volume, rel=1e-12)


def test_flipping_is_deterministic_and_does_nothing_above_the_threshold(shaken):
    tags = np.zeros(len(shaken.boundary_facets()), int)
    one, two = (flip_poor_cells(shaken, tags, 0.4)[0] for _ in range(2))
    assert np.array_equal(one.tets, two.tets)
    same, _, info = flip_poor_cells(shaken, tags, shaken.quality().min())
    assert info.flips == 0
    assert same is shaken
