"""Closed-loop quality: achieved settling against the exact optimum and the PID alone,
after 0, 1 and 2 refits, per plant (issue 4).

Run: ``python -m bench.loop_bench``.  Each plant starts from a deliberately wrong model
(gain x1.3, T x1.4, b x0.6, d x2) and makes three changes r -> r0 -> r in process; the
row after n refits is the (n+1)-th transient.  "optimum" is the same change by the
controller with the true model at the same sample period; "PID" the SIMC-tuned PID
alone (tuned from the true model).  Ratios below 1.05 against the optimum mean the
adaptation has converged; ratios against the PID say how much faster the product is.

The last rows are one change on the second-order plant with the true model at coarse
sample periods, with the default switch timing (``average``: the period holding a switch
gets the planned MV's mean over it) against the paper's ``sample`` in the same run.
"""
from __future__ import annotations

import time

from controller.models import SOPDT
from plant_sim.catalog import make_plant
from ddc.demo_rows import comparisons, true_model
from ddc.inprocess import run_campaign, run_change

PLANTS = ("normalized", "second-order", "water-tank")
COARSE_DT = (1.0, 2.0)      # s; the second-order plant's second bang is ~3 s


def wrong(m: SOPDT) -> SOPDT:
    return SOPDT(m.Kp * 1.3, m.T * 1.4, min(1.0, m.b * 0.6), m.d * 2.0)


def run() -> list[dict]:
    rows = []
    for name in PLANTS:
        plant = make_plant(name)
        true = true_model(plant)
        sc = plant.scenario
        t0 = time.perf_counter()
        camp = run_campaign(plant, [sc.r, sc.r0, sc.r], wrong(true), sc.dt)
        wall = time.perf_counter() - t0
        for n, row in enumerate(camp):
            pid, opt = comparisons(name, row.r0, row.r, sc.dt, row.model_used, true, row.plan["t5"])
            s2 = row.figures["settling_2"]
            rows.append({"name": f"{name}: 2 % settling after {n} refit(s)", "value": s2,
                         "unit": "s", "target": 1.05 * opt["settling_2"] if n == 2 else None,
                         "baseline": opt["settling_2"], "baseline_name": "exact optimum",
                         "vs_pid": s2 / pid["settling_2"], "pid": pid["settling_2"],
                         "overshoot_pct": row.figures["overshoot_pct"], "campaign_s": wall})
    return rows + switch_timing_rows()


def switch_timing_rows() -> list[dict]:
    plant = make_plant("second-order")
    true, sc = true_model(plant), plant.scenario
    rows = []
    for dt in COARSE_DT:
        fig = {timing: run_change(plant, sc.r0, sc.r, dt, sc.duration, policy="auto",
                                  model=true, switch_timing=timing).metrics()
               for timing in ("average", "sample")}
        for key, what, unit in (("settling_2", "2 % settling", "s"),
                                ("overshoot_pct", "overshoot", "%")):
            rows.append({"name": f"second-order at dt {dt:g} s: {what}, switches averaged",
                         "value": fig["average"][key], "unit": unit,
                         "baseline": fig["sample"][key],
                         "baseline_name": "switches at the next sample (paper)",
                         "overshoot_pct": fig["average"]["overshoot_pct"]})
    return rows


def print_table(rows: list[dict]) -> None:
    print(f"{'transient':<44} {'2% settle':>10} {'optimum':>9} {'/opt':>6} {'PID alone':>10} "
          f"{'/PID':>6} {'overshoot':>9}")
    for r in rows:
        if "pid" not in r:
            continue
        print(f"{r['name']:<44} {r['value']:>8.4g} s {r['baseline']:>7.4g} s "
              f"{r['value'] / r['baseline']:>6.3f} {r['pid']:>8.4g} s {r['vs_pid']:>6.3f} "
              f"{r['overshoot_pct']:>8.2f} %")
    print(f"\n{'one change, true model':<56} {'averaged':>10} {'at next sample':>15}")
    for r in rows:
        if "pid" not in r:
            print(f"{r['name']:<56} {r['value']:>8.4g} {r['unit']:<2}"
                  f"{r['baseline']:>13.4g} {r['unit']}")


if __name__ == "__main__":
    print_table(run())
