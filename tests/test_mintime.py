"""The numerical minimum-time planner (controller.mintime) against independent truth: the
closed-form switching times (controller.switching, controller.plan), exact simulation of
the returned sequence on plant_sim.linear.LinearPlant, and Pontryagin's switching
function for the third-order plan."""
import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import least_squares, linprog

from controller.metrics import settling_time
from controller.mintime import LinearModel, minimum_time, output_at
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


@pytest.mark.parametrize("finer", [1, 20])
@pytest.mark.parametrize("case", SOPDT_CASES)
def test_sopdt_plan_agrees_with_the_closed_form(case, finer):
    """On the case's grid (mostly searched on that grid itself) and 20 times finer (a
    coarse grid's plan, its horizon on the fine grid certified), the same times."""
    model, r0, r, K, k, m0, dt = SOPDT_CASES[case]
    res = _plan(model, r0, r, K, k, m0, dt / finer)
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


WN, ZETA = 1.0 / math.sqrt(200.0), 1.0 / math.sqrt(2.0)
UNDER = (LinearModel.build([[0.0, WN], [-WN, -2.0 * ZETA * WN]], [0.0, WN], [1.0, 0.0],
                           dead=2.0),
         lambda: LinearPlant.second_order(math.sqrt(200.0), ZETA, 1.0, 2.0, mv0=0.5))


def _band_case(case, **kw):
    """(result, its plan to rest, a fresh true plant at rest at 0.5, r0, r) of ``case``."""
    if case == "eq8":
        model, r0, r, K, k, m0, dt = SOPDT_CASES["eq8"]
        plant = LinearPlant.sopdt(model.Kp, model.T, model.b, model.d, mv0=m0)
        return (_plan(model, r0, r, K, k, m0, dt, **kw), _plan(model, r0, r, K, k, m0, dt),
                plant, r0, r)
    if case == "third":
        plant = LinearPlant.lag_cascade(THIRD[0], dead_time=THIRD[1], mv0=0.5)
        return _third_plan(**kw)[1], _third_plan()[1], plant, 0.5, 0.65
    lm, plant = UNDER
    plan = lambda **o: minimum_time(lm, lm.rest_per_mv * 0.5, 0.5, 0.65, 1.0, 0.0, 0.21, **o)
    return plan(**kw), plan(), plant(), 0.5, 0.65


@pytest.mark.parametrize("case", ["eq8", "third", "underdamped"])
def test_band_objective_enters_the_band_sooner_and_stays_with_the_final_mv_held(case):
    res, rest, plant, r0, r = _band_case(case, objective="band")
    assert res.status == "ok" and res.polished and res.t_rest >= res.t_band
    # Bang-bang segments, then the final MV held for good.
    assert {u for _, u in res.switches[:-1]} <= {0.0, 1.0}
    assert res.switches[-1][1] == pytest.approx(r)           # Kp = 1: mf = r
    # Into the band no later than the plan to rest, here sooner by more than 1 %: the
    # rest plan's band exit is not the minimum (the output may still move in the band).
    assert res.t_band < 0.99 * rest.t_band
    # The true plant (its own exact simulation) enters at t_band and stays, 300 s on.
    t, c = _simulate(plant, res.switches, res.t_rest + 300.0, 0.02)
    assert settling_time(t, c, r0, r, band=0.02) == pytest.approx(res.t_band, abs=0.02)
    tol = 0.02 * abs(r - r0)
    assert np.max(np.abs(c[t > res.t_band + 0.02] - r)) <= tol
    assert np.abs(c[-1] - r) < 1e-3 * tol                   # converging to r


def test_on_a_first_order_lag_both_objectives_enter_the_band_as_the_closed_form():
    """A first-order lag under K crosses into the band at ``dead + tau ln((K - y0) / (K -
    (r - tol)))`` whatever comes after: the plan to rest is already the fastest there."""
    lm = LinearModel.lag_chain([10.0], dead=1.0)
    tol = 0.02 * 0.15
    expect = 1.0 + 10.0 * math.log(0.5 / (1.0 - (0.65 - tol)))
    for objective in ("rest", "band"):
        res = minimum_time(lm, [0.5], 0.5, 0.65, 1.0, 0.0, 0.1, objective=objective)
        assert res.status == "ok" and res.t_band == pytest.approx(expect, abs=1e-6)


TENTH = [10.0] * 10


def _grid_lp_reaches_rest(lm, z0, mf, dt, N) -> bool:
    """Independent check: some MV sequence of ``N`` samples in [0, 1] held ``dt`` each
    brings the undelayed state from ``z0`` to rest at ``mf`` (HiGHS equality LP, each row
    scaled by its rest value)."""
    n = lm.order
    E = expm(np.block([[lm.A * dt, lm.B[:, None] * dt], [np.zeros((1, n + 1))]]))
    Phi, Gam = E[:n, :n], E[:n, n]
    cols, z = [Gam], z0
    for _ in range(N - 1):
        cols.append(Phi @ cols[-1])
    for _ in range(N):
        z = Phi @ z
    rest = np.linalg.solve(-lm.A, lm.B)
    M = np.array(cols[::-1]).T / rest[:, None]
    res = linprog(np.zeros(N), A_eq=M, b_eq=(rest * mf - z) / rest, bounds=(0.0, 1.0),
                  method="highs")
    return res.status == 0


def test_tenth_order_plan_on_a_thousand_step_grid_is_the_time_optimum():
    """Ten equal lags, dt = 0.131 s (the rest horizon about 1,000 steps): Feldbaum's ten
    alternating bang segments, at rest on the true plant at t_rest, Pontryagin's
    switching function of the bound's sign on every segment, and the grid minimum
    ``steps`` bracketed by an independent LP (feasible one step above, infeasible two
    below, the second step for the solver's tolerance)."""
    lm = LinearModel.lag_chain(TENTH)
    res = minimum_time(lm, lm.rest_per_mv * 0.5, 0.5, 0.65, 1.0, 0.0, 0.131)
    assert res.status == "ok" and res.polished
    bounds = [u for _, u in res.switches]
    assert bounds[:-1] == [1.0, 0.0] * 5 and bounds[-1] == pytest.approx(0.65)
    plant = LinearPlant.lag_cascade(TENTH, mv0=0.5)
    t, c = _simulate(plant, res.switches, res.t_rest + 50.0, 0.5)
    assert np.max(np.abs(c[t >= res.t_rest] - 0.65)) < 1e-6 * 0.15
    sigma = _switching_function(lm, res.switches)
    for (ta, u), (tb, _) in zip(res.switches[:-1], res.switches[1:]):
        inner = np.linspace(ta, tb, 8)[1:-1]
        assert {math.copysign(1.0, sigma(v)) for v in inner} == {1.0 if u == 1.0 else -1.0}
    z0 = lm.rest_per_mv * 0.5
    assert res.steps >= res.t_rest / 0.131 - 0.5           # no grid plan beats T by more
    assert _grid_lp_reaches_rest(lm, z0, 0.65, 0.131, res.steps + 1)
    assert not _grid_lp_reaches_rest(lm, z0, 0.65, 0.131, res.steps - 2)


RATE_CASES = {
    "from rest": (0.5, [(-2.0, 0.5)]),
    # MV at 1 for the last 1.5 s (inside the dead time): the first sample starts from 1.
    "moving": (0.5, [(-2.0, 0.5), (-1.5, 1.0)]),
}


@pytest.mark.parametrize("case", RATE_CASES)
def test_rate_limited_plan_respects_the_rate_and_reaches_rest(case):
    m0, u_hist = RATE_CASES[case]
    lm = LinearModel.lag_chain(THIRD[0], dead=THIRD[1])
    dt, rate = 0.5, 0.04
    res = minimum_time(lm, lm.rest_per_mv * m0, u_hist, 0.65, 1.0, 0.0, dt, rate=rate)
    assert res.status == "ok" and not res.polished
    times = np.array([s for s, _ in res.switches])
    mv = np.array([u for _, u in res.switches])
    assert np.allclose(times / dt, np.round(times / dt), atol=1e-9)      # on the grid
    assert np.all((mv >= -1e-9) & (mv <= 1.0 + 1e-9)) and mv[-1] == pytest.approx(0.65)
    # The MV per sample, from the MV now to mf held after the last sample.
    n = int(round((res.t_rest - lm.dead) / dt))
    per_sample = mv[np.searchsorted(times, dt * np.arange(n + 1) + 1e-9, side="right") - 1]
    steps = np.abs(np.diff(np.concatenate(([u_hist[-1][1]], per_sample))))
    assert np.max(steps) <= rate * dt * (1 + 1e-6)
    # At rest at r from t_rest on, on the true plant and by the exact response; not before.
    plant = LinearPlant.lag_cascade(THIRD[0], dead_time=THIRD[1], mv0=m0)
    if case == "moving":
        plant.step(1.5, 1.0)            # the MV of the last 1.5 s, still in the dead time
    t, c = _simulate(plant, res.switches, res.t_rest + 100.0, 0.1)
    assert np.max(np.abs(c[t >= res.t_rest] - 0.65)) < 1e-6 * 0.15
    assert np.max(np.abs(c[t < res.t_rest - dt] - 0.65)) > 1e-4 * 0.15
    y = output_at(lm, lm.rest_per_mv * m0, u_hist, res.switches,
                  np.linspace(res.t_rest, res.t_rest + 100.0, 101))
    assert np.max(np.abs(y - 0.65)) < 1e-6 * 0.15
    # A slower MV takes longer than the unlimited plan.
    free = minimum_time(lm, lm.rest_per_mv * m0, u_hist, 0.65, 1.0, 0.0, dt)
    assert res.t_rest > free.t_rest + dt


def test_a_huge_rate_limit_gives_the_unlimited_time_within_a_grid_step():
    lm = LinearModel.lag_chain(THIRD[0], dead=THIRD[1])
    dt = 0.5
    free = minimum_time(lm, lm.rest_per_mv * 0.5, 0.5, 0.65, 1.0, 0.0, dt)
    fast = minimum_time(lm, lm.rest_per_mv * 0.5, 0.5, 0.65, 1.0, 0.0, dt, rate=1e6)
    assert fast.status == "ok" and not fast.polished
    assert free.t_rest <= fast.t_rest <= free.t_rest + dt
    assert fast.steps == free.steps
    # The band objective under a rate limit plans to rest, and says so.
    band = minimum_time(lm, lm.rest_per_mv * 0.5, 0.5, 0.65, 1.0, 0.0, dt, rate=1e6,
                        objective="band")
    assert band.switches == fast.switches and "rest" in band.reason


def test_output_at_is_the_true_plants_response():
    """``output_at`` on a uniform grid (its vectorised path) and at scattered times equals
    plant_sim's own exact simulation, with direct feedthrough and a history in the dead
    time."""
    A, B, C, D = [[-0.5, 0.0], [0.3, -0.2]], [0.5, 0.0], [0.2, 1.0], 0.3
    lm = LinearModel.build(A, B, C, D, dead=1.5)
    x0 = np.array([0.2, 0.1])
    hist = [(-1.5, 0.4), (-0.7, 0.9)]
    plan = [(0.0, 1.0), (2.3, 0.0), (4.1, 0.6)]
    t_uni = np.linspace(0.05, 12.05, 241)
    t_odd = np.array([0.3, 1.77, 2.9, 5.05, 7.3])
    ref = _reference_output(lm, x0, hist, plan, np.concatenate((t_uni, t_odd)))
    assert output_at(lm, x0, hist, plan, t_uni) == pytest.approx(ref[:241], abs=1e-12)
    assert output_at(lm, x0, hist, plan, t_odd) == pytest.approx(ref[241:], abs=1e-12)


def _reference_output(lm, x0, hist, plan, times):
    """The PV by integrating the ODE (scipy's solve_ivp, tight tolerances) piece by piece:
    independent of the planner's matrix exponentials."""
    from scipy.integrate import solve_ivp
    pieces = hist + plan
    s = np.asarray(times) - lm.dead                       # input time of each output time
    ends = [p[0] for p in pieces[1:]] + [s.max() + 1.0]
    y, x = np.full(s.size, np.nan), np.array(x0, dtype=float)
    for (a, u), b in zip(pieces, ends):
        inside = np.flatnonzero((s >= a) & (s < b))
        order = inside[np.argsort(s[inside])]
        sol = solve_ivp(lambda _, v: lm.A @ v + lm.B * u, (a, b), x, rtol=1e-12,
                        atol=1e-14, dense_output=True)
        if order.size:
            y[order] = lm.C @ sol.sol(s[order]) + lm.D * u + lm.offset
        x = sol.y[:, -1]
    return y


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
    dict(rate=0.0), dict(rate=-1.0), dict(rate=float("nan")), dict(rate=True),
]


@pytest.mark.parametrize("bad", BAD, ids=[str(sorted(b))[:40] for b in BAD])
def test_bad_arguments_give_status_invalid(bad):
    lm = LinearModel.from_sopdt(SOPDT(1.0, 20.0, 0.5, 0.1))
    args = dict(model=lm, x0=[0.5, 0.5], u_hist=0.5, **GOOD) | bad
    if args["model"] is not lm and isinstance(args["model"], LinearModel):
        args["x0"] = [0.5]
    kw = {k: args.pop(k) for k in ("objective", "band", "max_steps", "rate") if k in args}
    res = minimum_time(args["model"], args["x0"], args["u_hist"], args["r"], args["K"],
                       args["k"], args["dt"], **kw)
    assert res.status == "invalid" and res.reason and not res.switches
