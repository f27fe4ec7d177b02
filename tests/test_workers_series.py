"""A warm-started series on the real engine, over worker processes: same bytes for 1 and 2."""

from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np
import pytest
import workers_helpers as wh

from lvstudio.engine.params import FitParams
from lvstudio.engine.surface import Surface
from lvstudio.engine.surface_io import read_surface, write_surface
from lvstudio.workers.batch import FitSettings, plan_batch
from lvstudio.workers.executors import LocalExecutor
from lvstudio.workers.series import SERIES_PRELOAD, iter_correspondence

CT = Path(__file__).resolve().parents[1] / "assets" / "samples" / "wholeheart_ct.off"
LV = "13036-19553"
pytestmark = pytest.mark.usefixtures("no_orphans_no_leaks")


@pytest.fixture
def no_orphans_no_leaks():
    yield from wh.assert_clean_afterwards()


def _cycle(folder: Path, scales=(1.0, 0.96, 0.92)) -> list[Path]:
    """The CT heart shrunk about its centroid: frames with one connectivity."""
    s = read_surface(CT)
    c = s.points.mean(axis=0)
    folder.mkdir()
    paths = []
    for k, f in enumerate(scales):
        p = folder / f"beat_t{k}.off"
        write_surface(p, Surface(c + f * (s.points - c), s.faces))
        paths.append(p)
    return paths


@pytest.mark.slow
def test_a_series_from_frame_0_gives_the_same_meshes_on_one_and_two_workers(tmp_path):
    paths = _cycle(tmp_path / "in")
    settings = FitSettings(FitParams().with_overrides({"template": "3.8k"}), faces=LV)
    meshes = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        frames = plan_batch(paths, out)
        with LocalExecutor(workers=workers, preload=SERIES_PRELOAD) as ex:
            rows = list(iter_correspondence(frames, settings, ex, "from-first", chunks=workers))
        assert [r["status"] for r in rows] == ["ok"] * 3
        assert rows[0]["frame"] == "beat_t0"  # frame 0 first, the others after it
        meshes[workers] = {p.name: p.read_bytes() for p in sorted(out.glob("*.vtu"))}
    assert meshes[1] == meshes[2]
    m0, m2 = (meshio.read(tmp_path / "w2" / f"beat_t{k}.vtu") for k in (0, 2))
    np.testing.assert_array_equal(m0.cells_dict["tetra"], m2.cells_dict["tetra"])
    assert not np.array_equal(m0.points, m2.points)
    assert rows[2]["inverted"] == 0
