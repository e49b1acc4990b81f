"""controller.identification: the ``--identify`` state machine on the real mode logic,
without Zenoh, files or fits (the models it is told are made up here)."""
import numpy as np
import pytest

from controller.identification import Identification, Phase, Ticket
from controller.models import SOPDT
from controller.modes import TimeOptimalController

DT = 0.1
MODEL = SOPDT(1.0, 20.0, 0.5, 0.1)
PLACEHOLDER = SOPDT(1.0, 2.0)


def ident(**kw):
    said = []
    kw = {"dt": DT, "mv_min": 0.0, "mv_max": 1.0, "say": said.append, **kw}
    return Identification(True, **kw), said


def ctl_at_rest(mv=0.5, pv=0.5, n=25):
    ctl = TimeOptimalController(PLACEHOLDER, 0.0, 1.0, dt=DT, preroll=20, mv0=mv)
    for i in range(n):
        ctl.on_sample(i * DT, pv)
    return ctl


def step_done(ctl, dm=0.1, c_end=0.6):
    """A made-up ``step_test_done`` event from PV 0.5 at rest MV ``ctl.mv``."""
    c = np.linspace(0.5, c_end, 50)
    return {"kind": "step_test_done", "t": ctl.t, "dm": dm, "m0": 0.5, "c0": 0.5,
            "settled": True, "record": (np.arange(50) * DT, np.full(50, 0.5 + dm), c)}


def fitting(**kw):
    """The first step test done and being fitted: ``(ident, said, ctl, its event)``."""
    idn, said = ident(**kw)
    ctl = ctl_at_rest()
    idn.start(ctl)
    ev = step_done(ctl)
    idn.fitting(ev)
    return idn, said, ctl, ev


def stepping_back(**kw):
    """The first model adopted and the step back running: ``(ident, said, ctl, the
    first step's event, the step back's step_test_started)``."""
    idn, said, ctl, ev = fitting(step_return="step", **kw)
    idn.identified(ctl, ev, MODEL, "ok")
    (back,) = idn.go_back(ctl, ev)
    return idn, said, ctl, ev, back


def test_without_identify_the_model_is_known_and_set_points_are_taken():
    idn = Identification(False, dt=DT, mv_min=0.0, mv_max=1.0)
    ctl = ctl_at_rest()
    idn.hold(ctl, 0.5)
    assert idn.phase is Phase.KNOWN and ctl.mode == "REGULATING"
    assert idn.refusal is None and idn.models_known and not idn.identifying
    assert not idn.due(True)


def test_the_step_test_starts_after_a_whole_preroll_towards_mid_range():
    idn, _ = ident()
    assert idn.phase is Phase.PREROLL and idn.identifying and not idn.models_known
    assert "step test" in idn.refusal
    ctl = ctl_at_rest(mv=0.8)
    idn.hold(ctl, 0.8)
    assert ctl.mode == "MANUAL" and ctl.mv == 0.8
    assert not idn.due(False) and idn.due(True)
    ev = idn.start(ctl)
    assert ev == {"kind": "step_test_started", "t": ctl.t, "dm": -0.1, "m0": 0.8,
                  "c0": 0.5}                              # above mid-range: down
    assert idn.phase is Phase.STEP and ctl.mode == "STEP_TEST"
    for direction, mv, dm in (("up", 0.8, 0.2), ("down", 0.2, -0.2), ("mid", 0.2, 0.2)):
        idn, _ = ident(step_direction=direction, step_size=0.2)
        assert idn.start(ctl_at_rest(mv=mv))["dm"] == pytest.approx(dm)


def test_a_fit_from_before_a_restart_no_longer_counts():
    idn, _ = ident()
    ctl = ctl_at_rest()
    idn.start(ctl)
    ticket, c_back = idn.fitting(step_done(ctl))
    assert ticket == Ticket(Phase.FITTING, 0) and c_back == 0.5 and idn.current(ticket)
    idn.restarted()
    assert idn.phase is Phase.PREROLL and not idn.current(ticket)
    known = Identification(False, dt=DT, mv_min=0.0, mv_max=1.0)
    known.restarted()
    assert known.phase is Phase.KNOWN


def test_identified_adopts_and_returns_by_a_minimum_time_change():
    idn, said, ctl, ev = fitting()
    adopted, why = idn.identified(ctl, ev, MODEL, "adopted the refit")
    assert adopted and why == "adopted the refit" and idn.phase is Phase.KNOWN
    assert ctl.models["up"] == ctl.models["down"] == MODEL.normalized()
    ctl.set_manual(0.6)                                   # where the step test left it
    ctl.on_sample(ctl.t + DT, 0.6)
    events = idn.go_back(ctl, ev)
    assert events == []                                   # applied at the next sample
    ctl.on_sample(ctl.t + DT, 0.6)
    (started,) = [e for e in ctl.pop_events() if e["kind"] == "transient_started"]
    assert (started["r0"], started["r"]) == (pytest.approx(0.6), 0.5)
    assert said[-1].startswith("returning to the pre-test PV 0.5: ok")


def test_no_model_fails_holding_the_pre_test_mv():
    idn, _, ctl, ev = fitting()
    adopted, why = idn.identified(ctl, ev, None, "step estimate failed")
    assert not adopted and why.endswith("holding the pre-test MV 0.5 in MANUAL")
    assert idn.phase is Phase.FAILED and ctl.mode == "MANUAL" and ctl.mv == 0.5
    assert idn.refusal == "no model: identification failed" and not idn.identifying
    idn.restarted()                                       # a new plant: try again
    assert idn.phase is Phase.PREROLL


def test_the_step_back_is_adopted_for_the_direction_the_pv_moved():
    idn, said, ctl, ev, back = stepping_back(per_direction=True)
    assert back["kind"] == "step_test_started" and back["dm"] == -0.1
    assert idn.phase is Phase.STEP_BACK and idn.models_known and idn.identifying
    assert "stepping the MV back to 0.5" in said[-1]
    ev2 = step_done(ctl, dm=-0.1, c_end=0.45)             # the PV went down
    ticket, c_back = idn.fitting(ev2)
    assert ticket.phase is Phase.FITTING_BACK and c_back == 0.5
    slow = SOPDT(1.0, 40.0, 0.5, 0.1)
    assert idn.stepped_back(ctl, ev2, slow, "ok") == (True, "ok", "down")
    assert ctl.models["down"] == slow.normalized() and ctl.models["up"] == MODEL.normalized()
    ctl.on_sample(ctl.t + DT, 0.45)
    assert idn.regulate(ctl, "identified") == []
    assert idn.phase is Phase.KNOWN and ctl.mode == "REGULATING" and ctl.setpoint == 0.5
    assert said[-1] == "identified; regulating at the pre-test PV 0.5"


@pytest.mark.parametrize("per_direction, model, words", [
    (False, SOPDT(1.0, 40.0, 0.5, 0.1), "one model for both directions"),
    (True, SOPDT(-1.0, 40.0, 0.5, 0.1), "has not the sign of the first step's"),
    (True, None, "the first step's model stays for both directions"),
])
def test_a_step_back_model_is_not_adopted_when(per_direction, model, words):
    idn, _, ctl, _, _ = stepping_back(per_direction=per_direction)
    adopted, why, applies_to = idn.stepped_back(ctl, step_done(ctl, -0.1, 0.45), model, "fit")
    assert not adopted and words in why and applies_to == "both"
    assert ctl.models["down"] == MODEL.normalized()


def test_a_lost_file_fails_the_first_step_and_ends_the_step_back():
    idn, _ = ident(step_return="step")
    ctl = ctl_at_rest()
    idn.start(ctl)
    assert idn.record_lost(ctl, step_done(ctl)) == []
    assert idn.phase is Phase.FAILED and ctl.mode == "MANUAL"
    idn, said, ctl, ev, _ = stepping_back()
    idn.record_lost(ctl, ev)
    assert idn.phase is Phase.KNOWN and ctl.mode == "REGULATING"
    assert said[-1].startswith("the step back's file failed; regulating")


def test_a_failsafe_trip_keeps_a_first_model_else_fails():
    for phase, after in ((Phase.PREROLL, Phase.FAILED), (Phase.FITTING, Phase.FAILED),
                         (Phase.STEP_BACK, Phase.KNOWN), (Phase.FITTING_BACK, Phase.KNOWN),
                         (Phase.KNOWN, Phase.KNOWN), (Phase.FAILED, Phase.FAILED)):
        idn, said = ident()
        idn.phase = phase
        ticket = Ticket(phase, idn.generation)
        idn.failsafe()
        assert idn.phase is after, phase
        assert bool(said) == (phase in (Phase.PREROLL, Phase.FITTING, Phase.STEP_BACK,
                                        Phase.FITTING_BACK))
        assert not idn.current(ticket) or not said
