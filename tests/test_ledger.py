"""supervisor.ledger and the status-mirroring functions of supervisor.validation: the
supervisor's bookkeeping, without Zenoh."""
from controller.models import SOPDT
from supervisor.ledger import MAX_SEQ, Ledger
from supervisor.validation import (ACCEPTED, REFUSED, Context, Decision, observe_model,
                                   observe_status)


def test_set_points_are_numbered_upward_and_the_last_one_remembered():
    book = Ledger("L1", first_seq=MAX_SEQ - 1)
    d = Decision(ACCEPTED, "ok", r=0.6, request_id="abc")
    msg = book.setpoint(d, "operator", t=12.5)
    assert msg == {"loop": "L1", "seq": MAX_SEQ - 1, "r": 0.6, "source": "operator",
                   "t": 12.5, "request_id": "abc"}
    assert book.published(msg, 12.5) == MAX_SEQ - 1
    assert book.seq == MAX_SEQ                               # and it stays there
    book.published(book.setpoint(d, "operator", None), None)
    assert book.seq == MAX_SEQ and book.counters["published"] == 2
    assert book.last_setpoint == {"seq": MAX_SEQ, "r": 0.6, "source": "operator", "t": None}


def test_decisions_are_counted_by_origin_and_said_in_one_line():
    book = Ledger("L1", 1)
    line = book.decided(Decision(ACCEPTED, "t2=1 s", r=0.6, source="alice"), "operator", 7)
    assert line == "request from operator 'alice': r=0.6: accepted seq=7: t2=1 s"
    book.decided(Decision(REFUSED, "lock-out", "lockout", r=0.7), "schedule", None)
    book.decided(Decision(ACCEPTED, "fine", r=0.7), "schedule", 8)
    c = book.counters
    assert (c["requests"], c["accepted"], c["refused"], c["auto_refused"]) == (1, 1, 0, 1)
    assert book.last_decision["origin"] == "schedule" and book.last_decision["status"] == ACCEPTED
    assert "1 requests (1 accepted" in book.summary({})


def test_controller_status_is_mirrored_and_only_changes_are_said():
    ctx = Context("L1")
    m = SOPDT(1.0, 20.0, 0.5, 0.1)
    status = {"t": 5.0, "mode": "REGULATING", "pv": 0.5, "mv": 0.5, "condition": "OK",
              "models": {"up": m.to_dict(), "down": m.to_dict()}}
    lines = observe_status(ctx, status)
    assert ctx.t == 5.0 and ctx.rest.r0 == 0.5 and ctx.models == {"up": m, "down": m}
    assert lines == [f"model up from controller status: {m}",
                     f"model down from controller status: {m}"]
    assert observe_status(ctx, {**status, "t": 4.0}) == []   # nothing new; time never rewinds
    assert ctx.t == 5.0
    assert observe_status(ctx, {**status, "identifying": True})[0].startswith("controller busy")
    assert observe_status(ctx, status) == ["controller ready for set points"]
    slower = SOPDT(1.0, 30.0, 0.5, 0.1)
    assert observe_model(ctx, "both", slower, "refit") == f"model up/down from refit: {slower}"
    assert observe_model(ctx, "up", slower, "refit") is None
