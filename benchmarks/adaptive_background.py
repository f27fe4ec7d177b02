"""Does the adaptive background pay? Uniform against adaptive backgrounds in whole fits.

    python benchmarks/adaptive_background.py [--cases ellipsoid,ct] [--repeat 2]

For the thesis's ellipsoid (the unit ball flowed onto the ellipsoid 0.7 x 0.8 x 0.6, placement
``none``) and the CT sample's LV (faces 13036-19553), fit through :func:`lvstudio.api.fit` with
the default uniform background (cube edge ``gvf.h = 0.5 sigma``), with a coarser uniform one
(``1 sigma``), and with the fit's adaptive backgrounds (``gvf.adaptive = true``: a coarse Kuhn
grid of edge ``gvf.h_coarse`` refined by the GVF's error estimate, never finer than
``gvf.h``). Reported per run: background vertices; the fit the flow reaches before the snap
(the mean and max distance of the boundary to the target at the flow's best step, in units of
``L``: what the background resolution limits); the flow's steps; the final fit after the snap;
the volume error; the minimum quality; the background stages' time and the whole fit's CPU
time (``time.process_time``, so other jobs on the machine do not count; best of
``--repeat`` rounds over all the rows). Run with ``OMP_NUM_THREADS=1``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from threadpoolctl import threadpool_limits

import lvstudio
from lvstudio.engine.params import resolve
from lvstudio.engine.validation import ellipsoid_target

CT = Path(__file__).resolve().parents[1] / "assets" / "samples" / "wholeheart_ct.off"
#: The stages that build the background and its fields.
BACKGROUND_STAGES = ("background", "distance", "edge_map", "gvf")


def run(target, overrides: dict) -> dict:
    """One fit; its figures."""
    params = resolve(None, overrides)
    events = []
    with threadpool_limits(limits=1, user_api="blas"):
        t0 = time.process_time()
        result = lvstudio.fit(target, params=params, on_event=events.append)
        cpu = time.process_time() - t0
    L = target.length_scale
    flow = [e.scalars for e in events if e.stage == "flow"]
    best = min(flow, key=lambda s: s["fit_mean"])
    rep = result.report
    stages = rep["stages_s"]
    return {
        "n_bg": rep["background"]["n_points"],
        "levels": len(rep["background"].get("levels", [None])),
        "flow_mean": best["fit_mean"] / L,
        "flow_max": best["fit_max"] / L,
        "steps": rep["flow"]["steps"],
        "fit_max": rep["fit"]["max_rel"],
        "volume": rep["volume"]["rel_error"],
        "qmin": rep["quality"]["min"],
        "bg_s": sum(stages.get(k, 0.0) for k in BACKGROUND_STAGES),
        "cpu": cpu,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="ellipsoid,ct")
    ap.add_argument("--repeat", type=int, default=2, help="runs per row; the best CPU counts")
    args = ap.parse_args(argv)
    targets = {
        "ellipsoid": (ellipsoid_target(), {"placement.method": "none"}),
        "ct": (lvstudio.load_target(CT, faces="13036-19553"), {}),
    }
    rows = [
        ("uniform 0.5 sigma", {}),
        ("uniform 1 sigma", {"gvf.h": 1.0}),
        ("adaptive 2->0.5", {"gvf.adaptive": True, "gvf.h_coarse": 2.0}),
        ("adaptive 1->0.5", {"gvf.adaptive": True, "gvf.h_coarse": 1.0}),
    ]
    head = (
        f"{'case':10} {'background':18} {'n_bg':>7} {'lev':>3} {'flow mean':>9} {'flow max':>9} "
        f"{'steps':>5} {'fit max':>8} {'vol err':>9} {'qmin':>5} {'bg wall':>7} {'fit cpu':>7}"
    )
    print(head)
    print("-" * len(head))
    for case in args.cases.split(","):
        target, base = targets[case]
        # Round by round over the rows, so that a drift of the machine's speed (shared hosts:
        # up to 40 % between minutes) touches every row alike; the best of each counts.
        runs = {name: [] for name, _ in rows}
        for _ in range(args.repeat):
            for name, extra in rows:
                runs[name].append(run(target, base | extra))
        for name, _ in rows:
            r = min(runs[name], key=lambda r: r["cpu"])
            print(
                f"{case:10} {name:18} {r['n_bg']:7d} {r['levels']:3d} {r['flow_mean']:9.2e} "
                f"{r['flow_max']:9.2e} {r['steps']:5d} {r['fit_max']:8.1e} {r['volume']:9.1e} "
                f"{r['qmin']:5.3f} {r['bg_s']:7.2f} {r['cpu']:7.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
