"""The disturbance estimator against independent truth: the repository's exactly simulated
plants (plant_sim.linear's matrix exponentials, the water tank's energy balances), with
the load added to the MV here and seeded noise from plant_sim.noise.Disturbed.

Truth for the undelayed state is a twin of the plant without its dead time driven by the
same input (its state is the undelayed cascade the controller plans from)."""
import copy
import math

import numpy as np
import pytest

from controller.estimator import DisturbanceEstimator, default_disturbance_tc, plan_with_disturbance
from controller.models import SOPDT, free_response
from controller.switching import INFEASIBLE, INVALID
from plant_sim.linear import LinearPlant
from plant_sim.noise import Disturbed
from plant_sim.water_tank import WaterTank

WIDE = dict(mv_min=-50.0, mv_max=50.0)      # the plant never clips MV + load
K, k = 1.0, 0.0                              # the controller's MV limits

MODELS = [
    SOPDT(1.0, 20.0, 0.5, 0.1),              # Eq 8: dead time 2 s
    SOPDT(-2.0, 1.0, 0.5, 0.1237),           # reverse acting, fractional dead time
    SOPDT(1.5, 3.0, 1.0, 0.37),              # repeated pole
    SOPDT(0.8, 2.0, 0.3, 0.21, 0.4),         # numerator
    SOPDT(1.2, 2.0, 0.0, 0.3),               # first order plus dead time
    SOPDT(1.0, 1.0, 2.0, 0.2),               # b > 1: the lags swapped
]


def tank_model() -> SOPDT:
    """The water tank's SOPDT model (Eq 25): its reference_model, else its linearization."""
    plant = WaterTank()
    if plant.reference_model:
        return SOPDT.from_dict(plant.reference_model)
    Kp, T1, T2, dead = plant.linearization()
    return SOPDT(Kp, T1, T2 / T1, dead / T1)


def plant_pair(model: SOPDT, mv0: float):
    """The plant (the model's parameters as given) and its undelayed twin, both at rest at
    mv0.  The twin is built from the normalized model (b <= 1), the cascade the estimator
    reports: for b > 1 the plant's lags come in the other order, which changes its
    states but not its output."""
    plant = LinearPlant.sopdt(**model.to_dict(), mv0=mv0, **WIDE)
    p = model.normalized().to_dict()
    p["d"] = 0.0
    return plant, LinearPlant.sopdt(**p, mv0=mv0, **WIDE)


def true_state(model: SOPDT, twin: LinearPlant, mv_last: float) -> tuple[float, float]:
    """(x1, x2) of the twin; with b = 0 the fast lag is the input itself."""
    x = twin.state
    if model.b == 0:
        return mv_last, float(x[0])
    return float(x[0]), float(x[1])


def random_inputs(rng, n, h_lo, h_hi, lo=0.1, hi=0.9):
    """Irregular sample spacings and a piecewise-constant MV that changes at random."""
    hs = rng.uniform(h_lo, h_hi, n)
    mv = np.where(rng.random(n) < 0.2, rng.uniform(lo, hi, n), np.nan)
    mv[0] = 0.7
    for i in range(1, n):
        if np.isnan(mv[i]):
            mv[i] = mv[i - 1]
    return hs, mv


# ------------------------------------------------------------------ noise-free, exact model
@pytest.mark.parametrize("model", MODELS, ids=str)
def test_exact_model_tracks_the_true_state(model, rng):
    """Noise-free, no load: the estimate is the true undelayed state to 1e-9 and the
    innovation ~0 at every sample, across irregular spacings (some shorter, some longer
    than the dead time, which is no multiple of any of them)."""
    m = model.normalized()
    plant, twin = plant_pair(model, 0.5)
    est = DisturbanceEstimator(model, plant.pv, 0.5, noise_sd=1e-3, t0=0.0)
    hs, mvs = random_inputs(rng, 600, 0.02 * m.T, 0.6 * m.T)
    t, worst = 0.0, 0.0
    for h, mv in zip(hs, mvs):
        pv = plant.step(h, mv)
        twin.step(h, mv)
        t += h
        est.update(t, pv, mv)
        x1, x2 = true_state(model, twin, mv)
        s = est.state
        worst = max(worst, abs(s.x1 - x1), abs(s.x2 - x2), abs(est.disturbance),
                    abs(est.innovation), abs(est.pv_hat - plant.pv))
    assert worst < 1e-9


def test_no_dead_time_and_first_update_without_t0():
    """Without t0 the first update only corrects (its MV is not used: no interval has
    passed); with no dead time the state is the plant's own."""
    model = SOPDT(1.0, 5.0, 0.4, 0.0)
    plant = LinearPlant.sopdt(1.0, 5.0, 0.4, 0.0, mv0=0.3, **WIDE)
    est = DisturbanceEstimator(model, plant.pv, 0.3, noise_sd=1e-3)
    offset = 10.0                            # the estimator's clock is the plant's + 10 s
    est.update(offset, plant.pv, 0.9)
    for i in range(200):
        mv = 0.2 + 0.6 * (i // 40 % 2)
        h = 0.1 + 0.05 * (i % 3)
        pv = plant.step(h, mv)
        est.update(plant.t + offset, pv, mv)
        assert (est.state.x1, est.state.x2) == pytest.approx(tuple(plant.state), abs=1e-10)


def test_from_record_then_on():
    """An estimator built from a record at rest continues exactly on the moving plant."""
    model = MODELS[0]
    plant, twin = plant_pair(model, 0.4)
    t = np.arange(50) * 0.3 + 7.0
    pv = np.full(t.size, plant.pv)
    est = DisturbanceEstimator.from_record(model, t, pv, np.full(t.size, 0.4), noise_sd=1e-3)
    assert est.t == t[-1]
    tt = t[-1]
    for i in range(300):
        mv = 0.9 if i < 100 else 0.25
        h = 0.1 + 0.07 * (i % 5)
        tt += h
        est.update(tt, plant.step(h, mv), mv)
        twin.step(h, mv)
    assert (est.state.x1, est.state.x2) == pytest.approx(tuple(twin.state), abs=1e-9)


@pytest.mark.parametrize("model", MODELS[:4], ids=str)
def test_predicted_pv_is_the_plants_future(model, rng):
    """predicted_pv(t_ahead, mv) is what a copy of the plant, under its load, shows
    t_ahead s later with mv held, inside and beyond the dead time."""
    m = model.normalized()
    load = -0.08
    plant, _ = plant_pair(model, 0.5)
    est = DisturbanceEstimator(model, plant.pv, 0.5, noise_sd=1e-3, t0=0.0,
                               disturbance_tc=0.3 * m.T)
    t = 0.0
    for _ in range(3000):                    # d_hat converges on the load
        t += 0.02 * m.T
        est.update(t, plant.step(0.02 * m.T, 0.5 + load), 0.5)
    hs, mvs = random_inputs(rng, 100, 0.01 * m.T, 0.1 * m.T)
    for h, mv in zip(hs, mvs):
        t += h
        est.update(t, plant.step(h, mv + load), mv)
    for ahead in (0.0, 0.3 * m.dead_time, m.dead_time, m.dead_time + 0.5 * m.T, 4 * m.T):
        future = copy.deepcopy(plant)
        want = future.step(ahead, 0.15 + load) if ahead else future.pv
        assert est.predicted_pv(ahead, 0.15) == pytest.approx(want, abs=1e-8)


def test_predicted_pv_beyond_the_dead_time_follows_the_state():
    """Beyond the dead time the prediction is the model's free response from the
    undelayed state (controller.models) with mv + d_hat held, also while d_hat is still
    moving (just after a load, e not yet at rest)."""
    model = MODELS[1]
    m = model.normalized()
    plant, _ = plant_pair(model, 0.5)
    est = DisturbanceEstimator(model, plant.pv, 0.5, noise_sd=1e-3, t0=0.0)
    t = 0.0
    for i in range(60):
        t += 0.03
        est.update(t, plant.step(0.03, 0.6 + (0.1 if i > 30 else 0.0)), 0.6)
    assert abs(est.state.x1 - est.state.x2) > 1e-3 and abs(est.disturbance) > 1e-3
    for extra in (0.0, 0.2, 1.5):
        y = free_response(m, est.state, 0.2 + est.disturbance, extra)
        want = est.c_ref + m.Kp * (float(y) - est.m_ref)
        assert est.predicted_pv(m.dead_time + extra, 0.2) == pytest.approx(want, abs=1e-12)


# ------------------------------------------------------------------ loads
def run_tank(est, plant, n, load, t_load, mv=1.1, period=1.0):
    """Run the tank ``n`` periods from its time now with the load added to the heater from
    t_load s on; return arrays of (t, d_hat, pv_hat - true pv, innovation, innovation_sd)."""
    rows = []
    for _ in range(n):
        t0 = plant.t
        pv = plant.step(period, mv + (load if t0 >= t_load else 0.0))
        est.update(plant.t, pv, mv)
        rows.append((plant.t, est.disturbance, est.pv_hat - plant.pv, est.innovation,
                     est.innovation_sd))
    return np.array(rows).T


def test_step_load_is_followed_noise_free():
    """An unknown step load on the heater: d_hat converges to it (within 5 % after about
    4.5 T, the figure the module reports), and the estimator's rest point and steady MV
    become the plant's own (offset free)."""
    model = tank_model()
    plant = WaterTank(mv0=1.1)
    est = DisturbanceEstimator(model, plant.pv, 1.1, noise_sd=0.0632, t0=0.0)
    load = -0.1
    t, d, err, innov, _ = run_tank(est, plant, 1800, load, 300.0)
    late = t >= 300.0 + 4.6 * model.T
    assert np.all(np.abs(d[late] - load) < 0.05 * abs(load))
    assert abs(d[-1] - load) < 0.003 * abs(load)
    pv_load = abs(model.Kp * load)             # the load seen in the PV at rest
    assert abs(innov[-1]) < 2e-3 * pv_load and abs(err[-1]) < 2e-3 * pv_load
    # The plant's own steady state with the heater at mv + load.
    assert est.rest_pv() == pytest.approx(plant.steady_pv(1.1 + load), abs=0.01)
    r = plant.pv - 1.0
    assert est.steady_mv(r) == pytest.approx(plant.steady_mv(r) - load, abs=1e-3)


def test_step_load_with_noise(rng):
    """At 2 % noise: d_hat settles on the load, the innovations are unbiased and as wide
    as the filter predicts, and the PV estimate is far quieter than the samples."""
    model = tank_model()
    noise_sd = 0.0632
    plant = Disturbed(WaterTank(mv0=1.1), noise_sd=noise_sd, seed=int(rng.integers(2**31)))
    est = DisturbanceEstimator(model, plant.pv, 1.1, noise_sd=noise_sd, t0=0.0)
    load = -0.1
    t, d, err, innov, innov_sd = run_tank(est, plant, 4000, load, 300.0)
    late = t >= 300.0 + 8 * model.T
    assert abs(np.mean(d[late]) - load) < 0.03 * abs(load)
    n = late.sum()
    assert abs(np.mean(innov[late])) < 4 * noise_sd / math.sqrt(n)
    assert np.std(innov[late]) == pytest.approx(np.mean(innov_sd[late]), rel=0.08)
    assert np.std(err[late]) < 0.2 * noise_sd
    assert abs(np.mean(err[late])) < 0.05 * noise_sd


def test_tracking_speed_does_not_depend_on_the_sample_period():
    """disturbance_tc sets the tracking speed whatever the sample period (the
    random walk's intensity scales with the mean spacing)."""
    model = tank_model()
    t63 = []
    for period in (2.0, 0.5):
        plant = WaterTank(mv0=1.1)
        est = DisturbanceEstimator(model, plant.pv, 1.1, noise_sd=0.0632, t0=0.0)
        t, d, *_ = run_tank(est, plant, int(1500 / period), -0.1, 100.0, period=period)
        t63.append(t[np.argmax(d / -0.1 >= 0.632)] - 100.0)
    assert t63[0] == pytest.approx(t63[1], rel=0.05)


def test_default_disturbance_tc_is_the_major_time_constant():
    m = SOPDT(1.0, 1.0, 2.0, 0.2)
    assert default_disturbance_tc(m) == pytest.approx(2.0)
    est = DisturbanceEstimator(m, 0.0, 0.0, noise_sd=0.1)
    assert est.disturbance_tc == pytest.approx(2.0)


# ------------------------------------------------------------------ plans from the estimate
def apply_plan(plant, plan, load=0.0):
    """Follow the plan on the plant (exact steps at the switching times); return the PV at
    t5 and at several later times with mf held."""
    plant.step(plan.t2, plan.first_bound + load)
    plant.step(plan.t4 - plan.t2, plan.second_bound + load)
    pv5 = plant.step(plan.t5 - plan.t4, plan.mf + load)
    later = [plant.step(dt, plan.mf + load) for dt in (0.05 * plan.t5, 0.5 * plan.t5, 3 * plan.t5)]
    return pv5, later


@pytest.mark.parametrize("model", MODELS, ids=str)
def test_plan_mid_transient_reaches_rest_at_t5(model, rng):
    """A plant moving after a previous change (inputs still inside the dead time), the
    estimate noise-free: plan_with_disturbance's sequence puts the true PV at rest at r at
    t5."""
    m = model.normalized()
    for _ in range(3):
        plant, _ = plant_pair(model, 0.5)
        est = DisturbanceEstimator(model, plant.pv, 0.5, noise_sd=1e-3, t0=0.0)
        t = 0.0
        for _ in range(int(rng.integers(5, 40))):
            h = float(rng.uniform(0.01, 0.05)) * m.T
            t += h
            est.update(t, plant.step(h, 0.95), 0.95)
        r = plant.steady_pv(float(rng.uniform(0.2, 0.8)))
        plan = plan_with_disturbance(est, r, K, k)
        assert plan.ok, plan.reason
        assert {plan.first_bound, plan.second_bound} <= {K, k, plan.mf}
        pv5, later = apply_plan(plant, plan)
        scale = abs(m.Kp) * (K - k)
        assert pv5 == pytest.approx(r, abs=1e-7 * scale)
        assert later == pytest.approx([r] * 3, abs=1e-7 * scale)


@pytest.mark.parametrize("model", MODELS[:3], ids=str)
def test_plan_under_a_load_reaches_rest_at_t5(model, rng):
    """Under an unknown input load, once d_hat has converged (noise-free), the plan in real
    MV units brings the true plant, load and all, to rest at r at t5."""
    m = model.normalized()
    load = 0.12
    plant, _ = plant_pair(model, 0.5)
    est = DisturbanceEstimator(model, plant.pv, 0.5, noise_sd=1e-3, t0=0.0,
                               disturbance_tc=0.3 * m.T)
    t, h = 0.0, 0.02 * m.T
    for _ in range(4000):
        t += h
        est.update(t, plant.step(h, 0.5 + load), 0.5)
    assert est.disturbance == pytest.approx(load, rel=1e-8)
    r = plant.steady_pv(0.7 + load)            # the MV that holds r is 0.7 with the load on
    plan = plan_with_disturbance(est, r, K, k)
    assert plan.ok, plan.reason
    assert plan.mf == pytest.approx(0.7, abs=1e-8)
    assert {plan.first_bound, plan.second_bound} == {K, k}     # real MV units, not K + d
    pv5, later = apply_plan(plant, plan, load)
    scale = abs(m.Kp) * (K - k)
    assert pv5 == pytest.approx(r, abs=1e-7 * scale)
    assert later == pytest.approx([r] * 3, abs=1e-7 * scale)


def test_plan_refused_when_the_load_leaves_no_room():
    """A set point reachable without the load but not against it is refused, the reason
    in real MV units."""
    model = MODELS[0]
    plant, _ = plant_pair(model, 0.5)
    est = DisturbanceEstimator(model, plant.pv, 0.5, noise_sd=1e-3, t0=0.0, disturbance_tc=5.0)
    t = 0.0
    for _ in range(3000):
        t += 0.4
        est.update(t, plant.step(0.4, 0.5 - 0.3), 0.5)
    r = plant.steady_pv(0.8)                   # needs MV 0.8 + 0.3 = 1.1 > K with the load
    plan = plan_with_disturbance(est, r, K, k)
    assert plan.status == INFEASIBLE
    assert plan.mf == pytest.approx(1.1, abs=1e-6) and "1.1" in plan.reason
    assert plan_with_disturbance(est, r, 0.0, 1.0).status == INVALID


# ------------------------------------------------------------------ rebase
def test_rebase_keeps_the_filter_sensible():
    """A refit with gain, lags and dead time all different, adopted at rest: the estimate
    stays finite, the rest PV does not jump, and after a later MV step the estimator is
    still offset free on the true plant (d_hat absorbs the gain error)."""
    true = MODELS[0]
    plant, _ = plant_pair(true, 0.5)
    est = DisturbanceEstimator(true, plant.pv, 0.5, noise_sd=0.01, t0=0.0)
    t = 0.0
    for _ in range(600):
        t += 0.5
        est.update(t, plant.step(0.5, 0.5), 0.5)
    before = est.rest_pv()
    refit = SOPDT(1.25, 26.0, 0.35, 0.14)
    est.rebase(refit)
    assert est.model == refit and est.rest_pv() == pytest.approx(before, abs=1e-12)
    assert all(math.isfinite(v) for v in est.snapshot().values() if v is not None)
    for _ in range(2000):
        t += 0.5
        est.update(t, plant.step(0.5, 0.75), 0.75)
        assert math.isfinite(est.disturbance) and abs(est.innovation) < 0.5
    assert est.rest_pv() == pytest.approx(plant.steady_pv(0.75), abs=1e-3)
    assert est.pv_hat == pytest.approx(plant.pv, abs=1e-3)
    assert est.innovation_sd == pytest.approx(0.01, rel=0.5)


def test_rebase_with_a_rest_point_and_a_bad_model():
    model = MODELS[0]
    est = DisturbanceEstimator(model, 2.0, 0.5, noise_sd=0.01, t0=0.0)
    est.update(1.0, 2.0, 0.5)
    est.rebase(SOPDT(2.0, 20.0, 0.5, 0.1), c_ref=3.0, m_ref=1.2)
    # The PV rests where it did, 2, under the MV held: 3 + 2 (0.5 + d - 1.2) = 2, d = 0.2.
    assert est.rest_pv() == pytest.approx(2.0) and est.disturbance == pytest.approx(0.2)
    assert (est.state.x1, est.state.x2) == pytest.approx((0.7, 0.7))     # at rest, u + d
    with pytest.raises(ValueError):
        est.rebase(SOPDT(0.0, 20.0, 0.5, 0.1))
    assert est.model.Kp == 2.0 and est.c_ref == 3.0


# ------------------------------------------------------------------ arguments and output
def test_bad_arguments_are_refused():
    model = MODELS[0]
    for kw in (dict(noise_sd=0.0), dict(noise_sd=math.nan), dict(noise_sd=0.1, disturbance_tc=0.0),
               dict(noise_sd=0.1, t0=math.inf)):
        with pytest.raises(ValueError):
            DisturbanceEstimator(model, 0.0, 0.0, **kw)
    with pytest.raises(ValueError):
        DisturbanceEstimator(SOPDT(1.0, -1.0), 0.0, 0.0, noise_sd=0.1)
    est = DisturbanceEstimator(model, 0.0, 0.0, noise_sd=0.1, t0=0.0)
    est.update(1.0, 0.0, 0.0)
    for args in ((1.0, 0.0, 0.0), (0.5, 0.0, 0.0), (2.0, math.nan, 0.0), (2.0, 0.0, math.inf)):
        with pytest.raises(ValueError):
            est.update(*args)
    with pytest.raises(ValueError):
        est.predicted_pv(-1.0)


def test_snapshot_is_plain_floats():
    est = DisturbanceEstimator(MODELS[1], 1.0, 0.5, noise_sd=0.1)
    snap = est.snapshot()
    assert snap["t"] is None and snap["innovation"] == 0.0
    est.update(3.0, 1.2, 0.5)
    snap = est.snapshot()
    assert set(snap) >= {"x1", "x2", "d", "innovation", "innovation_sd", "pv_hat"}
    assert all(type(v) is float for v in snap.values())
    # The innovation is the sample minus the model at rest; its SD the prior's plus R.
    assert snap["innovation"] == pytest.approx(0.2)
    assert snap["innovation_sd"] == pytest.approx(math.sqrt(2) * 0.1)
