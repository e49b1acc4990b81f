"""N-segment plans (controller.segments) and the mode logic running them
(controller.modes with a planning model), against independent truth: the closed form on
SOPDT models, the true plant's own simulation (plant_sim), and the plant's exact state."""
import math

import numpy as np
import pytest

from controller.classes import Lags
from controller.mintime import LinearModel
from controller.models import SOPDT
from controller.modes import BANG1, BANG2, HOLD, REGULATING, TimeOptimalController
from controller.segments import mean_mv, plan_segments, rest_start, state_after
from controller.switching import switching_times
from plant_sim.catalog import make_plant
from plant_sim.linear import LinearPlant

THIRD = ([20.0, 10.0, 6.0], 2.0)


def _third_model() -> LinearModel:
    return LinearModel.lag_chain(THIRD[0], 1.0, THIRD[1])


def _settling(t, y, r0, r, t0, band=0.02):
    out = np.flatnonzero(np.abs(np.asarray(y) - r) > band * abs(r - r0))
    return (t[out[-1] + 1] if out.size else t[0]) - t0


@pytest.mark.parametrize("model, r0, r, m0", [
    (SOPDT(1.0, 20.0, 0.5, 0.1), 0.5, 0.65, 0.5),
    (SOPDT(1.0, 20.0, 0.5, 0.1), 0.65, 0.5, 0.65),
    (SOPDT(12.09, 151.8, 0.5336, 0.1627), 73.3, 70.14, 1.2),
])
def test_on_sopdt_models_the_segments_are_the_closed_form(model, r0, r, m0):
    lin = LinearModel.from_sopdt(model, c0=r0, m0=m0)
    K = 2.0 if model.Kp > 5 else 1.0
    res = plan_segments(lin, *rest_start(lin, m0), r, K, 0.0, m0=m0)
    ref = switching_times(model, r0, r, K, 0.0, m0=m0)
    assert res.ok and ref.ok
    assert res.t2 == pytest.approx(ref.t2, rel=1e-3)
    assert res.t4 == pytest.approx(ref.t4, rel=1e-3)
    assert res.t5 == pytest.approx(ref.t5, rel=1e-3)
    assert (res.first_bound, res.second_bound) == (ref.first_bound, ref.second_bound)
    assert len(res.segments) == 3 and res.segments[-1][1] == pytest.approx(ref.mf)


def test_an_infeasible_set_point_is_refused_with_the_planners_reason():
    lin = _third_model()
    res = plan_segments(lin, *rest_start(lin, 0.5), 1.2, 1.0, 0.0)
    assert res.status == "infeasible" and "mf" in res.reason


def test_state_after_is_the_plants_own_state():
    """The delayed state and MV history after an arbitrary MV sequence equal the true
    plant's state after the same sequence (plant_sim propagates on its own)."""
    lin = _third_model()
    plant = LinearPlant.lag_cascade(*THIRD[:1], 1.0, THIRD[1])
    plant.reset(0.5)
    sched = [(0.0, 1.0), (3.3, 0.2), (7.9, 0.8)]
    tau, t = 9.4, 0.0
    for (ts, u), nxt in zip(sched, [s[0] for s in sched[1:]] + [tau]):
        plant.step(nxt - ts, u)
    x0, hist = state_after(lin, 0.5, sched, tau)
    assert np.allclose(x0, plant.state, atol=1e-12)
    # The MV still inside the dead time (2 s): 0.8 since 7.9 s, i.e. from -1.5 s.
    assert hist[0][0] == pytest.approx(-2.0) and hist[-1] == (pytest.approx(-1.5), 0.8)


def test_mean_mv_averages_the_schedule():
    sched = [(0.0, 1.0), (1.0, 0.0), (1.5, 0.5)]
    assert mean_mv(sched, 0.5, 1.0) == pytest.approx(0.5)
    assert mean_mv(sched, 1.25, 0.5) == pytest.approx(0.25)
    assert mean_mv(sched, 2.0, 1.0) == pytest.approx(0.5)


def _run(plant, ctl, t_change, r, t_end, dt, extra=None):
    t, y, rows, events = 0.0, plant.pv, [], []
    extra = dict(extra or {})
    while t < t_end:
        if abs(t - t_change) < dt / 2:
            ctl.request_setpoint(r)
        for t_req, r2 in list(extra.items()):
            if abs(t - t_req) < dt / 2:
                ctl.request_setpoint(r2)
        mv = ctl.on_sample(t, y)
        events += ctl.pop_events()
        rows.append((t, mv, plant.pv, str(ctl.mode)))
        y = plant.step(dt, mv)
        t += dt
    return rows, events


def _controller(plant, dt, **kw):
    # The SOPDT tunes the PID and sizes the record; the plan comes from the lag chain.
    sop = SOPDT(1.0, 22.0, 0.45, 0.3)
    return TimeOptimalController(sop, plant.mv_min, plant.mv_max, dt=dt, mv0=plant.mv,
                                 setpoint=plant.pv, plan_model=Lags(1.0, (20.0, 10.0, 6.0), 2.0),
                                 **kw)


@pytest.mark.parametrize("timing", ["average", "sample"])
def test_a_three_segment_plan_puts_the_true_plant_at_rest_at_r_at_t5(timing):
    plant = make_plant("third-order")          # e^-2s/((20s+1)(10s+1)(6s+1))
    dt = plant.scenario.dt
    ctl = _controller(plant, dt, switch_timing=timing)
    rows, events = _run(plant, ctl, 10.0, 0.65, 120.0, dt)
    started = next(e for e in events if e["kind"] == "transient_started")
    segs = started["plan"]["segments"]
    assert [u for _, u in segs[:3]] == [1.0, 0.0, 1.0] and len(segs) == 4
    assert started["plan_model"]["kind"] == "lags"
    switched = [e for e in events if e["kind"] == "switched"]
    assert [e["to"] for e in switched] == ["BANG2", "BANG2", "HOLD"]
    modes = [m for *_, m in rows]
    assert modes.index(str(BANG2)) < modes.index(str(HOLD)) < len(modes) - 1
    t = np.array([r[0] for r in rows])
    pv = np.array([r[2] for r in rows])
    t5 = 10.0 + started["plan"]["t5"]
    at = np.flatnonzero(t >= t5)[0]
    tol = (1e-3 if timing == "average" else 2e-2) * 0.15
    # At rest at r at t5: on r, and still there a dead time later (no motion left).
    assert abs(pv[at] - 0.65) < tol
    assert np.all(np.abs(pv[at:at + int(10 / dt)] - 0.65) < tol)
    assert REGULATING == modes[-1]


def test_the_true_plants_2pc_settling_is_the_plans_own():
    """The PV of the true plant settles into the 2 % band when the plan's exact response
    does (the planning model is exact here), within a sample."""
    plant = make_plant("third-order")
    dt = plant.scenario.dt
    ctl = _controller(plant, dt)
    rows, events = _run(plant, ctl, 10.0, 0.65, 120.0, dt)
    t = np.array([r[0] for r in rows])
    pv = np.array([r[2] for r in rows])
    lin = LinearModel.lag_chain(THIRD[0], 1.0, THIRD[1])
    lin = LinearModel.build(lin.A, lin.B, lin.C, dead=lin.dead, offset=0.0)
    ref = plan_segments(lin, *rest_start(lin, 0.5), 0.65, 1.0, 0.0)
    from controller.mintime import output_at
    tt = np.arange(0.0, 110.0, dt / 4)
    y = output_at(lin, *rest_start(lin, 0.5), ref.segments, tt)
    assert _settling(t, pv, 0.5, 0.65, 10.0) == pytest.approx(
        _settling(tt, y, 0.5, 0.65, 0.0), abs=dt)


def test_a_new_set_point_mid_plan_is_replanned_from_the_plants_state():
    """Asked for during the second bang, the change to 0.6 is re-planned from the state
    the MV applied so far left, and the PV is at rest at 0.6 at the new t5."""
    plant = make_plant("third-order")
    dt = plant.scenario.dt
    ctl = _controller(plant, dt)
    rows, events = _run(plant, ctl, 10.0, 0.65, 150.0, dt, extra={30.0: 0.6})
    rep = next(e for e in events if e["kind"] == "replanned")
    assert "segments" in rep["plan"] and rep["plan"]["r"] == 0.6
    t = np.array([r[0] for r in rows])
    pv = np.array([r[2] for r in rows])
    t5 = 10.0 + rep["plan"]["t5"]
    at = np.flatnonzero(t >= t5)[0]
    assert np.all(np.abs(pv[at:at + int(10 / dt)] - 0.6) < 1e-3 * 0.1)


def test_an_sopdt_plan_model_is_the_closed_form():
    plant = make_plant("second-order")
    dt = plant.scenario.dt
    sop = SOPDT(1.0, 20.0, 0.5, 0.1)
    a = TimeOptimalController(sop, 0.0, 1.0, dt=dt, mv0=plant.mv, setpoint=plant.pv,
                              plan_model=sop)
    assert a.plan_models == {"up": None, "down": None}
    ev = None
    a.on_sample(0.0, plant.pv)
    a.request_setpoint(0.65)
    a.on_sample(dt, plant.pv)
    ev = next(e for e in a.pop_events() if e["kind"] == "transient_started")
    assert "segments" not in ev["plan"] and "plan_model" not in ev


def test_a_bad_plan_model_is_refused():
    bad = Lags(1.0, (-5.0,), 0.0)                          # no lag
    with pytest.raises(ValueError, match="plan model"):
        TimeOptimalController(SOPDT(1.0, 20.0, 0.5, 0.1), 0.0, 1.0, dt=0.1,
                              plan_model=bad)


def test_the_status_carries_the_planning_model_and_validates_on_the_wire():
    from controller import wire
    from schemas import codec

    plant = make_plant("third-order")
    dt = plant.scenario.dt
    ctl = _controller(plant, dt)
    rows, events = _run(plant, ctl, 10.0, 0.65, 40.0, dt)
    st = ctl.status()
    assert st["plan_models"]["up"]["kind"] == "lags" and st["plan"]["segments"]
    msg = wire.status_message(st, condition="OK", identifying=False, models_known=True,
                              extra={})
    back = codec.decode("controller_status",
                        codec.encode("controller_status", {"loop": "L", "seq": 1, **msg}), "L")
    assert back["plan_models"] == st["plan_models"]
    # Without a planning model the status is as it was (no key).
    plain = TimeOptimalController(SOPDT(1.0, 20.0, 0.5, 0.1), 0.0, 1.0, dt=dt)
    plain.on_sample(0.0, 0.5)
    assert "plan_models" not in plain.status()


def test_a_change_asked_for_while_the_process_moves_is_planned_from_the_models_state():
    """After an operator's MANUAL move the PV still moves when the next change is asked
    for: it is planned on the planning model from the state the MV since the last change
    from rest left (start "moving", N segments), and the true plant is at rest at the new
    set point at t5."""
    plant = make_plant("third-order")
    dt = plant.scenario.dt
    ctl = _controller(plant, dt)
    t, y, events, manual = 0.0, plant.pv, [], None
    while t < 200.0:
        if abs(t - 10.0) < dt / 2:
            ctl.request_setpoint(0.65)
        if abs(t - 100.0) < dt / 2:
            ctl.set_manual(0.8)                     # a move by hand, 5 s long
        if abs(t - 105.0) < dt / 2:
            ctl.set_auto(0.65)
            ctl.request_setpoint(0.6)
        mv = ctl.on_sample(t, y)
        events += ctl.pop_events()
        if manual is None and any(e["kind"] == "transient_started" and e["r"] == 0.6
                                  for e in events):
            manual = next(e for e in events if e["kind"] == "transient_started"
                          and e["r"] == 0.6)
        y = plant.step(dt, mv)
        t += dt
        if manual is not None and t >= manual["t"] + manual["plan"]["t5"] + 1.0:
            break
    assert manual["start"] == "moving" and "segments" in manual["plan"]
    at_t5 = manual["t"] + manual["plan"]["t5"]
    assert t >= at_t5 and abs(plant.pv - 0.6) < 2e-3 * 0.05


def test_a_chain_of_two_lags_is_planned_by_the_closed_form():
    """A planning model that is an SOPDT in disguise (one or two lags) keeps the closed
    form, the fast path with the fast finish."""
    ctl = TimeOptimalController(SOPDT(1.0, 20.0, 0.5, 0.1), 0.0, 1.0, dt=0.1,
                                plan_model=Lags(1.0, (20.0, 10.0), 2.0))
    assert ctl.plan_models == {"up": None, "down": None}


def test_the_half_rule_tunes_from_the_planning_model_and_counts_an_inverse_zero():
    from controller.classes import half_rule

    h = half_rule(Lags(1.0, (20.0, 10.0, 6.0), 2.0))
    assert (h.T, h.b * h.T, h.dead_time) == pytest.approx((20.0, 13.0, 5.0))
    inverse = half_rule(Lags(1.0, (20.0, 10.0, 6.0), 2.0, zero=-8.0))
    assert inverse.dead_time == pytest.approx(13.0)            # SIMC: |zero| is delay
    ctl = _controller(make_plant("third-order"), 0.1)
    assert ctl.pid_model() == h


def test_a_replan_switches_through_every_segment_of_the_new_plan_with_events():
    plant = make_plant("third-order")
    dt = plant.scenario.dt
    ctl = _controller(plant, dt)
    rows, events = _run(plant, ctl, 10.0, 0.65, 150.0, dt, extra={33.5: 0.6})
    rep = next(e for e in events if e["kind"] == "replanned")
    after = [e for e in events if e["kind"] == "switched" and e["t"] > rep["t"]]
    middle = len(rep["plan"]["segments"]) - 3            # bangs between t2 and t4
    assert [e.get("segment") for e in after].count(None) == 2         # t2 and t4
    assert len(after) == 2 + middle
