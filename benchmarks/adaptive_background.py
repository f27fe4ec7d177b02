"""Does the adaptive background pay? Uniform against adaptive backgrounds in whole fits.

    python benchmarks/adaptive_background.py [--cases ellipsoid,ct] [--repeat 2]

For the thesis's ellipsoid (the unit ball flowed onto the ellipsoid 0.7 x 0.8 x 0.6, placement
``none``) and the CT sample's LV (faces 13036-19553, through :func:`lvstudio.api.fit`), fit
with the default uniform background (cube edge ``gvf.h = 0.5 sigma``), with a coarser uniform
one (``1 sigma``), and with adaptive backgrounds (:func:`lvstudio.engine.adapt.
adaptive_background`: a coarse Kuhn grid of edge ``h_coarse`` refined by the GVF's error
estimate, never finer than the uniform default's ``0.5 sigma``). Reported per run:
background vertices; the fit the flow reaches before the snap (the mean and max distance of
the boundary to the target at the flow's best step, in units of ``L``: what the background
resolution limits); the final fit after the snap; the volume error; the minimum quality; the
background stages' CPU time and the whole fit's CPU time (``time.process_time``, so other
jobs on the machine do not count; best of ``--repeat``).

The pipeline is not edited: the adaptive runs swap, for the duration of the fit, the
pipeline's ``BoxGrid`` (its ``around`` builds the adaptive background), ``SurfaceDistance``
(the background's distance, already computed while refining, is returned from a cache) and
``solve_gvf`` (the background's GVF, likewise): what the pipeline change proposed in the
report would do. Run with ``OMP_NUM_THREADS=1``.
"""

from __future__ import annotations

import argparse
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import lvstudio
from lvstudio.engine import pipeline
from lvstudio.engine.adapt import adaptive_background
from lvstudio.engine.distance import DistanceResult, SurfaceDistance
from lvstudio.engine.gvf import GVFResult, GVFStats
from lvstudio.engine.params import resolve
from lvstudio.engine.validation import ellipsoid_target

CT = Path(__file__).resolve().parents[1] / "assets" / "samples" / "wholeheart_ct.off"


@contextmanager
def adaptive_pipeline(record: dict, h_coarse: float, **options):
    """Make ``pipeline`` build its background with :func:`adaptive_background`.

    ``h_coarse`` is the coarse grid's edge in units of sigma; the finest cells are the
    uniform background's (``gvf.h``); ``options`` go to :func:`adaptive_background`.
    ``record`` receives the background and its report.
    """

    class CachedDistance(SurfaceDistance):
        def __init__(self, surface):
            super().__init__(surface)
            record["dist"] = self

        def query(self, x, band=None, signed=False):
            bg = record.get("bg")
            if bg is not None and x is bg.points and band is None and not signed:
                g = record["report"].g
                return DistanceResult(g, np.zeros((len(g), 3)), np.zeros(len(g), int), g == g)
            return super().query(x, band, signed)

    class AdaptiveGrid:
        @staticmethod
        def around(lo, hi, h, margin=0.0):
            p = record["params"]
            sigma = h / p.gvf.h
            bg, U, report = adaptive_background(
                record["dist"],
                lo,
                hi,
                h_coarse * sigma,
                sigma,
                p.gvf.alpha,
                margin=margin,
                h_min=h,
                normalise=p.edge.normalise,
                **options,
            )
            record.update(bg=bg, U=U, report=report)
            return bg

    def solve_gvf(mesh, f, alpha, **kw):
        stats = GVFStats("steady", int((~record["bg"].is_boundary_point).sum()))
        if mesh is record["bg"].mesh:
            return GVFResult(record["U"], stats)
        return saved["solve_gvf"](mesh, f, alpha, **kw)

    saved = {k: getattr(pipeline, k) for k in ("BoxGrid", "SurfaceDistance", "solve_gvf")}
    pipeline.BoxGrid, pipeline.SurfaceDistance, pipeline.solve_gvf = (
        AdaptiveGrid,
        CachedDistance,
        solve_gvf,
    )
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(pipeline, k, v)


def run(target, overrides: dict, adaptive: dict | None) -> dict:
    """One fit; its figures."""
    params = resolve(None, overrides)
    events = []
    record = {"params": params}
    with threadpool_limits(limits=1, user_api="blas"):
        t0 = time.process_time()
        if adaptive is None:
            result = lvstudio.fit(target, params=params, on_event=events.append)
        else:
            with adaptive_pipeline(record, **adaptive):
                result = lvstudio.fit(target, params=params, on_event=events.append)
        cpu = time.process_time() - t0
    L = target.length_scale
    flow = [e.scalars for e in events if e.stage == "flow"]
    best = min(flow, key=lambda s: s["fit_mean"])
    bg_event = next(e for e in events if e.stage == "background")
    shape = bg_event.meta["shape"]
    n_bg = record["bg"].n_points if adaptive else int(np.prod([s + 1 for s in shape]))
    stages = result.report["stages_s"]
    rep = result.report
    return {
        "n_bg": n_bg,
        "levels": len(record["report"].levels) if adaptive else 1,
        "flow_mean": best["fit_mean"] / L,
        "flow_max": best["fit_max"] / L,
        "steps": rep["flow"]["steps"],
        "fit_max": rep["fit"]["max_rel"],
        "volume": rep["volume"]["rel_error"],
        "qmin": rep["quality"]["min"],
        "bg_s": sum(stages[k] for k in ("background", "distance", "edge_map", "gvf")),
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
        ("uniform 0.5 sigma", {}, None),
        ("uniform 1 sigma", {"gvf.h": 1.0}, None),
        ("adaptive 2->0.5", {}, {"h_coarse": 2.0}),
        ("adaptive 1->0.5", {}, {"h_coarse": 1.0, "max_levels": 1}),
    ]
    head = (
        f"{'case':10} {'background':18} {'n_bg':>7} {'lev':>3} {'flow mean':>9} {'flow max':>9} "
        f"{'steps':>5} {'fit max':>8} {'vol err':>9} {'qmin':>5} {'bg wall':>7} {'fit cpu':>7}"
    )
    print(head)
    print("-" * len(head))
    for case in args.cases.split(","):
        target, base = targets[case]
        for name, extra, adaptive in rows:
            runs = [run(target, base | extra, adaptive) for _ in range(args.repeat)]
            r = min(runs, key=lambda r: r["cpu"])
            print(
                f"{case:10} {name:18} {r['n_bg']:7d} {r['levels']:3d} {r['flow_mean']:9.2e} "
                f"{r['flow_max']:9.2e} {r['steps']:5d} {r['fit_max']:8.1e} {r['volume']:9.1e} "
                f"{r['qmin']:5.3f} {r['bg_s']:7.2f} {r['cpu']:7.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
