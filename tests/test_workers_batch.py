"""Batches: jobs with dependencies and retries, crash isolation, resume, the CLI."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import meshio
import pytest
import workers_helpers as wh

from lvstudio.cli import main
from lvstudio.engine.errors import InputError
from lvstudio.engine.params import FitParams
from lvstudio.engine.tetmesh import signed_volumes
from lvstudio.workers import graph
from lvstudio.workers.batch import FitSettings, Frame, frame_names, plan_batch, run_frames
from lvstudio.workers.executors import LocalExecutor
from lvstudio.workers.jobs import job_key, record_path

FAKE = "workers_helpers:fake_fit_file"
pytestmark = pytest.mark.usefixtures("no_orphans_no_leaks")


@pytest.fixture
def no_orphans_no_leaks():
    yield from wh.assert_clean_afterwards()


def _batch(inputs, out, *extra) -> int:
    args = ["batch", *map(str, inputs), "--faces", "0-9", "-o", str(out), "--no-progress"]
    return main([*args, "--fit-function", FAKE, *extra])


def _summary(out: Path) -> dict[str, dict]:
    doc = json.loads((out / "summary.json").read_text())
    return {r["frame"]: r for r in doc["frames"]}


def _valid_mesh(path: Path) -> bool:
    m = meshio.read(path)
    tets = m.cells_dict["tetra"]
    return (
        len(m.points) == 8 and len(tets) == 6 and bool((signed_volumes(m.points, tets) > 0).all())
    )


# -- the graph runner ----------------------------------------------------------------------


def _plain_job(i, deps=()):
    return graph.Job(f"j{i}", "workers_helpers:plain", {"x": i}, tuple(deps))


def test_check_graph_names_duplicates_unknown_dependencies_and_cycles():
    with pytest.raises(ValueError, match="duplicate job ids: j1"):
        graph.check_graph([_plain_job(1), _plain_job(1)])
    with pytest.raises(ValueError, match="j1 depends on unknown job"):
        graph.check_graph([_plain_job(1, ["nope"])])
    with pytest.raises(ValueError, match="dependency cycle among j1, j2"):
        graph.check_graph([_plain_job(1, ["j2"]), _plain_job(2, ["j1"])])


def test_dependencies_run_in_order_and_a_failure_blocks_its_dependents():
    order = []
    jobs = [
        _plain_job(0),
        graph.Job("bad", "workers_helpers:raises", {}, ("j0",)),
        _plain_job(2, ["j0"]),
        _plain_job(3, ["bad"]),
        _plain_job(4, ["j2"]),
    ]
    with LocalExecutor(workers=2) as ex:
        res = graph.run_graph(jobs, ex, retries=1, on_start=lambda j, a: order.append((j.id, a)))
    assert {k: r.status for k, r in res.items()} == {
        "j0": "ok",
        "bad": "failed",
        "j2": "ok",
        "j3": "blocked",
        "j4": "ok",
    }
    assert res["bad"].attempts == 2
    assert res["bad"].error.type == "ValueError"
    assert "bad" in res["j3"].error.message
    started = [j for j, _ in order]
    assert started.index("j0") < started.index("j2") < started.index("j4")
    assert ("bad", 2) in order  # retried once
    assert res["j4"].value["x"] == 4


def test_user_errors_are_not_retried():
    jobs = [graph.Job("u", "workers_helpers:user_error")]
    with LocalExecutor(workers=1) as ex:
        res = graph.run_graph(jobs, ex, retries=3)
    assert res["u"].status == "failed"
    assert res["u"].attempts == 1
    assert res["u"].error.user_error


def test_a_job_over_its_time_limit_is_stopped_and_fails():
    jobs = [graph.Job("slow", "workers_helpers:sleeps_forever")]
    t0 = time.perf_counter()
    with LocalExecutor(workers=1, timeout=0.5) as ex:
        res = graph.run_graph(jobs, ex, retries=0)
    assert res["slow"].status == "failed"
    assert res["slow"].error.type == "TimeoutError"
    assert time.perf_counter() - t0 < 5


# -- frame planning, keys ------------------------------------------------------------------


def test_frame_names_are_stems_or_disambiguated_paths(tmp_path):
    a, b = tmp_path / "p01" / "heart.off", tmp_path / "p02" / "heart.off"
    assert frame_names([tmp_path / "x.off", tmp_path / "y.off"]) == ["x", "y"]
    assert frame_names([a, b]) == ["p01_heart", "p02_heart"]
    with pytest.raises(InputError, match="the same input is given twice"):
        frame_names([a, a])


def test_a_missing_input_is_named_before_anything_runs(tmp_path):
    with pytest.raises(InputError, match=r"nope\.off: no such input file"):
        plan_batch([tmp_path / "nope.off"], tmp_path / "out")


def test_the_job_key_changes_with_every_input_of_the_fit(tmp_path):
    base = {
        "template": None,
        "faces": "0-9",
        "labels": None,
        "allow_invalid": False,
        "fmt": "vtu",
        "fit": FAKE,
    }
    k0 = job_key(FitParams(), **base)
    assert k0 == job_key(FitParams(), **base)
    tpl = tmp_path / "t.vtu"
    tpl.write_text("a")
    changed = [
        job_key(FitParams().with_overrides({"sigma": 0.2}), **base),
        job_key(FitParams(), **{**base, "faces": "0-8"}),
        job_key(FitParams(), **{**base, "fmt": "msh"}),
        job_key(FitParams(), **{**base, "allow_invalid": True}),
        job_key(FitParams(), **{**base, "template": str(tpl)}),
    ]
    tpl.write_text("b")  # a warm-start template is hashed by content
    changed.append(job_key(FitParams(), **{**base, "template": str(tpl)}))
    assert len({k0, *changed}) == 1 + len(changed)


# -- batches -------------------------------------------------------------------------------


def test_a_sigkilled_worker_is_retried_the_others_are_intact_and_resume_runs_only_the_rest(
    tmp_path,
):
    specs = {
        "a": "sleep=0.3",
        "b": "sleep=0.6",
        "c": "sleep=0.3",
        "d": "kill=always",
        "e": "sleep=0.3",
    }
    inputs = wh.write_inputs(tmp_path / "in", specs)
    out = tmp_path / "out"
    killed = []

    def kill_b_mid_frame():
        pid_file = out / "b.pid"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not pid_file.exists():
            time.sleep(0.005)
        pid = int(pid_file.read_text())
        os.kill(pid, signal.SIGKILL)  # b is asleep in the middle of its fit
        killed.append(pid)

    killer = threading.Thread(target=kill_b_mid_frame)
    killer.start()
    assert _batch(inputs, out, "--workers", "2") == 1  # d failed for good
    killer.join()
    rows = _summary(out)
    assert {k: (r["status"], r["attempts"]) for k, r in rows.items()} == {
        "a": ("ok", 1),
        "b": ("ok", 2),
        "c": ("ok", 1),
        "d": ("failed", 2),
        "e": ("ok", 1),
    }
    assert "SIGKILL" in rows["d"]["error"]
    assert killed
    assert killed[0] != int((out / "b.pid").read_text())
    for name in "abce":
        assert _valid_mesh(out / f"{name}.vtu")
        assert json.loads(record_path(out / f"{name}.vtu").read_text())["figures"]["inverted"] == 0
        assert rows[name]["min_quality"] > 0
    assert not (out / "d.vtu").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no half-written file
    assert sorted(wh.runs(out)) == sorted(
        ["a.vtu", "b.vtu", "b.vtu", "c.vtu", "d.vtu", "d.vtu", "e.vtu"]
    )

    # d's input is fixed and a's output lost: --resume runs exactly those two.
    (tmp_path / "in" / "d.off").write_text("name=d\n")
    (out / "a.vtu").unlink()
    before = {n: (out / f"{n}.vtu").read_bytes() for n in "bce"}
    n_runs = len(wh.runs(out))
    assert _batch(inputs, out, "--workers", "2", "--resume") == 0
    assert sorted(wh.runs(out)[n_runs:]) == ["a.vtu", "d.vtu"]
    rows = _summary(out)
    assert {k: r["status"] for k, r in rows.items()} == {
        "a": "ok",
        "b": "skipped",
        "c": "skipped",
        "d": "ok",
        "e": "skipped",
    }
    assert rows["b"]["inverted"] == 0  # a skipped frame still reports its figures
    assert {n: (out / f"{n}.vtu").read_bytes() for n in "bce"} == before


def test_resume_reruns_frames_whose_parameters_or_input_changed(tmp_path):
    inputs = wh.write_inputs(tmp_path / "in", {"a": "", "b": ""})
    out = tmp_path / "out"
    assert _batch(inputs, out, "--workers", "2") == 0
    assert _batch(inputs, out, "--workers", "2", "--resume") == 0
    assert len(wh.runs(out)) == 2  # nothing to do
    (tmp_path / "in" / "b.off").write_text("name=b changed\n")
    assert _batch(inputs, out, "--workers", "2", "--resume") == 0
    assert wh.runs(out)[2:] == ["b.vtu"]
    assert _batch(inputs, out, "--workers", "2", "--resume", "--set", "sigma=0.2") == 0
    assert sorted(wh.runs(out)[3:]) == ["a.vtu", "b.vtu"]


def test_one_and_two_workers_write_byte_identical_meshes(tmp_path):
    inputs = wh.write_inputs(tmp_path / "in", {f"t{k:02d}": "" for k in range(3)})
    assert _batch(inputs, tmp_path / "w1", "--workers", "1", "--set", "p=0") == 0
    assert _batch(inputs, tmp_path / "w2", "--workers", "2", "--set", "p=0") == 0
    for k in range(3):
        a = (tmp_path / "w1" / f"t{k:02d}.vtu").read_bytes()
        assert a == (tmp_path / "w2" / f"t{k:02d}.vtu").read_bytes()
    assert len({(tmp_path / "w1" / f"t{k:02d}.vtu").read_bytes() for k in range(3)}) == 3


def test_the_summary_lists_every_frame_and_is_printed(tmp_path, capsys):
    inputs = wh.write_inputs(tmp_path / "in", {"ok1": "", "bad": "fail=input"})
    out = tmp_path / "out"
    assert _batch(inputs, out, "--workers", "2", "--format", "msh") == 1
    text = capsys.readouterr().out
    assert "1 of 2 frames done, 1 failed" in text
    assert "InputError: " in text
    doc = json.loads((out / "summary.json").read_text())
    assert doc["counts"] == {"ok": 1, "failed": 1}
    assert doc["parameters"] == FitParams().flat()
    assert doc["executor"] == "local: 2 worker processes"
    ok1, bad = doc["frames"]
    assert ok1["output"].endswith("ok1.msh")
    assert ok1["time_s"] > 0
    assert set(ok1) >= {"inverted", "min_quality", "fit_max_rel", "volume_rel_error"}
    assert bad["attempts"] == 1  # a user error is not retried
    assert bad["error"] == f"InputError: {tmp_path / 'in' / 'bad.off'}: line 1: not a heart"


def test_warm_started_frames_wait_for_their_template(tmp_path):
    inputs = wh.write_inputs(tmp_path / "in", {f"t{k}": "" for k in range(3)})
    out = tmp_path / "out"
    frames = plan_batch(inputs, out)
    from lvstudio.workers.series import chain_frames

    chained = chain_frames(frames, "from-first", template=None)
    assert [f.deps for f in chained] == [(), ("t0",), ("t0",)]
    assert chained[2].template == str(frames[0].output)
    assert [f.deps for f in chain_frames(frames, "chain")] == [(), ("t0",), ("t1",)]
    assert chain_frames(frames, "chain")[2].template == str(frames[1].output)
    assert [f.deps for f in chain_frames(frames, "independent", "3.8k")] == [()] * 3
    with LocalExecutor(workers=2) as ex:
        rows = run_frames(chained, FitSettings(fit=FAKE), ex)
    assert [r["status"] for r in rows] == ["ok"] * 3
    assert wh.runs(out)[0] == "t0.vtu"  # the others waited for it
    record = json.loads(record_path(out / "t2.vtu").read_text())
    assert record["template"] == str(out / "t0.vtu")


def test_ctrl_c_keeps_the_finished_frames_and_writes_the_summary(tmp_path):
    inputs = wh.write_inputs(tmp_path / "in", {"a": "", "b": "sleep=30", "c": "sleep=30"})
    out = tmp_path / "out"
    armed = threading.Event()

    def interrupt(signum, frame):
        if armed.is_set():  # only while the batch runs: never in pytest's own code
            raise KeyboardInterrupt

    old = signal.signal(signal.SIGINT, interrupt)
    try:

        def ctrl_c_once_a_is_done():
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not record_path(out / "a.vtu").exists():
                time.sleep(0.01)
            time.sleep(0.3)
            os.kill(os.getpid(), signal.SIGINT)

        t = threading.Thread(target=ctrl_c_once_a_is_done)
        armed.set()
        t.start()
        t0 = time.perf_counter()
        rc = _batch(inputs, out, "--workers", "3")
        armed.clear()
        t.join()
    finally:
        signal.signal(signal.SIGINT, old)
    assert rc == 130
    assert time.perf_counter() - t0 < 15  # b and c (30 s each) were stopped
    rows = _summary(out)
    assert rows["a"]["status"] == "ok"
    assert {rows["b"]["status"], rows["c"]["status"]} == {"interrupted"}
    assert _valid_mesh(out / "a.vtu")
    assert not (out / "b.vtu").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_a_correspondence_series_is_frame_0_then_parallel_chunks():
    from lvstudio.workers.series import correspondence_jobs, deal

    assert deal(list(range(7)), 3) == [[0, 3, 6], [1, 4], [2, 5]]
    assert deal([1], 4) == [[1]]
    frames = [Frame(f"t{k}", Path(f"t{k}.off"), Path(f"out/t{k}.vtu")) for k in range(6)]
    plan = correspondence_jobs(frames, FitSettings(), "from-first", chunks=2)
    assert [(job.id, job.deps, [f.name for f in group]) for job, group in plan] == [
        ("t0", (), ["t0"]),
        ("t1,t3,..,t5", ("t0",), ["t1", "t3", "t5"]),
        ("t2,t4", ("t0",), ["t2", "t4"]),
    ]
    kw = plan[1][0].kwargs({"t0": {"reference": "REF"}})
    assert kw["reference"] == "REF"
    assert kw["frames"] == [(f"t{k}.off", f"out/t{k}.vtu") for k in (1, 3, 5)]
    assert not kw["chain"]
    chain = correspondence_jobs(frames, FitSettings(), "chain", chunks=2)
    assert [job.id for job, _ in chain] == ["t0", "t1..t5"]
    assert chain[1][0].kwargs({"t0": {"reference": 1}})["chain"]
