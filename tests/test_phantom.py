"""The synthetic whole-heart phantom: the committed files, their geometry and their motion.

Most checks read the committed ``assets/phantom`` files (what users get); one regenerates two
frames in memory and compares bytes, so that files and generator cannot drift apart.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lvstudio.engine import phantom
from lvstudio.engine.capping import cap_holes, triangle_angles
from lvstudio.engine.distance import SurfaceDistance
from lvstudio.engine.errors import ParameterError
from lvstudio.engine.extract import extract_faces
from lvstudio.engine.offio import read_off, write_off
from lvstudio.engine.phantom import PARTS, PhantomParams
from lvstudio.engine.placement import solid_moments
from lvstudio.engine.surface import Surface
from lvstudio.engine.topology import boundary_loops, edge_table, face_components, half_edges

N_FRAMES = 34
PART_LINE = re.compile(r"# part (\d+): faces (\d+)-(\d+) \(0-based, inclusive\): (.+)")


@pytest.fixture(scope="module")
def folder(assets) -> Path:
    return assets / "phantom"


def header_ranges(path: Path) -> dict[str, tuple[int, int]]:
    """Part name -> (first, last) face, from the file's header comment."""
    names = {text: name for name, text in phantom.PART_DESCRIPTIONS.items()}
    ranges = {}
    for line in path.read_text().splitlines()[:12]:
        m = PART_LINE.fullmatch(line)
        if m:
            ranges[names[m[4]]] = (int(m[2]), int(m[3]))
    return ranges


def lv_range(path: Path) -> tuple[int, int]:
    return header_ranges(path)["lv_endocardium"]


@pytest.fixture(scope="module")
def ranges(folder) -> dict[str, tuple[int, int]]:
    return header_ranges(folder / "heart_t00.off")


def outside(surface: Surface, rng: tuple[int, int]) -> np.ndarray:
    """The points of ``surface`` used by no face of the range ``rng``."""
    inside = np.zeros(surface.n_faces, dtype=bool)
    inside[rng[0] : rng[1] + 1] = True
    return surface.points[np.unique(surface.faces[~inside])]


@pytest.fixture(scope="module")
def frames(folder):
    """Every committed frame, read back: (surface, LV endocardium extracted, capped)."""
    out = []
    for t in range(N_FRAMES):
        path = folder / f"heart_t{t:02d}.off"
        surface = read_off(path)
        first, last = lv_range(path)
        lv = extract_faces(surface, faces=f"{first}-{last}").surface
        out.append((surface, lv, cap_holes(lv)))
    return out


# ---------------------------------------------------------------------------------------------
# Measurements used below


def fan_cap(lv: Surface) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Close each boundary loop of ``lv`` with a fan around the loop's vertex centroid.

    Returns the closed surface's points and faces (the fans after the wall) and the loops;
    fan ``k``'s apex is point ``lv.n_points + k``.
    """
    table = edge_table(lv.faces)
    bhe = half_edges(lv.faces)[table.boundary]
    points, faces, loops = [lv.points], [lv.faces], []
    for k, info in enumerate(boundary_loops(lv.points, lv.faces, table)):
        loop = info.vertices
        mine = bhe[np.isin(bhe[:, 0], loop)]
        points.append(lv.points[loop].mean(axis=0)[None])
        faces.append(np.stack([mine[:, 1], mine[:, 0], np.full(len(mine), lv.n_points + k)], 1))
        loops.append(loop)
    return np.concatenate(points), np.concatenate(faces), loops


def rim_angles(lv: Surface) -> list[np.ndarray]:
    """Interior dihedral angle (degrees) between the wall and a centroid-fan cap along each
    rim edge, per loop: 90 for a straight tube under a flat cap, less for a sharper rim."""
    points, _, loops = fan_cap(lv)
    table = edge_table(lv.faces)
    bhe = half_edges(lv.faces)[table.boundary]
    wall = lv.faces[table.boundary // 3]
    out = []
    for k, loop in enumerate(loops):
        sel = np.isin(bhe[:, 0], loop)
        p, q = points[bhe[sel, 0]], points[bhe[sel, 1]]
        r = points[wall[sel]].sum(axis=1) - p - q
        apex = points[lv.n_points + k]
        n_wall = np.cross(q - p, r - p)
        n_cap = np.cross(p - q, apex - q)
        cos = np.einsum("ij,ij->i", n_wall, n_cap) / (
            np.linalg.norm(n_wall, axis=1) * np.linalg.norm(n_cap, axis=1)
        )
        turn = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        convex = np.einsum("ij,ij->i", apex - p, n_wall) < 0
        out.append(np.where(convex, 180.0 - turn, 180.0 + turn))
    return out


def apex_ratios(capped: Surface, wall: Surface, caps) -> tuple[float, float]:
    """Distance from the cavity's centroid to its apex in long semi-axes of (1) the
    volume-equivalent inertia ellipsoid (semi-axes in the ratios of the inertia ellipsoid's,
    scaled to the cavity's volume) and (2) the inertia ellipsoid the template is placed on
    (same second moments). Both are 1 for an ellipsoidal cavity."""
    moments = solid_moments(capped)
    semi, axes = moments.axes
    equivalent = semi * (moments.volume / (4.0 / 3.0 * np.pi * semi.prod())) ** (1.0 / 3.0)
    axis = axes[:, 0]
    if (np.mean([c.centroid for c in caps], axis=0) - moments.centroid) @ axis > 0:
        axis = -axis  # towards the apex, away from the orifices
    apex = wall.points[np.argmax((wall.points - moments.centroid) @ axis)]
    reach = float(np.linalg.norm(apex - moments.centroid))
    return reach / equivalent[0], reach / semi[0]


# ---------------------------------------------------------------------------------------------
# The files


@pytest.mark.parametrize("t", [0, 12])
def test_committed_frames_are_what_the_generator_writes(folder, tmp_path, t):
    surface, ranges = phantom.heart_frame(t)
    path = tmp_path / f"heart_t{t:02d}.off"
    write_off(path, surface, phantom.frame_comments(t, ranges), precision=phantom.OFF_PRECISION)
    assert path.read_bytes() == (folder / path.name).read_bytes()


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(phantom.HARD_VARIANTS))
def test_committed_hard_variants_are_what_the_generator_writes(folder, tmp_path, name):
    params = phantom.HARD_VARIANTS[name]
    surface, ranges = phantom.heart_frame(0, params)
    path = tmp_path / f"hard_{name}.off"
    comments = phantom.frame_comments(0, ranges, params, name)
    write_off(path, surface, comments, precision=phantom.OFF_PRECISION)
    assert path.read_bytes() == (folder / path.name).read_bytes()


def test_series_files_sort_in_frame_order_and_share_one_connectivity(folder, frames):
    names = sorted(p.name for p in folder.glob("heart_t*.off"))
    assert names == [f"heart_t{t:02d}.off" for t in range(N_FRAMES)]
    first = frames[0][0]
    ranges = header_ranges(folder / names[0])
    for name, (surface, _, _) in zip(names, frames, strict=True):
        assert np.array_equal(surface.faces, first.faces), name
        assert surface.n_points == first.n_points, name
        assert header_ranges(folder / name) == ranges, name
    assert not np.allclose(frames[0][0].points, frames[12][0].points)


def test_header_ranges_tile_the_file_with_the_lv_neither_first_nor_last(ranges, frames):
    spans = sorted(ranges.values())
    assert list(ranges) == list(PARTS)
    assert spans[0][0] == 0
    assert spans[-1][1] == frames[0][0].n_faces - 1
    assert all(b[0] == a[1] + 1 for a, b in itertools.pairwise(spans))
    first, last = ranges["lv_endocardium"]
    assert (first, last) not in (spans[0], spans[-1])
    assert 1500 <= last - first + 1 <= 3000
    assert phantom.heart_frame(0)[1] == ranges


def test_lv_range_is_one_open_surface_with_two_simple_rims(ranges, frames):
    surface, lv, _ = frames[0]
    n, _ = face_components(lv.faces)
    assert n == 1
    table = edge_table(lv.faces)
    assert table.counts.max() == 2
    loops = boundary_loops(lv.points, lv.faces, table)
    assert len(loops) == 2
    assert all(loop.simple and 30 <= loop.n_vertices <= 90 for loop in loops)
    # Non-planar rims (a saddle), but not wildly so.
    assert all(0.3 < loop.planarity < 3.0 for loop in loops)
    # The range is exactly the endocardium: no face outside it touches its vertices.
    others = outside(surface, ranges["lv_endocardium"])
    assert len(others) + lv.n_points == surface.n_points


def test_capped_cavity_is_watertight_and_outward_in_every_frame(frames):
    for t, (_, lv, capped) in enumerate(frames):
        table = edge_table(capped.surface.faces)
        assert (table.counts == 2).all(), t
        assert capped.volume > 0, t
        assert capped.volume == pytest.approx(capped.surface.signed_volume), t
        assert triangle_angles(lv.triangles).min() >= 20.0, t  # no slivers, ED to ES


# ---------------------------------------------------------------------------------------------
# Sizes and motion


def test_adult_sizes_at_end_diastole(frames):
    _, lv, capped = frames[0]
    mitral, aortic = capped.caps  # named by size: the larger is the mitral orifice
    assert 25.0 <= mitral.perimeter / np.pi <= 30.0
    assert 20.0 <= aortic.perimeter / np.pi <= 23.0
    apex_to_mitral = (mitral.centroid - lv.points) @ mitral.normal
    assert 80.0 <= apex_to_mitral.max() <= 90.0
    # Side by side, tilted relative to each other, with a thin ridge between them.
    tilt = np.degrees(np.arccos(mitral.normal @ aortic.normal))
    assert 10.0 <= tilt <= 45.0
    gap = np.linalg.norm(
        lv.points[mitral.loop][:, None] - lv.points[aortic.loop][None], axis=2
    ).min()
    assert 1.5 <= gap <= 6.0


def test_volume_curve_has_the_ejection_fraction_of_a_healthy_lv(frames):
    volumes = np.array([capped.volume for _, _, capped in frames]) / 1000.0  # mL
    edv, es = volumes[0], int(np.argmin(volumes))
    ef = 100.0 * (edv - volumes[es]) / edv
    assert 100.0 <= edv <= 160.0
    assert volumes.argmax() == 0
    assert 11 <= es <= 13
    assert 55.0 <= ef <= 60.0
    # Ejection then filling: volumes fall monotonically to end-systole and rise after it.
    assert (np.diff(volumes[: es + 1]) < 0).all()
    assert (np.diff(volumes[es:]) > 0).all()


def test_end_systolic_cavity_is_elongated(frames):
    ed, es = (apex_ratios(frames[t][2].surface, frames[t][1], frames[t][2].caps) for t in (0, 12))
    # A ball placed on the end-systolic inertia ellipsoid does not reach the apex.
    assert min(es) >= 1.2
    assert max(ed) < 1.1
    assert es[0] > ed[0] + 0.15


def test_motion_is_not_a_similarity(frames):
    a, b = frames[0][1].points, frames[12][1].points
    a0, b0 = a - a.mean(axis=0), b - b.mean(axis=0)
    u, s, vt = np.linalg.svd(b0.T @ a0)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ d @ vt
    scale = (s * np.diag(d)).sum() / (a0**2).sum()
    residual = np.sqrt(((b0 - scale * a0 @ rotation.T) ** 2).sum(axis=1).mean())
    assert residual >= 2.0  # mm: shortening, uneven radial contraction and twist


def test_wall_thickens_the_epicardium_moves_less(ranges, frames):
    first, last = ranges["lv_epicardium"]
    epi = [extract_faces(frames[t][0], faces=f"{first}-{last}").surface.points for t in (0, 12)]
    endo = [frames[t][1].points for t in (0, 12)]
    assert (
        np.linalg.norm(epi[1] - epi[0], axis=1).mean()
        < 0.7 * np.linalg.norm(endo[1] - endo[0], axis=1).mean()
    )


# ---------------------------------------------------------------------------------------------
# Rims and the other parts


def test_caps_meet_the_wall_at_sharp_angles_in_every_frame(frames):
    for t, (_, lv, _) in enumerate(frames):
        for angles in rim_angles(lv):
            assert angles.max() <= 100.0, t
            assert 60.0 <= angles.mean() <= 90.0, t


def test_no_other_part_reaches_into_the_lv_cavity(ranges, frames):
    for t in (0, 6, 12, 20):
        surface, _, capped = frames[t]
        others = outside(surface, ranges["lv_endocardium"])
        d = SurfaceDistance(capped.surface).query(others, signed=True).distance
        assert d.min() > 0.5, t  # outside the cavity, caps included, with a gap (mm)


def test_closed_parts_do_not_contain_the_lv(ranges, frames):
    surface, lv, _ = frames[12]
    for name in ("left_atrium", "right_atrium", "right_ventricle"):
        first, last = ranges[name]
        part = extract_faces(surface, faces=f"{first}-{last}").surface
        d = SurfaceDistance(part).query(lv.points, signed=True).distance
        assert d.min() > 0.5, name


# ---------------------------------------------------------------------------------------------
# Hard variants


def variant_lv(folder: Path, name: str) -> tuple[Surface, object]:
    path = folder / f"hard_{name}.off"
    first, last = lv_range(path)
    lv = extract_faces(read_off(path), faces=f"{first}-{last}").surface
    return lv, cap_holes(lv)


def test_cap160_mitral_rim_meets_its_cap_at_20_degrees(folder):
    lv, capped = variant_lv(folder, "cap160")
    mitral_loop = set(capped.caps[0].loop.tolist())
    angles = rim_angles(lv)
    mitral = [a for a, loop in zip(angles, fan_cap(lv)[2], strict=True) if loop[0] in mitral_loop]
    (m,) = mitral
    # Interior angle ~20 degrees: the outward normals of wall and cap ~160 degrees apart.
    assert m.min() >= 15.0
    assert m.max() <= 25.0
    assert m.mean() == pytest.approx(20.0, abs=2.0)
    assert max(a.max() for a in angles) <= 100.0


def test_close_orifices_nearly_touch(folder):
    lv, capped = variant_lv(folder, "close_orifices")
    mitral, aortic = capped.caps
    gap = np.linalg.norm(
        lv.points[mitral.loop][:, None] - lv.points[aortic.loop][None], axis=2
    ).min()
    assert 0.5 <= gap <= 1.5
    assert (edge_table(capped.surface.faces).counts == 2).all()


def test_thin_apex_is_pointed(folder, frames):
    lv, capped = variant_lv(folder, "thin_apex")
    _, lv0, capped0 = frames[0]
    ratio = apex_ratios(capped.surface, lv, capped.caps)[0]
    assert ratio >= 1.15
    assert ratio > apex_ratios(capped0.surface, lv0, capped0.caps)[0] + 0.15


# ---------------------------------------------------------------------------------------------
# API


def test_frame_api_ranges_labels_and_periodic_cycle():
    p = PhantomParams()
    surface, ranges = phantom.heart_frame(0, p)
    assert list(ranges) == list(PARTS)
    for number, name in enumerate(PARTS, start=1):
        first, last = ranges[name]
        assert (surface.labels[first : last + 1] == number).all()
    assert phantom.contraction(0, p) == 0.0
    assert phantom.contraction(p.end_systole, p) == 1.0
    assert phantom.contraction(p.n_frames + 5.5, p) == pytest.approx(phantom.contraction(5.5, p))
    again, _ = phantom.heart_frame(p.n_frames, p)
    assert np.array_equal(again.points, surface.points)
    between, _ = phantom.heart_frame(11.5, p)
    assert np.array_equal(between.faces, surface.faces)


def test_bad_parameters_are_refused_with_the_value_named():
    p = PhantomParams()
    with pytest.raises(ParameterError, match="end_systole = 40"):
        phantom.heart_frame(0, replace(p, end_systole=40))
    with pytest.raises(ParameterError, match="offset = 12"):
        phantom.heart_frame(0, replace(p, aortic=replace(p.aortic, offset=12.0)))
    with pytest.raises(ParameterError, match=r"shortening = 0\.6"):
        phantom.heart_frame(0, replace(p, shortening=0.6))
