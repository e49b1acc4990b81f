"""Set-point request validation (supervisor.validation, supervisor.options): every
rejection path with its reason, and accepted plans equal to switching_times."""
import json
import math

import pytest

from controller.models import SOPDT
from controller.switching import switching_times
from schemas import codec
from supervisor import options
from supervisor.requestlog import RequestLog, record
from supervisor.validation import (Context, RestPoint, check_setpoint, controller_busy,
                                   decode_request, reply_message, rest_from_status,
                                   validate_request)

LOOP = "tank1"
MODEL = SOPDT(1.0, 20.0, 0.5, 0.1)


def ctx(**kw) -> Context:
    base = dict(loop=LOOP, mv_min=0.0, mv_max=1.0, models={"up": MODEL, "down": MODEL},
                rest=RestPoint(0.5, 0.5), t=100.0)
    base.update(kw)
    return Context(**base)


def req(**fields) -> bytes:
    return json.dumps({"loop": LOOP, **fields}).encode()


def test_accepted_plan_equals_switching_times_and_reply_is_valid():
    d = validate_request(req(r=0.65, request_id="a1", source="alice"), ctx())
    assert d.status == "accepted" and d.category is None and d.direction == "up"
    ref = switching_times(MODEL, 0.5, 0.65, 1.0, 0.0, 0.5)
    assert (d.plan.t2, d.plan.t4, d.plan.t5) == (ref.t2, ref.t4, ref.t5)
    assert "t2=" in d.reason
    msg = reply_message(d, LOOP, seq=7, t=100.0)
    back = codec.decode("setpoint_reply", codec.encode("setpoint_reply", msg), LOOP)
    assert back["plan"]["t2"] == ref.t2 and back["plan"]["mf"] == ref.mf
    assert back["seq"] == 7 and back["request_id"] == "a1" and back["source"] == "alice"
    assert back["model"] == MODEL.to_dict()


def test_preview_is_previewed_and_down_uses_down_model():
    down = SOPDT(1.0, 30.0, 0.3, 0.05)
    d = validate_request(req(r=0.3, preview=True), ctx(models={"up": MODEL, "down": down}))
    assert d.status == "previewed" and d.ok and d.preview and d.direction == "down"
    ref = switching_times(down, 0.5, 0.3, 1.0, 0.0, 0.5)
    assert d.plan.t4 == ref.t4 and d.model == down


def test_missing_direction_falls_back_to_the_other_model():
    d = check_setpoint(0.3, ctx(models={"up": MODEL}))
    assert d.status == "accepted" and d.model == MODEL and "planned with the up model" in d.reason


def test_degenerate_change_is_accepted_without_times():
    d = check_setpoint(0.5, ctx())
    assert d.status == "accepted" and "no transient" in d.reason
    msg = reply_message(d, LOOP)
    codec.encode("setpoint_reply", msg)
    assert msg["plan"]["t2"] is None and msg["plan"]["mf"] == 0.5


@pytest.mark.parametrize("payload,category,words", [
    (None, "no_payload", "no setpoint_request"),
    (b"", "no_payload", "no setpoint_request"),
    (b"hello", "not_json", "not JSON"),
    (b'{"loop": "tank1", "r": ', "not_json", "not JSON"),
    (b"\xff\xfe", "not_json", "UTF-8"),
    (b'{"loop": "tank1", "r": NaN}', "non_finite", "NaN"),
    (b'{"loop": "tank1", "r": Infinity}', "non_finite", "Infinity"),
    (b'{"loop": "tank1", "r": 1e400}', "non_finite", "finite"),
    (b'{"loop": "tank1", "r": "abc"}', "schema", "r: expected number"),
    (b'{"loop": "tank1"}', "schema", "r"),
    (b'{"loop": "tank1", "r": 0.6, "extra": 1}', "schema", "extra"),
    (b'[0.6]', "schema", "not a JSON object"),
    (b'{"loop": "other", "r": 0.6}', "wrong_loop", "other"),
])
def test_undecodable_requests_are_invalid_with_reason(payload, category, words):
    d = validate_request(payload, ctx())
    assert d.status == "invalid" and d.category == category and not d.ok
    assert words in d.reason
    codec.encode("setpoint_reply", reply_message(d, LOOP))   # still a valid reply


@pytest.mark.parametrize("r", [math.nan, math.inf, -math.inf, "0.6", None, True])
def test_check_setpoint_rejects_non_numbers(r):
    d = check_setpoint(r, ctx())
    assert d.status == "invalid" and d.category == "non_finite" and "finite" in d.reason


@pytest.mark.parametrize("kw,r,category,words", [
    (dict(pv_range=(0.0, 1.0)), 1.5, "out_of_range", "outside the PV range [0, 1]"),
    (dict(pv_range=(0.4, 1.0)), 0.3, "out_of_range", "outside the PV range"),
    (dict(mv_min=None, mv_max=None), 0.6, "no_plant", "no plant description"),
    (dict(models={}), 0.6, "no_model", "no model known"),
    (dict(rest=None), 0.6, "no_state", "no controller status"),
    (dict(busy="the controller is identifying"), 0.6, "controller_busy", "identifying"),
    ({}, 1.5, "infeasible", "not strictly inside the MV limits"),
    ({}, -0.1, "infeasible", "not strictly inside the MV limits"),
    (dict(models={"up": SOPDT(0.0, 20.0)}), 0.6, "plan_invalid", "Kp must be non-zero"),
    (dict(lockout=30.0, last_change_t=80.0), 0.6, "lockout", "10 s of 30 s left"),
])
def test_refusals_with_reason(kw, r, category, words):
    d = check_setpoint(r, ctx(**kw))
    assert d.status == "refused" and d.category == category and not d.ok
    assert words in d.reason, d.reason
    codec.encode("setpoint_reply", reply_message(d, LOOP, t=100.0))


def test_range_check_comes_before_model_and_feasibility():
    d = check_setpoint(5.0, ctx(pv_range=(0.0, 1.0), models={}))
    assert d.category == "out_of_range"


def test_lockout_ends_and_does_not_hold_automatic_sources():
    assert check_setpoint(0.6, ctx(lockout=30.0, last_change_t=70.0)).status == "accepted"
    assert check_setpoint(0.6, ctx(lockout=30.0, last_change_t=80.0),
                          apply_lockout=False).status == "accepted"
    # A lock-out refusal still says what the plan would be.
    d = check_setpoint(0.6, ctx(lockout=30.0, last_change_t=90.0))
    assert d.category == "lockout" and d.plan.ok


def test_rest_point_from_status_at_rest_in_transient_and_before_samples():
    st = {"loop": LOOP, "seq": 1, "t": 5.0, "mode": "REGULATING", "pv": 0.51, "sp": 0.5,
          "mv": 0.49, "counters": {}}
    assert rest_from_status(st) == RestPoint(0.51, 0.49, "controller status")
    plan = {"t2": 1.0, "t4": 2.0, "t5": 3.0, "first_bound": 1.0, "second_bound": 0.0,
            "mf": 0.65, "r0": 0.5, "r": 0.65}
    rp = rest_from_status({**st, "mode": "BANG1", "plan": plan})
    assert (rp.r0, rp.m0) == (0.65, 0.65) and "transient" in rp.note
    assert rest_from_status({**st, "t": None, "pv": None, "mv": None}) is None
    # With the controller's estimate: its filtered PV, not the noisy sample.
    est = {"x1": 0.49, "x2": 0.49, "d": 0.0, "d_sd": 0.0, "innovation": 0.01,
           "innovation_sd": 0.01, "pv_hat": 0.5, "pv_sd": 0.001}
    assert rest_from_status({**st, "estimate": est}) == RestPoint(
        0.5, 0.49, "controller status, estimated PV")


def test_rest_point_while_the_pid_recovers_is_the_set_point_at_its_steady_mv():
    """After an aborted transient the PID drives the MV at its bound: the MV now is no
    rest MV (the water tank: 2 kW at 73.49 degF made 75.6 degF look infeasible, mf
    2.02 kW, when it needs 1.29 kW); the controller's fallback MV is the one for sp."""
    m = SOPDT(12.09, 151.8, 0.5336, 0.1627)
    st = {"loop": LOOP, "seq": 1, "t": 300.0, "mode": "REGULATING", "pv": 73.49,
          "sp": 75.3, "mv": 2.0, "fallback": 1.2654, "counters": {}}
    assert rest_from_status(st) == RestPoint(75.3, 1.2654,
                                             "set point and the controller's steady MV for it")
    c = Context(LOOP, mv_min=0.0, mv_max=2.0, models={"up": m, "down": m}, t=300.0,
                rest=rest_from_status(st))
    d = check_setpoint(75.6, c)
    assert d.status == "accepted" and abs(d.plan.mf - (1.2654 + 0.3 / 12.09)) < 1e-9, d
    old = rest_from_status({**st, "fallback": None})          # without it: the MV now
    assert old == RestPoint(73.49, 2.0, "controller status")
    assert check_setpoint(75.6, Context(LOOP, mv_min=0.0, mv_max=2.0, models={"up": m},
                                        t=300.0, rest=old)).category == "infeasible"
    assert rest_from_status({**st, "mode": "MANUAL"}).r0 == 73.49  # the operator's MV


def test_controller_busy_from_status():
    st = {"loop": LOOP, "mode": "REGULATING", "condition": "OK"}
    assert controller_busy(st) is None
    assert "identifying" in controller_busy({**st, "identifying": True})
    assert "identifying" in controller_busy({**st, "mode": "STEP_TEST"})
    assert "BAD" in controller_busy({**st, "condition": "BAD"})


def test_identifying_the_refusal_says_how_long_to_wait_before_no_model():
    """While the step test runs nothing is known (no model yet): the refusal is the
    controller's, with the wait it reports in plant time and, realtime, wall time."""
    from supervisor.validation import observe_status
    st = {"loop": LOOP, "t": 64.0, "mode": "STEP_TEST", "condition": "OK", "pv": 0.5,
          "mv": 0.5, "sp": 0.5, "identifying": True, "models": None,
          "identification": {"phase": "step", "elapsed": 41.0, "expected": 120.0,
                             "accept_in": 80.0, "accept_at_least": 159.0, "speed": 30.0}}
    c = ctx(models={})
    observe_status(c, st)
    d = check_setpoint(0.6, c)
    assert d.category == "controller_busy", d
    assert "80 s plant time, ~2.7 s wall at 30x" in d.reason and "41 of ~120 s" in d.reason
    del st["identification"]["speed"]                       # lockstep: plant time only
    observe_status(c, st)
    assert check_setpoint(0.6, c).reason.endswith("set points accepted in ~80 s plant time")


def test_decode_request_returns_request():
    msg, bad = decode_request(req(r=1, request_id="x"), LOOP)
    assert bad is None and msg["r"] == 1.0 and isinstance(msg["r"], float)


def test_request_log_record_and_file(tmp_path):
    path = tmp_path / "req.jsonl"
    log = RequestLog(str(path))
    good = validate_request(req(r=0.65, source="op"), ctx())
    bad = validate_request(b"nope", ctx())
    log.write(record(good, LOOP, "operator", t=100.0, seq=3))
    log.write(record(bad, LOOP, "operator", t=None, seq=None))
    log.close()
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert [x["status"] for x in lines] == ["accepted", "invalid"]
    assert lines[0]["r"] == 0.65 and lines[0]["seq"] == 3 and lines[0]["t2"] > 0
    assert lines[1]["r"] is None and lines[1]["category"] == "not_json" and lines[1]["reason"]
    assert all({"time", "t", "source", "origin", "reason"} <= set(x) for x in lines)


@pytest.mark.parametrize("parse,text,value", [
    (options.parse_schedule, "0:0.5, 20:0.6", [(0.0, 0.5), (20.0, 0.6)]),
    (options.parse_price_schedule, "0:2:1e-3,3600:2:3e-3",
     [(0.0, 2.0, 1e-3), (3600.0, 2.0, 3e-3)]),
    (options.parse_model, "1,20,0.5,0.1", SOPDT(1.0, 20.0, 0.5, 0.1)),
    (options.parse_model, "-2,20,0.5,0.1,0.2", SOPDT(-2.0, 20.0, 0.5, 0.1, 0.2)),
    (options.parse_range, "-5:5", (-5.0, 5.0)),
])
def test_option_parsers(parse, text, value):
    assert parse(text) == value


@pytest.mark.parametrize("parse,text,words", [
    (options.parse_schedule, "", "empty"),
    (options.parse_schedule, "10:0.5,5:0.6", "increasing"),
    (options.parse_schedule, "10", "T:SP"),
    (options.parse_schedule, "-1:0.5", ">= 0"),
    (options.parse_schedule, "0:nan", "finite"),
    (options.parse_price_schedule, "0:2", "T:VALUE:COOLANT_COST"),
    (options.parse_model, "1,20,0.5", "KP,T,B,D"),
    (options.parse_model, "0,20,0.5,0.1", "Kp must be non-zero"),
    (options.parse_model, "1,x,0.5,0.1", "not a number"),
    (options.parse_range, "1:1", "LO < HI"),
    (options.parse_range, "1", "LO:HI"),
])
def test_option_parsers_reject_with_reason(parse, text, words):
    with pytest.raises(ValueError, match=words):
        parse(text)
