"""``lvstudio fit``, ``series`` and ``validate ellipsoid``: what they write and print, and one
clear error (exit 1, one line, nothing left behind) for each bad input; exit 2 for bad usage."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import replace
from pathlib import Path

import meshio
import numpy as np
import pytest

import lvstudio
from lvstudio import api
from lvstudio.engine.params import FitParams
from lvstudio.engine.pipeline import FitResult
from lvstudio.engine.tetmesh import boundary_facets, mean_ratio
from lvstudio.engine.validation import VOLUME, distance_to_ellipsoid

STAGES = ("placement", "background", "distance", "edge_map", "gvf", "flow", "snap", "smooth")


def fit_args(sample, output) -> list:
    return ["fit", sample.path, "--faces", sample.faces, "-o", output, "--template", "auto-3.8k"]


def one_error_line(run, command: str = "fit") -> str:
    """The single message of a failed run (no traceback)."""
    assert run.code == 1, run.stderr
    assert "Traceback" not in run.stderr
    lines = [x for x in run.stderr.splitlines() if x.strip()]
    assert len(lines) == 1, run.stderr
    assert lines[0].startswith(f"lvstudio {command}: error: ")
    return lines[0]


def listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# -- fit ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cli_fit(tmp_path_factory, cli, ct_sample):
    out = tmp_path_factory.mktemp("cli_fit") / "lv.vtu"
    return cli(fit_args(ct_sample, out)), out


def test_fit_writes_mesh_report_plot_and_markers(cli_fit):
    run, out = cli_fit
    assert run.code == 0, run.stderr
    assert listing(out.parent) == ["lv.json", "lv.png", "lv.vtu", "markers.json"]
    markers = json.loads((out.parent / "markers.json").read_text())
    assert markers["facet_tags"] == {"0": "wall"}


def test_fit_prints_the_summary(cli_fit):
    run, out = cli_fit
    report = json.loads(out.with_suffix(".json").read_text())
    lines = run.stdout.splitlines()
    q, m = report["quality"], report["mesh"]
    assert lines[0] == (
        f"mesh: {m['n_points']} vertices, {m['n_tets']} tetrahedra, {m['n_facets']} facets"
    )
    for start in ("volume:", "fit:", "Hausdorff:", "quality:", "flow:", "time:", "wrote:"):
        assert any(x.startswith(start) for x in lines), start
    assert f"inverted {q['inverted']}" in run.stdout
    assert f"{report['flow']['steps']} steps ({report['flow']['stopped_because']})" in run.stdout
    assert str(out) in run.stdout


def test_fit_report_has_every_field_the_issue_lists(cli_fit, ct_sample):
    _, out = cli_fit
    r = json.loads(out.with_suffix(".json").read_text())
    assert r["input"]["sha256"] == hashlib.sha256(ct_sample.path.read_bytes()).hexdigest()
    assert r["input"]["path"] == str(ct_sample.path)
    assert r["input"]["faces"] == ct_sample.faces == r["target"]["selection"]
    assert r["parameters"] == FitParams(template="auto-3.8k").flat()
    assert r["version"] == lvstudio.__version__
    assert set(STAGES) <= set(r["stages_s"])
    assert all(t >= 0 for t in r["stages_s"].values())
    assert r["flow"]["steps"] >= 0
    assert r["flow"]["stopped_because"]
    v = r["volume"]
    assert v["rel_error"] == pytest.approx((v["mesh"] - v["target"]) / v["target"])
    for key in ("mean", "max", "hausdorff_mesh_to_target", "hausdorff_target_to_mesh"):
        assert r["fit"][key] >= 0
        assert r["fit"][f"{key}_rel"] == pytest.approx(r["fit"][key] / r["fit"]["length_scale"])
    assert {"min", "mean", "p1", "min_dihedral_deg", "inverted"} <= set(r["quality"])
    assert r["outputs"][0] == str(out)


def test_fit_mesh_file_is_the_api_result(cli_fit, ct_fit):
    """Same engine, same parameters: the CLI writes exactly what the API returns."""
    _, out = cli_fit
    m = meshio.read(out)
    res = ct_fit.result
    np.testing.assert_array_equal(m.points, res.mesh.points)
    np.testing.assert_array_equal(m.get_cells_type("tetra"), res.mesh.tets)
    r = json.loads(out.with_suffix(".json").read_text())
    q = mean_ratio(m.points, m.get_cells_type("tetra"))
    assert r["quality"]["min"] == pytest.approx(q.min(), rel=1e-12)
    assert r["quality"]["inverted"] == int((q <= 0).sum())


def test_range_outside_the_file(tmp_path, cli, ct_sample):
    run = cli(["fit", ct_sample.path, "--faces", "13036-99999", "-o", tmp_path / "lv.vtu", "-q"])
    assert "99999" in one_error_line(run)
    assert listing(tmp_path) == []


def test_unwritable_output_path(tmp_path, cli, ct_sample):
    blocker = tmp_path / "afile"
    blocker.write_text("not a folder")
    out = blocker / "lv.vtu"
    assert str(out) in one_error_line(cli([*fit_args(ct_sample, out), "-q"]))
    assert listing(tmp_path) == ["afile"]
    assert blocker.read_text() == "not a folder"


def test_output_path_equal_to_the_input(tmp_path, cli, ct_sample):
    heart = Path(shutil.copy(ct_sample.path, tmp_path / "heart.off"))
    before = heart.read_bytes()
    args = ["fit", heart, "--faces", ct_sample.faces, "-o", heart, "-q"]
    assert "overwrite the input" in one_error_line(cli(args))
    assert heart.read_bytes() == before
    assert listing(tmp_path) == ["heart.off"]


def test_unknown_extension(tmp_path, cli, ct_sample):
    line = one_error_line(cli([*fit_args(ct_sample, tmp_path / "lv.stl"), "-q"]))
    assert "'.stl'" in line
    assert ".vtu" in line  # says what is supported
    assert listing(tmp_path) == []


def test_bad_parameter(tmp_path, cli, ct_sample):
    run = cli([*fit_args(ct_sample, tmp_path / "lv.vtu"), "--set", "sigmaa=0.1", "-q"])
    assert "'sigmaa'" in one_error_line(run)
    assert listing(tmp_path) == []


def test_every_accepted_placement_method_works_or_is_refused_cleanly(tmp_path, cli, ct_sample):
    run = cli([*fit_args(ct_sample, tmp_path / "lv.vtu"), "--set", "placement.method=landmarks"])
    assert "landmarks" in one_error_line(run)
    assert listing(tmp_path) == []


@pytest.mark.parametrize(
    "argv",
    [
        ["fit", "heart.off", "--faces", "1-2"],  # no -o
        ["fit", "heart.off", "-o", "lv.vtu"],  # no selection
        ["fit", "heart.off", "--faces", "1-2", "--labels", "1", "-o", "lv.vtu"],
        ["fit", "heart.off", "--faces", "1-2", "-o", "lv.vtu", "--msh-version", "3"],
        ["fit", "heart.off", "--faces", "1-2", "-o", "lv.vtu", "--bogus"],
        ["validate", "ellipsoid", "--mode", "fast"],
        ["validate"],
    ],
)
def test_bad_usage_exits_2(tmp_path, cli, argv):
    run = cli(argv)
    assert run.code == 2
    assert "usage:" in run.stderr
    assert listing(tmp_path) == []


def test_no_command_prints_help_and_exits_2(cli):
    run = cli([])
    assert run.code == 2
    assert "usage:" in run.stdout


def _turned_inside_out(res: FitResult) -> FitResult:
    tets = res.mesh.tets.copy()
    tets[:2, [0, 1]] = tets[:2, [1, 0]]
    mesh = replace(res.mesh, tets=tets)
    return replace(res, mesh=mesh, quality=mean_ratio(mesh.points, tets))


def test_inverted_cells_exit_1_naming_where_and_write_nothing(
    tmp_path, cli, ct_sample, ct_fit, monkeypatch
):
    bad = _turned_inside_out(ct_fit.result)

    def fake_fit_events(target, params, template=None):
        return bad
        yield  # a generator that yields nothing and returns the result

    monkeypatch.setattr(api, "fit_events", fake_fit_events)
    out = tmp_path / "lv.vtu"
    line = one_error_line(cli([*fit_args(ct_sample, out), "-q"]))
    assert "2 inverted cells" in line
    x, y, z = bad.mesh.points[bad.mesh.tets[0]].mean(axis=0)
    assert f"({x:.4g}, {y:.4g}, {z:.4g})" in line
    assert listing(tmp_path) == []
    # --allow-invalid writes it anyway.
    run = cli([*fit_args(ct_sample, out), "-q", "--allow-invalid"])
    assert run.code == 0, run.stderr
    m = meshio.read(out)
    assert (mean_ratio(m.points, m.get_cells_type("tetra")) <= 0).sum() == 2


# -- series ---------------------------------------------------------------------------------


@pytest.mark.slow  # ~8 s: a frame-0 fit and one follower
def test_series_with_a_glob(tmp_path, cli, assets):
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in (0, 1):
        shutil.copy(assets / "phantom" / f"heart_t{k:02d}.off", frames / f"lv_t{k}.off")
    out = tmp_path / "out" / "cycle.xdmf"
    args = ["series", frames / "lv_t*.off", "--faces", "1307-3968", "-o", out]
    run = cli([*args, "--template", "auto-3.8k"])
    assert run.code == 0, run.stderr
    assert listing(out.parent) == ["cycle.h5", "cycle.json", "cycle.xdmf", "cycle_volume.png"]
    table = run.stdout.splitlines()
    assert table[0].split()[:3] == ["frame", "volume", "target"]
    assert [row.split()[0] for row in table[1:3]] == ["0", "1"]
    assert table[3].startswith("ejection fraction")
    report = json.loads(out.with_suffix(".json").read_text())
    assert [Path(f["file"]).name for f in report["frames"]] == ["lv_t0.off", "lv_t1.off"]


def test_series_glob_matching_nothing(tmp_path, cli):
    run = cli(["series", tmp_path / "none_*.off", "--faces", "1-2", "-o", tmp_path / "s.xdmf"])
    assert "no file matches" in one_error_line(run, "series")
    assert listing(tmp_path) == []


# -- validate ellipsoid ---------------------------------------------------------------------


def test_validate_ellipsoid_writes_its_outputs_and_prints_the_figures(ellipsoid_validation):
    run, folder = ellipsoid_validation
    assert run.code == 0, run.stderr
    assert listing(folder) == ["ellipsoid.json", "ellipsoid.png", "ellipsoid.vtu", "markers.json"]
    out = run.stdout
    assert out.splitlines()[0].split() == [
        "step",
        "volume",
        "err(%)",
        "min",
        "q",
        "mean",
        "q",
        "fit",
        "mean",
        "fit",
        "max",
    ]
    for figure in ("volume:", "boundary to the ellipsoid:", "Hausdorff:", "quality:", "wall time"):
        assert figure in out
    rep = json.loads((folder / "ellipsoid.json").read_text())
    assert rep["parameters"]["placement.method"] == "none"  # the thesis keeps the ball in place
    assert rep["parameters"]["template"] == "3.8k"
    # The analytic figures it prints are those of the mesh it wrote.
    m = meshio.read(folder / "ellipsoid.vtu")
    tets = m.get_cells_type("tetra")
    d = distance_to_ellipsoid(m.points[np.unique(boundary_facets(tets))])
    assert rep["analytic"]["boundary_max_distance"] == pytest.approx(d.max(), rel=1e-9)
    assert f"max {d.max():.2e}" in out
    assert rep["analytic"]["volume"] == VOLUME
    n_steps = rep["flow"]["steps"]
    assert len([x for x in out.splitlines()[1:] if x.split()[0].isdigit()]) == n_steps


def test_a_command_builds_only_its_own_parser(loaded_by):
    # Every subcommand module imports what its command needs: ``fit`` must not pay for the
    # GVF validation's plots or the batch workers (1.5 s -> 0.3 s for ``fit --help``).
    loaded = loaded_by(
        "from lvstudio.cli import build_parser\n"
        "build_parser('fit').parse_args(['fit', 'x.off', '--faces', '0-9', '-o', 'y.vtu'])"
    )
    assert "lvstudio.cli.fit" in loaded
    assert not {"lvstudio.cli.validate_gvf", "lvstudio.workers.batch", "matplotlib"} & loaded


def test_top_level_options_come_before_the_command(cli, ct_sample):
    run = cli(["--debug", "info", ct_sample.path])
    assert run.code == 0
    assert "components" in run.stdout.lower()
