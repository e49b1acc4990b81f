"""The numerical minimum-time planner (:mod:`controller.mintime`): plan time before and
after issue 14's speed work, and the band objective's band exit.

Run: ``python -m bench.mintime_bench [--repeats N]``.

*Before* is the planner as of commit :data:`BEFORE` (LP feasibility with bisection on the
caller's grid, each LP over the whole horizon; the band objective an LP with the band at
every sample after entry), read with ``git show`` into a private module, so both run in
the same process on the same machine.  Without the git history those columns are left out.

Models (from rest at 0.5 to 0.65, K 1, k 0, Kp 1): the catalogue's third-order
``e^-2s/((20s+1)(10s+1)(6s+1))``, tenth-order ``1/(10s+1)^10``, underdamped
``e^-2s/(200s^2+20s+1)`` and triple-lag ``1/(s+1)^3``.  Grids: the default (the time
scale over 200, as ``ddc plan`` and the controller use) and a 1,000-step horizon (``dt =
T/1000``, ``T`` the minimum time to rest without the dead time).  Figures: the median plan
time over the runs, the LPs each plan solves (``linprog`` calls), the ratio and the 50 ms
target at 1,000 steps; then the band exit ``t_band`` of the band objective beside the
rest plan's own and before's band plan.  The machine's load average is printed: the
figures are wall-clock times on a shared 2-core machine (BLAS threads compete with any
other load; ``OPENBLAS_NUM_THREADS=1`` steadies them).
"""
from __future__ import annotations

import argparse
import importlib.util
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from controller import mintime

#: The last commit of controller/mintime.py before the speed work (the "before" planner).
BEFORE = "dbda982f27543fed38c23dc64763f3b19182a096"
TARGET_MS = 50.0
WN, ZETA = 1.0 / math.sqrt(200.0), 1.0 / math.sqrt(2.0)


def _models(mod) -> dict:
    LM = mod.LinearModel
    return {
        "third-order": LM.lag_chain([20.0, 10.0, 6.0], dead=2.0),
        "tenth-order": LM.lag_chain([10.0] * 10),
        "underdamped": LM.build([[0.0, WN], [-WN, -2.0 * ZETA * WN]], [0.0, WN], [1.0, 0.0],
                                dead=2.0),
        "triple-lag": LM.lag_chain([1.0, 1.0, 1.0]),
    }


def _before():
    """The planner at :data:`BEFORE` as a module, or None without the git history."""
    root = Path(__file__).resolve().parent.parent
    try:
        src = subprocess.run(["git", "show", f"{BEFORE}:controller/mintime.py"], cwd=root,
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    name = "controller._mintime_before"
    mod = importlib.util.module_from_spec(importlib.util.spec_from_loader(name, loader=None))
    mod.__package__ = "controller"          # its relative import of controller.models
    sys.modules[name] = mod                 # dataclasses look their module up
    exec(compile(src, f"<controller/mintime.py at {BEFORE[:7]}>", "exec"), mod.__dict__)
    return mod


class _Counted:
    """``linprog`` of a planner module, counting its calls."""

    def __init__(self, mod):
        self.mod, self.inner, self.calls = mod, mod.linprog, 0
        mod.linprog = self

    def __call__(self, *a, **kw):
        self.calls += 1
        return self.inner(*a, **kw)


def _time(mod, model, dt, repeats, **kw):
    """(median ms, LPs per plan, result) of ``repeats`` plans from rest at 0.5."""
    lp = mod.linprog if isinstance(mod.linprog, _Counted) else _Counted(mod)
    x0 = model.rest_per_mv * 0.5
    times, res = [], None
    for _ in range(repeats):
        lp.calls = 0
        t0 = time.perf_counter()
        res = mod.minimum_time(model, x0, 0.5, 0.65, 1.0, 0.0, dt, **kw)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, lp.calls, res


def _default_dt(model) -> float:
    scale = float(np.sum(1.0 / np.abs(np.linalg.eigvals(model.A).real))) + model.dead
    return scale / 200.0


def run(repeats: int = 7) -> list[dict]:
    inner = mintime.linprog
    try:
        return _run(repeats)
    finally:
        mintime.linprog = inner             # the counting wrapper off again


def _run(repeats: int) -> list[dict]:
    old = _before()
    new_models = _models(mintime)
    old_models = _models(old) if old else {}
    rows = []
    for name, model in new_models.items():
        dt0 = _default_dt(model)
        ref = mintime.minimum_time(model, model.rest_per_mv * 0.5, 0.5, 0.65, 1.0, 0.0, dt0)
        grids = [("default grid", dt0), ("1,000 steps", (ref.t_rest - model.dead) / 1000.0)]
        for label, dt in grids:
            ms, lps, res = _time(mintime, model, dt, repeats)
            row = {"name": f"plan to rest, {name}, {label} (dt {dt:.4g} s, {res.steps} "
                           f"steps)", "value": ms, "unit": "ms", "lps": lps,
                   "t_rest": res.t_rest, "target": TARGET_MS if label != "default grid"
                   else None}
            if old:
                ms_b, lps_b, res_b = _time(old, old_models[name], dt, max(1, repeats // 2))
                row.update(baseline=ms_b, lps_before=lps_b, t_rest_before=res_b.t_rest,
                           baseline_name=f"before ({BEFORE[:7]}): LP bisection on the grid")
            rows.append(row)
    for name, model in new_models.items():
        dt0 = _default_dt(model)
        ms, _, band = _time(mintime, model, dt0, max(1, repeats // 2), objective="band")
        rest = mintime.minimum_time(model, model.rest_per_mv * 0.5, 0.5, 0.65, 1.0, 0.0, dt0)
        row = {"name": f"band objective t_band, {name}", "value": band.t_band, "unit": "s",
               "baseline": rest.t_band, "baseline_name": "the rest plan's own band exit",
               "ms": ms, "segments": len(band.switches) - 1}
        if old:
            ms_b, _, band_b = _time(old, old_models[name], dt0, 1, objective="band")
            row.update(t_band_before=band_b.t_band, ms_before=ms_b)
        rows.append(row)
    return rows


def print_table(rows: list[dict]) -> None:
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "-")
    print(f"load average {load}; OPENBLAS_NUM_THREADS={threads}")
    _print_plans([r for r in rows if r["unit"] == "ms"])
    _print_bands([r for r in rows if r["unit"] == "s"])
    print()


def _print_plans(plans: list[dict]) -> None:
    w = max(len(r["name"]) for r in plans)
    print(f"{'plan (median)':<{w}}  {'after':>9}  {'LPs':>4}  {'before':>9}  {'LPs':>4}  "
          f"{'ratio':>6}  target")
    for r in plans:
        before = f"{'-':>9}  {'':>4}  {'':>6}"
        if "baseline" in r:
            before = (f"{r['baseline']:7.1f} ms  {r['lps_before']:>4}  "
                      f"{r['value'] / r['baseline']:6.3f}")
        tgt = "" if r["target"] is None else (
            f"{r['target']:g} ms " + ("ok" if r["value"] <= r["target"] else "MISSED"))
        print(f"{r['name']:<{w}}  {r['value']:6.1f} ms  {r['lps']:>4}  {before}  {tgt}")
        if "t_rest_before" in r and abs(r["t_rest_before"] - r["t_rest"]) > 1e-9 * r["t_rest"]:
            print(f"{'':<{w}}    t_rest {r['t_rest']:.9g} s, before {r['t_rest_before']:.9g} s")


def _print_bands(bands: list[dict]) -> None:
    w = max(len(r["name"]) for r in bands)
    print(f"\n{'band exit (default grid)':<{w}}  {'band obj':>9}  {'rest plan':>9}  "
          f"{'before':>9}  {'plan ms':>8}  {'before ms':>9}")
    for r in bands:
        before = (f"{r['t_band_before']:7.3f} s  {r['ms']:8.1f}  {r['ms_before']:9.1f}"
                  if "t_band_before" in r else f"{'-':>9}  {r['ms']:8.1f}")
        print(f"{r['name']:<{w}}  {r['value']:7.3f} s  {r['baseline']:7.3f} s  {before}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=7, help="runs per figure (median)")
    print_table(run(p.parse_args(argv).repeats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
