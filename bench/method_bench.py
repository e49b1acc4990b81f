"""Method-library benchmarks: switching-time solve, a 10,000-request batch, one refit.

Run: ``python -m bench.method_bench``.  Each figure is printed beside a baseline measured
in the same run on the same machine (the straightforward implementation an engineer
would write first), so the ratio means something on any machine.  Targets (issue 2, on
the 2-core reference machine): <= 30 us per solve, <= 0.1 s for the batch, <= 0.1 s per
refit of a 2,000-sample transient.
"""
from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, least_squares

from controller.models import SOPDT, response
from controller.refit import refit
from controller.switching import switching_times, switching_times_batch


def _median_call(fn, n=2000, repeats=5) -> float:
    """Median over ``repeats`` of the mean time per call of ``fn()``, s."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n)
    return statistics.median(out)


def _naive_eq2(m: SOPDT, w0: float, wf: float) -> float:
    """Textbook Eq 2 with brentq on the method.md bracket (baseline)."""
    b = m.b
    f = lambda x: (math.log(1 - w0 * math.exp(-x)) - b * math.log(1 - w0 * math.exp(-x / b))
                   - (1 - b) * math.log(1 - wf))
    return brentq(f, math.log(w0 / wf), math.log(w0 / (1 - (1 - wf) ** (1 - b))))


def bench_solve() -> dict:
    m = SOPDT(1.0, 20.0, 0.5, 0.1)
    ours = _median_call(lambda: switching_times(m, 0.5, 0.65, 1.0, 0.0))
    base = _median_call(lambda: _naive_eq2(m, 0.5, 0.35))
    return {"name": "switching-time solve (median per call)", "value": ours * 1e6,
            "unit": "us", "target": 30.0, "baseline": base * 1e6,
            "baseline_name": "naive Eq 2 + brentq, no validation"}


def _requests(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return dict(Kp=rng.choice([-1, 1], n) * rng.uniform(0.2, 5, n), T=rng.uniform(1, 50, n),
                b=rng.uniform(0, 1, n), d=rng.uniform(0, 0.5, n), r0=np.zeros(n),
                K=np.ones(n), k=np.zeros(n))


def bench_batch(n: int = 10_000) -> list[dict]:
    q = _requests(n)
    mf = np.random.default_rng(1).uniform(0.05, 0.95, n)
    m0 = np.random.default_rng(2).uniform(0.05, 0.95, n)
    r = q["Kp"] * (mf - m0)
    t0 = time.perf_counter()
    switching_times_batch(q["Kp"], q["T"], q["b"], q["r0"], r, q["K"], q["k"], d=q["d"], m0=m0)
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(n):
        switching_times(SOPDT(float(q["Kp"][i]), float(q["T"][i]), float(q["b"][i]),
                              float(q["d"][i])), 0.0, float(r[i]), 1.0, 0.0, m0=float(m0[i]))
    loop = time.perf_counter() - t0
    lines = "\n".join(json.dumps(dict(Kp=float(q["Kp"][i]), T=float(q["T"][i]),
                                      b=float(q["b"][i]), d=float(q["d"][i]), r0=0.0,
                                      r=float(r[i]), K=1.0, k=0.0, m0=float(m0[i])))
                      for i in range(n))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "ddc", "times", "--batch", "-"],
                       input=lines, capture_output=True, text=True)
    cli = time.perf_counter() - t0
    assert p.returncode == 0 and p.stdout.count("\n") == n, p.stderr
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ddc", "--help"], capture_output=True)
    startup = time.perf_counter() - t0
    return [
        {"name": f"batch of {n:,} requests (library)", "value": ours, "unit": "s",
         "target": 0.1, "baseline": loop, "baseline_name": "loop of scalar solves"},
        {"name": f"batch of {n:,} requests (ddc times --batch, JSON Lines)", "value": cli,
         "unit": "s", "target": None, "baseline": startup,
         "baseline_name": "ddc --help (process start-up)"},
    ]


def _bang_bang_record(n: int = 2000, h: float = 0.1, noise: float = 0.00075, seed: int = 0):
    true = SOPDT(1.0, 20.0, 0.5, 0.1)
    t = np.arange(n) * h - 2.0
    m = np.where(t < 0, 0.5, np.where(t < 17.6, 1.0, np.where(t < 21.5, 0.0, 0.65)))
    c = response(true, t, m, 0.5, 0.5) + np.random.default_rng(seed).normal(0, noise, n)
    return t, m, c


def _naive_refit(t, m, c, x0):
    """least_squares with the model integrated by solve_ivp at every evaluation."""
    def sim(p):
        Kp, T, b, D = p
        u = lambda s: m[max(0, np.searchsorted(t, s - D, "right") - 1)]  # noqa: E731
        rhs = lambda s, x: [(u(s) - x[0]) / (b * T), (x[0] - x[1]) / T]
        sol = solve_ivp(rhs, (t[0], t[-1]), [m[0], m[0]], t_eval=t, max_step=0.5, rtol=1e-6)
        return c[0] + Kp * (sol.y[1] - m[0])
    return least_squares(lambda p: sim(p) - c, x0, bounds=([0.1, 1, 0.05, 0], [10, 100, 1, 10]),
                         max_nfev=20)


def bench_refit() -> dict:
    t, m, c = _bang_bang_record()
    near = SOPDT(1.1, 22.0, 0.45, 0.12)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        res = refit(t, m, c, model0=near)
        times.append(time.perf_counter() - t0)
    assert res.accepted, res.reason
    t0 = time.perf_counter()
    _naive_refit(t, m, c, [near.Kp, near.T, near.b, near.dead_time])
    naive = time.perf_counter() - t0
    return {"name": "refit of a 2,000-sample transient (nearby start)",
            "value": statistics.median(times), "unit": "s", "target": 0.1,
            "baseline": naive, "baseline_name": "least_squares + solve_ivp model (20 nfev cap)"}


def run() -> list[dict]:
    return [bench_solve(), *bench_batch(), bench_refit()]


def print_table(rows: list[dict]) -> None:
    print(f"{'benchmark':<58} {'value':>12} {'target':>9} {'baseline':>12} {'ratio':>7}  baseline is")
    for r in rows:
        tgt = "-" if r["target"] is None else f"{r['target']:g} {r['unit']}"
        ok = "" if r["target"] is None else ("  ok" if r["value"] <= r["target"] else "  MISSED")
        print(f"{r['name']:<58} {r['value']:>9.4g} {r['unit']:<2} {tgt:>9} "
              f"{r['baseline']:>9.4g} {r['unit']:<2} {r['value'] / r['baseline']:>7.3g}  "
              f"{r['baseline_name']}{ok}")


if __name__ == "__main__":
    print_table(run())
