"""The numerical minimum-time planner (controller.mintime) against independent truth: the
closed-form switching times (controller.switching, controller.plan), exact simulation of
the returned sequence on plant_sim.linear.LinearPlant, and Pontryagin's switching
function for the third-order plan."""
import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import least_squares

from controller.metrics import settling_time
from controller.mintime import LinearModel, minimum_time
from controller.models import SOPDT, ModelState, propagate, step_response
from controller.plan import plan_from_state
from controller.switching import switching_times
from plant_sim.linear import LinearPlant
from plant_sim.water_tank import WaterTank

TANK = SOPDT(12.09, 151.8, 0.5336, 0.1627)
TANK_M0 = WaterTank().steady_mv(73.299)

# (model, r0, r, K, k, m0, dt)
SOPDT_CASES = {
    "eq8": (SOPDT(1.0, 20.0, 0.5, 0.1), 0.5, 0.65, 1.0, 0.0, 0.5, 0.5),
    "eq8-down": (SOPDT(1.0, 20.0, 0.5, 0.1), 0.65, 0.5, 1.0, 0.0, 0.65, 0.5),
    "b-near-1": (SOPDT(2.0, 10.0, 0.999, 0.3), 0.8, 1.5, 1.0, 0.0, 0.4, 0.25),
    "negative-gain": (SOPDT(-2.0, 1.0, 0.5, 0.1), -1.0, -1.3, 1.0, 0.0, 0.5, 0.02),
    "water-tank": (TANK, 73.299, 70.139, 2.0, 0.0, TANK_M0, 2.0),
}


def _plan(model, r0, r, K, k, m0, dt, **kw):
    lm = LinearModel.from_sopdt(model, c0=r0, m0=m0)
    return minimum_time(lm, lm.rest_per_mv * m0, m0, r, K, k, dt, **kw)


def _simulate(plant: LinearPlant, switches, t_end: float, h: float):
    """PV of ``plant`` (reset at rest beforehand) under ``switches`` on a grid of ``h`` s
    plus every switch instant; exact (the plant propagates with the matrix exponential)."""
    times = np.union1d(np.arange(0.0, t_end, h), [s for s, _ in switches if s < t_end])
    starts = np.array([s for s, _ in switches])
    pv = [plant.pv]
    for t0, t1 in zip(times[:-1], times[1:]):
        u = switches[int(np.searchsorted(starts, t0, side="right")) - 1][1]
        pv.append(plant.step(t1 - t0, u))
    return times, np.array(pv)


@pytest.mark.parametrize("case", SOPDT_CASES)
def test_sopdt_plan_agrees_with_the_closed_form(case):
    model, r0, r, K, k, m0, dt = SOPDT_CASES[case]
    res = _plan(model, r0, r, K, k, m0, dt)
    ref = switching_times(model, r0, r, K, k, m0=m0)
    assert res.status == "ok" and ref.ok and res.polished
    (ta, ua), (t2, ub), (t4, uf) = res.switches
    assert ta == 0 and (ua, ub) == (ref.first_bound, ref.second_bound)
    assert t2 == pytest.approx(ref.t2, rel=1e-3) and t4 == pytest.approx(ref.t4, rel=1e-3)
    assert uf == res.mf == pytest.approx(ref.mf, rel=1e-9)
    assert res.t_rest == pytest.approx(ref.t5, rel=1e-3)


@pytest.mark.parametrize("case", SOPDT_CASES)
def test_sopdt_plan_brings_the_simulated_plant_to_rest_at_t_rest(case):
    model, r0, r, K, k, m0, dt = SOPDT_CASES[case]
    res = _plan(model, r0, r, K, k, m0, dt)
    plant = LinearPlant.sopdt(model.Kp, model.T, model.b, model.d, model.a,
                              pv_offset=r0 - model.Kp * m0, mv_min=k, mv_max=K, mv0=m0)
    t, c = _simulate(plant, res.switches, res.t_rest + 3 * model.T, model.T / 200)
    change = abs(r - r0)
    after = t >= res.t_rest
    assert np.max(np.abs(c[after] - r)) < 1e-6 * change
    # Not at rest before: the plan does not end early by accident.
    before = t < res.t_rest - 0.05 * model.T
    assert np.max(np.abs(c[before] - r)) > 1e-3 * change
    assert res.t_band == pytest.approx(settling_time(t, c, r0, r, band=0.02), abs=model.T / 200)


def test_replanning_mid_transient_through_the_dead_time_agrees_with_plan_from_state():
    model = SOPDT(1.0, 20.0, 0.5, 0.1)                    # dead time 2 s
    # At rest at 0.5, MV at 1 for the last 5 s: 3 s of it have reached the states the PV
    # shows, 2 s are still in the dead time.
    x_now = propagate(model, ModelState.at_rest(0.5), 1.0, 3.0)
    z_now = propagate(model, ModelState.at_rest(0.5), 1.0, 5.0)
    lm = LinearModel.from_sopdt(model)
    res = minimum_time(lm, [x_now.x1, x_now.x2], [(-5.0, 1.0)], 0.62, 1.0, 0.0, 0.25)
    ref = plan_from_state(model, z_now, 0.62, 1.0, 0.0)
    assert res.status == "ok" and ref.ok
    times = [t for t, _ in res.switches]
    expect = [0.0, ref.t2, ref.t4] if ref.t2 > 0 else [0.0, ref.t4]
    assert times == pytest.approx(expect, rel=1e-3)
    assert res.t_rest == pytest.approx(ref.t5, rel=1e-3)


THIRD = ([20.0, 10.0, 6.0], 2.0)


def _third_plan(**kw):
    lm = LinearModel.lag_chain(THIRD[0], dead=THIRD[1])
    return lm, minimum_time(lm, lm.rest_per_mv * 0.5, 0.5, 0.65, 1.0, 0.0, 0.5, **kw)


def _switching_function(lm, switches):
    """Pontryagin's sigma(t) = lambda^T exp(A (tf - t)) B, lambda from sigma = 0 at the two
    interior switches (tf the last switch): the plan is time-optimal if its sign is the
    bound's on every segment."""
    tf = switches[-1][0]
    rows = [expm(lm.A * (tf - t)) @ lm.B for t, _ in switches[1:-1]]
    lam = np.linalg.svd(np.array(rows))[2][-1]
    sigma = lambda t: lam @ expm(lm.A * (tf - t)) @ lm.B      # noqa: E731
    return (lambda t: sigma(t) * math.copysign(1.0, sigma(0.0)))


def test_third_order_plan_is_bang_bang_with_two_switches_and_reaches_rest():
    lm, res = _third_plan()
    assert res.status == "ok" and res.polished
    bounds = [u for _, u in res.switches]
    assert bounds[:3] == [1.0, 0.0, 1.0] and bounds[3] == pytest.approx(0.65, rel=1e-12)
    plant = LinearPlant.lag_cascade(*THIRD[:1], dead_time=THIRD[1], mv0=0.5)
    t, c = _simulate(plant, res.switches, res.t_rest + 150.0, 0.1)
    assert np.max(np.abs(c[t >= res.t_rest] - 0.65)) < 1e-6 * 0.15
    sigma = _switching_function(lm, res.switches)
    for (ta, u), (tb, _) in zip(res.switches[:-1], res.switches[1:]):
        inner = np.linspace(ta, tb, 12)[1:-1]
        signs = {math.copysign(1.0, sigma(s)) for s in inner}
        assert signs == {1.0 if u == 1.0 else -1.0}


def _sopdt_fit_of_third_order() -> SOPDT:
    """Least-squares SOPDT fit of the third-order unit step response (independent of the
    planner), as the project's refit would give from a step test."""
    plant = LinearPlant.lag_cascade(THIRD[0], dead_time=THIRD[1], mv0=0.0)
    t, y = _simulate(plant, [(0.0, 1.0)], 200.0, 0.25)

    def res(p):
        return step_response(SOPDT(1.0, p[0], p[1], p[2]), t) - y

    p = least_squares(res, [25.0, 0.4, 0.2], bounds=([1, 0, 0], [100, 1, 1])).x
    return SOPDT(1.0, *p)


def test_third_order_plan_settles_no_later_than_the_sopdt_fitted_plan():
    lm, res = _third_plan()
    fit = _sopdt_fit_of_third_order()
    ref = switching_times(fit, 0.5, 0.65, 1.0, 0.0)
    sopdt_plan = [(0.0, ref.first_bound), (ref.t2, ref.second_bound), (ref.t4, ref.mf)]
    out = {}
    for name, plan in (("ours", res.switches), ("sopdt", sopdt_plan)):
        plant = LinearPlant.lag_cascade(THIRD[0], dead_time=THIRD[1], mv0=0.5)
        t, c = _simulate(plant, plan, 300.0, 0.05)
        out[name] = settling_time(t, c, 0.5, 0.65, band=0.02)
    assert out["ours"] <= out["sopdt"]
    assert out["ours"] == pytest.approx(res.t_band, abs=0.05)


@pytest.mark.parametrize("case", ["eq8", "third"])
def test_band_objective_enters_the_band_and_stays(case):
    if case == "third":
        lm, res = _third_plan(objective="band")
        _, rest = _third_plan()
        plant = LinearPlant.lag_cascade(THIRD[0], dead_time=THIRD[1], mv0=0.5)
        r0, r, dt = 0.5, 0.65, 0.5
    else:
        model, r0, r, K, k, m0, dt = SOPDT_CASES["eq8"]
        res = _plan(model, r0, r, K, k, m0, dt, objective="band")
        rest = _plan(model, r0, r, K, k, m0, dt)
        plant = LinearPlant.sopdt(model.Kp, model.T, model.b, model.d, mv0=m0)
    assert res.status == "ok" and res.t_rest >= res.t_band
    assert res.switches[-1][1] == pytest.approx(r)         # Kp = 1: mf = r
    t, c = _simulate(plant, res.switches, res.t_rest + 200.0, 0.05)
    settled = settling_time(t, c, r0, r, band=0.02)
    assert settled == pytest.approx(res.t_band, abs=0.05)
    assert np.max(np.abs(c[t >= res.t_rest] - r)) < 1e-6 * abs(r - r0)
    # The band plan is no slower into the band than the plan to rest (one grid step).
    # Third order: not yet, the band holds only at the samples (issue 14, left to do).
    if case == "eq8":
        assert res.t_band <= rest.t_band + dt


def test_infeasible_final_mv_is_refused_with_the_reason():
    model, r0, _, K, k, m0, dt = SOPDT_CASES["eq8"]
    res = _plan(model, r0, 1.2, K, k, m0, dt)
    assert res.status == "infeasible" and res.mf == pytest.approx(1.2)
    assert "mf" in res.reason and not res.switches
    res = _plan(model, r0, 0.65, K, k, m0, dt, max_steps=5)
    assert res.status == "infeasible" and "max_steps" in res.reason


GOOD = dict(r=0.65, K=1.0, k=0.0, dt=0.5)
BAD = [
    dict(K=0.0), dict(dt=0.0), dict(dt=-1.0), dict(r=float("nan")), dict(K=True),
    dict(objective="fast"), dict(band=0.0), dict(band=1.5), dict(max_steps=0),
    dict(x0=[0.5]), dict(x0=[0.5, float("inf")]), dict(u_hist=[]), dict(u_hist="x"),
    dict(u_hist=[(-0.5, 1.0)]),               # does not cover the 2 s dead time
    dict(u_hist=[(-3.0, 1.0), (-4.0, 0.0)]),  # times decrease
    dict(model="eq8"),
    dict(model=LinearModel.build([[0.1]], [1.0], [1.0])),        # unstable
    dict(model=LinearModel.build([[-1.0]], [1.0], [0.0])),       # zero gain
]


@pytest.mark.parametrize("bad", BAD, ids=[str(sorted(b))[:40] for b in BAD])
def test_bad_arguments_give_status_invalid(bad):
    lm = LinearModel.from_sopdt(SOPDT(1.0, 20.0, 0.5, 0.1))
    args = dict(model=lm, x0=[0.5, 0.5], u_hist=0.5, **GOOD) | bad
    if args["model"] is not lm and isinstance(args["model"], LinearModel):
        args["x0"] = [0.5]
    kw = {k: args.pop(k) for k in ("objective", "band", "max_steps") if k in args}
    res = minimum_time(args["model"], args["x0"], args["u_hist"], args["r"], args["K"],
                       args["k"], args["dt"], **kw)
    assert res.status == "invalid" and res.reason and not res.switches
