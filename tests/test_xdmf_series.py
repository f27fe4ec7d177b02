"""The moving-mesh XDMF series: one connectivity, exact per-frame geometry, ALE velocities,
incremental commits that survive a crash, and readers other than ours (meshio, VTK)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

from lvstudio.engine.errors import InputError
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.xdmf_series import (
    XdmfSeriesWriter,
    read_xdmf_facets,
    read_xdmf_series,
    write_xdmf_series,
)

ROOT = Path(__file__).resolve().parents[1]
MARKERS = {0: "wall", 1: "mitral", 2: "aortic"}
T = 5
TIMES = np.linspace(0.0, 0.8, T)
VELOCITY = np.array([0.3, -0.2, 0.1])


@pytest.fixture(scope="module")
def series():
    """A 2x2x2 Kuhn cube moving as x(t) = x0 * (1 + 0.2 sin t) + t * VELOCITY."""
    mesh = BoxGrid(np.zeros(3), 0.5, (2, 2, 2)).mesh
    facets = mesh.boundary_facets()
    tags = (mesh.points[facets].mean(axis=1)[:, 0] < 1e-9).astype(np.int64)
    frames = [mesh.points * (1 + 0.2 * np.sin(t)) + t * VELOCITY for t in TIMES]
    return mesh.tets, facets, tags, frames


def _write(path, series, **kw):
    tets, facets, tags, frames = series
    fit = [np.full(len(frames[0]), 0.01 * k) for k in range(T)]
    return write_xdmf_series(
        path, tets, facets, tags, frames, TIMES, {"fit_error": fit}, MARKERS, **kw
    )


def test_every_frame_references_one_connectivity_written_once(tmp_path, series):
    paths = _write(tmp_path / "lv.xdmf", series)
    assert paths == [tmp_path / "lv.xdmf", tmp_path / "lv.h5"]
    root = ET.parse(paths[0]).getroot()
    volume = root.findall("Domain/Grid[@Name='volume']/Grid")
    assert len(volume) == T
    assert {g.find("Topology/DataItem").text for g in volume} == {"lv.h5:/mesh/tets"}
    with h5py.File(paths[1]) as f:
        int_datasets = []
        f.visititems(
            lambda name, obj: (
                int_datasets.append(name)
                if isinstance(obj, h5py.Dataset) and obj.dtype.kind == "i"
                else None
            )
        )
    assert sorted(int_datasets) == ["mesh/facet_tags", "mesh/facets", "mesh/tets"]
    tets, *_ = read_xdmf_series(paths[0])
    np.testing.assert_array_equal(tets, series[0])


def test_geometry_and_times_round_trip_exactly(tmp_path, series):
    _write(tmp_path / "lv.xdmf", series)
    _, points, times, data = read_xdmf_series(tmp_path / "lv.xdmf")
    np.testing.assert_array_equal(points, np.stack(series[3]))
    np.testing.assert_array_equal(times, TIMES)
    np.testing.assert_array_equal(data["fit_error"][:, 0], 0.01 * np.arange(T))


def test_displacement_from_frame_0_and_velocity_between_frames(tmp_path, series):
    _write(tmp_path / "lv.xdmf", series)
    _, x, t, data = read_xdmf_series(tmp_path / "lv.xdmf")
    np.testing.assert_array_equal(data["displacement"], x - x[0])
    np.testing.assert_array_equal(data["velocity"][0], 0.0)
    expected = (x[1:] - x[:-1]) / (t[1:] - t[:-1])[:, None, None]
    np.testing.assert_allclose(data["velocity"][1:], expected, rtol=1e-15, atol=1e-15)
    # The motion's translation part is t * VELOCITY: a vertex at the origin moves with it
    # exactly, whatever the scaling part does.
    origin = int(np.flatnonzero(~x[0].any(axis=1))[0])
    np.testing.assert_allclose(data["velocity"][1:, origin], np.tile(VELOCITY, (T - 1, 1)))


def test_facets_tags_and_markers_are_stored(tmp_path, series):
    _write(tmp_path / "lv.xdmf", series)
    facets, tags, markers = read_xdmf_facets(tmp_path / "lv.xdmf")
    np.testing.assert_array_equal(facets, series[1])
    np.testing.assert_array_equal(tags, series[2])
    assert markers == MARKERS


def test_frames_can_come_from_an_iterator(tmp_path, series):
    tets, facets, tags, frames = series
    write_xdmf_series(tmp_path / "lv.xdmf", tets, facets, tags, iter(frames), TIMES)
    _, points, _, data = read_xdmf_series(tmp_path / "lv.xdmf")
    np.testing.assert_array_equal(points, np.stack(frames))
    assert sorted(data) == ["displacement", "velocity"]


def test_each_append_commits_a_readable_series(tmp_path, series):
    tets, facets, tags, frames = series
    path = tmp_path / "lv.xdmf"
    writer = XdmfSeriesWriter(path, tets, facets, tags, MARKERS)
    assert read_xdmf_series(path)[2].size == 0  # a valid, empty series from the start
    for k in range(T):
        writer.append(TIMES[k], frames[k])
        _, points, times, _ = read_xdmf_series(path)
        np.testing.assert_array_equal(points, np.stack(frames[: k + 1]))
        np.testing.assert_array_equal(times, TIMES[: k + 1])


CRASH = """
import os, sys
import numpy as np
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine import xdmf_series as xs

mesh = BoxGrid(np.zeros(3), 0.5, (2, 2, 2)).mesh
facets = mesh.boundary_facets()
path, k, where = sys.argv[1], int(sys.argv[2]), sys.argv[3]
writer = xs.XdmfSeriesWriter(path, mesh.tets, facets, np.zeros(len(facets)), {0: "wall"})
commit = writer._commit
if where == "mid-frame":  # frame k's data reach the HDF5 file, its commit never happens
    writer._commit = lambda: os._exit(3) if writer.n_frames > k else commit()
for i in range(10):
    if where == "between" and i == k:
        os._exit(3)
    writer.append(0.1 * i, mesh.points * (1 + 0.1 * i))
"""


@pytest.mark.parametrize("where", ["between", "mid-frame"])
def test_a_crash_leaves_the_finished_frames_and_resume_continues(tmp_path, series, where):
    path = tmp_path / "lv.xdmf"
    k = 3
    run = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(CRASH), str(path), str(k), where],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 3, run.stderr
    tets, points, times, _ = read_xdmf_series(path)
    assert len(points) == len(times) == k
    with h5py.File(path.with_suffix(".h5")) as f:
        assert (str(k) in f["frames"]) == (where == "mid-frame")  # an uncommitted frame
    mesh_points = points[0]
    np.testing.assert_array_equal(points[-1], mesh_points * (1 + 0.1 * (k - 1)))
    # Resume: the next frames follow the committed ones; leftovers of frame k are replaced.
    facets, tags, _ = read_xdmf_facets(path)
    writer = XdmfSeriesWriter(path, tets, facets, tags, resume=True)
    assert writer.n_frames == k
    for i in range(k, 5):
        writer.append(0.1 * i, mesh_points * (1 + 0.1 * i))
    _, points, times, data = read_xdmf_series(path)
    np.testing.assert_array_equal(points, [mesh_points * (1 + 0.1 * i) for i in range(5)])
    np.testing.assert_allclose(data["velocity"][k], mesh_points, rtol=1e-12)  # 0.1 x0 / 0.1


def test_resume_refuses_another_connectivity(tmp_path, series):
    _write(tmp_path / "lv.xdmf", series)
    tets = series[0][::-1]
    with pytest.raises(InputError, match="cannot resume, its connectivity"):
        XdmfSeriesWriter(tmp_path / "lv.xdmf", tets, series[1], series[2], resume=True)


def test_times_must_increase_and_the_bad_frame_is_not_committed(tmp_path, series):
    tets, facets, tags, frames = series
    path = tmp_path / "lv.xdmf"
    writer = XdmfSeriesWriter(path, tets, facets, tags)
    writer.append(0.5, frames[0])
    with pytest.raises(InputError, match=r"frame 1 at t = 0.5 does not follow t = 0.5"):
        writer.append(0.5, frames[1])
    assert len(read_xdmf_series(path)[2]) == 1


def test_point_data_names_are_checked(tmp_path, series):
    tets, facets, tags, frames = series
    writer = XdmfSeriesWriter(tmp_path / "lv.xdmf", tets, facets, tags)
    with pytest.raises(ValueError, match="reserved"):
        writer.append(0.0, frames[0], {"velocity": frames[0]})
    writer.append(0.0, frames[0], {"fit": frames[0][:, 0]})
    with pytest.raises(ValueError, match="differ from frame 0"):
        writer.append(1.0, frames[1], {"other": frames[1][:, 0]})


def test_not_a_series_is_an_input_error(tmp_path):
    path = tmp_path / "mesh.xdmf"
    meshio.write(path, meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))]))
    with pytest.raises(InputError, match=r"mesh\.xdmf: no temporal collection"):
        read_xdmf_series(path)
    with pytest.raises(InputError, match=r"written as \.xdmf"):
        XdmfSeriesWriter(tmp_path / "lv.vtu", np.zeros((0, 4)), np.zeros((0, 3)), [])


def test_meshio_time_series_reader_reads_tets_frame0_and_per_frame_data(tmp_path, series):
    _write(tmp_path / "lv.xdmf", series)
    frames = series[3]
    with meshio.xdmf.TimeSeriesReader(tmp_path / "lv.xdmf") as reader:
        points, cells = reader.read_points_cells()
        np.testing.assert_array_equal(points, frames[0])
        assert [c.type for c in cells] == ["tetra"]
        np.testing.assert_array_equal(cells[0].data, series[0])
        assert reader.num_steps == T
        for k in range(T):
            t, point_data, _ = reader.read_data(k)
            assert t == TIMES[k]
            np.testing.assert_allclose(points + point_data["displacement"], frames[k], atol=1e-15)


def test_vtk_xdmf_reader_plays_every_time_step(tmp_path, series):
    xdmf = pytest.importorskip("vtkmodules.vtkIOXdmf2")
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline

    _write(tmp_path / "lv.xdmf", series)
    reader = xdmf.vtkXdmfReader()
    reader.SetFileName(str(tmp_path / "lv.xdmf"))
    reader.UpdateInformation()
    steps = reader.GetOutputInformation(0).Get(vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    np.testing.assert_array_equal(steps, TIMES)
    for k, t in enumerate(TIMES):
        reader.UpdateTimeStep(t)
        out = reader.GetOutputDataObject(0)
        blocks = {
            out.GetMetaData(i).Get(out.NAME()): out.GetBlock(i)
            for i in range(out.GetNumberOfBlocks())
        }
        assert sorted(blocks) == ["facets", "volume"]
        volume, facets = blocks["volume"], blocks["facets"]
        assert volume.GetNumberOfCells() == len(series[0])
        np.testing.assert_array_equal(vtk_to_numpy(volume.GetPoints().GetData()), series[3][k])
        np.testing.assert_array_equal(vtk_to_numpy(facets.GetPoints().GetData()), series[3][k])
        np.testing.assert_array_equal(vtk_to_numpy(facets.GetCellData().GetArray("tag")), series[2])
        velocity = vtk_to_numpy(volume.GetPointData().GetArray("velocity"))
        assert np.any(velocity) == (k > 0)


def test_a_new_series_replaces_an_old_one_and_spares_inputs(tmp_path, series):
    tets, facets, tags, frames = series
    path = tmp_path / "lv.xdmf"
    _write(path, series)
    writer = XdmfSeriesWriter(path, tets, facets, tags)  # not resuming: start over
    writer.append(0.0, frames[2])
    _, points, times, _ = read_xdmf_series(path)
    np.testing.assert_array_equal(points, [frames[2]])
    np.testing.assert_array_equal(times, [0.0])
    before = path.read_bytes()
    with pytest.raises(InputError, match="refusing to overwrite the input"):
        XdmfSeriesWriter(path, tets, facets, tags, forbid=(path.with_suffix(".h5"),))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lv.h5", "lv.xdmf"]
