"""In-process simulation against python-control's simulation of the same linear plant.

Run: ``python -m bench.sim_bench`` (also part of ``python -m bench``; python-control is a
dev-only dependency: without it the comparison rows are left out).

The plant is the catalogue's ``third-order`` (lags 20, 10, 6 s, dead time 2 s) sampled at
dt = 0.1 s under a pseudo-random MV sequence, 20,000 samples:

* **ours, step by step**: ``Plant.step(dt, mv)`` per sample, as the plant simulator
  service runs it (exact matrix-exponential propagation, any dead time);
* **python-control**: ``c2d(ss(A, B, C, D), dt, 'zoh')`` with the dead time as 20 unit
  delays, then ``forced_response`` over the whole sequence at once (batch), and fed one
  sample at a time with its state carried between calls, as a service would have to
  (2,000 samples).

The outputs of ours and python-control's must agree to rounding (printed): the
comparison is of speed at equal results.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

DT = 0.1
N = 20000


def _plant():
    from plant_sim.catalog import make_plant
    return make_plant("third-order")


def _inputs(n: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    # Held for 5-50 samples each, inside the limits: a plant under control, not white noise.
    out, i = np.empty(n), 0
    while i < n:
        k = int(rng.integers(5, 50))
        out[i:i + k] = rng.uniform(0.2, 0.8)
        i += k
    return out


def ours(u: np.ndarray) -> tuple[np.ndarray, float]:
    p = _plant()
    p.reset(0.5)
    y = np.empty(u.size)
    t0 = time.perf_counter()
    for i, m in enumerate(u):
        y[i] = p.step(DT, float(m))
    return y, time.perf_counter() - t0


def _control_system(p):
    import control
    sysd = control.c2d(control.ss(p.A, p.B.reshape(-1, 1), p.C.reshape(1, -1), p.D), DT, "zoh")
    k = int(round(p.dead_time / DT))
    delay = control.ss(np.eye(k, k, -1), np.eye(k, 1), np.eye(1, k, k - 1), 0.0, DT)
    return control.series(delay, sysd)


def theirs(u: np.ndarray) -> tuple[np.ndarray, float]:
    import control
    p = _plant()
    p.reset(0.5)
    sys_ = _control_system(p)
    t0 = time.perf_counter()
    # Deviation from rest at MV 0.5; y[i] is the PV after the step holding u[i].
    resp = control.forced_response(sys_, U=np.append(u - 0.5, 0.0))
    el = time.perf_counter() - t0
    y = resp.outputs[1:] + p.steady_pv(0.5)
    return y, el


def theirs_per_sample(u: np.ndarray) -> float:
    """python-control fed one sample at a time (state carried between calls), s."""
    import control
    p = _plant()
    p.reset(0.5)
    sys_ = _control_system(p)
    x = np.zeros(sys_.nstates)
    t0 = time.perf_counter()
    for m in u:
        r = control.forced_response(sys_, U=np.array([m - 0.5, m - 0.5]), X0=x, return_x=True)
        x = r.states[:, 1]
    return time.perf_counter() - t0


def run(n: int = N) -> list[dict]:
    u = _inputs(n)
    y1, t1 = ours(u)
    rows = [{"name": "ours: Plant.step per sample (third-order, dt 0.1 s)",
             "value": n / t1, "unit": "samples/s"}]
    try:
        import control  # noqa: F401
    except ImportError:
        rows[0]["note"] = "python-control not installed (pip install -e '.[dev]')"
        return rows
    y2, t2 = theirs(u)
    m = 2000
    t3 = theirs_per_sample(u[:m])
    err = float(np.max(np.abs(y1 - y2)))
    rows += [{"name": "python-control: forced_response, whole record", "value": n / t2,
              "unit": "samples/s", "max_abs_diff": err},
             {"name": "python-control: forced_response per sample", "value": m / t3,
              "unit": "samples/s"}]
    rows[0]["ratio_batch"] = (n / t1) / (n / t2)
    rows[0]["ratio_per_sample"] = (n / t1) / (m / t3)
    rows[0]["max_abs_diff"] = err
    return rows


def print_table(rows: list[dict]) -> None:
    for r in rows:
        extra = f"  max |ours - python-control| = {r['max_abs_diff']:.2e}" if "max_abs_diff" in r else ""
        note = f"  ({r['note']})" if "note" in r else ""
        print(f"{r['name']:<56} {r['value']:>10.0f} {r['unit']}{extra}{note}")
    r = rows[0]
    if "ratio_batch" in r:
        print(f"ours per sample is {r['ratio_batch']:.2f}x python-control's batch rate and "
              f"{r['ratio_per_sample']:.0f}x its per-sample rate, at equal results")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.sim_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, default=N)
    a = p.parse_args(argv)
    print_table(run(a.samples))
    return 0


if __name__ == "__main__":
    sys.exit(main())


def summary(rows: list[dict]) -> list[tuple]:
    """Headline figures for ``python -m bench``."""
    ours = rows[0]
    out = []
    for r in rows[1:]:
        out.append((f"in-process sim (exact to {r.get('max_abs_diff', ours['max_abs_diff']):.0e})",
                    ours["value"], "/s", r["name"], r["value"]))
    return out
