"""A slow consumer does not slow the engine down, and still ends on the final state."""

from __future__ import annotations

import time

import numpy as np
import pytest
import workers_helpers as wh

from lvstudio.workers import messages
from lvstudio.workers.process import start_worker

pytestmark = pytest.mark.usefixtures("no_orphans_no_leaks")


@pytest.fixture
def no_orphans_no_leaks():
    yield from wh.assert_clean_afterwards()


# The 27.6k template's sizes (27,593 vertices, ~150k cells) and ~25 ms of numpy work per step.
RUN = {"n": 32, "n_points": 27_600, "n_cells": 150_000, "work": 60}


def _unobserved() -> tuple[float, float, dict]:
    """The same engine in a worker process, nobody consuming its events: (wall, cpu, result)."""
    with start_worker("workers_helpers:steps_unobserved", RUN) as h:
        return h.result()


def _observed_slowly() -> list:
    received = []
    with start_worker("workers_helpers:steps", RUN) as h:
        for msg in h.messages():
            received.append(msg)
            time.sleep(0.2)  # a consumer that draws slowly
    return received


@pytest.mark.slow
def test_a_slow_consumer_never_slows_the_engine_and_ends_on_the_final_state():
    # Interleaved pairs, best of five each: run-to-run noise on a shared 2-core machine is
    # 5-20 % (six pairs one evening: 0.787-0.858 s alone, 0.752-0.871 s observed), and best
    # of three differed by up to 17 % either way; the streaming's own cost on the engine
    # thread is ~0.1 ms per event.
    alone, observed = [], []
    for _ in range(5):
        alone.append(_unobserved())
        observed.append(_observed_slowly())
    wall, cpu, expected = min(alone)
    received = min(observed, key=lambda r: r[-1].elapsed)
    last = received[-1]
    assert isinstance(last, messages.Finished)
    times = (
        f"engine {last.elapsed:.3f} s (cpu {last.cpu:.3f}) with a slow consumer, "
        f"{wall:.3f} s (cpu {cpu:.3f}) without"
    )
    # The streaming's own work, on the CPU clock, which the machine's load moves less than
    # the wall clock (a fresh-clone CI run: wall +10.1 %, cpu +2.0 %) ...
    assert last.cpu <= 1.10 * cpu, times
    # ... and no waiting for the consumer, which would cost its 0.2 s per message read (it
    # reads ~9: over 1.6 s, against ~0.65 s alone), with room for the wall clock's noise.
    assert last.elapsed <= 1.25 * wall, times
    assert last.result == expected  # the same final state as without a consumer

    steps = [m for m in received if isinstance(m, messages.Step)]
    assert 0 < len(steps) < RUN["n"] / 2  # the consumer saw a few steps ...
    assert last.n_dropped == RUN["n"] - len(steps)  # ... the engine dropped the rest
    final = steps[-1].event
    assert final.step == RUN["n"]
    for name, a in wh.state(RUN["n_points"], RUN["n_cells"], RUN["n"]).items():
        np.testing.assert_array_equal(final.arrays[name], a)
    assert wh.checksum(dict(final.arrays)) == last.result["checksum"]
    assert [type(m).__name__ for m in received[-2:]] == ["Stage", "Finished"]
