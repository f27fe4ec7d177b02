"""``lvstudio info`` and ``lvstudio extract``, driven through ``lvstudio.cli.main``."""

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

import lvstudio
from lvstudio.cli import main
from lvstudio.engine.surface import Surface
from lvstudio.engine.surface_io import read_surface, write_surface
from lvstudio.engine.topology import surface_report


@pytest.fixture(scope="module")
def ct(assets) -> Path:
    """The whole-heart CT model (seven closed parts; LV blood pool = faces 13036-19553)."""
    return assets / "samples" / "wholeheart_ct.off"


def open_tube(path: Path, m=40, rings=10) -> Path:
    """A tapered tube, open at both ends (two loops, the bottom one larger), with labels."""
    t = 2 * np.pi * np.arange(m) / m
    z = np.linspace(0, 2, rings + 1)
    r = 1 - 0.3 * z / 2
    pts = np.stack(
        [np.outer(r, np.cos(t)), np.outer(r, np.sin(t)), np.repeat(z[:, None], m, 1)], -1
    ).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(m), np.arange(rings))
    a, b = (j * m + i).ravel(), (j * m + (i + 1) % m).ravel()
    faces = np.concatenate([np.stack([a, b, b + m], 1), np.stack([a, b + m, a + m], 1)])
    labels = np.repeat([5, 6], len(faces) // 2)
    write_surface(path, Surface(pts, faces, labels=labels))
    return path


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_extract_ct_lv_is_closed_and_its_volume_matches_trimesh(ct, tmp_path, capsys):
    out = tmp_path / "lv.vtp"
    code, text, _ = run_cli(capsys, "extract", ct, "--faces", "13036-19553", "--cap", "-o", out)
    assert code == 0
    assert "components: 1" in text
    assert "watertight: yes" in text
    assert "boundary loops: 0" in text
    assert "caps: 0" in text
    report = json.loads(out.with_suffix(".json").read_text())
    after = report["report_after"]
    assert after["n_components"] == 1
    assert after["watertight"] is True
    assert after["n_boundary_loops"] == 0
    assert report["caps"] == []
    whole = read_surface(ct)
    mesh = trimesh.Trimesh(whole.points, whole.faces[13036:19554])
    assert after["volume"] == pytest.approx(mesh.volume, rel=1e-9)
    assert report["input"]["sha256"] == hashlib.sha256(ct.read_bytes()).hexdigest()
    assert report["input"]["path"] == str(ct)
    assert report["selection"]["source_faces"] == "13036-19553"
    assert report["lvstudio_version"] == lvstudio.__version__
    # The written surface: the same triangles in the same order, all wall.
    lv = read_surface(out)
    assert lv.n_faces == 6518
    np.testing.assert_array_equal(lv.face_tags, 0)
    np.testing.assert_allclose(lv.triangles, whole.triangles[13036:19554])


def test_one_based_selection_is_the_same_part(ct, tmp_path, capsys):
    a, b = tmp_path / "a.off", tmp_path / "b.off"
    assert run_cli(capsys, "extract", ct, "--faces", "13036-19553", "-o", a)[0] == 0
    code, _, _ = run_cli(capsys, "extract", ct, "--faces", "13037-19554", "--one-based", "-o", b)
    assert code == 0
    sa, sb = read_surface(a), read_surface(b)
    np.testing.assert_array_equal(sa.faces, sb.faces)
    np.testing.assert_array_equal(sa.points, sb.points)


def test_info_lists_the_seven_parts_of_the_ct_model(ct, capsys):
    code, text, _ = run_cli(capsys, "info", ct)
    assert code == 0
    assert "components: 7" in text
    header = re.findall(r"part \d: faces (\d+-\d+)", ct.read_text(errors="replace")[:3000])
    assert len(header) == 7
    for rng in header:
        assert re.search(rf"file faces {rng}, closed, volume", text)
    code, text, _ = run_cli(capsys, "info", ct, "--json")
    data = json.loads(text)
    assert [c["face_ranges"] for c in data["report"]["components"]] == header
    assert all(c["closed"] for c in data["report"]["components"])
    assert any("LV blood pool" in line for line in data["header_comments"])


def test_capped_tube_writes_tags_caps_and_report(tmp_path, capsys):
    src = open_tube(tmp_path / "tube.vtp")
    out = tmp_path / "capped.vtp"
    rep = tmp_path / "r.json"
    code, text, _ = run_cli(
        capsys, "extract", src, "--labels", "5,6", "--cap", "-o", out, "--report", rep
    )
    assert code == 0
    assert "boundary loops: 2" in text
    assert "1 mitral" in text
    assert "2 aortic" in text
    closed = read_surface(out)
    assert sorted(np.unique(closed.face_tags).tolist()) == [0, 1, 2]
    r = surface_report(closed)
    assert r.watertight
    assert r.outward
    report = json.loads(rep.read_text())
    assert [c["name"] for c in report["caps"]] == ["mitral", "aortic"]
    assert report["report_before"]["n_boundary_loops"] == 2
    assert report["report_after"]["watertight"] is True
    assert report["report_after"]["volume"] == pytest.approx(r.volume)
    assert report["markers"] == {"0": "wall", "1": "mitral", "2": "aortic"}
    # The bottom (larger, z = 0) loop is the mitral cap.
    mitral = closed.triangles[closed.face_tags == 1]
    np.testing.assert_allclose(mitral[..., 2], 0, atol=1e-12)
    # Frustum of a 40-gon: V = A h (1 + s + s²) / 3 with s = 0.7; flat caps make it exact.
    area = 0.5 * 40 * np.sin(2 * np.pi / 40)
    assert r.volume == pytest.approx(area * 2 * (1 + 0.7 + 0.49) / 3, rel=1e-9)


def test_info_reports_labels_and_their_ranges(tmp_path, capsys):
    src = open_tube(tmp_path / "tube.vtp")
    code, text, _ = run_cli(capsys, "info", src)
    assert code == 0
    assert "5: 400 faces, file faces 0-399" in text
    assert "6: 400 faces, file faces 400-799" in text
    data = json.loads(run_cli(capsys, "info", src, "--json")[1])
    assert data["labels"] == [
        {"value": 5, "n_faces": 400, "ranges": "0-399", "contiguous": True},
        {"value": 6, "n_faces": 400, "ranges": "400-799", "contiguous": True},
    ]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--faces", "719-619"], r"tube\.vtp: face selection piece '719-619' is reversed"),
        (["--faces", "0-900"], r"index 900 is out of range; the file has 800 faces"),
        (["--faces", "0-10,5-20"], r"pieces '0-10' and '5-20' overlap"),
        (["--labels", "7"], r"no faces carry label\(s\) \[7\]"),
    ],
)
def test_bad_selections_fail_with_one_line(tmp_path, capsys, extra, message):
    src = open_tube(tmp_path / "tube.vtp")
    code, out, err = run_cli(capsys, "extract", src, *extra, "-o", tmp_path / "x.vtp")
    assert code == 1
    assert out == ""
    assert err.count("\n") == 1
    assert err.startswith("lvstudio extract: error: ")
    assert re.search(message, err)
    assert not (tmp_path / "x.vtp").exists()


def test_labels_on_an_unlabelled_file(tmp_path, capsys):
    src = tmp_path / "plain.off"
    write_surface(src, Surface(np.eye(3), [[0, 1, 2]]))
    code, _, err = run_cli(capsys, "extract", src, "--labels", "1", "-o", tmp_path / "x.off")
    assert code == 1
    assert "the file has no face labels" in err


def test_output_may_not_overwrite_the_input(tmp_path, capsys):
    src = open_tube(tmp_path / "tube.vtp")
    before = src.read_bytes()
    code, _, err = run_cli(capsys, "extract", src, "--faces", "0-9", "-o", src)
    assert code == 1
    assert "refusing to overwrite the input file" in err
    code, _, err = run_cli(
        capsys, "extract", src, "--faces", "0-9", "-o", tmp_path / "o.vtp", "--report", src
    )
    assert code == 1
    assert src.read_bytes() == before


def test_missing_file_is_bad_input(tmp_path, capsys):
    code, _, err = run_cli(capsys, "extract", tmp_path / "no.off", "--faces", "0", "-o", "x.off")
    assert code == 1
    assert "no such file" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["extract", "f.off", "-o", "x.off"],
        ["extract", "f.off", "--faces", "0", "--labels", "1", "-o", "x.off"],
        ["extract", "f.off", "--faces", "0"],
        ["extract", "f.off", "--labels", "a,b", "-o", "x.off"],
        ["info"],
    ],
)
def test_bad_usage_exits_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
