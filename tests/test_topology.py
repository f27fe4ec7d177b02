"""Surface topology: edges, components, loops, manifoldness, orientation and the report."""

import json

import numpy as np
import pytest
import trimesh

from lvstudio.engine.surface import Surface
from lvstudio.engine.topology import (
    boundary_cycles,
    boundary_loops,
    degenerate_faces,
    edge_table,
    face_components,
    half_edges,
    non_manifold_vertices,
    orient_faces,
    surface_report,
)

TET = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
TET_POINTS = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])


def sphere(subdivisions=3, center=(0, 0, 0)):
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    return ico.vertices + center, np.asarray(ico.faces, dtype=np.int64)


def grid_with_hole(n=8, hole=(3, 5)):
    """Unit square sheet in z = 0 (normals +z) of n x n cells, cells hole x hole removed."""
    x, y = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1) / n
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    keep = ~((i >= hole[0]) & (i < hole[1]) & (j >= hole[0]) & (j < hole[1]))
    i, j = i[keep], j[keep]
    v = lambda a, b: a * (n + 1) + b  # noqa: E731
    faces = np.concatenate(
        [
            np.stack([v(i, j), v(i + 1, j), v(i + 1, j + 1)], 1),
            np.stack([v(i, j), v(i + 1, j + 1), v(i, j + 1)], 1),
        ]
    )
    return pts, faces


def test_edge_table_of_a_tetrahedron():
    t = edge_table(TET)
    assert t.edges.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    assert t.counts.tolist() == [2] * 6
    he = half_edges(TET)
    np.testing.assert_array_equal(t.edges[t.half_edge_edge], np.sort(he, axis=1))
    assert t.incidence.shape == (6, 4)
    np.testing.assert_array_equal(t.incidence.sum(axis=1).A1, t.counts)
    np.testing.assert_array_equal(t.incidence.sum(axis=0).A1, [3] * 4)
    assert t.boundary.size == 0
    assert t.non_manifold.size == 0


def test_components_connect_through_edges_not_vertices():
    p1, f1 = sphere(1)
    # Second sphere shares vertex 0 of the first only: still a separate component.
    p2, f2 = sphere(1, center=2 * p1[0])
    f2 = f2 + len(p1)
    pts = np.concatenate([p1, p2])
    f2[f2 == len(p1) + np.argmin(np.linalg.norm(p2 - p1[0], axis=1))] = 0
    faces = np.concatenate([f2, f1])
    n, labels = face_components(faces)
    assert n == 2
    np.testing.assert_array_equal(labels, np.repeat([0, 1], [len(f2), len(f1)]))
    assert non_manifold_vertices(faces).tolist() == [0]
    report = surface_report(Surface(pts, faces))
    assert report.closed
    assert not report.watertight
    assert report.n_non_manifold_vertices == 1


def test_boundary_loops_of_a_sheet_with_a_hole():
    pts, faces = grid_with_hole()
    loops = boundary_cycles(faces)
    assert len(loops) == 2
    he = {tuple(e) for e in half_edges(faces).tolist()}
    for loop in loops:
        # Each consecutive pair is a half-edge of its face: ordered along the orientation.
        assert all((a, b) in he for a, b in zip(loop, np.roll(loop, -1), strict=True))
        assert loop[0] == loop.min()
    outer, inner = boundary_loops(pts, faces)
    assert outer.n_vertices == 32
    assert inner.n_vertices == 8
    assert outer.perimeter == pytest.approx(4.0)
    assert inner.perimeter == pytest.approx(1.0)
    np.testing.assert_allclose(inner.centroid, [0.5, 0.5, 0])
    np.testing.assert_allclose(outer.centroid, [0.5, 0.5, 0])
    # A cap of the hole continues the sheet: normal +z; the outer loop's "cap" is the back.
    np.testing.assert_allclose(inner.normal, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(outer.normal, [0, 0, -1], atol=1e-12)
    assert inner.planarity == 0
    assert inner.simple


def test_loop_planarity_of_a_saddle():
    m = 40
    t = 2 * np.pi * np.arange(m) / m
    rim = np.stack([np.cos(t), np.sin(t), 0.2 * np.cos(2 * t)], axis=1)
    pts = np.concatenate([rim, [[0, 0, 0]]])
    faces = np.stack([np.full(m, m), np.arange(m), (np.arange(m) + 1) % m], axis=1)
    (loop,) = boundary_loops(pts, faces)
    assert loop.planarity == pytest.approx(0.2)
    np.testing.assert_allclose(loop.normal, [0, 0, -1], atol=1e-12)
    np.testing.assert_array_equal(loop.vertices, np.arange(m))


def test_non_manifold_edge_and_degenerate_faces():
    pts = np.array(
        [[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [2, 0, 0], [5, 5, 5], [6, 5, 5]]
    )
    # Four faces on edge 0-1 (one of them flat: 0, 1, 5 are collinear), one with a repeated index.
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [6, 7, 6], [0, 1, 5]])
    t = edge_table(faces)
    assert t.edges[t.non_manifold].tolist() == [[0, 1]]
    assert t.counts[t.non_manifold].tolist() == [4]
    assert degenerate_faces(pts, faces).tolist() == [3, 4]
    report = surface_report(Surface(pts, faces))
    assert report.n_non_manifold_edges == 1
    assert report.n_degenerate_faces == 2
    assert not report.watertight


def test_orientation_is_restored_from_random_flips():
    pts, faces = sphere(3)
    rng = np.random.default_rng(3)
    flip = rng.random(len(faces)) < 0.3
    scrambled = np.where(flip[:, None], faces[:, ::-1], faces)
    o = orient_faces(pts, scrambled)
    assert not o.consistent
    assert o.orientable.all()
    np.testing.assert_array_equal(o.flipped, flip)
    np.testing.assert_array_equal(o.faces, faces)


def test_closed_surfaces_are_turned_outward_open_ones_keep_the_majority():
    pts, faces = sphere(2)
    inside_out = faces[:, ::-1]
    o = orient_faces(pts, inside_out)
    assert o.consistent
    assert o.flipped.all()
    assert Surface(pts, o.faces).signed_volume > 0
    # An open hemisphere, mostly inward: the majority (inward) is kept.
    upper = inside_out[pts[inside_out].mean(axis=1)[:, 2] > 0]
    rng = np.random.default_rng(0)
    flip = rng.random(len(upper)) < 0.2
    o = orient_faces(pts, np.where(flip[:, None], upper[:, ::-1], upper))
    np.testing.assert_array_equal(o.faces, upper)


def test_moebius_strip_is_not_orientable():
    n = 24
    t = 2 * np.pi * np.arange(n) / n
    centre = np.stack([np.cos(t), np.sin(t), 0 * t], axis=1)
    across = np.stack([np.cos(t / 2) * np.cos(t), np.cos(t / 2) * np.sin(t), np.sin(t / 2)], axis=1)
    pts = np.concatenate([centre - 0.2 * across, centre + 0.2 * across])
    i = np.arange(n)
    j = (i + 1) % n
    # The strip joins bottom-to-top at the seam (the half twist).
    jb = np.where(j == 0, n, j)
    jt = np.where(j == 0, 0, j + n)
    faces = np.concatenate([np.stack([i, jb, jt], 1), np.stack([i, jt, i + n], 1)])
    o = orient_faces(pts, faces)
    assert not o.orientable.any()
    report = surface_report(Surface(pts, faces))
    assert not report.orientable
    assert report.n_boundary_loops == 1
    assert report.loops[0].n_vertices == 2 * n


def test_report_of_a_sphere_matches_trimesh():
    pts, faces = sphere(3)
    mesh = trimesh.Trimesh(pts, faces)
    r = surface_report(Surface(pts, faces, path="ball.off"))
    assert (r.n_vertices, r.n_faces, r.n_components, r.n_boundary_loops) == (
        len(pts),
        len(faces),
        1,
        0,
    )
    assert r.watertight
    assert r.oriented
    assert r.outward
    assert r.volume == pytest.approx(mesh.volume, rel=1e-12)
    assert r.area == pytest.approx(mesh.area, rel=1e-12)
    assert r.components[0].face_ranges == f"0-{len(faces) - 1}"
    np.testing.assert_allclose(r.bounds, mesh.bounds)
    d = json.loads(json.dumps(r.to_dict()))
    assert d["watertight"] is True
    assert d["volume"] == r.volume
    assert d["n_components"] == 1
    text = r.format()
    assert "watertight: yes" in text
    assert f"{r.volume:.10g}" in text


def test_report_of_an_open_inward_surface():
    pts, faces = grid_with_hole()
    r = surface_report(Surface(pts, faces))
    assert not r.closed
    assert r.volume is None
    assert r.outward is None
    assert r.n_boundary_loops == 2
    assert r.n_boundary_edges == 40
    assert r.components[0].volume is None
    assert not r.components[0].closed
    assert "volume: n/a (open)" in r.format()


def test_two_component_report_lists_file_face_ranges():
    p1, f1 = sphere(1)
    p2, f2 = sphere(1, center=(3, 0, 0))
    pts = np.concatenate([p1, p2])
    faces = np.concatenate([f1, f2 + len(p1)])
    # File faces 0..79 triangles, then a second sphere whose first two triangles are one quad.
    source = np.concatenate([np.arange(80), 80 + np.maximum(np.arange(80) - 1, 0)])
    r = surface_report(Surface(pts, faces, face_source=source))
    assert [c.face_ranges for c in r.components] == ["0-79", "80-158"]
    assert r.volume == pytest.approx(2 * trimesh.Trimesh(p1, f1).volume)
