"""The same command twice, in fresh processes, writes byte-identical meshes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow  # two fresh processes fitting the CT LV side by side: ~15 s


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory, ct_sample) -> list[Path]:
    """``python -m lvstudio fit`` on the CT LV with the 3.8k-class template, twice, side by
    side (one per core); returns the two output folders."""
    folders = [tmp_path_factory.mktemp(f"run{i}") for i in range(2)]
    command = [sys.executable, "-m", "lvstudio", "fit", str(ct_sample.path), "-q"]
    command += ["--faces", ct_sample.faces, "--template", "auto-3.8k"]
    procs = [
        subprocess.Popen(
            [*command, "-o", str(folder / "lv.vtu")],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for folder in folders
    ]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    return folders


def test_mesh_files_are_byte_identical(two_runs):
    a, b = (folder / "lv.vtu" for folder in two_runs)
    assert a.stat().st_size > 0
    assert a.read_bytes() == b.read_bytes()
    assert (two_runs[0] / "markers.json").read_bytes() == (
        two_runs[1] / "markers.json"
    ).read_bytes()


def test_reports_differ_only_in_timings_and_paths(two_runs):
    a, b = (json.loads((folder / "lv.json").read_text()) for folder in two_runs)
    for r in (a, b):
        assert set(r.pop("stages_s")) >= {"placement", "flow", "snap", "smooth"}
        r.pop("outputs")
    assert a == b
