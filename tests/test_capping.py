"""Capping: watertight, outward, no intersections, no slivers, volumes of known shapes."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lvstudio.engine.capping import cap_holes, triangle_angles, triangle_quality
from lvstudio.engine.errors import InputError
from lvstudio.engine.surface import Surface
from lvstudio.engine.topology import edge_table, surface_report

# ---------------------------------------------------------------- shapes with known volumes


def arc_length_curve(fn, m, fine=20000):
    """``m`` points evenly spaced by arc length on the closed plane curve ``fn(t)``, 0 <= t < 2π."""
    t = np.linspace(0, 2 * np.pi, fine, endpoint=False)
    p = fn(t)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.roll(p, -1, 0) - p, axis=1))])
    return fn(np.interp(np.linspace(0, s[-1], m, endpoint=False), s, np.r_[t, 2 * np.pi]))


def circle(m):
    return arc_length_curve(lambda t: np.stack([np.cos(t), np.sin(t)], 1), m)


def ellipse(m, a=3.0, b=1.0):
    return arc_length_curve(lambda t: np.stack([a * np.cos(t), b * np.sin(t)], 1), m)


def kidney(m):
    """A bean outline, concave on one side (star-shaped about the origin)."""

    def fn(t):
        r = 1 + 0.18 * np.cos(t) - 0.28 * np.cos(2 * t)
        return np.stack([r * np.cos(t), r * np.sin(t)], 1)

    return arc_length_curve(fn, m)


def polygon_area(p):
    return 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])


def tube(outline, length, rings, top=None, taper=1.0, close_bottom=False):
    """Open tube over the CCW ``outline (m, 2)`` from z = 0 to z = length (+ ``top`` on the rim).

    The outline shrinks linearly by ``taper`` towards the top, so the side quads stay planar and
    the tube with flat caps is a prismatoid of volume A L (1 + s + s²) / 3.
    """
    m = len(outline)
    t = np.linspace(0, 1, rings + 1)[:, None]
    z = t * (length + (np.zeros(m) if top is None else top)[None])
    scale = 1 + (taper - 1) * t
    xy = outline[None] * scale[..., None]
    pts = np.concatenate([xy, z[..., None]], axis=2).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(m), np.arange(rings))
    a, b = (j * m + i).ravel(), (j * m + (i + 1) % m).ravel()
    faces = np.concatenate([np.stack([a, b, b + m], 1), np.stack([a, b + m, a + m], 1)])
    if close_bottom:
        pts = np.concatenate([pts, [[0, 0, 0]]])
        fan = np.stack([np.full(m, len(pts) - 1), (np.arange(m) + 1) % m, np.arange(m)], 1)
        faces = np.concatenate([faces, fan])
    return Surface(pts, faces)


def uv_sphere(z_top, z_bottom, n_theta=48, n_rings=24):
    """Unit sphere between the planes z = z_bottom and z = z_top (two planar circular holes)."""
    z = np.linspace(z_top, z_bottom, n_rings + 1)
    r = np.sqrt(1 - z**2)
    th = 2 * np.pi * np.arange(n_theta) / n_theta
    pts = np.stack(
        [np.outer(r, np.cos(th)), np.outer(r, np.sin(th)), np.repeat(z[:, None], n_theta, 1)], -1
    ).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_theta), np.arange(n_rings))
    a, b = (j * n_theta + i).ravel(), (j * n_theta + (i + 1) % n_theta).ravel()
    # Ring j + 1 is below ring j: (a, a+n, b+n) is counter-clockwise seen from outside.
    faces = np.concatenate(
        [np.stack([a, a + n_theta, b + n_theta], 1), np.stack([a, b + n_theta, b], 1)]
    )
    return Surface(pts, faces)


def sphere_zone_volume(z_top, z_bottom):
    return np.pi * ((z_top - z_top**3 / 3) - (z_bottom - z_bottom**3 / 3))


# ------------------------------------------------------------- triangle-triangle intersections


def _segment_hits_triangle(p, q, tri, eps=1e-12):
    """(n,) bool: segment p->q ((n, 3) each) meets triangle tri (n, 3, 3) (Möller–Trumbore)."""
    d = q - p
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > eps * np.linalg.norm(d, axis=1) * np.linalg.norm(e1, axis=1) ** 2
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    s = p - tri[:, 0]
    u = np.einsum("ij,ij->i", s, h) * inv
    qv = np.cross(s, e1)
    v = np.einsum("ij,ij->i", d, qv) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    return ok & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t >= -eps) & (t <= 1 + eps)


def intersecting_pairs(surface):
    """(p, 2) face pairs that intersect other than in shared vertices or edges.

    Candidates are the pairs of triangles whose bounding boxes overlap (a KD-tree on box
    centres). Pairs without a shared vertex intersect if an edge of one crosses the other;
    pairs sharing one vertex intersect beyond it if the edge opposite the shared vertex of
    one crosses the other; pairs sharing an edge are left to the orientation checks (coplanar
    fold-overs). Coplanar pairs without a shared vertex are not detected; planar caps are
    checked by their orientation instead (see ``assert_planar_cap_embedded``).
    """
    tri = surface.triangles
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    radius = np.linalg.norm(half, axis=1)
    pairs = cKDTree(centre).query_pairs(2 * radius.max(), output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    overlap = np.all(np.abs(centre[i] - centre[j]) <= half[i] + half[j] + 1e-12, axis=1)
    i, j = i[overlap], j[overlap]
    fi, fj = surface.faces[i], surface.faces[j]
    same = fi[:, :, None] == fj[:, None, :]
    shared = same.any(axis=2).sum(axis=1)
    hit = np.zeros(len(i), dtype=bool)
    free = shared == 0
    for a, b in ((i, j), (j, i)):
        for k in range(3):
            p, q = tri[a, k], tri[a, (k + 1) % 3]
            hit |= free & _segment_hits_triangle(p, q, tri[b])
    one = np.flatnonzero(shared == 1)
    for a, b, fa in ((i, j, same.any(axis=2)), (j, i, same.any(axis=1))):
        corner = np.argmax(fa[one], axis=1)  # the shared corner of face a
        p, q = tri[a[one], (corner + 1) % 3], tri[a[one], (corner + 2) % 3]
        hit[one] |= _segment_hits_triangle(p, q, tri[b[one]])
    return np.stack([i[hit], j[hit]], axis=1)


def test_intersection_helper_finds_crossings():
    # Two triangles piercing each other, one touching only at a shared vertex, one pair folded
    # through each other around a shared vertex.
    pts = np.array(
        [[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [0.5, 0.5, -1], [0.5, 0.5, 1], [1.5, 1.5, 1], [5, 5, 5]]
    )
    assert intersecting_pairs(Surface(pts, [[0, 1, 2], [3, 4, 5]])).tolist() == [[0, 1]]
    assert intersecting_pairs(Surface(pts, [[0, 1, 2], [0, 4, 6]])).size == 0
    assert intersecting_pairs(Surface(pts, [[0, 1, 2], [0, 3, 5]])).tolist() == [[0, 1]]


def test_intersection_helper_catches_a_cap_pushed_through_the_wall():
    capped = cap_holes(tube(circle(24), 2.0, 8))
    closed = capped.surface
    assert intersecting_pairs(closed).size == 0
    # Drag the cap vertex nearest the rim sideways through the tube wall and down.
    new = np.arange(closed.n_points) >= 24 * 9
    top = new & (closed.points[:, 2] > 1)
    r = np.linalg.norm(closed.points[:, :2], axis=1)
    v = int(np.flatnonzero(top)[np.argmax(r[top])])
    pts = closed.points.copy()
    pts[v] = pts[v] * [1.6, 1.6, 1] - [0, 0, 0.3]
    bad = intersecting_pairs(closed.replace(points=pts))
    tags = closed.face_tags[bad]
    assert bad.size
    assert np.any((tags == 0).any(axis=1) & (tags > 0).any(axis=1))  # a cap-wall pair


# ------------------------------------------------------------------------------- assertions


def assert_closed_and_clean(capped):
    """Watertight, consistently oriented outward, one piece, no intersecting triangles."""
    report = surface_report(capped.surface)
    assert report.watertight
    assert report.oriented
    assert report.outward
    assert report.n_components == 1
    assert intersecting_pairs(capped.surface).size == 0
    return report


def check_capped(surface, expected_volume, rel, n_caps, wall=None):
    capped = cap_holes(surface)
    closed = capped.surface
    report = assert_closed_and_clean(capped)
    assert len(capped.caps) == n_caps
    assert capped.volume == pytest.approx(report.volume, rel=1e-12)
    assert capped.volume == pytest.approx(expected_volume, rel=rel)
    # The wall is kept as it was (same points, same triangles, tag 0) and comes first.
    np.testing.assert_array_equal(closed.points[: surface.n_points], surface.points)
    wall_faces = surface.faces if wall is None else wall
    np.testing.assert_array_equal(closed.faces[: surface.n_faces], wall_faces)
    np.testing.assert_array_equal(closed.face_tags[: surface.n_faces], 0)
    for cap in capped.caps:
        mine = closed.face_tags == cap.tag
        tri = closed.triangles[mine]
        assert cap.n_new_faces == mine.sum()
        assert cap.min_angle == pytest.approx(triangle_angles(tri).min())
        assert cap.min_quality == pytest.approx(triangle_quality(tri).min())
        assert cap.min_angle >= 20.0
        # Cap edges are about as long as the loop's edges.
        loop_edges = np.linalg.norm(
            closed.points[np.roll(cap.loop, -1)] - closed.points[cap.loop], axis=1
        )
        cap_edges = np.linalg.norm(np.roll(tri, -1, axis=1) - tri, axis=2)
        assert 0.6 < np.median(cap_edges) / loop_edges.mean() < 1.5
        # The loop is consecutive wall boundary edges run in the wall's direction.
        wall = closed.faces[closed.face_tags == 0]
        he = {tuple(e) for e in np.stack([wall, np.roll(wall, -1, 1)], -1).reshape(-1, 2).tolist()}
        assert all((a, b) in he for a, b in zip(cap.loop, np.roll(cap.loop, -1), strict=True))
    return capped


def assert_planar_cap_embedded(capped, tag, normal):
    """A planar cap is embedded if all its triangles face one way and its area is the hole's."""
    closed = capped.surface
    mine = closed.face_tags == tag
    n = closed.face_normals[mine]
    np.testing.assert_allclose(n, np.broadcast_to(normal, n.shape), atol=1e-9)


# ----------------------------------------------------------------------------------- tests


@pytest.mark.parametrize(
    ("name", "outline"),
    [
        ("circle", circle(40)),
        ("ellipse", ellipse(60)),
        ("kidney", kidney(50)),
        ("circle100", circle(100)),
    ],
)
def test_flat_caps_on_prisms_give_the_exact_volume(name, outline):
    surface = tube(outline, length=2.0, rings=12)
    capped = check_capped(surface, polygon_area(outline) * 2.0, rel=1e-9, n_caps=2)
    top, bottom = sorted(capped.caps, key=lambda c: -c.centroid[2])
    assert_planar_cap_embedded(capped, top.tag, [0, 0, 1])
    assert_planar_cap_embedded(capped, bottom.tag, [0, 0, -1])
    for cap in capped.caps:
        assert cap.area == pytest.approx(polygon_area(outline), rel=1e-12)
        assert cap.method == "plane"


def test_tapered_tube_caps_are_named_by_size():
    outline = circle(48)
    surface = tube(outline, length=3.0, rings=12, taper=0.6)
    s = 0.6
    capped = check_capped(surface, polygon_area(outline) * 3.0 * (1 + s + s * s) / 3, 1e-9, 2)
    mitral, aortic = capped.caps
    assert (mitral.tag, mitral.name, aortic.tag, aortic.name) == (1, "mitral", 2, "aortic")
    assert mitral.perimeter > aortic.perimeter
    np.testing.assert_allclose(mitral.normal, [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(mitral.centroid, [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(aortic.centroid, [0, 0, 3], atol=1e-12)


def test_saddle_rim_gets_a_smooth_cap():
    m = 48
    outline = circle(m)
    theta = np.arctan2(outline[:, 1], outline[:, 0])
    rim = 0.3 * np.cos(2 * theta)
    surface = tube(outline, length=2.0, rings=12, top=rim)
    # The harmonic cap over a circle with boundary heights a cos 2θ has mean height 0.
    capped = check_capped(surface, polygon_area(outline) * 2.0, rel=2e-3, n_caps=2)
    saddle = next(c for c in capped.caps if c.centroid[2] > 1)
    closed = capped.surface
    inner = np.setdiff1d(closed.faces[closed.face_tags == saddle.tag], saddle.loop)
    x = closed.points[inner]
    # Interior heights follow the harmonic function 0.3 r² cos 2θ (within discretisation).
    exact = 2.0 + 0.3 * (x[:, 0] ** 2 - x[:, 1] ** 2)
    assert np.abs(x[:, 2] - exact).max() < 0.02
    assert saddle.n_new_vertices == len(inner)


def test_two_latitude_holes_in_a_sphere():
    surface = uv_sphere(0.6, -0.8, n_theta=64, n_rings=30)
    capped = check_capped(surface, sphere_zone_volume(0.6, -0.8), rel=5e-3, n_caps=2)
    big, small = capped.caps
    assert big.centroid[2] == pytest.approx(0.6)
    assert small.centroid[2] == pytest.approx(-0.8)


def test_jagged_oblique_hole_in_an_icosphere():
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=4)
    centre = ico.vertices[ico.faces].mean(axis=1)
    axis = np.array([1.0, 0.5, 2.0]) / np.linalg.norm([1.0, 0.5, 2.0])
    keep = centre @ axis < 0.7
    surface = Surface(ico.vertices, ico.faces[keep])
    capped = cap_holes(surface)
    assert_closed_and_clean(capped)
    (cap,) = capped.caps
    assert cap.name == "cap1"
    np.testing.assert_allclose(cap.normal, axis, atol=0.05)
    # Within the zig-zag of the cut: between the sphere cut at 0.7 and the closed icosphere.
    assert sphere_zone_volume(0.7, -1) * 0.98 < capped.volume < ico.volume


def test_inward_input_comes_out_outward():
    outline = kidney(40)
    surface = tube(outline, 1.5, 8, close_bottom=True)
    inward = surface.replace(faces=surface.faces[:, ::-1])
    capped = check_capped(inward, polygon_area(outline) * 1.5, 1e-9, 1, wall=surface.faces)
    assert capped.caps[0].name == "cap1"


def test_closed_surface_is_returned_unchanged():
    surface = uv_sphere(0.5, -0.5)
    closed = cap_holes(surface).surface
    again = cap_holes(closed)
    assert again.caps == ()
    np.testing.assert_array_equal(again.surface.points, closed.points)
    np.testing.assert_array_equal(again.surface.faces, closed.faces)
    np.testing.assert_array_equal(again.surface.face_tags, 0)
    assert again.volume == pytest.approx(closed.signed_volume)


def test_labels_and_sources_of_caps():
    surface = tube(circle(24), 1.0, 4)
    labelled = surface.replace(labels=np.full(surface.n_faces, 3))
    closed = cap_holes(labelled).surface
    caps = closed.face_tags > 0
    np.testing.assert_array_equal(closed.labels[caps], -1)
    np.testing.assert_array_equal(closed.labels[~caps], 3)
    np.testing.assert_array_equal(closed.face_source, np.arange(closed.n_faces))


def test_steep_saddle_cup():
    # A cup whose rim rises and falls by 0.8 (its radius is 1), four times a mitral annulus.
    m, rings = 60, 10
    th = 2 * np.pi * np.arange(m) / m
    rim = np.stack([np.cos(th), np.sin(th), 0.8 * np.cos(2 * th)], 1)
    t = np.linspace(1, 0, rings + 1)[1:-1]
    shrunk = [np.stack([s * rim[:, 0], s * rim[:, 1], s * rim[:, 2] - 3 * (1 - s)], 1) for s in t]
    pts = np.concatenate([rim, *shrunk, [[0.0, 0, -3]]])
    i, j = np.meshgrid(np.arange(m), np.arange(rings - 1))
    a, b = (j * m + i).ravel(), (j * m + (i + 1) % m).ravel()
    faces = np.concatenate([np.stack([a, a + m, b + m], 1), np.stack([a, b + m, b], 1)])
    last = (rings - 1) * m
    pole = np.full(m, len(pts) - 1)
    fan = np.stack([last + np.arange(m), pole, last + (np.arange(m) + 1) % m], 1)
    capped = cap_holes(Surface(pts, np.concatenate([faces, fan])))
    assert_closed_and_clean(capped)
    (cap,) = capped.caps
    assert cap.method == "plane"
    # The planar lattice is stretched where the cap is steep (20° is met up to ~0.5 R).
    assert cap.min_angle >= 15.0


def test_c_shaped_slit_folds_in_projection_and_is_capped_as_a_disk():
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=4)
    c = ico.vertices[ico.faces].mean(axis=1)
    longitude = np.degrees(np.arctan2(c[:, 1], c[:, 0])) % 360
    slit = (longitude < 270) & (np.abs(c[:, 2]) < 0.25)
    capped = cap_holes(Surface(ico.vertices, ico.faces[~slit]))
    assert_closed_and_clean(capped)
    (cap,) = capped.caps
    assert cap.method == "disk"
    assert cap.min_angle >= 10.0
    assert 0.8 * ico.volume < capped.volume < ico.volume


def test_non_manifold_and_non_orientable_inputs_are_refused():
    surface = tube(circle(16), 1.0, 3)
    extra = np.array([[0, 1, 16]])  # a third face on the wall edge 0-1
    bad = Surface(surface.points, np.concatenate([surface.faces, extra]), path="tube.off")
    assert edge_table(bad.faces).non_manifold.size == 1
    with pytest.raises(InputError, match=r"tube\.off: 1 non-manifold edges .*vertices 0 and 1"):
        cap_holes(bad)
    n = 20
    t = 2 * np.pi * np.arange(n) / n
    centre = np.stack([np.cos(t), np.sin(t), 0 * t], 1)
    across = np.stack([np.cos(t / 2) * np.cos(t), np.cos(t / 2) * np.sin(t), np.sin(t / 2)], 1)
    pts = np.concatenate([centre - 0.2 * across, centre + 0.2 * across])
    i = np.arange(n)
    j = (i + 1) % n
    jb, jt = np.where(j == 0, n, j), np.where(j == 0, 0, j + n)
    strip = np.concatenate([np.stack([i, jb, jt], 1), np.stack([i, jt, i + n], 1)])
    with pytest.raises(InputError, match="not orientable"):
        cap_holes(Surface(pts, strip))


def test_real_lv_with_two_cut_orifices(assets):
    """The CT LV blood pool with a hole cut at each end of its long axis (jagged real loops)."""
    from lvstudio.engine.extract import extract_faces
    from lvstudio.engine.surface_io import read_surface

    heart = read_surface(assets / "samples" / "wholeheart_ct.off")
    lv = extract_faces(heart, "13036-19553").surface
    x = lv.points - lv.points.mean(axis=0)
    axis = np.linalg.eigh(np.cov(x.T))[1][:, -1]
    s = (lv.triangles.mean(axis=1) - lv.points.mean(axis=0)) @ axis
    along = x @ axis
    keep = (s < 0.8 * along.max()) & (s > 0.8 * along.min())
    surface = Surface(lv.points, lv.faces[keep])
    capped = check_capped(surface, surface_report(lv).volume, rel=0.1, n_caps=2)
    assert capped.volume < surface_report(lv).volume
    assert [c.name for c in capped.caps] == ["mitral", "aortic"]
