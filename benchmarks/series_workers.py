"""Series fitting over worker processes: ``--workers 1`` vs ``--workers 2``, in one run.

Fits the 34-frame synthetic cycle (``assets/phantom/heart_t*.off``, LV face range from their
header comment; generated into a temporary folder with :mod:`lvstudio.engine.phantom` if the
assets are absent) the parallel way -- frame 0 from the template, every later frame from frame
0's fit, in as many chunks as workers -- with 1 and then 2 local worker processes, and prints
wall time, speed-up and whether every mesh file is byte-identical between the two.

``--how follow`` (default) follows frame 0's fit along the surface correspondence
(:func:`lvstudio.workers.series.iter_correspondence`); ``--how fit`` runs a full fit per frame
from frame 0's mesh (:func:`lvstudio.workers.series.iter_series`, one job per frame).

``--protocol`` measures the worker protocol instead: time to the first message of a spawned
worker (and to the first engine event of the real pipeline), and the throughput of step
messages carrying 27.6k-vertex arrays (points 27,600 x 3 and 150,000 cell qualities, float64)
through shared memory and through the pipe.

    python benchmarks/series_workers.py [--template auto] [--frames 34] [--how follow|fit]
                                        [--repeat 2]
    python benchmarks/series_workers.py --protocol
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# No LV Studio import at module level: spawn replays this module's top level in every worker.


def phantom_frames(folder: Path | None) -> tuple[list[Path], str]:
    """The phantom's frames and the LV endocardium's face range (from the header comment)."""
    folder = folder or ROOT / "assets" / "phantom"
    paths = sorted(folder.glob("heart_t*.off"))
    if not paths:
        from lvstudio.engine.phantom import write_series

        folder = Path(tempfile.mkdtemp(prefix="lvstudio-phantom-"))
        print(f"no phantom in assets/phantom: writing it to {folder}", file=sys.stderr)
        paths = write_series(folder)
    head = paths[0].read_text(encoding="utf-8")[:4000]
    m = re.search(r"faces (\d+)-(\d+) \(0-based, inclusive\): LV endocardium", head)
    if m is None:
        raise SystemExit(f"{paths[0]}: no 'LV endocardium' face range in the header comment")
    return paths, f"{m.group(1)}-{m.group(2)}"


def run_series(paths, faces, template, workers, outdir, how, allow_invalid):
    from lvstudio.engine.params import FitParams
    from lvstudio.workers.batch import FitSettings, plan_batch
    from lvstudio.workers.executors import LocalExecutor
    from lvstudio.workers.series import SERIES_PRELOAD, iter_correspondence, iter_series

    params = FitParams().with_overrides({"template": template})
    settings = FitSettings(params, faces=faces, allow_invalid=allow_invalid)
    frames = plan_batch(paths, outdir)
    t0 = time.perf_counter()
    with LocalExecutor(workers=workers, preload=SERIES_PRELOAD) as ex:
        if how == "follow":
            rows = list(iter_correspondence(frames, settings, ex, "from-first", chunks=workers))
        else:
            rows = list(iter_series(frames, settings, ex, "from-first"))
    return time.perf_counter() - t0, rows


def series_benchmark(args) -> None:
    paths, faces = phantom_frames(args.folder)
    paths = paths[: args.frames]
    print(f"{len(paths)} frames, LV faces {faces}, template {args.template}, {args.how}")
    results = {}
    walls: dict[int, list[float]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory(prefix="lvstudio-bench-") as tmp:
        # Alternating 1, 2, 1, 2, ...: a drift of the machine's speed (shared hosts) then
        # touches both, and the best of each is compared.
        for rep in range(args.repeat):
            for workers in (1, 2):
                out = Path(tmp) / f"w{workers}-{rep}"
                wall, rows = run_series(
                    paths, faces, args.template, workers, out, args.how, args.allow_invalid
                )
                bad = [r for r in rows if r["status"] != "ok"]
                if bad:
                    raise SystemExit(f"--workers {workers}: {bad[0]['frame']}: {bad[0]['error']}")
                meshes = {p.name: p.read_bytes() for p in sorted(out.glob("*.vtu"))}
                # Against the kept run before a faster one replaces it, so every repeat counts.
                if workers in results and results[workers][2] != meshes:
                    raise SystemExit(f"--workers {workers}: repeat {rep} wrote other meshes")
                walls[workers].append(wall)
                if wall == min(walls[workers]):
                    results[workers] = (wall, rows, meshes)
    w1, rows1, m1 = results[1]
    inverted = sum(r["inverted"] or 0 for r in rows1)
    if inverted:
        print(f"(--allow-invalid: {inverted} inverted cells over the series)")
    print(
        f"frame 0: {rows1[0]['time_s']:.1f} s; later frames: "
        f"{sum(r['time_s'] for r in rows1[1:]) / max(len(rows1) - 1, 1):.2f} s each "
        f"(inside the worker, --workers 1)"
    )
    print(f"best of {args.repeat} alternating runs each; all walls: {walls}")
    print(f"{'workers':>7}  {'wall s':>7}  {'speed-up':>8}  {'x of w1':>7}  identical meshes")
    for workers, (wall, _, meshes) in results.items():
        same = (
            "-"
            if workers == 1
            else (
                f"yes ({len(meshes)} files)"
                if meshes == m1
                else f"NO: {sorted(k for k in m1 if meshes.get(k) != m1[k])[:3]}"
            )
        )
        print(f"{workers:>7}  {wall:7.1f}  {w1 / wall:8.2f}  {wall / w1:7.2f}  {same}")


def protocol_benchmark() -> None:
    sys.path.insert(0, str(ROOT / "tests"))  # the test-only generators
    from lvstudio.workers import messages
    from lvstudio.workers.process import start_worker

    starts = []
    for _ in range(5):
        t0 = time.perf_counter()
        with start_worker("workers_helpers:plain") as h:
            h.poll(None)
            starts.append(time.perf_counter() - t0)
    starts.sort()
    print(
        f"spawn -> Started: median {starts[2] * 1e3:.0f} ms (min {starts[0] * 1e3:.0f}, "
        f"max {starts[-1] * 1e3:.0f}) over 5 workers"
    )

    import lvstudio
    from lvstudio.engine.params import FitParams

    target = lvstudio.load_target(ROOT / "assets/samples/wholeheart_ct.off", faces="13036-19553")
    t0 = time.perf_counter()
    kw = {"target": target, "params": FitParams().with_overrides({"template": "27.6k"})}
    with start_worker("lvstudio.engine.pipeline:fit_events", kw) as h:
        first = h.poll(None)
        t_started = time.perf_counter() - t0
        second = h.poll(None)
        t_event = time.perf_counter() - t0
    assert isinstance(first, messages.Started), first
    print(
        f"real pipeline (27.6k template, CT sample): Started after {t_started * 1e3:.0f} ms, "
        f"first engine event ({second.event.stage}) after {t_event * 1e3:.0f} ms"
    )

    n = 2000
    run = {"n": n, "n_points": 27_600, "n_cells": 150_000, "fresh": False, "sleep": 1e-3}
    mb = (27_600 * 3 + 150_000) * 8 / 1e6
    print(
        f"{n} steps of {mb:.2f} MB each, about one per ms (the engine sleeps 1 ms), the consumer "
        "reading as fast as it can:"
    )
    for shm in (True, False):
        with start_worker("workers_helpers:steps", run, shared_memory=shm) as h:
            got = 0
            t0 = None
            for msg in h.messages():
                if isinstance(msg, messages.Step):
                    t0 = t0 or time.perf_counter()
                    got += 1
                    _ = msg.event.arrays["points"][-1]  # touch the data
            dt = time.perf_counter() - t0
        print(
            f"  {'shared memory' if shm else 'pipe (pickled)':>15}: {got} of {n} steps "
            f"received, {got / dt:6.0f} msg/s, {got * mb / dt:6.0f} MB/s; engine "
            f"{msg.elapsed:.2f} s for {n} steps ({msg.n_dropped} coalesced)"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--template",
        default="auto",
        help="frame 0's template (default: the fit's own default, chosen from the LV's shape)",
    )
    p.add_argument("--frames", type=int, default=34, help="first N frames (default 34)")
    p.add_argument(
        "--repeat", type=int, default=2, help="runs of each, alternating; the best counts (2)"
    )
    p.add_argument("--folder", type=Path, help="the series' folder (default assets/phantom)")
    p.add_argument("--how", choices=("follow", "fit"), default="follow")
    p.add_argument("--allow-invalid", action="store_true", help="keep meshes with inverted cells")
    p.add_argument("--protocol", action="store_true", help="measure the worker protocol")
    args = p.parse_args()
    if args.protocol:
        protocol_benchmark()
    else:
        series_benchmark(args)


if __name__ == "__main__":
    main()
