"""The feature-aware boundary map on a phantom frame: fold-free, caps on caps, rims on rims."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from lvstudio.engine import templates
from lvstudio.engine.boundary_map import (
    BoundaryMap,
    _simple_cycle,
    map_boundary,
    sliding_by_tags,
    template_sphere,
)
from lvstudio.engine.capping import triangle_quality
from lvstudio.engine.distance import SurfaceDistance
from lvstudio.engine.flow import BoundaryTopology
from lvstudio.engine.placement import apply_map, mesh_moments, placing_map
from lvstudio.engine.sphere_map import orientation, untangle_on_sphere
from lvstudio.engine.surface import WALL, Surface


@dataclass
class Mapped:
    target: object
    bnd: BoundaryTopology
    bmap: BoundaryMap
    edge: float  # mean boundary edge length of the mapped template


def unit_normals(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    t = x[faces]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def distance_to_polyline(p: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """(q,) distance of points ``p (q, 3)`` to the closed polyline ``loop (m, 3)``."""
    a, b = loop, np.roll(loop, -1, axis=0)
    ab = b - a
    t = np.einsum("qmd,md->qm", p[:, None] - a[None], ab) / np.einsum("md,md->m", ab, ab)
    foot = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - foot, axis=2).min(axis=1)


def _placed_map(target, template: str) -> tuple[BoundaryTopology, BoundaryMap]:
    """The template placed on the target's inertia ellipsoid, its boundary mapped through the
    sphere with the placed boundary as the proxy (no flow)."""
    name = templates.resolve_template(template, target.moments)
    ref = templates.load_template(name)
    A, b = placing_map(mesh_moments(ref), target.moments, "inertia")
    placed = ref.with_points(apply_map(ref.points, A, b))
    bnd = BoundaryTopology.of(placed)
    u, flips = untangle_on_sphere(template_sphere(ref.points[bnd.vertices]), bnd.local)
    assert flips == 0
    return bnd, map_boundary(target, bnd, u, placed.points[bnd.vertices])


@pytest.fixture(scope="module", params=["flowed", "placed"])
def mapped(request, phantom_target, quick) -> Mapped:
    """The phantom frame's boundary map with the two proxies the module documents: the
    template's boundary after the GVF flow (what the pipeline used in ``phantom_fit``) and
    the template's boundary as placed on the inertia ellipsoid."""
    if request.param == "flowed":
        recorded = request.getfixturevalue("phantom_fit")
        assert recorded.boundary_map is not None
        bnd, bmap = recorded.boundary_map
    else:
        bnd, bmap = _placed_map(phantom_target, quick["template"])
    x = bmap.points[bnd.local]
    edge = float(np.linalg.norm(x - np.roll(x, 1, axis=1), axis=2).mean())
    return Mapped(phantom_target, bnd, bmap, edge)


def test_template_sphere_is_a_valid_embedding(phantom_target, quick):
    name = templates.resolve_template(quick["template"], phantom_target.moments)
    ref = templates.load_template(name)
    bnd = BoundaryTopology.of(ref)
    u = template_sphere(ref.points[bnd.vertices])
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0)
    assert (orientation(u, bnd.local) > 0).all()


def test_mapped_boundary_lies_on_the_target(mapped):
    d = SurfaceDistance(mapped.target.surface).query(mapped.bmap.points).distance
    assert d.max() <= 1e-9 * mapped.target.length_scale
    assert mapped.bmap.points.shape == (len(mapped.bnd.vertices), 3)
    assert mapped.bmap.facet_tags.shape == (len(mapped.bnd.local),)


def test_no_facet_is_flipped_against_the_target(mapped):
    surf = mapped.target.surface
    x = mapped.bmap.points
    n = unit_normals(x, mapped.bnd.local)
    target_n = SurfaceDistance(surf).normals(x[mapped.bnd.local].mean(axis=1))
    assert (np.einsum("ij,ij->i", n, target_n) > 0).all()


def test_no_facet_is_squeezed_onto_a_rim(mapped):
    # The tangential relaxation used to slide wall vertices onto the rim between two rim
    # vertices at 3.8k: facets of mean ratio 0.003, the worst cells' facets in the fit.
    assert triangle_quality(mapped.bmap.points[mapped.bnd.local]).min() >= 0.1


def test_the_map_keeps_its_best_coverage_round(mapped):
    # The largest gap wanders by a few per cent once the template's resolution is reached;
    # the pulls stop after a few rounds without a new best and keep the best one.
    surf = mapped.target.surface
    probe = np.concatenate([surf.points, surf.triangles.mean(axis=1)])
    assert len(probe) <= 4 * len(mapped.bnd.vertices)  # the pulls probe all of them here
    gaps = mapped.bmap.info["coverage"]
    final = SurfaceDistance(Surface(mapped.bmap.points, mapped.bnd.local)).query(probe)
    assert final.distance.max() == pytest.approx(min(gaps), rel=1e-12)
    assert min(gaps) < gaps[0]


def test_every_cap_facet_is_on_its_cap(mapped):
    surf = mapped.target.surface
    tags = mapped.bmap.facet_tags
    caps = tags > WALL
    assert set(np.unique(tags)) == set(mapped.target.markers)  # wall and both caps present
    near = SurfaceDistance(surf).query(mapped.bmap.points[mapped.bnd.local[caps]].mean(axis=1))
    np.testing.assert_array_equal(surf.face_tags[near.face], tags[caps])


def test_rim_vertices_lie_on_the_cap_loops(mapped):
    surf = mapped.target.surface
    bmap = mapped.bmap
    assert bmap.info["rim_vertices"] == int(bmap.rim.sum())
    for cap in mapped.target.caps:
        on_rim = bmap.rim & (bmap.region == cap.tag)
        assert on_rim.sum() >= 3
        d = distance_to_polyline(bmap.points[on_rim], surf.points[cap.loop])
        assert d.max() <= 1e-6 * mapped.edge
        # A rim vertex touches facets of its cap and of the wall.
        touching = np.isin(mapped.bnd.local, np.flatnonzero(on_rim)).any(axis=1)
        assert {WALL, cap.tag} <= set(np.unique(bmap.facet_tags[touching]))


def _ridges(surf, n: int = 20):
    """``(midpoints, n1, n2)`` of the ``n`` sharpest convex edges of ``surf``."""
    f = surf.faces
    key = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(f)), 3)
    order = np.lexsort((key[:, 1], key[:, 0]))
    same = (key[order][1:] == key[order][:-1]).all(axis=1)
    edge = key[order][:-1][same]
    f1, f2 = owner[order][:-1][same], owner[order][1:][same]
    normals = surf.face_normals
    mid = surf.points[edge].mean(axis=1)
    convex = np.einsum("ij,ij->i", surf.triangles[f2].mean(axis=1) - mid, normals[f1]) < 0
    cos = np.einsum("ij,ij->i", normals[f1], normals[f2])
    pick = np.flatnonzero(convex)[np.argsort(cos[convex])[:n]]
    return mid[pick], normals[f1[pick]], normals[f2[pick]]


def test_sliding_projection_depends_only_on_the_closest_point(ct_fit):
    bnd, bmap = ct_fit.boundary_map
    res, target = ct_fit.result, ct_fit.target
    L = target.length_scale
    offset = 1e-3 * L
    _, project = bmap.sliding(bnd.vertices, res.mesh.n_points, offset)
    mid, n1, n2 = _ridges(target.surface)
    t = np.linspace(0.05, 0.95, 11)[:, None]
    for m, a, b in zip(mid, n1, n2, strict=True):
        # Points around a ridge at the offset distance: all have the ridge point as closest.
        d = (1 - t) * a + t * b
        p = m + offset * d / np.linalg.norm(d, axis=1, keepdims=True)
        q = project(p, np.full(len(p), bnd.vertices[0]))
        assert np.linalg.norm(q - q[0], axis=1).max() <= 1e-9 * L


def test_sliding_rim_vertices_go_to_the_closest_point_of_their_rim(mapped):
    bnd, bmap = mapped.bnd, mapped.bmap
    slide, project = bmap.sliding(bnd.vertices, int(bnd.vertices.max()) + 1)
    rim = bnd.vertices[bmap.rim]
    assert slide[rim].all()  # rims slide (along the rim), pinned or not
    off = bmap.points[bmap.rim]
    off = off + np.random.default_rng(3).normal(scale=0.3 * mapped.edge, size=off.shape)
    out = project(off, rim)
    surf = mapped.target.surface
    for cap in mapped.target.caps:
        mine = bmap.region[bmap.rim] == cap.tag
        loop = surf.points[cap.loop]
        assert distance_to_polyline(out[mine], loop).max() <= 1e-12 * mapped.edge
        np.testing.assert_allclose(
            np.linalg.norm(out[mine] - off[mine], axis=1),
            distance_to_polyline(off[mine], loop),
            rtol=1e-9,
        )


def test_tags_alone_give_the_maps_regions_and_rims(phantom_fit):
    # A followed series frame knows only the reference's facet tags.
    res, (bnd, bmap) = phantom_fit.result, phantom_fit.boundary_map
    slide, project = sliding_by_tags(
        phantom_fit.target, res.mesh.points, res.facets, res.facet_tags
    )
    # A contraction drops interior vertices and renumbers the rest in order, so the fit's
    # boundary vertices are the template's, in the same order, at other indices.
    b = np.unique(res.facets)
    assert len(b) == len(bnd.vertices)
    np.testing.assert_array_equal(project.rim[b], bmap.rim)
    np.testing.assert_array_equal(project.region[b], bmap.region)
    inside = np.setdiff1d(np.arange(res.mesh.n_points), b)
    assert not slide[inside].any()
    assert (project.region[inside] == -1).all()


def test_the_apex_landmark_stays_on_the_targets_tip(phantom_sample, quick):
    # The end-systolic frame's pointed apex: the coverage pulls come after the landmark, and
    # carried it 1.4 mm off the tip before they held it.
    from lvstudio.api import load_target

    es = phantom_sample.path.with_name("heart_t12.off")
    target = load_target(es, faces=phantom_sample.faces)
    _, bmap = _placed_map(target, quick["template"])
    on_tip = np.linalg.norm(bmap.points - np.asarray(bmap.info["apex"]), axis=1) == 0.0
    assert on_tip.sum() == 1
    assert bmap.pinned[on_tip].all()


def test_each_uncovered_probe_pulls_its_own_vertex_worst_first_on_its_own_part():
    from lvstudio.engine.boundary_map import _distinct_nearest

    # Five vertices on a line; vertex 4 is on the other part (a cap). Probes 0-2 all lie
    # nearest vertex 0; probe 3 is on the cap, nearer vertex 1 than to vertex 4.
    x = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [1.5, 1, 0]])
    part = np.array([0, 0, 0, 0, 1])
    probes = np.array([[-0.1, 0, 0], [-0.2, 0, 0], [-0.3, 0, 0], [1.1, 0.3, 0]])
    gap = np.array([1.0, 3.0, 2.0, 0.5])
    on = np.array([[1, 0], [1, 0], [1, 0], [0, 1]], bool)
    pick, vert = _distinct_nearest(x, probes, gap, on, part, k=5)
    got = dict(zip(pick.tolist(), vert.tolist(), strict=True))
    assert got == {1: 0, 2: 1, 0: 2, 3: 4}
    # With only two candidates each, the least uncovered probe of the three finds none.
    pick, vert = _distinct_nearest(x, probes, gap, on, part, k=2)
    assert sorted(pick.tolist()) == [1, 2, 3]
    assert len(set(vert.tolist())) == len(vert)


@pytest.mark.slow  # ~15 s: one fit at 27.6k
def test_the_end_systolic_apex_is_covered_at_the_default_size(phantom_sample):
    # Issue 8's floors on the phantom's end-systolic frame, cold: its apex is a cone sharper
    # than the template's vertices are spaced. One vertex per uncovered probe draws a ring up
    # to the tip; moving each vertex to the mean of its probes left 1.9 % of D uncovered.
    from lvstudio.api import fit, load_target

    target = load_target(phantom_sample.path.with_name("heart_t12.off"), faces=phantom_sample.faces)
    res = fit(target)
    assert res.n_inverted == 0
    assert res.report["quality"]["min"] >= 0.2
    assert res.report["quality"]["min_dihedral_deg"] >= 5.0
    assert res.report["fit"]["hausdorff_target_to_mesh_rel"] <= 0.01


@pytest.mark.parametrize("template", ["auto-3.8k", "auto"])
def test_no_facet_spans_from_rim_to_rim_where_the_orifices_are_close(phantom_sample, template):
    # The hard variant whose mitral and aortic rims come within 1.6 % of D of each other,
    # closer than an edge: a facet with its corners on both rims cut the wall's ridge between
    # them (1.5 % of D at 27.6k). A row of wall vertices stays between the rims. The graded
    # 27.6k template's edges there are shorter than its mean: counted in mean edges, the
    # rims were far enough apart to need no row, and 8 facets spanned them.
    from lvstudio.api import load_target

    close = phantom_sample.path.with_name("hard_close_orifices.off")
    target = load_target(close, faces=_lv_faces(close))
    bnd, bmap = _placed_map(target, template)
    rim_tag = np.where(bmap.rim, bmap.region, -1)[bnd.local]
    all_rim = bmap.rim[bnd.local].all(axis=1)
    assert not (all_rim & (np.ptp(rim_tag, axis=1) > 0)).any()


def _lv_faces(path) -> str:
    """The LV face range a phantom file's header names."""
    import re

    text = path.read_text().split("\n", 40)
    line = next(t for t in text if "LV endocardium" in t)
    a, b = re.search(r"faces (\d+)-(\d+)", line).groups()
    return f"{a}-{b}"


@pytest.mark.parametrize(
    ("walk", "cycle"),
    [
        # An excursion in the middle (out to 3, 4 and back to 2) is dropped ...
        ([1, 2, 3, 4, 2, 5, 6, 7], [1, 2, 5, 6, 7]),
        # ... and so is one at the end, where the last leg runs back over the first: the
        # loop round the rim is the long part in between (phantom frame 6 kept [1, 2]).
        ([1, 2, 3, 4, 5, 6, 7, 8, 2, 9], [2, 3, 4, 5, 6, 7, 8]),
        # Several, nested and not.
        ([1, 2, 3, 2, 4, 5, 6, 5, 7, 8, 9, 10, 1], [1, 2, 4, 5, 7, 8, 9, 10]),
    ],
)
def test_a_rim_walk_keeps_its_longest_simple_loop(walk, cycle):
    out = _simple_cycle(np.array(walk))
    assert out.tolist() == cycle
    assert len(set(out.tolist())) == len(out)


def test_a_rim_leg_past_the_search_limit_is_still_joined(monkeypatch):
    # The legs between a rim's seeds are searched for within a limit; one not reached by then
    # was joined through scipy's "no predecessor" (-9999), an index that picks a real vertex
    # once the boundary has more vertices than that (the 200k template's has 26k).
    from lvstudio.engine import boundary_map

    ref = templates.load_template("ball-3.8k")
    bnd = BoundaryTopology.of(ref)
    u = template_sphere(ref.points[bnd.vertices])
    phi = np.linspace(0.0, 2 * np.pi, 60, endpoint=False)
    curve = np.stack([0.9 * np.cos(phi), 0.9 * np.sin(phi), np.full_like(phi, np.sqrt(0.19))], 1)
    avoid = np.zeros(len(u), bool)
    free = boundary_map._rim_path(bnd, u, curve, avoid)

    search = boundary_map.dijkstra

    def short(*args, **kwargs):  # every limited search stops at once
        if "limit" in kwargs:
            kwargs["limit"] = 1e-9
        return search(*args, **kwargs)

    monkeypatch.setattr(boundary_map, "dijkstra", short)
    limited = boundary_map._rim_path(bnd, u, curve, avoid)
    assert limited.tolist() == free.tolist()
    edges = {tuple(e) for e in boundary_map._edges(bnd).tolist()}
    assert all(tuple(sorted(e)) in edges for e in zip(limited, np.roll(limited, -1), strict=True))
