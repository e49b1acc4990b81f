"""The controller's mode logic driven sample by sample against exact plants."""

import numpy as np
import pytest

from controller.models import SOPDT
from controller.modes import BANG1, BANG2, HOLD, REGULATING, TimeOptimalController
from controller.switching import switching_times
from plant_sim.linear import LinearPlant

EQ8 = SOPDT(1.0, 20.0, 0.5, 0.1)


def drive(plant, ctl, dt, n, at=None):
    """Run ``n`` samples; ``at`` maps a sample index to a set point to request."""
    at = at or {}
    t_, pv_, mv_, modes, events = [], [], [], [], []
    for i in range(n):
        t = i * dt
        pv = plant.pv
        if i in at:
            ctl.request_setpoint(at[i])
        mv = ctl.on_sample(t, pv)
        for e in ctl.pop_events():
            events.append((i, e))
        t_.append(t), pv_.append(pv), mv_.append(mv), modes.append(ctl.mode)
        plant.step(dt, mv)
    return np.array(t_), np.array(pv_), np.array(mv_), modes, events


def setup(model=EQ8, m0=0.5, dt=0.1, **kw):
    plant = LinearPlant.sopdt(model.Kp, model.T, model.b, model.d, model.a)
    plant.reset(m0)
    ctl = TimeOptimalController(model, 0.0, 1.0, dt=dt, mv0=m0, **kw)
    return plant, ctl


def test_sequence_switches_at_first_sample_at_or_after_plan_and_hands_off_bumplessly():
    dt = 0.1
    plant, ctl = setup(dt=dt, switch_timing="sample")
    t, pv, mv, modes, events = drive(plant, ctl, dt, 1200, at={50: 0.65})
    ref = switching_times(EQ8, 0.5, 0.65, 1, 0)
    t0 = t[50]
    i2 = next(i for i, m in enumerate(modes) if m == BANG2)
    i4 = next(i for i, m in enumerate(modes) if m == HOLD)
    i5 = next(i for i in range(51, len(modes)) if modes[i] == REGULATING)
    for i, planned in ((i2, ref.t2), (i4, ref.t4), (i5, ref.t5)):
        assert t[i] - t0 >= planned - 1e-9 and t[i - 1] - t0 < planned
    assert np.all(mv[50:i2] == 1.0) and np.all(mv[i2:i4] == 0.0)
    assert np.all(mv[i4:i5 + 1] == pytest.approx(ref.mf))        # bumpless: PID starts at mf
    # Error bound of the sampled switches (modes.py): |c(t5) - r| <~ |Kp|(K-k) h / T.
    assert abs(pv[i5] - 0.65) <= abs(EQ8.Kp) * 1.0 * dt / EQ8.T
    assert abs(pv[-1] - 0.65) < 1e-4
    assert ((pv[50:] - 0.65) / 0.15).max() < 0.01                 # < 1 % overshoot
    kinds = [e["kind"] for _, e in events]
    assert kinds[:4] == ["transient_started", "switched", "switched", "handoff"]
    assert "transient_done" in kinds


def test_average_switch_timing_keeps_the_planned_mv_integral_and_lands_on_r():
    """switch_timing "average": the period containing t2 (t4) holds the time-average of
    the planned MV over it, so the MV's integral is the planned one at every sample; the
    PV at t5 is then far closer to r than with switches taken at the next sample."""
    for dt in (1.0, 0.5, 0.25):                 # coarse: the second bang is ~3 s
        runs = {}
        for timing in ("sample", "average"):
            # The switch conventions themselves: without the estimator's fast finish,
            # which would correct the sampled switches' miss at t5.
            plant, ctl = setup(dt=dt, switch_timing=timing, estimate=False)
            n0 = int(round(10 / dt))
            t, pv, mv, modes, _ = drive(plant, ctl, dt, n0 + int(round(40 / dt)),
                                        at={n0: 0.65})
            i5 = next(i for i in range(n0 + 1, len(modes)) if modes[i] == REGULATING)
            runs[timing] = (t, pv, mv, modes, n0, i5)
        ref = switching_times(EQ8, 0.5, 0.65, 1, 0)
        t, pv, mv, modes, n0, i5 = runs["average"]
        assert modes == runs["sample"][3]       # the modes change at the same samples
        # The planned MV (1 to t2, 0 to t4, mf after) integrated from the change to the
        # end of each period, against the held MV's integral: equal at every period.
        tau = t[n0 + 1:i5 + 1] - t[n0]
        planned = (np.minimum(tau, ref.t2) + ref.mf * np.maximum(tau - ref.t4, 0.0))
        held = np.cumsum(mv[n0:i5]) * dt
        np.testing.assert_allclose(held, planned, atol=1e-9)
        between = (mv[n0:i5] > 0) & (mv[n0:i5] < 1) & (np.abs(mv[n0:i5] - ref.mf) > 1e-12)
        assert 1 <= between.sum() <= 2          # only the periods that hold a switch
        err = abs(pv[i5] - 0.65)
        err_sample = abs(runs["sample"][1][runs["sample"][5]] - 0.65)
        bound = abs(EQ8.Kp) * 1.0 * dt / EQ8.T  # the sampled switches' first-order bound
        assert err < 0.01 * bound and err < err_sample / 5, (dt, err, err_sample)


@pytest.mark.parametrize("spacing", [0.5, 1.5])
def test_average_switch_timing_follows_the_actual_sample_spacing(spacing):
    """A plant sampled every ``spacing`` s though the controller was told dt = 1 s: the
    averaged switch uses the spacing of the samples themselves, so the PV at t5 stays
    far inside the sampled-switch bound (planned with the declared dt it was 12 % of
    the bound at 0.5 s)."""
    plant, ctl = setup(dt=1.0)
    n0 = int(round(10 / spacing))
    t, pv, _, modes, _ = drive(plant, ctl, spacing, n0 + int(round(40 / spacing)),
                               at={n0: 0.65})
    i5 = next(i for i in range(n0 + 1, len(modes)) if modes[i] == REGULATING)
    bound = abs(EQ8.Kp) * 1.0 * spacing / EQ8.T
    assert abs(pv[i5] - 0.65) < 0.01 * bound, (abs(pv[i5] - 0.65), bound)


def test_average_switch_timing_needs_the_sample_period():
    with pytest.raises(ValueError, match="dt"):
        TimeOptimalController(EQ8, 0.0, 1.0)                # "average" is the default
    with pytest.raises(ValueError, match="switch_timing"):
        TimeOptimalController(EQ8, 0.0, 1.0, dt=0.1, switch_timing="late")
    TimeOptimalController(EQ8, 0.0, 1.0, switch_timing="sample")   # needs no dt


def test_error_at_t5_shrinks_with_the_sample_period():
    errs = []
    for dt in (0.4, 0.1, 0.025):
        plant, ctl = setup(dt=dt, switch_timing="sample", estimate=False)   # the paper's loop
        n0 = int(round(5 / dt))
        t, pv, _, modes, _ = drive(plant, ctl, dt, n0 + int(round(25 / dt)), at={n0: 0.65})
        i5 = next(i for i in range(n0 + 1, len(modes)) if modes[i] == REGULATING)
        errs.append(abs(pv[i5] - 0.65))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.15 * 0.01


def test_pid_does_not_integrate_during_the_transient():
    plant, ctl = setup()
    _, _, _, modes, _ = drive(plant, ctl, 0.1, 60, at={10: 0.65})
    assert modes[-1] == BANG1 and ctl.pid.mode == "MANUAL"
    P, I, D = ctl.pid.terms
    assert P + I + D == pytest.approx(1.0)                       # I back-calculated, not wound up


@pytest.mark.parametrize("timing", ["sample", "average"])
def test_setpoint_changed_mid_transient_replans_from_state(timing):
    dt = 0.05
    plant, ctl = setup(dt=dt, switch_timing=timing)
    t, pv, mv, modes, events = drive(plant, ctl, dt, 2400, at={100: 0.65, 300: 0.40})
    replans = [e for _, e in events if e["kind"] == "replanned"]
    assert len(replans) == 1 and replans[0]["r"] == 0.40
    i5 = next(i for i in range(301, len(modes)) if modes[i] == REGULATING)
    plan = replans[0]["plan"]
    # Sampled switches: within twice their first-order bound (two plans); averaged,
    # far inside it (measured 1e-7 here, 4e-5 at dt 0.5).
    bound = abs(EQ8.Kp) * 2 * dt / EQ8.T * 2
    assert abs(pv[i5] - 0.40) < (bound if timing == "sample" else 0.01 * bound)
    assert abs(pv[-1] - 0.40) < 1e-3
    # One transient covers both changes; the record holds every sample in order.
    done = [e["transient"] for _, e in events if e["kind"] == "transient_done"]
    assert len(done) == 1 and done[0].replans == 1
    tt, _, _ = done[0].record()
    assert np.all(np.diff(tt) > 0)
    assert plan["first_bound"] == 0.0                             # heading back down first


@pytest.mark.parametrize("after", [1, 5, 6])
def test_a_change_soon_after_a_hand_off_is_planned_from_the_rest_after_it(after):
    """The rest point (mean PV and MV over up to T s) starts at the hand-off: a change
    asked for ``after`` samples after it (fewer than the pre-roll of 10, or 3 s) is
    planned from about r and mf, not from samples that reach back into the bang-bang
    (which gave a PV of 0.56-0.58 here: the second bang lasts 3 s, the pre-roll 5 s)."""
    dt = 0.5
    plant, ctl = setup(dt=dt)
    modes = drive(plant, ctl, dt, 200, at={20: 0.65})[3]
    i5 = next(i for i in range(21, len(modes)) if modes[i] == REGULATING)
    n = i5 + after                             # at most 3 s after t5, inside T = 20 s
    plant, ctl = setup(dt=dt)                  # again, with the second change at n
    _, _, _, _, events = drive(plant, ctl, dt, n + 5, at={20: 0.65, n: 0.5})
    _, second = [e for _, e in events if e["kind"] == "transient_started"]
    assert second["r0"] == pytest.approx(0.65, abs=2e-3)
    assert second["m0"] == pytest.approx(0.65, abs=1e-2)   # mf of 0.65 (Kp = 1); the PID
    # is still settling the MV after t5


def test_infeasible_setpoint_is_refused_and_regulation_goes_on():
    plant, ctl = setup()
    drive(plant, ctl, 0.1, 20)
    res = ctl.request_setpoint(1.5)                              # needs mf = 1.5 > K
    assert res.status == "infeasible"
    res2 = ctl.request_setpoint(float("nan"))
    assert res2 is None
    refused = ctl.pop_events()
    assert [e["kind"] for e in refused] == ["setpoint_refused"] * 2
    assert "strictly inside" in refused[0]["reason"]
    t, pv, mv, modes, events = drive(plant, ctl, 0.1, 20)
    assert set(modes) == {REGULATING} and ctl.setpoint == pytest.approx(0.5)
    assert ctl.counters["setpoints_refused"] == 2
    assert [e["kind"] for _, e in events] == []


def test_bad_samples_are_rejected_counted_and_the_mv_held():
    plant, ctl = setup()
    ctl.on_sample(0.0, 0.5)
    mv = ctl.on_sample(0.1, 0.5)
    assert ctl.on_sample(0.2, float("nan")) == mv
    assert ctl.on_sample(0.1, 0.5) == mv                          # not later than the last
    assert ctl.on_sample(float("inf"), 0.5) == mv
    assert ctl.counters["rejected_samples"] == 3 and ctl.counters["samples"] == 2


def test_direction_specific_models_and_negative_gain():
    up, down = SOPDT(-2.0, 10.0, 0.3, 0.1), SOPDT(-2.0, 20.0, 0.6, 0.2)
    plant = LinearPlant.sopdt(-2.0, 15.0, 0.5, 0.15)
    plant.reset(0.5)
    ctl = TimeOptimalController({"up": up, "down": down}, 0.0, 1.0, dt=0.1, mv0=0.5)
    drive(plant, ctl, 0.1, 20)
    r0 = ctl.pv
    res_up = ctl.preview(r0 + 0.3)
    res_dn = ctl.preview(r0 - 0.3)
    assert res_up.t2 == pytest.approx(switching_times(up, r0, r0 + 0.3, 1, 0, m0=0.5).t2)
    assert res_dn.t2 == pytest.approx(switching_times(down, r0, r0 - 0.3, 1, 0, m0=0.5).t2)
    assert res_up.first_bound == 0.0                              # PV up = MV down (Kp < 0)


def test_record_starts_at_rest_and_closes_when_settled():
    plant, ctl = setup()
    t, pv, mv, modes, events = drive(plant, ctl, 0.1, 1500, at={30: 0.65})
    tr = next(e["transient"] for _, e in events if e["kind"] == "transient_done")
    tt, mm, cc = tr.record()
    assert np.all(mm[:ctl.preroll] == 0.5) and np.allclose(cc[:ctl.preroll], 0.5)
    assert tt[ctl.preroll] == pytest.approx(t[30])
    assert abs(cc[-1] - 0.65) <= 0.02 * 0.15
    assert tt[-1] - tr.t5 >= EQ8.T                               # stayed settled for T


def test_no_handoff_holds_mf():
    plant, ctl = setup(handoff=False)
    t, pv, mv, modes, _ = drive(plant, ctl, 0.1, 600, at={10: 0.65})
    assert REGULATING not in modes[11:] and mv[-1] == pytest.approx(0.65)


def test_step_test_then_identify_then_time_optimal_return():
    from controller.identify import step_estimate
    from controller.refit import refit
    from controller.modes import MANUAL, STEP_TEST
    dt = 0.1
    plant, _ = setup()                                           # the Eq 8 plant
    ctl = TimeOptimalController(SOPDT(1.0, 5.0, 0.2, 0.5), 0.0, 1.0, dt=dt, mv0=0.5)  # poor model
    drive(plant, ctl, dt, 30)
    ctl.start_step_test(0.1, max_duration=400.0, min_duration=20.0)
    events, t = [], 3.0
    for i in range(30, 6000):
        t = i * dt
        mv = ctl.on_sample(t, plant.pv)
        events += ctl.pop_events()
        plant.step(dt, mv)
        if ctl.mode != STEP_TEST:
            break
    done = next(e for e in events if e["kind"] == "step_test_done")
    assert done["settled"] and ctl.mode == MANUAL
    tt, mm, cc = done["record"]
    assert np.allclose(mm[:ctl.preroll], 0.5) and mm[-1] == pytest.approx(0.6)
    assert cc[-1] == pytest.approx(0.6, abs=0.01 * 0.1 + 1e-3)
    fit = refit(tt, mm, cc, model0=step_estimate(tt, mm, cc))
    assert fit.accepted
    assert fit.model.T == pytest.approx(20.0, rel=0.02) and fit.model.Kp == pytest.approx(1.0, rel=0.02)
    ctl.set_model(fit.model)
    assert ctl.request_setpoint(0.5).ok                          # time-optimal return
    for i in range(i + 1, i + 1500):
        mv = ctl.on_sample(i * dt, plant.pv)
        plant.step(dt, mv)
    assert ctl.mode == REGULATING and abs(plant.pv - 0.5) < 1e-3


def test_preview_is_the_plan_the_change_gets():
    """preview and the applied change share one plan: from rest, and mid-transient (a
    re-plan from the model state, there one sample older than the applied one's, so only
    mf and the bounds compare)."""
    plant, ctl = setup()
    dt, events = 0.1, []

    def run(i0, n):
        for i in range(i0, i0 + n):
            plant.step(dt, ctl.on_sample(i * dt, plant.pv))
            events.extend(ctl.pop_events())
        return i0 + n

    i = run(0, 30)
    before = ctl.preview(0.65)
    ctl.request_setpoint(0.65)
    i = run(i, 1)
    started = next(e for e in events if e["kind"] == "transient_started")
    assert (started["plan"]["t2"], started["plan"]["t4"]) == pytest.approx(
        (before.t2, before.t4), abs=1e-12)
    assert started["plan"]["mf"] == before.mf
    i = run(i, 50)                                           # into the first bang
    again = ctl.preview(0.6)
    ctl.request_setpoint(0.6)
    run(i, 1)
    replanned = next(e for e in events if e["kind"] == "replanned")
    assert again.ok and replanned["plan"]["replans"] == 1
    assert replanned["plan"]["mf"] == again.mf
    assert replanned["plan"]["first_bound"] == again.first_bound


def test_modes_are_str_enums_and_status_is_plain_str():
    from controller.modes import Mode
    from controller.pid import PIDMode
    plant, ctl = setup()
    _, _, _, modes, events = drive(plant, ctl, 0.1, 300, at={10: 0.65})
    assert {BANG1, BANG2, HOLD, REGULATING} <= set(modes)
    assert all(isinstance(m, Mode) for m in modes) and BANG1 == "BANG1"
    st = ctl.status()
    assert type(st["mode"]) is str and type(st["pid_mode"]) is str
    assert ctl.pid.mode is PIDMode.AUTO and st["pid_mode"] == "AUTO"
    switched = [e["to"] for _, e in events if e["kind"] == "switched"]
    assert switched == ["BANG2", "HOLD"] and all(type(x) is str for x in switched)
