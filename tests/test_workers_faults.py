"""A worker that fails, dies or will not stop never hangs the caller or outlives it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import workers_helpers as wh

from lvstudio.engine.errors import CancelledError, InputError
from lvstudio.workers import messages
from lvstudio.workers.process import COOPERATIVE_S, WorkerError, start_worker

TESTS = Path(__file__).resolve().parent
pytestmark = pytest.mark.usefixtures("no_orphans_no_leaks")


@pytest.fixture
def no_orphans_no_leaks():
    yield from wh.assert_clean_afterwards()


def _first(h, kind, timeout=20.0):
    """Read until a message of ``kind`` arrives."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = h.poll(0.1)
        if isinstance(msg, kind):
            return msg
        assert not messages.is_terminal(msg), msg
    raise AssertionError(f"no {kind.__name__} within {timeout} s")


# -- deaths --------------------------------------------------------------------------------


def test_an_exception_is_an_error_with_the_workers_traceback():
    with start_worker("workers_helpers:raises", {"after": 2}) as h:
        msg = h.join(timeout=20)
    assert isinstance(msg, messages.Error)
    assert (msg.type, msg.message) == ("ValueError", "boom after 2 steps")
    assert "workers_helpers.py" in msg.traceback
    assert "in raises" in msg.traceback
    assert not msg.user_error
    assert msg.exitcode is None
    assert isinstance(msg.exception, ValueError)


def test_a_user_error_comes_back_as_itself():
    with start_worker("workers_helpers:user_error") as h, pytest.raises(InputError, match="line 7"):
        h.result()


def test_other_exceptions_come_back_as_worker_errors_with_the_traceback():
    with start_worker("workers_helpers:raises") as h, pytest.raises(WorkerError) as info:
        h.result()
    assert "ValueError: boom" in str(info.value)
    assert "in raises" in str(info.value)


@pytest.mark.parametrize(
    ("target", "exitcode", "words"),
    [
        ("workers_helpers:exits", 3, "exited with code 3"),
        ("workers_helpers:sigkills_self", -signal.SIGKILL, "killed by SIGKILL"),
    ],
)
def test_a_worker_that_dies_becomes_an_error_saying_how(target, exitcode, words):
    with start_worker(target) as h:
        msg = h.join(timeout=20)
        assert h.poll(0) is None
    assert isinstance(msg, messages.Error)
    assert msg.type == "WorkerDied"
    assert msg.exitcode == exitcode
    assert words in msg.message
    assert msg.signal == (-exitcode if exitcode < 0 else None)
    assert wh.gone(h.pid)


def test_a_worker_killed_from_outside_mid_run_becomes_an_error():
    with start_worker("workers_helpers:sleeps_between_events", {"sleep": 0.02}) as h:
        _first(h, messages.Step)
        os.kill(h.pid, signal.SIGKILL)
        while not messages.is_terminal(msg := h.poll(None)):
            pass
    assert isinstance(msg, messages.Error)
    assert msg.signal == signal.SIGKILL
    assert "out of memory" in msg.message  # the likeliest reason, said so


def test_running_out_of_memory_is_an_error_not_a_crash_of_the_caller():
    with start_worker("workers_helpers:exhausts_memory", {"headroom_mb": 150}) as h:
        msg = h.join(timeout=30)
    assert isinstance(msg, messages.Error)
    assert msg.type.endswith("MemoryError"), msg  # numpy's ArrayMemoryError
    assert isinstance(msg.exception, MemoryError)
    assert "exhausts_memory" in msg.traceback


# -- cancel --------------------------------------------------------------------------------


def test_cancel_stops_a_yielding_run_cooperatively_within_one_second(tmp_path, monkeypatch):
    marker = tmp_path / "finally"
    monkeypatch.setenv("LVS_TEST_FINALLY", str(marker))
    h = start_worker("workers_helpers:sleeps_between_events", {"sleep": 0.05})
    _first(h, messages.Step)
    t0 = time.perf_counter()
    h.cancel()
    dt = time.perf_counter() - t0
    assert dt < 1.0
    assert wh.gone(h.pid)
    msg = h.poll(0)
    assert msg == messages.Cancelled(forced=False)
    assert dt < COOPERATIVE_S  # it did not need the SIGTERM
    assert int(marker.read_text()) >= 1  # the generator was closed: its finally block ran
    assert h.poll(0) is None


@pytest.mark.parametrize(
    ("target", "exitcode"),
    [
        ("workers_helpers:spins", 0),  # SIGTERM stops Python code at once: it unwinds, exits
        ("workers_helpers:sleeps_forever", 0),
        ("workers_helpers:spins_ignoring_sigterm", -signal.SIGKILL),
    ],
)
def test_cancel_stops_a_run_that_never_yields_within_one_second(target, exitcode):
    h = start_worker(target)
    _first(h, messages.Stage)
    t0 = time.perf_counter()
    h.cancel()
    dt = time.perf_counter() - t0
    assert dt < 1.0
    assert wh.gone(h.pid)
    assert h.poll(0) == messages.Cancelled(forced=True, exitcode=exitcode)


def test_a_terminated_run_unwinds_so_atomic_writes_leave_no_temporary_file(tmp_path):
    out = tmp_path / "mesh.vtu"
    h = start_worker("workers_helpers:writes_forever", {"path": str(out)})
    _first(h, messages.Stage)
    h.cancel()
    assert h.poll(0).forced
    assert list(tmp_path.iterdir()) == []  # atomic_path removed its temporary file


def test_cancel_without_waiting_escalates_during_polls():
    h = start_worker("workers_helpers:spins")
    _first(h, messages.Stage)
    t0 = time.perf_counter()
    h.cancel(wait=False)
    assert time.perf_counter() - t0 < 0.05  # a GUI timer is not held up
    while (msg := h.poll(0.02)) is None:
        assert time.perf_counter() - t0 < 1.0
    assert msg.forced
    assert wh.gone(h.pid)
    with pytest.raises(CancelledError):
        h.result()


def test_close_on_an_unread_run_stops_it():
    h = start_worker("workers_helpers:steps", {"n": 10**6, "n_points": 30_000, "n_cells": 10})
    time.sleep(0.5)  # segments pile up nowhere: the mailbox coalesces, the pipe holds 2
    h.close()
    assert wh.gone(h.pid)


# -- the caller dies -----------------------------------------------------------------------


def test_a_worker_exits_by_itself_when_its_parent_is_killed():
    code = (
        "import sys, time\n"
        f"sys.path[:0] = [{str(TESTS)!r}, {str(TESTS.parent)!r}]\n"
        "from lvstudio.workers.process import start_worker\n"
        "h = start_worker('workers_helpers:sleeps_between_events', {'sleep': 0.05})\n"
        "h.poll(30)\n"
        "print(h.pid, flush=True)\n"
        "while True:\n"
        "    h.poll(1)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        family = set(wh.children(parent.pid))  # the worker and multiprocessing's tracker
        assert worker in family
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not all(wh.gone(p) for p in family):
            time.sleep(0.02)
        assert [p for p in family if not wh.gone(p)] == []
    finally:
        parent.kill()
        parent.wait()
        parent.stdout.close()
