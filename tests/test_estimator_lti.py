"""The Kalman filter on a planning model (controller.estimator_lti) against independent
truth: the true plant simulated by plant_sim.linear (its own exact holds and dead-time
queue) with a step input load and noise, the plant's own state, and plans simulated on
the true plant with the load."""
import copy

import numpy as np
import pytest

from controller.classes import Lags, Underdamped, linear
from controller.estimator_lti import LoadFilter, plan_with_load
from controller.segments import plan_segments, state_after
from plant_sim.linear import LinearPlant

MODELS = {
    "third-order": Lags(1.0, (20.0, 10.0, 6.0), 2.05),        # dead time 20.5 periods
    "underdamped": Underdamped(1.5, 0.2, 0.3, 3.37),
    "ten lags": Lags(0.8, (5.0,) * 10, 1.3),
}


def _plant(pm, mv0=0.5):
    lin = linear(pm)
    return LinearPlant(lin.A, lin.B, lin.C, lin.D, dead_time=lin.dead, mv_min=-10.0,
                       mv_max=10.0, mv0=mv0, pv_offset=0.2)


def _undelayed(plant):
    """The plant's state one dead time on: what the inputs already applied make it."""
    p = copy.deepcopy(plant)
    p.step(p.dead_time, 0.0)
    return p.state


def _run(pm, load, noise, spacing, n, seed=1, t_load=30.0):
    """Filter and plant side by side: an MV wandering about 0.5, the load from
    ``t_load``; returns the filter, the plant and the PV errors (filtered - true)."""
    plant = _plant(pm)
    lin = linear(pm, plant.pv, plant.mv)
    f = LoadFilter(lin, plant.mv, noise_sd=max(noise, 1e-6), t0=0.0)
    rng = np.random.default_rng(seed)
    t, errs = 0.0, []
    for i in range(n):
        h = spacing(rng)
        u = 0.5 + 0.2 * np.sin(t / 17.0) + (0.1 if (t // 40) % 2 else 0.0)
        if t >= t_load and plant.load != load:
            plant.set_load(load)
        pv = plant.step(h, u)
        t += h
        f.update(t, pv + noise * rng.standard_normal(), u)
        errs.append(f.pv_hat - pv)
    return f, plant, np.array(errs)


def _irregular(rng):
    # A few lengths drawn at random: irregular, yet the simulator's holds are cached.
    return float(rng.choice([0.05, 0.09, 0.13, 0.21]))


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("spacing", [lambda rng: 0.1, _irregular], ids=["regular", "irregular"])
def test_noise_free_the_undelayed_state_and_the_load_are_the_plants(name, spacing):
    pm = MODELS[name]
    f, plant, errs = _run(pm, -0.05, 0.0, spacing, 4000)
    assert f.d_hat == pytest.approx(-0.05, abs=1e-5)
    # In effective-input coordinates the plant's state is driven by u + load.
    np.testing.assert_allclose(f.state, _undelayed(plant), atol=1e-5)
    assert abs(errs[-1]) < 1e-6


@pytest.mark.parametrize("name", sorted(MODELS))
def test_without_a_load_the_state_is_exact_from_the_start(name):
    f, plant, errs = _run(MODELS[name], 0.0, 0.0, _irregular, 500)
    np.testing.assert_allclose(f.state, _undelayed(plant), atol=1e-9)
    assert np.max(np.abs(errs)) < 1e-9 and abs(f.d_hat) < 1e-9


@pytest.mark.parametrize("name", ["third-order", "ten lags"])
def test_with_noise_the_load_is_found_and_the_pv_estimate_is_far_below_the_noise(name):
    noise, load = 0.01, -0.05
    f, plant, errs = _run(MODELS[name], load, noise, _irregular, 6000)
    gain = linear(MODELS[name]).gain
    late = errs[-2000:]
    assert np.sqrt(np.mean(late ** 2)) < 0.3 * noise
    # d_hat within a few of its own SDs of the load, which in PV units is below the
    # noise of one sample (the default tuning follows a load fast: it averages little).
    assert abs(f.d_hat - load) < 4.0 * f.d_sd
    assert abs(gain) * f.d_sd < noise


def test_bad_arguments_are_refused():
    lin = linear(MODELS["third-order"])
    with pytest.raises(ValueError):
        LoadFilter(lin, 0.5, noise_sd=0.0)
    f = LoadFilter(lin, 0.5, noise_sd=1e-3, t0=0.0)
    with pytest.raises(ValueError):
        f.update(0.0, 0.5, 0.5)
    with pytest.raises(ValueError):
        f.update(1.0, float("nan"), 0.5)
    assert plan_with_load(f, 0.6, 0.0, 1.0).status == "invalid"


def _simulate(plant, segments, t_end, h=0.01):
    """The true plant (a copy) under ``segments`` (``[(t, mv)]`` from now): ``(t, pv)``."""
    p = copy.deepcopy(plant)
    ts, ys, t = [0.0], [p.pv], 0.0
    while t < t_end:
        u = [mv for s, mv in segments if s <= t + 1e-12][-1]
        nxt = min([s for s, _ in segments if s > t + 1e-12] + [t + h])
        ys.append(p.step(nxt - t, u))
        t = nxt
        ts.append(t)
    return np.array(ts), np.array(ys)


def test_a_plan_with_the_load_puts_the_loaded_plant_at_rest_at_r_at_t5():
    """A load, then an MV step: the process moves under the load when the change to
    0.65 is asked for.  The plan from the filter, simulated on the true plant with the
    load, is at rest at r at t5; the plan from the open-loop track misses."""
    pm = MODELS["third-order"]
    plant = _plant(pm)
    c_ref, m_ref = plant.pv, plant.mv
    lin = linear(pm, c_ref, m_ref)
    f = LoadFilter(lin, m_ref, noise_sd=1e-6, t0=0.0)
    t, dt, schedule = 0.0, 0.1, []
    plant.set_load(-0.06)
    while t < 130.0 - 1e-9:
        u = 0.5 if t < 100.0 else 0.6
        if not schedule or schedule[-1][1] != u:
            schedule.append((t, u))
        pv = plant.step(dt, u)
        t += dt
        f.update(t, pv, u)
    r, change = 0.65 + 0.2, 0.15             # the plant's PV offset is 0.2
    res = plan_with_load(f, r, 1.0, 0.0)
    assert res.ok and len(res.segments) >= 3
    assert all(0.0 <= u <= 1.0 for _, u in res.segments)
    assert res.mf == pytest.approx(0.65 + 0.06, abs=1e-4)     # gain 1: u + load = 0.65
    ts, ys = _simulate(plant, res.segments, res.t5 + 20.0)
    after = ts >= res.t5
    assert np.max(np.abs(ys[after] - r)) < 1e-3 * change
    # The open-loop track (the MV since the rest point, no load) misses by a lot.
    old = plan_segments(lin, *state_after(lin, m_ref, schedule, t), r, 1.0, 0.0)
    ts, ys = _simulate(plant, old.segments, old.t5 + 20.0)
    assert abs(ys[np.flatnonzero(ts >= old.t5)[0]] - r) > 0.2 * change
