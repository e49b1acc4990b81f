"""The estimator in the mode logic: plans from a moving state, the fast finish, the
model-mismatch guard and the PID's measurement (controller.modes, Estimation)."""
import numpy as np
import pytest

from controller.models import SOPDT
from controller.modes import BANG1, REGULATING, TimeOptimalController
from ddc.inprocess import run_change
from plant_sim.linear import LinearPlant
from plant_sim.noise import Disturbed

EQ8 = SOPDT(1.0, 20.0, 0.5, 0.1)


def drive(plant, ctl, dt, n, at=None, t0=0.0):
    """``n`` samples from ``t0``; ``at(i, ctl) -> r or None`` requests set points."""
    rows, events = [], []
    y = plant.pv
    for i in range(n):
        t = t0 + i * dt
        r = at(i, ctl) if at else None
        if r is not None:
            ctl.request_setpoint(r)
        mv = ctl.on_sample(t, y)
        events += [(i, e) for e in ctl.pop_events()]
        rows.append((t, y, plant.pv, mv, ctl.mode))      # sampled and noise-free PV
        y = plant.step(dt, mv)
    return rows, events


def eq8_plant(m0=0.5):
    p = LinearPlant.sopdt(EQ8.Kp, EQ8.T, EQ8.b, EQ8.d, EQ8.a)
    p.reset(m0)
    return p


def test_a_change_asked_for_while_the_pv_moves_lands_at_rest_on_r_at_t5():
    """Exact model, no noise: the operator steps the MV in MANUAL, and while the PV
    still answers that step a set point is asked for; planned from the estimated
    state, the PV is at rest at r at t5 (the sequence simulated on the true plant)."""
    dt = 0.05
    plant = eq8_plant()
    ctl = TimeOptimalController(EQ8, 0.0, 1.0, dt=dt, mv0=0.5)

    def at(i, c):
        if i == 100:
            c.set_manual(0.6)
        if i == 300:                          # 10 s later: the PV is on its way to 0.6
            c.set_auto()
            return 0.55
        return None

    rows, events = drive(plant, ctl, dt, 4000, at)
    (start,) = [e for _, e in events if e["kind"] == "transient_started"]
    assert start["start"] == "moving"
    t5 = start["t"] + start["plan"]["t5"]
    t = np.array([r[0] for r in rows])
    pv = np.array([r[2] for r in rows])
    after = (t >= t5) & (t <= t5 + 2 * EQ8.T)
    assert np.max(np.abs(pv[after] - 0.55)) < 0.01 * 0.05       # at rest at r from t5
    ctl_paper = TimeOptimalController(EQ8, 0.0, 1.0, dt=dt, mv0=0.5, estimate=False)
    rows_p, _ = drive(eq8_plant(), ctl_paper, dt, 4000, at)
    pv_p = np.array([r[2] for r in rows_p])
    assert np.max(np.abs(pv_p[after] - 0.55)) > 10 * np.max(np.abs(pv[after] - 0.55))


def test_from_rest_the_estimator_plans_what_the_paper_plans():
    """At rest the plan is the closed form's (switching.switching_times)."""
    from controller.switching import switching_times
    dt = 0.1
    plant = eq8_plant()
    ctl = TimeOptimalController(EQ8, 0.0, 1.0, dt=dt, mv0=0.5)
    rows, events = drive(plant, ctl, dt, 600, lambda i, c: 0.65 if i == 400 else None)
    (start,) = [e for _, e in events if e["kind"] == "transient_started"]
    ref = switching_times(EQ8, 0.5, 0.65, 1.0, 0.0, m0=0.5)
    assert start["start"] == "rest"
    assert start["plan"]["t2"] == pytest.approx(ref.t2, rel=1e-6)
    assert start["plan"]["t4"] == pytest.approx(ref.t4, rel=1e-6)


@pytest.mark.parametrize("model", [SOPDT(0.95, 17.0, 0.5, 2 / 17), SOPDT(1.05, 23.0, 0.5, 2 / 23)])
def test_the_fast_finish_corrects_a_predicted_miss(model):
    """A model a few percent off misses r after t5; the fast finish plans a corrective
    move from the estimate and the PV settles to 2 % sooner than with the PID alone
    finishing (the paper's loop, estimate=False)."""
    from controller.metrics import settling_time
    dt = 0.1
    figs = {}
    for estimate in (False, True):
        ctl = TimeOptimalController(model, 0.0, 1.0, dt=dt, mv0=0.5, estimate=estimate)
        rows, events = drive(eq8_plant(), ctl, dt, 3000, lambda i, c: 0.65 if i == 100 else None)
        t = np.array([r[0] for r in rows]) - 100 * dt
        pv = np.array([r[2] for r in rows])
        figs[estimate] = (settling_time(t, pv, 0.5, 0.65, 0.02),
                          [e["kind"] for _, e in events])
    assert "corrected" in figs[True][1] and "corrected" not in figs[False][1]
    assert figs[True][0] < 0.9 * figs[False][0]


def test_a_far_off_model_hands_over_to_the_pid_and_costs_less_than_the_pid_alone():
    """Eq 8 from a model with half the gain and three times the dead time: the guard
    abandons the plan and the first transient's IAE stays within 1.5x the SIMC PID
    alone's (tuned from the true model)."""
    bad = SOPDT(0.5, 20.0, 0.5, 0.3)
    sc = (0.5, 0.65, 0.1, 300.0)
    ours = run_change(eq8_plant(), *sc, policy="auto", model=bad)
    pid = run_change(eq8_plant(), *sc, policy="pid", model=EQ8)
    assert "abandoned" in [e["kind"] for e in ours.events]
    assert ours.metrics()["iae"] <= 1.5 * pid.metrics()["iae"]


def test_the_pid_measures_the_filtered_pv_only_when_the_noise_matters():
    dt = 0.5
    for sd, want in ((0.0, False), (0.01, True)):
        plant = Disturbed(eq8_plant(), noise_sd=sd, seed=3)
        ctl = TimeOptimalController(EQ8, 0.0, 1.0, dt=dt, mv0=0.5)
        drive(plant, ctl, dt, 200)
        assert ctl.filtering() is want
        if sd:
            assert ctl.noise_sd() == pytest.approx(sd, rel=0.25)
        st = ctl.status()["estimate"]
        assert set(st) >= {"x1", "x2", "d", "innovation", "pv_hat"}


def test_estimate_off_is_the_papers_loop():
    ctl = TimeOptimalController(EQ8, 0.0, 1.0, dt=0.1, mv0=0.5, estimate=False)
    ctl.on_sample(0.0, 0.5)
    assert ctl.est is None and ctl.status()["estimate"] is None
    assert ctl.request_setpoint(0.65).ok
    ctl.on_sample(0.1, 0.5)
    assert ctl.mode == BANG1


def test_every_event_of_the_fast_finish_and_the_guard_goes_on_the_wire_and_in_the_log():
    """The events a service publishes and logs (controller.wire): the guard's
    ``abandoned``, the fast finish's ``corrected`` and a moving start encode under the
    schema and make a log line (a KeyError there once stopped the service's sample
    handling before the sample reached the transient file)."""
    import json
    from controller import wire
    from schemas import codec
    runs = {
        "abandoned": run_change(eq8_plant(), 0.5, 0.65, 0.1, 200.0, policy="auto",
                                model=SOPDT(0.5, 20.0, 0.5, 0.3)).events,
        "corrected": run_change(eq8_plant(), 0.5, 0.65, 0.1, 200.0, policy="auto",
                                model=SOPDT(0.95, 17.0, 0.5, 2 / 17)).events,
    }
    seen = set()
    for kind, events in runs.items():
        assert kind in [e["kind"] for e in events]
        for seq, ev in enumerate(events):
            msg = {"loop": "L", "seq": seq, **wire.event_message(ev, "f.mcap")}
            msg = json.loads(codec.encode("transient_event", msg))
            line = wire.event_line(msg)
            assert line.startswith(ev["kind"])
            seen.add(ev["kind"])
    assert {"transient_started", "abandoned", "corrected", "handoff", "switched",
            "transient_done"} <= seen
    for ev in ({"kind": "adapted", "t": 3.0, "model": EQ8.to_dict()},
               {"kind": "adapt_refused", "t": 3.0, "reason": "Kp or T poorly determined"}):
        msg = {"loop": "L", "seq": 0, **wire.event_message(ev)}
        line = wire.event_line(json.loads(codec.encode("transient_event", msg)))
        assert line.startswith(ev["kind"])


def test_a_joint_refit_of_a_step_test_and_a_cut_short_transient_finds_the_plant():
    """controller.refit.refit_joint on two exact records of the Eq 8 plant (a 10 % MV
    step, and a bang-bang cut short at t2), from a model 30 % off: the plant's model."""
    from controller.models import response
    from controller.refit import refit_joint
    t1 = np.arange(0.0, 150.0, 0.1)
    m1 = np.where(t1 < 5.0, 0.5, 0.6)
    c1 = response(EQ8, t1, m1, 0.5, 0.5)
    t2 = np.arange(0.0, 20.0, 0.1)
    m2 = np.where(t2 < 2.0, 0.5, 1.0)                 # the first bang, to t2
    c2 = response(EQ8, t2, m2, 0.5, 0.5)
    start = SOPDT(1.3, 26.0, 0.35, 0.13)
    model, why = refit_joint([(t2, m2, c2, 0.5), (t1, m1, c1, 0.5)], start)
    assert why == "accepted", why
    for name in ("Kp", "T", "b", "dead_time"):
        assert getattr(model, name) == pytest.approx(getattr(EQ8, name), rel=1e-3), name
