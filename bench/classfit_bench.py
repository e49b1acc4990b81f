"""``python -m bench.classfit_bench``: what the model classes cost (issue 14, item 1).

* ``classes.response`` on a 3,000-sample record (60 MV changes) per class, beside the
  SOPDT's closed form (``controller.models.response``, which superposes step responses
  up to 64 changes) on the same record;
* ``classfit.select_class`` on one step test of each catalogue plant (20 samples of
  pre-roll, an MV step of 5 % of the span, the scenario's period; the third-order record
  lengthened to 3,000 samples), beside ``controller.refit.refit`` of the SOPDT on the same
  record, with the class chosen and why.

Times are the best of a few repeats (wall clock, this process alone; on a loaded 2-core
machine they grow, the ratios much less).
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np

from controller import classes, classfit, models, refit
from ddc import inprocess
from plant_sim.catalog import make_plant



def step_test(name: str, duration: float | None = None):
    """The catalogue plant's step test (5 % of the MV span from rest at r0), with the
    product's pre-roll (:func:`ddc.inprocess.step_test`)."""
    plant = make_plant(name)
    sc = plant.scenario
    m0 = plant.steady_mv(sc.r0)
    t, m, c = inprocess.step_test(plant, m0, 0.05 * (plant.mv_max - plant.mv_min), sc.dt,
                                  duration or sc.duration)
    return t, m, c, m0


def best_of(fn, repeats: int) -> float:
    out = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return out


def run() -> list[dict]:
    rows = []
    t = np.arange(3000) * 0.1
    m = np.repeat(np.random.default_rng(1).uniform(0, 1, 60), 50)
    sop = models.SOPDT(1.0, 20.0, 0.5, 0.1)
    base = best_of(lambda: models.response(sop, t, m, 0.5, 0.0), 50)
    for label, model in [("lags (20, 10, 6) + 2 s", classes.Lags(1, (20, 10, 6), 2.0)),
                         ("strejc 10 x 10 s", classes.Lags(1, (10.0,) * 10)),
                         ("underdamped", classes.Underdamped(1, 0.0707, 0.707, 2.0)),
                         ("sopdt", sop)]:
        v = best_of(lambda: classes.response(model, t, m, 0.5, 0.0), 50)
        rows.append({"name": f"response, 3000 samples, {label}", "value": v * 1e3,
                     "unit": "ms", "baseline": base * 1e3,
                     "baseline_name": "models.response SOPDT, same record"})
    for name, duration in [("third-order", 300.0), ("tenth-order", None),
                           ("underdamped", None), ("triple-lag", None),
                           ("second-order", None), ("water-tank", None)]:
        rec = step_test(name, duration)
        sel = None

        def select():
            nonlocal sel
            sel = classfit.select_class([rec])
        v = best_of(select, 2)
        t_, m_, c_, m0 = rec
        ref = best_of(lambda: refit.refit(t_, m_, c_), 2)
        rows.append({"name": f"select_class {name} ({t_.size} samples)", "value": v,
                     "unit": "s", "baseline": ref, "baseline_name": "refit.refit SOPDT",
                     "chosen": classes.describe(sel.model), "reason": sel.reason,
                     "fitted": len(sel.fits)})
    return rows


def print_table(rows: list[dict]) -> None:
    w = max(len(r["name"]) for r in rows)
    print(f"{'figure':<{w}}  {'value':>9}       {'anchor':>9}  ratio")
    for r in rows:
        print(f"{r['name']:<{w}}  {r['value']:9.3g} {r['unit']:<4}  {r['baseline']:9.3g}  "
              f"{r['value'] / r['baseline']:.3g}")
        if "chosen" in r:
            print(f"{'':<{w}}    -> {r['chosen']} ({r['fitted']} classes fitted)")
    print()


def main() -> int:
    print_table(run())
    return 0


if __name__ == "__main__":
    sys.exit(main())
