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


# -- progress ---------------------------------------------------------------------------

def _first_order(t_end, T=100.0, d=10.0, K=2.0, every=10.0, base=5.0):
    """A first-order step response with dead time sampled every ``every`` s to ``t_end``."""
    import math
    n = int(t_end / every)
    return [(i * every, base + (K * (1 - math.exp(-(i * every - d) / T)) if i * every > d
                               else 0.0)) for i in range(n + 1)]


def _settles_at(T=100.0, d=10.0, t_min=200.0):
    """When the mode logic's rule (last third moved < 1 % of the change) first holds on
    that response, by a fine scan (the independent truth)."""
    import math
    y = lambda t: 1 - math.exp(-(t - d) / T) if t > d else 0.0   # noqa: E731
    tau = t_min
    while abs(y(tau) - y(2 * tau / 3)) >= 0.01 * abs(y(tau)):
        tau += 0.1
    return tau


def test_the_step_length_is_estimated_from_the_response_so_far():
    from controller.identification import expected_step
    truth = _settles_at()
    assert 680 < truth < 700                               # about 7 time constants
    assert expected_step(_first_order(20), 200, 20000) is None    # dead time: not moved
    for t in (100, 200, 400):
        assert abs(expected_step(_first_order(t), 200, 20000) - truth) < 0.02 * truth, t
    # Flat (noise-free rest) or still accelerating: unknown, not a guess.
    assert expected_step([(t, 1.0) for t in range(10)], 200, 20000) is None
    assert expected_step([(float(t), t * t) for t in range(10)], 200, 20000) is None


def test_progress_through_preroll_step_and_fit_says_when_set_points_are_taken():
    idn, _ = ident(speed=30.0)
    ctl = ctl_at_rest()
    p = idn.progress(0.0, 0.5)
    assert p["phase"] == "preroll" and p["expected"] == 20 * DT and p["accept_in"] is None
    assert p["accept_at_least"] == pytest.approx(20 * DT + 200 * DT) and p["speed"] == 30.0
    assert idn.progress(1.0, 0.5)["elapsed"] == pytest.approx(1.0)
    idn.start(ctl)
    t0 = ctl.t
    resp = [(t0 + t, c) for t, c in _first_order(300, T=10.0, d=1.0, K=0.1, every=1.0,
                                                              base=0.5)]
    for t, c in resp[:41]:                                  # 40 s into the step
        p = idn.progress(t, c)
    truth = _settles_at(T=10.0, d=1.0, t_min=200 * DT)
    assert p["phase"] == "step" and p["elapsed"] == pytest.approx(40.0)
    assert p["expected"] == pytest.approx(truth, rel=0.05)
    assert p["accept_in"] == pytest.approx(p["expected"] - 40.0)   # step_return optimal
    ev = dict(step_done(ctl), t=t0 + truth)
    idn.fitting(ev)
    p = idn.progress(t0 + truth, 0.6)
    assert p["phase"] == "fitting" and p["accept_in"] == 0.0 and p["expected"] is None
    idn.identified(ctl, ev, MODEL, "ok")
    assert idn.progress(t0 + truth + 1, 0.6) is None              # known: nothing to say


def test_with_a_step_back_the_wait_includes_it_at_the_first_steps_length():
    idn, _ = ident(step_return="step")
    ctl = ctl_at_rest()
    idn.start(ctl)
    ev = dict(step_done(ctl), t=ctl.t + 50.0)              # the first step took 50 s
    idn.fitting(ev)
    assert idn.progress(10.0, 0.6)["accept_in"] == 50.0           # fitting, then the back
    idn.identified(ctl, ev, MODEL, "ok")
    idn.go_back(ctl, ev)
    p = idn.progress(ctl.t + 5.0, 0.6)
    assert p["phase"] == "step_back" and p["expected"] == 50.0
    assert p["accept_in"] == pytest.approx(45.0) and "speed" not in p    # lockstep


def test_progress_in_words():
    from controller.identification import progress_text
    p = {"phase": "step", "elapsed": 41.0, "expected": 120.0, "accept_in": 80.0,
         "accept_at_least": 159.0, "speed": 30.0}
    assert progress_text(p) == ("identifying: step test, 41 of ~120 s plant time; set "
                                "points accepted in ~80 s plant time, ~2.7 s wall at 30x")
    p.update(expected=None, accept_in=None, speed=None)
    assert progress_text(p) == ("identifying: step test, 41 s plant time, its length not "
                                "known yet; set points accepted in at least 159 s plant time")
    assert "once the fit is adopted" in progress_text({**p, "phase": "fitting", "accept_in": 0.0})
    assert progress_text({**p, "elapsed": 250.0, "accept_at_least": 0.0}).endswith(
        "set points accepted once the step has settled")


def test_the_status_carries_the_progress_and_validates_with_and_without_it():
    from controller import wire
    from schemas import codec
    idn, _ = ident(speed=30.0)
    ctl = ctl_at_rest()
    idn.start(ctl)

    def status(progress):
        msg = wire.status_message(ctl.status(), condition="OK", identifying=True,
                                  models_known=False, extra={}, progress=progress)
        return codec.decode("controller_status",
                            codec.encode("controller_status", {"loop": "L", "seq": 0, **msg}))

    got = status(idn.progress(ctl.t, ctl.pv))["identification"]
    assert got["phase"] == "step" and got["speed"] == 30.0 and got["expected"] is None
    assert "identification" not in status(None)              # a status as before
    with pytest.raises(codec.WireError):
        status({**got, "phase": "resting"})


def test_the_step_length_estimate_on_noise_overshoot_inverse_and_integrating_responses():
    import math
    import random
    from controller.identification import expected_step
    rnd = random.Random(4)
    # 2 % noise of the change: the rule, met on noisy samples, ends the step early and
    # at random; the estimate at 250 s is within 25 % of where that seed's own samples
    # meet it (single samples swung the estimate 3-10x).
    for seed in range(5):
        rnd.seed(seed)
        full = [(t, y + rnd.gauss(0.0, 0.04)) for t, y in _first_order(2000, every=1.0)]
        end = next(i for i in range(200, 2000)
                   if abs(full[i][1] - full[round(2 * i / 3)][1]) < 0.01 * abs(full[i][1] - 5.0))
        est = expected_step(full[:251], 200, 20000)
        assert est is not None and abs(est - end) < 0.25 * end, (seed, est, end)
    # An underdamped response past its first peak is going back: no exponential, no guess.
    wn, z = 0.05, 0.2
    under = [(float(t), 1 - math.exp(-z * wn * t) * math.cos(wn * math.sqrt(1 - z * z) * t))
             for t in range(0, 120)]
    assert expected_step(under, 200, 20000) is None
    # An inverse start (a right-half-plane zero), once it turns back: no guess.
    inverse = [(float(t), (1 - math.exp(-t / 100)) - 1.5 * (1 - math.exp(-t / 10)))
               for t in range(0, 90)]
    assert expected_step(inverse, 200, 20000) is None
    # Integrating: unknown early, the longest step once half of it has gone.
    ramp = [(float(t), 0.01 * t) for t in range(0, 200)]
    assert expected_step(ramp, 20, 1000) is None
    assert expected_step([(float(t), 0.01 * t) for t in range(0, 600)], 20, 1000) == 1000
