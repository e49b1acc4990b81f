"""Linear plants, disturbance wrapper and catalogue, checked against independent truth:
closed-form step responses, an ODE integrator, the controller's closed-form SOPDT
response and the settling time in method.md section 5."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.special import gammainc

from controller.models import SOPDT, response
from plant_sim.base import Plant
from plant_sim.catalog import PLANTS, make_plant, plant_names, register
from plant_sim.linear import LinearPlant, lag_cascade, second_order, sopdt
from plant_sim.noise import Disturbed

R0, R = 0.5, 0.65


def run(plant: Plant, mvs, dts) -> np.ndarray:
    """PV at the end of each step (the plant's own time grid)."""
    return np.array([plant.step(h, m) for h, m in zip(dts, mvs)])


def step_test(name: str):
    """Catalogue plant from rest at R0, MV stepped to R at t = 0; (t, pv) incl. t = 0."""
    p = make_plant(name)
    sc = p.scenario
    n = round(sc.duration / sc.dt)
    pv = np.concatenate([[p.pv], run(p, [R] * n, [sc.dt] * n)])
    return sc.dt * np.arange(n + 1), pv


def delayed(f, theta):
    """Unit step response ``f`` delayed by ``theta`` s (zero before)."""
    return lambda t: np.where(t > theta, f(np.maximum(t - theta, 0.0)), 0.0)


def two_lags(T1, T2):
    return lambda t: 1 - (T1 * np.exp(-t / T1) - T2 * np.exp(-t / T2)) / (T1 - T2)


ANALYTIC = {
    "normalized": delayed(two_lags(1.0, 0.5), 0.1),
    "sopdt": delayed(two_lags(1.0, 0.5), 0.1),
    "second-order": delayed(two_lags(20.0, 10.0), 2.0),
    "triple-lag": lambda t: 1 - np.exp(-t) * (1 + t + t ** 2 / 2),
    "tenth-order": lambda t: gammainc(10, t / 10.0),
    # 200 s^2 + 20 s + 1: sigma = 0.05 1/s and omega_d = 0.05 rad/s, zeta = 1/sqrt(2).
    "underdamped": delayed(lambda t: 1 - np.exp(-0.05 * t) * (np.cos(0.05 * t)
                                                              + np.sin(0.05 * t)), 2.0),
}


# -- (1) step responses -------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(ANALYTIC))
def test_step_response_matches_closed_form(name):
    t, pv = step_test(name)
    assert np.max(np.abs(pv - (R0 + (R - R0) * ANALYTIC[name](t)))) < 1e-10


def test_third_order_matches_ode_integration():
    t, pv = step_test("third-order")
    # Independent integration of the undelayed lag chain, written as one polynomial ODE:
    # (20s+1)(10s+1)(6s+1) y = u with u = 1 (unit step), y(t) = y'(t) = y''(t) = 0 at 0.
    den = np.polymul(np.polymul([20.0, 1.0], [10.0, 1.0]), [6.0, 1.0])

    def f(_, z):
        return [z[1], z[2], (1.0 - den[3] * z[0] - den[2] * z[1] - den[1] * z[2]) / den[0]]

    tau = t[t > 2.0] - 2.0
    sol = solve_ivp(f, (0.0, tau[-1]), [0.0, 0.0, 0.0], t_eval=tau, rtol=1e-10,
                    atol=1e-13, method="DOP853")
    truth = np.full(t.size, R0)
    truth[t > 2.0] += (R - R0) * sol.y[0]
    assert np.max(np.abs(pv - truth)) < 1e-7


def test_step_responses_settle_well_inside_two_percent():
    for name in ANALYTIC.keys() | {"third-order"}:
        _, pv = step_test(name)
        assert abs(pv[-1] - R) < 0.002 * (R - R0), name


# -- (2) fractional dead time -------------------------------------------------------------

def test_fractional_dead_time_samples():
    dt, theta = 0.1, 0.37 * 0.1
    p = lag_cascade([2.0, 0.7], dead_time=theta, mv0=0.2)
    t = dt * np.arange(1, 101)
    pv = run(p, [0.9] * t.size, [dt] * t.size)
    truth = 0.2 + 0.7 * delayed(two_lags(2.0, 0.7), theta)(t)
    assert np.max(np.abs(pv - truth)) < 1e-12


def test_irregular_steps_and_mid_sample_changes_are_exact():
    # Random step lengths that are no multiple of anything, and a dead time that puts
    # every input change in the middle of some later step.
    rng = np.random.default_rng(7)
    theta, T1, T2 = 0.237, 1.3, 0.4
    p = lag_cascade([T1, T2], gain=1.0, dead_time=theta, mv0=0.3)
    dts = rng.uniform(0.013, 0.21, 150)
    mvs = rng.uniform(0.0, 1.0, 150)
    pv = run(p, mvs, dts)
    t_change = np.concatenate([[0.0], np.cumsum(dts)[:-1]])
    du = np.diff(mvs, prepend=0.3)
    t_end = np.cumsum(dts)
    s = delayed(two_lags(T1, T2), theta)
    truth = 0.3 + s(t_end[:, None] - t_change[None, :]) @ du
    assert np.max(np.abs(pv - truth)) < 1e-12
    assert math.isclose(p.t, t_end[-1], rel_tol=1e-14)


def test_delay_queue_stays_bounded():
    dt, theta = 0.01, 0.5
    p = sopdt(1.0, 1.0, 0.5, theta)
    for k in range(2000):
        p.step(dt, 0.5 + 0.4 * math.sin(0.1 * k))
        assert len(p._queue) <= theta / dt + 2


# -- (3) step splitting -------------------------------------------------------------------

@pytest.mark.parametrize("plant", [
    lambda: sopdt(1.0, 1.0, 0.5, 0.3),
    lambda: lag_cascade([10.0] * 10, dead_time=0.77),
    lambda: second_order(2.0, 0.3, gain=-1.5, dead_time=0.05),
])
def test_split_step_equals_whole_step(plant):
    a, b = plant(), plant()
    for p in (a, b):
        p.reset(0.2)
        p.step(0.05, 0.9)          # a change is in transit through the dead time
    a.step(0.11, 0.9)
    a.step(0.23, 0.9)
    b.step(0.34, 0.9)
    assert a.t == pytest.approx(b.t, abs=1e-15)
    np.testing.assert_allclose(a.state, b.state, rtol=0, atol=1e-13)
    assert a.pv == pytest.approx(b.pv, abs=1e-13)


# -- (4) saturation -----------------------------------------------------------------------

def test_saturation_clips_and_flags():
    p, ref = make_plant("second-order"), make_plant("second-order")
    p.step(1.0, 1.7)
    assert p.saturated and p.mv == 1.0
    ref.step(1.0, 1.0)
    assert not ref.saturated
    np.testing.assert_array_equal(p.state, ref.state)
    p.step(1.0, -0.3)
    ref.step(1.0, 0.0)
    assert p.saturated and p.mv == 0.0
    np.testing.assert_array_equal(p.state, ref.state)
    p.step(1.0, 0.4)
    assert not p.saturated


# -- (5) steady state ---------------------------------------------------------------------

@pytest.mark.parametrize("name", ["normalized", "third-order", "tenth-order",
                                  "underdamped"])
def test_steady_round_trip_and_rest(name):
    p = make_plant(name)
    for pv in (0.0, 0.3, 0.65, 1.0):
        assert p.steady_pv(p.steady_mv(pv)) == pytest.approx(pv, abs=1e-14)
    assert p.steady_mv(1.2) is None and p.steady_mv(-0.1) is None
    p.reset(0.42)
    assert p.pv == pytest.approx(0.42, abs=1e-14)     # Kp = 1, no offset
    for _ in range(50):
        assert p.step(p.scenario.dt * 7, 0.42) == pytest.approx(0.42, abs=1e-13)


def test_steady_with_offset_and_negative_gain():
    # c = 3 - 2 m at rest (Kp = -2, offset 3); MV limits [0, 1] reach c in [1, 3].
    p = sopdt(-2.0, 5.0, 0.3, 0.1, pv_offset=3.0, scenario=make_plant("sopdt").scenario)
    assert p.dc_gain == pytest.approx(-2.0, rel=1e-14)
    assert p.steady_pv(0.25) == pytest.approx(2.5, abs=1e-14)
    assert p.steady_mv(2.5) == pytest.approx(0.25, abs=1e-14)
    assert p.steady_mv(0.9) is None and p.steady_mv(3.1) is None
    assert p.steady_mv(1.0) == pytest.approx(1.0)
    p.reset(0.25)
    assert p.pv == pytest.approx(2.5, abs=1e-14)


# -- (6) disturbances ---------------------------------------------------------------------

def noisy_run(seed, n=200, **kw):
    d = Disturbed(make_plant("normalized"), seed=seed, **kw)
    return run(d, [0.5] * n, [0.005] * n)


def test_disturbed_is_deterministic_per_seed():
    kw = dict(noise_sd=0.01, loads=["walk:0.02"])
    np.testing.assert_array_equal(noisy_run(3, **kw), noisy_run(3, **kw))
    assert np.max(np.abs(noisy_run(3, **kw) - noisy_run(4, **kw))) > 1e-3
    d = Disturbed(make_plant("normalized"), seed=3, **kw)
    first = run(d, [0.5] * 50, [0.005] * 50)
    d.reset(0.5)
    np.testing.assert_array_equal(run(d, [0.5] * 50, [0.005] * 50), first)


def test_noise_sd_and_noise_free_pv():
    d = Disturbed(make_plant("normalized"), noise_sd=0.02, seed=11)
    n = 20000
    noise = np.empty(n)
    for k in range(n):
        noise[k] = d.step(0.005, 0.5) - d.pv
    assert d.pv == pytest.approx(0.5, abs=1e-13)
    assert np.std(noise) == pytest.approx(0.02, rel=0.1)
    assert abs(np.mean(noise)) < 4 * 0.02 / math.sqrt(n)


def test_load_step_enters_at_its_time_through_the_dynamics():
    # An input load of -0.05 from t = 3 s (transient 0 at t = 0, offset 3 s): at rest
    # otherwise, so the PV is the plant's own response to an MV step of -0.05 at 3 s.
    d = Disturbed(make_plant("second-order"), loads=["step:0:3.0:-0.05"], seed=0)
    d.change_at(0, 0.0)
    pv = run(d, [0.5] * 600, [0.1] * 600)
    ref = make_plant("second-order")
    ref_pv = run(ref, [0.5] * 30 + [0.45] * 570, [0.1] * 600)
    np.testing.assert_allclose(pv, ref_pv, rtol=0, atol=1e-12)
    assert d.load == -0.05 and d.plant.load == -0.05
    # The steady relations of the wrapper are those a run from reset starts under.
    assert d.steady_mv(0.5) == pytest.approx(0.5) and d.plant.steady_mv(0.5) == \
        pytest.approx(0.55)


def test_load_walk_statistics():
    # The walk's increments over dt s have sd SD * sqrt(dt), whatever the sample period.
    for dt in (0.005, 0.02):
        d = Disturbed(make_plant("normalized"), loads=["walk:0.1"], seed=5)
        loads = []
        for _ in range(5000):
            d.step(dt, 0.5)
            loads.append(d.load)
        assert np.std(np.diff(loads)) == pytest.approx(0.1 * math.sqrt(dt), rel=0.05)


def test_disturbed_delegates_the_interface():
    inner = make_plant("third-order")
    d = Disturbed(inner, seed=1)
    assert isinstance(d, Plant)
    assert (d.name, d.pv_name, d.mv_name, d.mv_min, d.mv_max) == ("third-order", "c", "m",
                                                                  0.0, 1.0)
    assert d.scenario == inner.scenario
    d.step(0.5, 3.0)
    assert d.saturated and d.t == inner.t == 0.5
    np.testing.assert_array_equal(d.state, inner.state)
    assert d.dead_time == 2.0                      # plant-specific attribute forwarded
    assert d.describe()["name"] == "third-order"


# -- (7) two independent SOPDT implementations --------------------------------------------

@pytest.mark.parametrize("Kp,T,b,d,a", [
    (1.0, 1.0, 0.5, 0.1, 0.0),
    (-2.0, 3.0, 1.0, 0.437, 0.0),
    (1.5, 2.0, 0.2, 0.0, 0.3),
    (0.8, 1.0, 0.0, 0.2337, 0.4),
    (1.0, 0.6, 2.5, 0.51, -0.2),                   # b > 1: the model swaps the lags
])
def test_sopdt_plant_matches_controller_model(Kp, T, b, d, a):
    model = SOPDT(Kp, T, b, d, a)
    dt, n = 0.01, 800
    m0, mf = 0.4, 0.55
    m = np.full(n + 1, mf)
    m[:int(0.7 * T / dt)] = 1.0
    m[int(0.7 * T / dt):int(0.9 * T / dt)] = 0.0
    c0 = 0.3
    p = sopdt(Kp, T, b, d, a, pv_offset=c0 - Kp * m0, mv0=m0)
    pv = np.concatenate([[p.pv], run(p, m[:n], [dt] * n)])
    truth = response(model, dt * np.arange(n + 1), m, m0=m0, c0=c0)
    assert np.max(np.abs(pv - truth)) < 1e-9


# -- (8) the tenth-order settling time (method.md section 5) ------------------------------

def test_tenth_order_simple_step_settling_time():
    t, c = step_test("tenth-order")
    band = 0.1 * abs(R - R0)
    k = np.flatnonzero(np.abs(c - R) > band)[-1]     # last sample outside the band
    # Interpolate the crossing of the band edge between samples k and k + 1.
    edge = R - math.copysign(band, R - R0)
    t_exit = t[k] + (edge - c[k]) / (c[k + 1] - c[k]) * (t[k + 1] - t[k])
    assert t_exit == pytest.approx(142.06, abs=0.5)


# -- catalogue ----------------------------------------------------------------------------

def test_catalogue_names_and_conventions():
    names = ["normalized", "second-order", "third-order", "triple-lag", "tenth-order",
             "underdamped", "sopdt"]
    assert set(names) <= set(plant_names())
    for name in names:
        p = make_plant(name)
        assert p.name == name
        labels = (p.mv_min, p.mv_max, p.pv_name, p.mv_name, p.pv_units)
        assert labels == (0, 1, "c", "m", "")
        assert p.dc_gain == pytest.approx(1.0, rel=1e-13)
        assert (p.scenario.r0, p.scenario.r) == (R0, R)
        assert p.pv == pytest.approx(R0, abs=1e-14) and p.mv == pytest.approx(R0)
        steps = p.scenario.duration / p.scenario.dt
        assert 1000 <= steps <= 5000 and abs(steps - round(steps)) < 1e-9


def test_sopdt_default_is_normalized_and_overrides():
    a, b = make_plant("sopdt"), make_plant("normalized")
    assert a.scenario == b.scenario
    for attr in ("A", "B", "C"):
        np.testing.assert_array_equal(getattr(a, attr), getattr(b, attr))
    assert (a.D, a.dead_time) == (b.D, b.dead_time)
    p = make_plant("sopdt", Kp=2.0, T=20.0, b=0.5, d=0.1, r0=0.2, dt=0.25)
    assert p.dc_gain == pytest.approx(2.0) and p.dead_time == pytest.approx(2.0)
    assert p.scenario.r0 == 0.2 and p.scenario.dt == 0.25
    assert p.pv == pytest.approx(0.2)
    with pytest.raises(TypeError):
        make_plant("second-order", Kp=2.0)
    with pytest.raises(KeyError):
        make_plant("no-such-plant")


def test_register_extends_the_catalogue():
    register("test-lag", lambda **kw: lag_cascade([3.0], name="test-lag", **kw))
    try:
        assert "test-lag" in plant_names()
        assert make_plant("test-lag").name == "test-lag"
        with pytest.raises(ValueError):
            register("test-lag", lambda **kw: None)
    finally:
        PLANTS.pop("test-lag")


def test_bidiagonal_cascade_is_well_conditioned():
    # A companion form of (10s+1)^10 has cond ~ 1e20; the cascade's A is near-normal.
    p = make_plant("tenth-order")
    assert np.linalg.cond(p.A) < 1e4
    assert isinstance(p, LinearPlant)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_plain_float_stepping_agrees_with_the_numpy_propagation(n):
    """Up to 4 states the state is propagated in unrolled float arithmetic; it must
    follow the numpy matrix product (the path of larger plants) to rounding, without
    drift, through dead time, irregular steps and saturation."""
    rng = np.random.default_rng(10 + n)
    taus = rng.uniform(0.5, 5.0, n)
    ref = LinearPlant.lag_cascade(list(taus), 1.7, 0.35)
    fast = LinearPlant.lag_cascade(list(taus), 1.7, 0.35)
    assert fast._unrolled is not None
    ref._unrolled = None                        # force the numpy path on the reference
    ref.reset(0.5)
    ref._x = np.asarray(ref._x, dtype=float)
    fast.reset(0.5)
    worst = 0.0
    for i in range(5000):
        dt = (0.01, 0.05, 0.013)[i % 3]
        mv = float(rng.uniform(-0.2, 1.2))      # sometimes beyond the limits
        a, b = ref.step(dt, mv), fast.step(dt, mv)
        worst = max(worst, abs(a - b), float(np.max(np.abs(ref.state - fast.state))))
    assert worst < 1e-12, worst
    assert fast.t == ref.t
