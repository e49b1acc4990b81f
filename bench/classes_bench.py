"""Issue 14's table: out-of-class plants before and after the planning models, beside the
true plant's minimum-time bound.

Run: ``python -m bench.classes_bench [--seeds N]``.

For each plant: a step test, then the changes 0.5 -> 0.65 -> 0.5 -> 0.65 in process (K 1,
k 0), once on the SOPDT alone (*before*: the paper's loop, ``run_campaign`` as it was)
and once learning a planning model (*after*: ``plan_classes=True``).  Figures are the
third transient's, on the noise-free PV: 2 % and 10 % settling (s from the change),
beside the bound (:func:`plant_sim.bound.bound`, the least 2 % settling any admissible MV
achieves on the true plant, computed from its own matrices, not by the planner), the
ratio after/bound, and the same with 2 % PV noise (SD 2 % of the change on the step test
and the loop; median over ``--seeds`` seeds of the third transient).  The SOPDT plants
(Eq 8's second-order, the water tank) are the control: the class selection must keep the
closed form there (same figures before and after).
"""
from __future__ import annotations

import argparse
import statistics
import time

from controller.metrics import summary
from ddc.inprocess import PREROLL, identify_by_step_test, run_campaign
from plant_sim.bound import bound
from plant_sim.catalog import make_plant
from plant_sim.noise import Disturbed

PLANTS = ("third-order", "tenth-order", "underdamped", "triple-lag", "second-order",
          "water-tank")
NOISE = 0.02            # PV noise SD as a fraction of the change
TARGET = 1.3            # issue 14: within 1.3x the bound by the third transient


def _third(name: str, classes: bool, noise: float = 0.0, seed: int = 1) -> dict:
    """The third transient's noise-free figures (settling_2, settling_10), and the kind
    of model it was planned on."""
    sc = make_plant(name).scenario
    changes = [sc.r, sc.r0, sc.r]
    sd = noise * abs(sc.r - sc.r0)
    probe = make_plant(name) if sd == 0 else Disturbed(make_plant(name), sd, seed + 100)
    model0, ident = identify_by_step_test(probe, sc.r0, sc.r, sc.dt, sc.duration)
    plant = make_plant(name) if sd == 0 else Disturbed(make_plant(name), sd, seed)
    rows = run_campaign(plant, changes, model0, sc.dt, step_test=ident,
                        plan_classes=classes)
    row = rows[2]
    t, _, c = row.record
    pv = c if row.pv_true is None else row.pv_true
    fig = summary(t, pv, row.r0, row.r, t_change=t[PREROLL], noise=0.0)
    kind = (row.plan_model or {}).get("kind", "sopdt")
    if kind == "lags":
        kind = f"lags-{len(row.plan_model['taus'])}"
    return {"settling_2": fig["settling_2"], "settling_10": fig["settling_10"],
            "kind": kind}


def run(seeds: int = 3) -> list[dict]:
    rows = []
    for name in PLANTS:
        plant = make_plant(name)
        sc = plant.scenario
        t0 = time.monotonic()
        before, after = _third(name, False), _third(name, True)
        noisy = [_third(name, True, NOISE, s)["settling_2"] for s in range(1, seeds + 1)]
        noisy_before = [_third(name, False, NOISE, s)["settling_2"]
                        for s in range(1, seeds + 1)]
        linear = hasattr(plant, "A")
        b = bound(plant, sc.r0, sc.r).t_band if linear else None
        rows.append({"name": f"{name} 2 % settling, third transient",
                     "value": after["settling_2"], "unit": "s",
                     "baseline_name": "the SOPDT loop (before)",
                     "baseline": before["settling_2"], "bound": b,
                     "before_10": before["settling_10"], "after_10": after["settling_10"],
                     "kind": after["kind"], "noisy": statistics.median(noisy),
                     "noisy_before": statistics.median(noisy_before),
                     "seconds": time.monotonic() - t0})
    return rows


def _f(v, fmt=".1f") -> str:
    return "-" if v is None else f"{v:{fmt}}"


def print_table(rows: list[dict]) -> None:
    print(f"{'plant':<13} {'planned on':<12} {'2% before':>9} {'2% after':>9} "
          f"{'bound':>7} {'after/bound':>11} {'10% before':>10} {'10% after':>9} "
          f"{'noisy before':>12} {'noisy after':>11} {'/bound':>6}")
    for r in rows:
        name = r["name"].split(" ")[0]
        b = r["bound"]
        ratio = None if b is None else r["value"] / b
        nratio = None if b is None else r["noisy"] / b
        flag = "" if ratio is None else ("" if ratio <= TARGET else "  MISSED")
        print(f"{name:<13} {r['kind']:<12} {r['baseline']:>9.1f} {r['value']:>9.2f} "
              f"{_f(b, '.2f'):>7} {_f(ratio, '.3f'):>11} {r['before_10']:>10.1f} "
              f"{r['after_10']:>9.1f} {r['noisy_before']:>12.1f} {r['noisy']:>11.1f} "
              f"{_f(nratio, '.2f'):>6}{flag}")
    print(f"(s from the change, noise-free PV; 'noisy': {NOISE:.0%} PV noise, median over "
          "seeds; bound: plant_sim.bound, the least 2 % settling of the true plant; "
          f"target after/bound <= {TARGET})")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=3, help="noise seeds (default 3)")
    args = p.parse_args()
    print_table(run(args.seeds))


if __name__ == "__main__":
    main()
