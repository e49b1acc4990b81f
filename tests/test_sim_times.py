"""``ddc sim --t2/--t4`` applies the switching times it is given (issue 13, item 3),
checked against an independent integration of that exact sequence."""

import json
import subprocess
import sys

import numpy as np
from scipy.integrate import solve_ivp

from controller.metrics import settling_time


def _tenth_order_settling_10(t2: float, t4: float) -> float:
    """10 % settling (s) of 1/(10 s + 1)^10 from rest at 0.5 under MV 1 until t2, 0 until
    t4, then 0.65 (0.5 -> 0.65), by scipy's integrator on the lag chain."""
    def rhs(t, x):
        u = 1.0 if t < t2 else 0.0 if t < t4 else 0.65
        return (np.concatenate(([u], x[:-1])) - x) / 10.0
    x0, ts_all, ys = np.full(10, 0.5), [], []
    for a, b in ((0.0, t2), (t2, t4), (t4, 600.0)):      # each piece integrated whole
        ts = np.arange(np.ceil(a / 0.05) * 0.05, b, 0.05)
        seg = solve_ivp(rhs, (a, b), x0, t_eval=np.append(ts, b), rtol=1e-10, atol=1e-12)
        ts_all.append(seg.t[:-1]), ys.append(seg.y[-1, :-1])
        x0 = seg.y[:, -1]
    tt, y = np.concatenate(ts_all), np.concatenate(ys)
    # The same definition of settling as the CLI's (interpolated band exit).
    return float(settling_time(tt, y, 0.5, 0.65, band=0.10))


def test_ddc_sim_switches_at_the_times_given_at_the_default_dt():
    out = subprocess.run([sys.executable, "-m", "ddc", "sim", "--plant", "tenth-order",
                          "--t2", "20.1", "--t4", "22.9", "--json"],
                         capture_output=True, text=True, check=True).stdout
    d = json.loads(out)
    assert (d["t2"], d["t4"], d["dt"]) == (20.1, 22.9, 0.5)   # off the 0.5 s grid
    truth = _tenth_order_settling_10(20.1, 22.9)
    assert abs(d["settling_10"] - truth) <= 0.5, (d["settling_10"], truth)
    # At the next samples (20.5, 23.0) it would be another sequence: 144.8 s, not 136.3.
    assert abs(_tenth_order_settling_10(20.5, 23.0) - truth) > 5.0
