"""Figures under measurement noise (controller.metrics' noise rule), against independent
truth: analytic responses with seeded Gaussian noise, the plain definitions written out
here, and noise-free simulations."""
import math

import numpy as np
import pytest

from controller.metrics import (band_width, iae, overshoot_pct, settling_time, start_state,
                                summary)
from controller.models import SOPDT
from ddc.inprocess import run_change
from plant_sim.catalog import make_plant

SEEDS = range(20)


def plain_figures(t, c, r0, r, t_change=0.0):
    """method.md section 6 written out directly (no noise rule): the last band exit,
    interpolated; the largest excursion past r; the trapezoid IAE."""
    keep = t >= t_change
    t, c = t[keep], c[keep]
    out = {}
    for key, band in (("settling_10", 0.10), ("settling_2", 0.02)):
        tol = band * abs(r - r0)
        outside = np.flatnonzero(np.abs(c - r) > tol)
        if outside.size == 0:
            out[key] = 0.0
        elif outside[-1] == c.size - 1:
            out[key] = math.inf
        else:
            i = outside[-1]
            e0, e1 = abs(c[i] - r), abs(c[i + 1] - r)
            out[key] = t[i] + (e0 - tol) / (e0 - e1) * (t[i + 1] - t[i]) - t_change
    past = (c - r) * np.sign(r - r0)
    out["overshoot_pct"] = max(0.0, past.max()) / abs(r - r0) * 100.0
    e = np.abs(c - r)
    out["iae"] = float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(t)))
    return out


def first_order(T: float, sigma: float, seed: int, n: int = 600, pre: int = 20, dt=1.0):
    """0 -> 1 through a first-order lag T (s) from t = 0, ``pre`` samples at rest before;
    ``(t, noise-free PV, noisy PV)``."""
    t = (np.arange(pre + n) - pre) * dt
    clean = np.where(t < 0, 0.0, 1.0 - np.exp(-np.maximum(t, 0.0) / T))
    noisy = clean + sigma * np.random.default_rng(seed).standard_normal(t.size)
    return t, clean, noisy


def underdamped(zeta: float, wn: float, sigma: float, seed: int, n: int = 800, pre: int = 20):
    """0 -> 1 through a second-order lag (damping ``zeta``, natural frequency ``wn``
    rad/s), dt 1 s; its overshoot is exp(-pi zeta / sqrt(1 - zeta^2))."""
    t = np.arange(-pre, n, dtype=float)
    wd = wn * math.sqrt(1 - zeta ** 2)
    tp = np.maximum(t, 0.0)
    clean = 1 - np.exp(-zeta * wn * tp) * (np.cos(wd * tp) + zeta * wn / wd * np.sin(wd * tp))
    clean[t < 0] = 0.0
    noisy = clean + sigma * np.random.default_rng(seed).standard_normal(t.size)
    return t, clean, noisy


# ------------------------------------------------------------------ noise-free: unchanged

def _noise_free_records():
    t, clean, _ = first_order(10.0, 0.0, 0)
    yield "first order", t, clean, 0.0, 1.0
    t, clean, _ = underdamped(0.4, 0.15, 0.0, 0)
    yield "underdamped", t, clean, 0.0, 1.0
    yield "downward", t, 5.0 - 2.0 * clean, 5.0, 3.0
    t, clean, _ = first_order(10.0, 0.0, 0)
    tail = 0.002 * np.exp(-(t - t[0]) / 15.0)     # the previous change still settling
    yield "settling pre-roll", t, clean + tail, 0.0, 1.0
    for name in ("second-order", "underdamped", "water-tank", "reactor"):
        p = make_plant(name)
        sc = p.scenario
        run = run_change(p, sc.r0, sc.r, sc.dt, sc.duration / 4, policy="step")
        yield name, run.t, run.pv, sc.r0, sc.r


@pytest.mark.parametrize("name,t,c,r0,r", list(_noise_free_records()),
                         ids=lambda v: v if isinstance(v, str) else "")
def test_a_noise_free_record_gives_exactly_the_plain_figures(name, t, c, r0, r):
    """The pre-roll's measured noise is round-off (simulations) or exactly 0: no
    smoothing, no discount, every figure bit for bit the plain definition's."""
    want = plain_figures(t, c, r0, r)
    for got in (summary(t, c, r0, r), summary(t, c, r0, r, noise=0.0)):
        assert got["noise_sd"] == 0.0
        for k, v in want.items():
            assert got[k] == v, (k, got[k], v)
        assert got["band_2"] == 0.02 * abs(r - r0) and got["band_10"] == 0.10 * abs(r - r0)


def test_simulated_runs_report_the_plain_figures():
    """What the demo's comparisons use (Run.metrics on noise-free catalogue plants)."""
    p = make_plant("second-order")
    run = run_change(p, 0.5, 0.65, 0.1, 150.0, policy="auto",
                     model=SOPDT.from_dict(p.reference_model))
    fig, want = run.metrics(), plain_figures(run.t, run.pv, 0.5, 0.65)
    assert all(fig[k] == want[k] for k in want) and fig["noise_sd"] == 0.0


# ------------------------------------------------------------------ settling under noise

@pytest.mark.parametrize("T,sigma", [(10.0, 0.002), (5.0, 0.005), (4.0, 0.01)])
def test_settling_under_noise_is_within_two_samples_of_the_truth(T, sigma):
    """First-order 0 -> 1 (dt 1 s): in the band the figure used, the noise-free response
    leaves it at T ln(1/band) (analytic); the noisy record's figure is within 2 samples
    of that, seed after seed.  (0.002, 0.005: the 2 % band rules; 0.01: 3 sigma does.)
    The noise moves the crossing by about (sigma / sqrt 5) T / band, here 0.45-0.6 of a
    sample (a slower approach or more noise moves it further, noise rule or not)."""
    for seed in SEEDS:
        t, clean, noisy = first_order(T, sigma, seed)
        fig = summary(t, noisy, 0.0, 1.0)
        assert fig["noise_sd"] == pytest.approx(sigma, rel=0.5)
        for key in ("settling_2", "settling_10"):
            band = fig["band_" + key.split("_")[1]]
            assert abs(fig[key] - T * math.log(1.0 / band)) <= 2.0, (seed, key, fig)
            # and the noise-free record read in that band agrees with the analytic exit
            assert settling_time(t, clean, 0.0, 1.0, band) == pytest.approx(
                T * math.log(1.0 / band), abs=0.1)


def test_noise_alone_does_not_read_as_not_settled():
    """A long settled tail with noise of 1 % of the change (3 sigma beyond the 2 % band):
    the plain rule reads 'never settled' or far too late on most seeds; the noise rule
    within 2 samples of the truth on every one."""
    T, sigma, plain_wrong = 4.0, 0.01, 0
    for seed in SEEDS:
        t, _, noisy = first_order(T, sigma, seed, n=3000)
        fig = summary(t, noisy, 0.0, 1.0)
        truth = T * math.log(1.0 / fig["band_2"])
        assert math.isfinite(fig["settling_2"]) and abs(fig["settling_2"] - truth) <= 2.0
        plain = settling_time(t, noisy, 0.0, 1.0, fig["band_2"])     # same band, no rule
        plain_wrong += not (abs(plain - truth) <= 2.0)
    assert plain_wrong >= len(SEEDS) // 2


# ------------------------------------------------------------------ overshoot under noise

@pytest.mark.parametrize("sigma", [0.002, 0.01, 0.03])
def test_a_monotone_response_reads_no_overshoot_under_noise(sigma):
    """No overshoot in truth; the raw noisy PV passes r on every seed, the figure is 0."""
    for seed in SEEDS:
        t, clean, noisy = first_order(8.0, sigma, seed)
        assert np.all(np.diff(clean[t >= 0]) >= 0)
        assert plain_figures(t, noisy, 0.0, 1.0)["overshoot_pct"] > 0
        assert summary(t, noisy, 0.0, 1.0)["overshoot_pct"] == 0.0
        assert summary(t, 1.0 - noisy, 1.0, 0.0)["overshoot_pct"] == 0.0     # downward


def test_a_real_overshoot_reads_low_by_at_most_the_noise_discount():
    """Second-order, zeta 0.5: overshoot 16.3 % (analytic).  Under noise of 0.5 % of the
    change the figure is the truth less the 3-sigma discount (1.5 points), give or take
    3 SDs of the smoothed noise at the peak (3 sigma / sqrt 5 = 0.67 points)."""
    zeta, sigma = 0.5, 0.005
    true_pct = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2))
    for seed in SEEDS:
        t, clean, noisy = underdamped(zeta, 0.08, sigma, seed)
        assert plain_figures(t, clean, 0.0, 1.0)["overshoot_pct"] == pytest.approx(
            true_pct, abs=0.05)
        got = overshoot_pct(t, noisy, 0.0, 1.0, noise=sigma)
        assert got == pytest.approx(true_pct - 300 * sigma, abs=300 * sigma / math.sqrt(5)), seed


# ------------------------------------------------------------------ IAE, bands, start

def test_iae_stays_the_plain_integral_of_the_noisy_pv():
    t, _, noisy = first_order(10.0, 0.01, 3)
    keep = t >= 0
    e = np.abs(noisy[keep] - 1.0)
    want = float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(t[keep])))
    assert summary(t, noisy, 0.0, 1.0)["iae"] == want == iae(t, noisy, 1.0)


def test_a_given_noise_sets_the_bands():
    t, _, noisy = first_order(10.0, 0.02, 1)
    fig = summary(t, noisy, 0.0, 2.0, noise=0.02)
    assert fig["noise_sd"] == 0.02
    assert fig["band_2"] == pytest.approx(0.06) and fig["band_10"] == pytest.approx(0.2)
    assert band_width(0.02, 0.0, 2.0, 0.001) == pytest.approx(0.04)
    with pytest.raises(ValueError):
        summary(t, noisy, 0.0, 1.0, noise=-1.0)


def test_start_is_rest_under_noise_and_moving_on_a_drift():
    """A rest pre-roll reads ``rest`` whatever the noise; a pre-roll still drifting by
    1 % of the change (5 x the rule's floor, well beyond the noise) reads ``moving``."""
    pre = 20
    t = np.arange(-pre, 100, dtype=float)
    for seed in SEEDS:
        noise = 0.003 * np.random.default_rng(seed).standard_normal(t.size)
        assert start_state(t, 0.0 * t + noise, 0.0, 1.0) == "rest"
        drift = np.where(t < 0, 0.01 * (t + pre) / (pre - 1), 0.0)
        assert start_state(t, drift + 0.0002 * noise / 0.003, 0.0, 1.0) == "moving"
    assert start_state(t, 0.0 * t, 0.0, 1.0) == "rest"
    assert start_state(t, np.where(t < 0, 0.01 * (t + pre) / (pre - 1), 0.0), 0.0,
                       1.0) == "moving"
    # no pre-roll to tell: taken at rest
    assert start_state(t[pre:], t[pre:] * 0.0, 0.0, 1.0) == "rest"
