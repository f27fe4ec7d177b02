"""A batch through a real dask.distributed scheduler gives what local workers give."""

from __future__ import annotations

import json

import pytest
import workers_helpers as wh

from lvstudio.cli import main

distributed = pytest.importorskip("distributed")
FAKE = "workers_helpers:fake_fit_file"
pytestmark = pytest.mark.usefixtures("no_orphans_no_leaks")


@pytest.fixture
def no_orphans_no_leaks():
    yield from wh.assert_clean_afterwards(timeout=10.0)


def _batch(inputs, out, *extra) -> int:
    args = ["batch", *map(str, inputs), "--faces", "0-9", "-o", str(out), "--no-progress"]
    return main([*args, "--fit-function", FAKE, "--set", "sigma=0.05", *extra])


@pytest.mark.slow
def test_a_batch_on_a_local_dask_cluster_matches_local_workers(tmp_path, capsys):
    specs = {"f0": "", "f1": "", "f2": "", "bad": "fail=input"}
    inputs = wh.write_inputs(tmp_path / "in", specs)
    assert _batch(inputs, tmp_path / "local", "--workers", "2") == 1

    # Scheduler and workers are separate processes talking TCP on the loopback interface.
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        host="127.0.0.1",
        protocol="tcp",
    ) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        worker_pids = {w.pid for w in cluster.workers.values()}
        assert len(worker_pids) == 2
        assert _batch(inputs, tmp_path / "dask", "--scheduler", address) == 1
    assert f"dask.distributed at {address}: 2 worker threads" in capsys.readouterr().err

    ran_on = {
        line.split()[1] for line in (tmp_path / "dask" / "runs.log").read_text().split("\n") if line
    }
    assert {int(p) for p in ran_on} <= worker_pids  # the fits ran in the dask workers
    for name in ("f0", "f1", "f2"):
        local = (tmp_path / "local" / f"{name}.vtu").read_bytes()
        assert (tmp_path / "dask" / f"{name}.vtu").read_bytes() == local
    local = json.loads((tmp_path / "local" / "summary.json").read_text())
    dask = json.loads((tmp_path / "dask" / "summary.json").read_text())
    keys = ("frame", "status", "attempts", "inverted", "min_quality", "fit_max_rel", "error")
    assert [{k: r.get(k) for k in keys} for r in dask["frames"]] == [
        {k: r.get(k) for k in keys} for r in local["frames"]
    ]
    assert dask["frames"][3]["error"].startswith("InputError: ")  # not retried on dask either
