"""The worker protocol: mailbox coalescing and credit, shared-memory transport, streaming."""

from __future__ import annotations

import os
import signal
import threading
import time
from types import MappingProxyType

import numpy as np
import pytest
import workers_helpers as wh

from lvstudio.engine.events import Event
from lvstudio.workers import messages, shm, transport
from lvstudio.workers.mailbox import Mailbox
from lvstudio.workers.process import (
    KEEP_FREED_MEMORY,
    THREAD_VARS,
    WorkerError,
    spawn_worker,
    start_worker,
)

pytestmark = pytest.mark.usefixtures("no_orphans_no_leaks")


@pytest.fixture
def no_orphans_no_leaks():
    yield from wh.assert_clean_afterwards()


# -- mailbox -------------------------------------------------------------------------------


def test_mailbox_keeps_only_the_newest_pending_step_per_key_in_put_order():
    dropped = []
    box = Mailbox(window=1, on_drop=dropped.append)
    box.put("stage A")
    for k in range(5):
        box.put(("fine", k), key="fine")
        box.put(("coarse", k), key="coarse")
    box.put("stage B")
    box.put(("fine", 5), key="fine")
    box.close()
    got = []
    while (item := box.take()) is not None:
        got.append(item)
    # A subsequence of the puts, in order: every non-step item, the newest step of each key.
    assert got == ["stage A", ("coarse", 4), "stage B", ("fine", 5)]
    assert box.dropped == len(dropped) == 9
    assert sorted(dropped) == sorted(
        [("fine", k) for k in range(5)] + [("coarse", k) for k in range(4)]
    )


def test_mailbox_take_waits_for_credit_and_close_releases_the_rest():
    box = Mailbox(window=1)
    box.put("a")
    box.put("b")
    assert box.take(timeout=0) == "a"
    assert box.take(timeout=0.05) is None  # no credit: "b" waits
    box.add_credit()
    assert box.take(timeout=0) == "b"
    box.put("c")
    box.put("d")
    box.close()  # the run is over: deliver without credit
    assert [box.take(0), box.take(0), box.take(0)] == ["c", "d", None]


def test_mailbox_put_never_blocks_without_credit():
    box = Mailbox(window=1)
    t0 = time.perf_counter()
    for k in range(10_000):
        box.put(k, key="view")
    assert time.perf_counter() - t0 < 1.0
    assert len(box) == 1
    assert box.dropped == 9_999


def test_mailbox_wakes_a_waiting_taker():
    box = Mailbox(window=1)
    got = []
    t = threading.Thread(target=lambda: got.append(box.take(timeout=5)))
    t.start()
    box.put("x")
    t.join(5)
    assert got == ["x"]


def test_mailbox_rejects_a_zero_window():
    with pytest.raises(ValueError, match="window = 0"):
        Mailbox(window=0)


# -- transport -----------------------------------------------------------------------------


needs_shm = pytest.mark.skipif(not shm.available(), reason="no /dev/shm")


@needs_shm
def test_large_arrays_travel_through_shared_memory_and_the_consumer_owns_them():
    writer = shm.SegmentWriter(shm.new_token())
    pts = np.arange(27_600 * 3, dtype=np.float64).reshape(-1, 3)
    small = np.arange(10)
    ev = Event("flow", "step 1", step=1, arrays={"points": pts, "small": small[::2]})
    packed = transport.pack(messages.Step(ev), writer)
    assert len(packed.segments) == 1  # the small array stays inside the pickle
    assert len(packed.data) < 2_000
    assert set(shm.segments()) >= set(packed.segments)
    msg = transport.unpack(packed.data)
    assert shm.segments() == []  # unlinked on receipt; the mapping lives on
    got = msg.event.arrays["points"]
    np.testing.assert_array_equal(got, pts)
    np.testing.assert_array_equal(msg.event.arrays["small"], small[::2])
    assert not got.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        got[0, 0] = 1.0


@needs_shm
def test_packing_copies_at_once_so_the_engine_may_reuse_its_buffer():
    writer = shm.SegmentWriter(shm.new_token())
    a = np.ones((100_000,))
    packed = transport.pack({"a": a}, writer)
    a[:] = 7.0
    assert (transport.unpack(packed.data)["a"] == 1.0).all()


@needs_shm
def test_dropped_messages_release_their_segments():
    writer = shm.SegmentWriter(shm.new_token())
    packed = transport.pack({"a": np.zeros(50_000), "b": np.zeros((300, 300))}, writer)
    assert len(packed.segments) == 2
    transport.discard(packed)
    assert shm.segments() == []


@needs_shm
def test_an_unpicklable_message_leaves_no_segment():
    writer = shm.SegmentWriter(shm.new_token())
    with pytest.raises((TypeError, AttributeError, __import__("pickle").PicklingError)):
        transport.pack({"a": np.zeros(50_000), "f": lambda: None}, writer)
    assert shm.segments() == []


def test_without_shared_memory_arrays_travel_inside_the_pickle():
    a = np.linspace(0, 1, 100_000).reshape(-1, 4)
    ev = Event("gvf", "U", arrays={"U": a})  # default mappings are read-only proxies
    assert isinstance(Event("gvf", "x").meta, MappingProxyType)
    packed = transport.pack(messages.Stage(ev), None)
    assert packed.segments == ()
    np.testing.assert_array_equal(transport.unpack(packed.data).event.arrays["U"], a)


@needs_shm
def test_sweep_stale_removes_segments_of_dead_creators_only():
    dead = shm.SegmentWriter("deadbeef", pid=2**22 + 12345)  # beyond pid_max: never running
    live = shm.SegmentWriter("cafecafe")
    name_dead = dead.write(np.zeros(20_000))
    name_live = live.write(np.zeros(20_000))
    assert shm.sweep_stale() >= 1
    assert name_dead not in shm.segments()
    assert name_live in shm.segments()
    live.sweep()


# -- streaming from a worker process -------------------------------------------------------


def test_a_run_streams_started_then_events_then_finished():
    with start_worker("workers_helpers:steps", {"n": 6, "n_points": 10, "n_cells": 5}) as h:
        got = list(h.messages())
        assert h.poll(0) is None  # nothing after the last message
    assert isinstance(got[0], messages.Started)
    assert got[0].pid == h.pid
    assert isinstance(got[-1], messages.Finished)
    kinds = [type(m).__name__ for m in got]
    assert kinds.count("Finished") == 1
    assert isinstance(got[1], messages.Stage)
    assert got[1].event.stage == "placement"
    assert got[-2].event.stage == "done"
    steps = [m.event.step for m in got if isinstance(m, messages.Step)]
    assert steps == sorted(steps)
    assert steps[-1] == 6
    assert got[-1].n_events == 8
    assert got[-1].n_dropped == 6 - len(steps)
    assert got[-1].result["steps"] == 6
    assert h.exitcode == 0


def test_a_slow_reader_gets_the_newest_steps_and_every_stage():
    with start_worker(
        "workers_helpers:steps", {"n": 200, "n_points": 3, "n_cells": 3}, window=1
    ) as h:
        got = []
        for msg in h.messages():
            got.append(msg)
            time.sleep(0.02)
    steps = [m.event.step for m in got if isinstance(m, messages.Step)]
    assert len(steps) < 50  # most of the 200 were coalesced ...
    assert steps[-1] == 200  # ... but never the newest
    assert [m.event.stage for m in got if isinstance(m, messages.Stage)] == ["placement", "done"]
    assert got[-1].n_dropped == 200 - len(steps)


def test_step_arrays_arrive_intact_through_shared_memory():
    n_points, n_cells = 27_600, 150_000
    kw = {"n": 4, "n_points": n_points, "n_cells": n_cells}
    with start_worker("workers_helpers:steps", kw) as h:
        got = [m for m in h.messages() if isinstance(m, messages.Step)]
    for m in got:
        want = wh.state(n_points, n_cells, m.event.step)
        for name, a in want.items():
            np.testing.assert_array_equal(m.event.arrays[name], a)


def test_a_large_result_arrives_intact():
    with start_worker("workers_helpers:big_result") as h:
        res = h.result()
    np.testing.assert_array_equal(res["points"], wh.state(27_600, 1, 7)["points"])


def test_a_worker_starts_with_the_allocator_keeping_freed_memory():
    # Set before the worker's interpreter starts; the consumer's own environment is untouched.
    names = sorted(KEEP_FREED_MEMORY)
    before = {k: os.environ.get(k) for k in names}
    with start_worker("workers_helpers:environment", {"names": names}) as h:
        assert h.result() == KEEP_FREED_MEMORY
    assert {k: os.environ.get(k) for k in names} == before


def test_a_one_thread_worker_gets_one_thread_in_every_numerical_library():
    # BLAS and OpenMP, and libigl, whose distance queries of 10k points or more otherwise
    # take every core: two workers on two cores then ran 4 threads (2 workers: 0.65x -> 0.54x
    # of one worker's wall time on the phantom series).
    names = list(THREAD_VARS)
    assert {"IGL_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"} <= set(names)
    with start_worker("workers_helpers:environment", {"names": names}, threads=1) as h:
        assert h.result() == dict.fromkeys(names, "1")


def test_a_worker_imports_no_gui_and_nothing_heavy_before_its_job_needs_it():
    with start_worker("workers_helpers:loaded_modules") as h:
        loaded = {name.split(".")[0] for name in h.result()}
    assert "lvstudio" in loaded
    assert "numpy" in loaded
    heavy = {
        "PySide6",
        "PyQt5",
        "PyQt6",
        "pyvista",
        "pyvistaqt",
        "vtk",
        "vtkmodules",
        "matplotlib",
        "scipy",
        "pyamg",
        "meshio",
        "trimesh",
        "dask",
        "distributed",
    }
    assert loaded.isdisjoint(heavy), sorted(loaded & heavy)


def test_a_plain_function_is_a_run_without_events():
    with start_worker("workers_helpers:plain", {"x": 5}) as h:
        res = h.result()
    assert res == {"x": 5, "pid": h.pid}


def test_warnings_of_every_kind_reach_the_consumer():
    with start_worker("workers_helpers:warns") as h:
        got = list(h.messages())
    warn = [m for m in got if isinstance(m, messages.Warning)]
    cats = {m.category for m in warn}
    assert cats == {"UserWarning", "log:lvstudio.test", "event"}
    assert any("a python warning" in m.message for m in warn)
    assert next(m for m in warn if m.category == "event").event.message == "a warning event"
    assert isinstance(got[-1], messages.Finished)
    assert got[-1].result == "ok"


def test_an_unknown_target_is_an_error_naming_it():
    with start_worker("workers_helpers:no_such_function") as h:
        msg = h.join()
    assert isinstance(msg, messages.Error)
    assert "no_such_function" in msg.message
    with (
        start_worker("no_such_module_xyz:f") as h,
        pytest.raises(WorkerError, match="no_such_module_xyz"),
    ):
        h.result()


def test_an_unpicklable_result_is_an_error_not_a_hang():
    with start_worker("workers_helpers:unpicklable_result") as h:
        msg = h.join(timeout=10)
    assert isinstance(msg, messages.Error)
    assert "cannot send the Finished message" in msg.message


def test_join_with_a_timeout_returns_none_while_the_run_goes_on():
    with start_worker("workers_helpers:sleeps_forever") as h:
        assert h.join(timeout=0.3) is None
        assert h.alive


# -- spare workers -------------------------------------------------------------------------


def test_a_spare_worker_runs_later_with_large_arguments_through_shared_memory():
    spare = spawn_worker(preload=("workers_helpers",))
    assert spare.alive
    pts = wh.state(27_600, 1, 3)["points"]
    with spare.run("workers_helpers:echo_checksum", {"arrays": {"points": pts}}) as h:
        assert not spare.alive  # used up
        assert h.result() == wh.checksum({"points": pts})
    with pytest.raises(RuntimeError, match="already has its run"):
        spare.run("workers_helpers:plain")


def test_an_unused_spare_closes_without_a_trace():
    spare = spawn_worker()
    spare.close()
    assert wh.gone(spare.pid)
    spare.close()  # idempotent


def test_a_spare_that_died_waiting_reports_it_when_run():
    spare = spawn_worker()
    os.kill(spare.pid, signal.SIGKILL)
    with spare.run("workers_helpers:plain") as h:
        msg = h.join(timeout=10)
    assert isinstance(msg, messages.Error)
    assert msg.signal == signal.SIGKILL
