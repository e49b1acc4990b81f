"""``python -m bench.estimator_bench``: how the disturbance estimator follows a step load
on the water tank (paper Eq 25), how noisy it is at rest, and what one update costs.

The plant is the water-tank simulator itself (exactly Eq 25 with no heat loss) at 1.1 kW,
sampled every second; the load is added to the heater power by this script (the MV the
plant holds is ``mv + load``; the estimator is told ``mv``).  The Kalman gain does not
depend on the data, so the step-load tracking is measured noise-free and is exact; the
noise figures are medians over seeds at 2 % noise (SD 0.0632 degF, 2 % of the paper's
3.16 degF change).
"""
from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from controller.estimator import DisturbanceEstimator, default_disturbance_tc
from controller.models import SOPDT
from plant_sim.water_tank import WaterTank

NOISE_SD = 0.0632     # degF
LOAD = -0.1           # kW, added to the heater power
HEATER = 1.1          # kW
PERIOD = 1.0          # s


def tank_model() -> SOPDT:
    """The tank's SOPDT model: its reference_model when it has one, else Eq 25 from its
    own linearization."""
    plant = WaterTank()
    if plant.reference_model:
        return SOPDT.from_dict(plant.reference_model)
    Kp, T1, T2, dead = plant.linearization()
    return SOPDT(Kp, T1, T2 / T1, dead / T1)


def run(tc: float | None, noise_sd: float, seed: int, t_load: float, n: int):
    """(t, d_hat, pv_hat - true pv) of one run with the load from ``t_load`` s."""
    plant = WaterTank(mv0=HEATER)
    model = tank_model()
    est = DisturbanceEstimator(model, plant.pv, HEATER, noise_sd=NOISE_SD,
                               disturbance_tc=tc, t0=0.0)
    rng = np.random.default_rng(seed)
    ts, ds, errs = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        t = (i + 1) * PERIOD
        load = LOAD if t - PERIOD >= t_load else 0.0
        pv = plant.step(PERIOD, HEATER + load)
        est.update(t, pv + noise_sd * rng.standard_normal(), HEATER)
        ts[i], ds[i], errs[i] = t, est.disturbance, est.pv_hat - pv
    return ts, ds, errs


def _first_time_within(t, x, target, frac):
    """First time after which ``x`` stays within ``frac`` of ``target``."""
    out = np.abs(x - target) > frac * abs(target)
    idx = np.flatnonzero(out)
    return t[0] if idx.size == 0 else t[min(idx[-1] + 1, t.size - 1)]


def tracking(tc: float | None) -> dict:
    """Times (s after the load enters the heater) for ``d_hat`` to reach 63 % of the load
    and to stay within 10 % and 5 % of it, noise-free (exact)."""
    t_load = 600.0
    t, d, _ = run(tc, 0.0, 0, t_load, 4000)
    after = t > t_load
    t63 = t[after][np.argmax(d[after] / LOAD >= 0.632)] - t_load
    return {"t63": t63, "t10": _first_time_within(t, d, LOAD, 0.10) - t_load,
            "t5": _first_time_within(t, d, LOAD, 0.05) - t_load}


def noise(tc: float | None, seeds=range(40)) -> dict:
    """Medians over seeds of the SD of ``d_hat`` (kW) and of the PV estimate's error
    (degF) at rest, after a warm-up of 2000 s."""
    sd_d, sd_pv = [], []
    for seed in seeds:
        _, d, e = run(tc, NOISE_SD, seed, np.inf, 5000)
        sd_d.append(float(np.std(d[2000:])))
        sd_pv.append(float(np.std(e[2000:])))
    return {"d_sd": statistics.median(sd_d), "pv_sd": statistics.median(sd_pv)}


def pv_t63() -> float:
    """Time (s) for the tank's PV to make 63 % of its response to the load step."""
    plant = WaterTank(mv0=HEATER)
    c0, t = plant.pv, 0.0
    while (plant.pv - c0) / (LOAD * tank_model().Kp) < 0.632:
        plant.step(PERIOD, HEATER + LOAD)
        t += PERIOD
    return t


def update_cost(period: float = 0.5, n: int = 5000, repeats: int = 5) -> float:
    """Wall time of one update, us (best of ``repeats`` runs of ``n``: the machine is
    shared), at a dead time of about 49 samples."""
    model = tank_model()
    rng = np.random.default_rng(1)
    pv = 73.3 + NOISE_SD * rng.standard_normal(n * repeats)
    mv = HEATER + 0.01 * rng.standard_normal(n * repeats)
    est = DisturbanceEstimator(model, 73.3, HEATER, noise_sd=NOISE_SD, t0=0.0)
    return _best_us(lambda i: est.update((i + 1) * period, pv[i], mv[i]), n, repeats)


def _best_us(step, n: int, repeats: int) -> float:
    """Wall time (us) of one ``step(i)``: the best of ``repeats`` runs of ``n`` calls, ``i``
    counting on across the runs."""
    best = float("inf")
    for r in range(repeats):
        t0 = time.perf_counter()
        for i in range(r * n, (r + 1) * n):
            step(i)
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def lti_update_cost(order: int = 10, period: float = 0.5, n: int = 5000,
                    repeats: int = 5) -> float:
    """Wall time (us, best of ``repeats`` runs of ``n``) of one update of the planning
    model's filter (controller.estimator_lti) on a chain of ``order`` equal 5 s lags with
    a dead time of 7.3 periods (not a whole number of them)."""
    from controller.classes import Lags, linear
    from controller.estimator_lti import LoadFilter
    lin = linear(Lags(1.0, (5.0,) * order, 7.3 * period), 0.5, 0.5)
    rng = np.random.default_rng(1)
    pv = 0.5 + 1e-3 * rng.standard_normal(n * repeats)
    mv = 0.5 + 0.01 * rng.standard_normal(n * repeats)
    f = LoadFilter(lin, 0.5, noise_sd=1e-3, t0=0.0)
    return _best_us(lambda i: f.update((i + 1) * period, pv[i], mv[i]), n, repeats)


def main() -> int:
    model = tank_model()
    print(f"water tank model: {model}; dead time {model.dead_time:.4g} s; "
          f"default disturbance_tc {default_disturbance_tc(model):.4g} s")
    print(f"{'tc (s)':>8} {'t63 (s)':>8} {'t10 (s)':>8} {'t5 (s)':>8} "
          f"{'d SD (kW)':>10} {'d SD (degF)':>11} {'PV est SD':>10}")
    m = model
    for tc in (m.dead_time, 100.0, None, m.T + m.minor_tc + m.dead_time, 3 * m.T):
        tr, nz = tracking(tc), noise(tc)
        name = f"{tc:.4g}" if tc is not None else f"{default_disturbance_tc(model):.4g}*"
        print(f"{name:>8} {tr['t63']:8.0f} {tr['t10']:8.0f} {tr['t5']:8.0f} "
              f"{nz['d_sd']:10.5f} {nz['d_sd'] * abs(model.Kp):11.4f} {nz['pv_sd']:10.4f}")
    print(f"(* default; noise SD {NOISE_SD} degF; load {LOAD} kW = "
          f"{LOAD * model.Kp:.3g} degF at rest; the PV itself reaches 63 % of that "
          f"{pv_t63():.0f} s after the load enters the heater)")
    print(f"(the mean PV over T s, the controller's rest point, has SD "
          f"{NOISE_SD * (PERIOD / model.T) ** 0.5:.4f} degF)")
    print(f"one update: {update_cost():.1f} us (dead time {model.dead_time / 0.5:.1f} samples)")
    print(f"lti: one update of the planning model's filter, n = 10 lags: "
          f"{lti_update_cost():.1f} us (dead time 7.3 samples)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
