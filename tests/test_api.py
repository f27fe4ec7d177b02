"""The Python API: load, fit, check, write -- every output format read back with its tags."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import replace
from pathlib import Path

import meshio
import numpy as np
import pytest

# The meshio decoding helpers of the writers' own round-trip tests (tests/test_writers.py).
from test_writers import _blocks, _triangles, read_dolfin_facets

import lvstudio
from lvstudio import api
from lvstudio.engine import writers
from lvstudio.engine.distance import SurfaceDistance
from lvstudio.engine.errors import FitError, InputError, ParameterError
from lvstudio.engine.pipeline import check_valid
from lvstudio.engine.surface import WALL
from lvstudio.engine.surface_io import read_surface
from lvstudio.engine.tetmesh import mean_ratio

FORMATS = [(".vtu", None), (".xdmf", None), (".msh", None), (".msh", "2.2")]
FORMATS += [(".xml", None), (".mesh", None), (".inp", None)]
FORMAT_IDS = ["vtu", "xdmf", "msh41", "msh22", "dolfin", "medit", "abaqus"]


def read_back(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """``(points, tets, facets, tags, point_data)`` of a mesh :func:`api.write_fit` wrote,
    read with meshio and the ids ``markers.json`` records for the format."""
    ids = json.loads((path.parent / writers.MARKERS_FILE).read_text())["format_ids"]
    fmt = writers.format_of(path)
    if fmt == "xdmf":
        vol = meshio.read(path)
        facets, tags = _triangles(
            meshio.read(writers.facets_xdmf_path(path)), "tag", ids[fmt]["facets"]
        )
        return vol.points, vol.cells[0].data, facets, tags, vol.point_data
    if fmt == "dolfin-xml":
        alone = path.parent / "alone"  # meshio would also try to parse the marker files
        alone.mkdir()
        mesh = meshio.read(shutil.copy(path, alone))
        cells, facets, tags = read_dolfin_facets(path, ids[fmt]["facets"])
        np.testing.assert_array_equal(cells, mesh.cells[0].data)
        return mesh.points, cells, facets, tags, {}
    mesh = meshio.read(path)
    (i,) = _blocks(mesh, "tetra")
    if fmt == "abaqus":
        (j,) = _blocks(mesh, "triangle")
        facets = mesh.cells[j].data
        tags = np.full(len(facets), -1)
        for tag, name in ids[fmt]["element_sets"].items():
            tags[mesh.cell_sets[name][j]] = int(tag)
    else:
        key = {"vtu": "tag", "gmsh": "gmsh:physical", "medit": "medit:ref"}[fmt]
        facets, tags = _triangles(mesh, key, ids[fmt]["facets"])
    data = {k: v for k, v in mesh.point_data.items() if not k.startswith(("gmsh:", "medit:"))}
    return mesh.points, mesh.cells[i].data, facets, tags, data


def sorted_rows(facets: np.ndarray, tags: np.ndarray) -> np.ndarray:
    rows = np.column_stack([np.sort(facets, axis=1), tags])
    return rows[np.lexsort(rows.T[::-1])]


@pytest.mark.parametrize(("ext", "version"), FORMATS, ids=FORMAT_IDS)
def test_every_format_round_trips_with_its_tags(tmp_path, phantom_fit, ext, version):
    res, target = phantom_fit.result, phantom_fit.target
    path = tmp_path / f"lv{ext}"
    written = api.write_fit(res, path, gmsh_version=version)
    outputs = api.output_paths(path)
    for p in (path, tmp_path / writers.MARKERS_FILE, outputs["report"], outputs["plot"]):
        assert p in written
        assert p.stat().st_size > 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left

    points, tets, facets, tags, point_data = read_back(path)
    np.testing.assert_array_equal(points, res.mesh.points)
    if ext == ".xml":  # DOLFIN's UFC ordering sorts each cell's vertices
        np.testing.assert_array_equal(tets, np.sort(res.mesh.tets, axis=1))
    else:
        np.testing.assert_array_equal(tets, res.mesh.tets)
    np.testing.assert_array_equal(
        sorted_rows(facets, tags), sorted_rows(res.facets, res.facet_tags)
    )
    # Tags as read back: every cap facet lies on that cap of the target.
    caps = tags > WALL
    assert caps.any()
    near = SurfaceDistance(target.surface).query(points[facets[caps]].mean(axis=1)).face
    np.testing.assert_array_equal(target.surface.face_tags[near], tags[caps])
    markers = json.loads((tmp_path / writers.MARKERS_FILE).read_text())["facet_tags"]
    assert markers == {str(k): v for k, v in target.markers.items()}
    if ext in (".vtu", ".xdmf", ".msh"):  # the formats that keep point data
        np.testing.assert_array_equal(point_data["fit_error"], res.fit_error)
    report = json.loads(outputs["report"].read_text())
    assert report["outputs"] == [str(p) for p in written[:-2]]  # mesh files, then report, plot


def test_check_output_refuses_before_any_work(tmp_path, ct_sample):
    with pytest.raises(InputError, match="overwrite the input"):
        api.check_output(ct_sample.path, [ct_sample.path])
    with pytest.raises(InputError, match=r"unknown mesh extension '\.stl'"):
        api.check_output(tmp_path / "lv.stl")
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(InputError, match="not a writable folder"):
        api.check_output(blocker / "lv.vtu")
    deep = tmp_path / "new" / "deeper" / "lv.vtu"
    assert api.check_output(deep) == deep  # missing folders are made when writing
    assert not (tmp_path / "new").exists()


def _inverted(res):
    """``res`` with its first cell turned inside out."""
    tets = res.mesh.tets.copy()
    tets[0, [0, 1]] = tets[0, [1, 0]]
    mesh = replace(res.mesh, tets=tets)
    return replace(res, mesh=mesh, quality=mean_ratio(mesh.points, tets))


def test_check_valid_names_where_the_inverted_cells_are(ct_fit):
    res = ct_fit.result
    check_valid(res)  # valid: nothing raised
    bad = _inverted(res)
    assert bad.n_inverted == 1
    with pytest.raises(FitError, match="1 inverted cells") as err:
        check_valid(bad)
    x, y, z = bad.mesh.points[bad.mesh.tets[0]].mean(axis=0)
    assert f"({x:.4g}, {y:.4g}, {z:.4g})" in str(err.value)
    assert "no output written" in str(err.value)
    check_valid(bad, allow_invalid=True)


def test_load_target_takes_a_file_or_a_surface(ct_sample, ct_target):
    again = api.load_target(read_surface(ct_sample.path), faces=ct_sample.faces)
    np.testing.assert_array_equal(again.surface.points, ct_target.surface.points)
    np.testing.assert_array_equal(again.surface.faces, ct_target.surface.faces)
    one_based = api.load_target(ct_sample.path, faces="13037-19554", one_based=True)
    np.testing.assert_array_equal(one_based.surface.faces, ct_target.surface.faces)


def test_fit_refuses_bad_parameters_before_any_work(ct_target):
    with pytest.raises(ParameterError, match="sigma"):
        api.fit(ct_target, overrides={"sigma": -1})
    with pytest.raises(ParameterError, match="'sigmaa'"):
        api.fit(ct_target, overrides={"sigmaa": 0.1})


def test_file_hash_is_the_sha256_of_the_bytes(ct_sample):
    assert (
        api.file_sha256(ct_sample.path) == hashlib.sha256(ct_sample.path.read_bytes()).hexdigest()
    )


def test_package_exposes_the_api_lazily():
    assert lvstudio.fit is api.fit
    assert lvstudio.write_fit is api.write_fit
    from lvstudio.series import fit_series

    assert lvstudio.fit_series is fit_series
    with pytest.raises(AttributeError, match="'nothing'"):
        lvstudio.nothing  # noqa: B018


def test_fit_file_imports_the_plotting_while_it_fits(ct_sample, tmp_path):
    # In a fresh interpreter, a stand-in for the fit waits for the plotting module (and so
    # matplotlib) to arrive: fit_file must have started importing it before the fit ends.
    import subprocess
    import sys

    code = f"""
import sys, time
from lvstudio import api

def fit(*args, **kwargs):
    for _ in range(200):
        if "lvstudio.engine.plots" in sys.modules and "matplotlib.figure" in sys.modules:
            print("imported during the fit")
            break
        time.sleep(0.05)
    raise SystemExit(0)

assert "lvstudio.engine.plots" not in sys.modules
api.fit = fit
api.fit_file({str(ct_sample.path)!r}, {str(tmp_path / "lv.vtu")!r}, faces={ct_sample.faces!r})
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "imported during the fit"
    assert not (tmp_path / "lv.vtu").exists()
