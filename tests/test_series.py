"""A short cardiac cycle: one connectivity, valid frames, velocity and displacement, the volume
curve's ejection fraction -- and frames that cannot be part of one series.

The series is the phantom's frames t = 0, 6, 12 (end-diastole to end-systole), copied under
names whose plain sort is not their natural order.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from lvstudio.engine.distance import SurfaceDistance
from lvstudio.engine.errors import InputError
from lvstudio.engine.params import resolve
from lvstudio.engine.series import check_same_connectivity, natural_key, natural_sort
from lvstudio.engine.surface import WALL
from lvstudio.engine.surface_io import read_surface
from lvstudio.engine.target import make_target
from lvstudio.engine.tetmesh import mean_ratio
from lvstudio.engine.xdmf_series import read_xdmf_facets, read_xdmf_series
from lvstudio.series import fit_series

FRAMES = (0, 6, 12)
TIMES = (0.0, 0.18, 0.36)  # seconds: not the frame indices, so velocities divide by dt
LV = "1307-3968"


def copy_frames(assets: Path, folder: Path) -> list[Path]:
    """The phantom's FRAMES as ``lv_t0.off``, ``lv_t6.off``, ``lv_t12.off``."""
    folder.mkdir(parents=True, exist_ok=True)
    return [
        Path(shutil.copy(assets / "phantom" / f"heart_t{k:02d}.off", folder / f"lv_t{k}.off"))
        for k in FRAMES
    ]


@pytest.fixture(scope="module")
def series(tmp_path_factory, assets, quick):
    folder = tmp_path_factory.mktemp("series")
    frames = copy_frames(assets, folder / "frames")
    out = folder / "out" / "cycle.xdmf"
    res = fit_series(
        sorted(frames, key=str),  # lv_t0, lv_t12, lv_t6: fit_series must reorder them
        LV,
        output=out,
        params=resolve(None, quick),
        times=TIMES,
    )
    return res, frames, out


@pytest.fixture(scope="module")
def readback(series):
    _, _, out = series
    return read_xdmf_series(out)


def test_frames_are_sorted_naturally(series):
    res, frames, _ = series
    assert res.frames == frames
    np.testing.assert_array_equal(res.times, TIMES)
    names = ["heart_t10.off", "heart_t9.off", "Heart_T1.off", "heart_t0.off"]
    assert [p.name for p in natural_sort(names)] == [
        "heart_t0.off",
        "Heart_T1.off",
        "heart_t9.off",
        "heart_t10.off",
    ]
    assert natural_key("a/t9.off") < natural_key("b/t10.off")


def test_one_connectivity_for_every_frame(series, readback):
    res, _, _ = series
    tets, points, times, _ = readback
    assert points.shape == (len(FRAMES), res.fits[0].mesh.n_points, 3)
    np.testing.assert_array_equal(times, TIMES)
    for fr, x in zip(res.fits, points, strict=True):
        np.testing.assert_array_equal(fr.mesh.tets, tets)
        np.testing.assert_array_equal(fr.facets, res.fits[0].facets)
        np.testing.assert_array_equal(fr.facet_tags, res.fits[0].facet_tags)
        np.testing.assert_array_equal(fr.mesh.points, x)


def test_every_frame_is_valid(readback, series):
    tets, points, _, _ = readback
    for x in points:
        assert mean_ratio(x, tets).min() > 0
    report = series[0].report
    assert [f["inverted"] for f in report["frames"]] == [0] * len(FRAMES)


def test_velocity_and_displacement(readback):
    _, points, times, data = readback
    np.testing.assert_array_equal(data["velocity"][0], 0.0)
    for k in range(1, len(times)):
        expected = (points[k] - points[k - 1]) / (times[k] - times[k - 1])
        np.testing.assert_allclose(data["velocity"][k], expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(data["displacement"], points - points[0], rtol=0, atol=1e-12)
    assert np.abs(data["displacement"][-1]).max() > 0  # the ventricle did move


def test_volume_curve_and_ejection_fraction(series):
    res, frames, out = series
    # The targets' volumes, each frame capped on its own (not through the series' code).
    own = np.array([make_target(read_surface(p), faces=LV).volume for p in frames])
    ef_targets = (own.max() - own.min()) / own.max()
    assert abs(res.ejection_fraction - ef_targets) <= 0.01  # within one point
    np.testing.assert_allclose(res.volumes, [f.mesh.volume for f in res.fits])
    np.testing.assert_allclose(res.target_volumes, own, rtol=5e-3)
    np.testing.assert_allclose(res.volumes, res.target_volumes, rtol=5e-3)
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["ejection_fraction"] == pytest.approx(res.ejection_fraction)
    assert report["ejection_fraction_target"] == pytest.approx(ef_targets, abs=0.01)
    assert (report["end_diastole_frame"], report["end_systole_frame"]) == (0, len(FRAMES) - 1)
    assert [f["file"] for f in report["frames"]] == [str(p) for p in frames]
    assert (out.parent / "cycle_volume.png").stat().st_size > 0


def test_cap_facets_stay_on_their_caps_in_every_frame(series):
    res, _, out = series
    facets, tags, markers = read_xdmf_facets(out)
    assert markers == res.fits[0].markers
    caps = tags > WALL
    for fr, target in zip(res.fits, res.targets, strict=True):
        centroids = fr.mesh.points[facets[caps]].mean(axis=1)
        near = SurfaceDistance(target.surface).query(centroids).face
        np.testing.assert_array_equal(target.surface.face_tags[near], tags[caps])


def test_a_frame_with_other_faces_is_refused_naming_it(tmp_path, assets, quick):
    frames = copy_frames(assets, tmp_path / "frames")
    text = frames[1].read_text().splitlines()
    n_points, n_faces, _ = map(int, next(x for x in text if x[:1].isdigit()).split())
    header = next(i for i, x in enumerate(text) if x[:1].isdigit())
    text[header] = f"{n_points} {n_faces - 1} 0"
    frames[1].write_text("\n".join(text[:-1]) + "\n")  # one face fewer
    out = tmp_path / "out" / "cycle.xdmf"
    with pytest.raises(InputError, match=str(frames[1])) as err:
        fit_series(frames, LV, output=out, params=resolve(None, quick))
    assert f"{n_faces - 1} faces" in str(err.value)
    assert not out.parent.exists()  # refused before anything was written


def test_same_face_count_other_connectivity_is_refused(assets):
    first = read_surface(assets / "phantom" / "heart_t00.off")
    other = first.replace(faces=np.roll(first.faces, 1, axis=0))
    check_same_connectivity(first, first, "t0")
    with pytest.raises(InputError, match="t6: its faces connect other vertices"):
        check_same_connectivity(first, other, "t6")
