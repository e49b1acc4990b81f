"""The controller service's parts that need no Zenoh: sample order and watchdog
(controller.arrivals), the outbox, and the transient recorder (controller.recording)."""
import json

import pytest

from controller.arrivals import Arrival, Condition, SampleOrder, Watchdog
from controller.outbox import Outbox
from controller.recording import PREROLL, Recorder
from schemas import codec
from schemas.mcaplog import is_complete, read_messages, read_record

LOOP = "L"
UNITS = {"pv_units": "K", "mv_units": "cc/s"}


# -- arrivals -----------------------------------------------------------------------------

def test_sample_order_places_each_sample_against_the_last_answer():
    order = SampleOrder(1e-9)
    assert order.classify(5, 0.5, None, False, 0.5) is Arrival.FIRST
    order.answered(5, 0.5, 0.7, b"mv5")
    assert order.classify(5, 0.5, None, False, 0.7) is Arrival.RESENT
    assert order.classify(6, 0.6, None, False, 0.7) is Arrival.NEXT
    assert order.classify(4, 0.4, None, False, 0.7) is Arrival.STALE      # late
    assert order.classify(4, 0.6, None, False, 0.7) is Arrival.STALE      # seq older
    assert order.classify(0, 0.0, None, False, 0.7) is Arrival.RESTART    # seq 0 again
    assert order.classify(4, 0.4, None, True, 0.7) is Arrival.RESTART     # after a gap
    assert order.last == (5, 0.5, b"mv5")
    order.forget()
    assert order.classify(6, 0.6, None, False, 0.7) is Arrival.FIRST


def test_after_a_gap_a_held_mv_none_of_our_recent_answers_is_foreign():
    order = SampleOrder(1e-9)
    n = SampleOrder.RECENT + 1
    mvs = [0.1 + 0.5 * i / n for i in range(n)]          # a slow ramp, as a PID's MV
    for i, mv in enumerate(mvs):
        order.answered(i, 0.1 * i, mv, b"", fallback=mv - 0.01)
    # Ours: the latest, or any answer or fallback of the recent ones (on a loaded host
    # the plant holds answers that reached it late: 18 back was measured), or now's.
    for held in (mvs[-1], mvs[-2], mvs[-19], mvs[1], mvs[-19] - 0.01, 0.9):
        assert order.classify(n + 5, 9e3, held, True, 0.9) is Arrival.NEXT, held
    assert order.classify(n + 5, 9e3, mvs[0], True, 0.9) is Arrival.FOREIGN  # fell out
    assert order.classify(n + 5, 9e3, 0.05, True, 0.9) is Arrival.FOREIGN    # never ours
    assert order.classify(n + 5, 9e3, 0.05, False, 0.9) is Arrival.NEXT  # no gap: not asked
    assert order.classify(n + 5, 9e3, None, True, 0.9) is Arrival.NEXT   # not said
    assert SampleOrder(1e-9, check_held=False).classify(0, 0.0, 0.1, True, 0.9) \
        is Arrival.FIRST
    own = SampleOrder(1e-9, check_held=False)     # the controller's own fail-safe decides
    own.answered(0, 0.0, 0.4, b"")
    assert own.classify(1, 0.1, 0.1, True, 0.4) is Arrival.NEXT


def test_watchdog_bad_after_the_timeout_ok_at_the_next_sample():
    w = Watchdog(0.5, now=100.0)
    assert w.condition is Condition.WAITING and w.condition == "WAITING"
    assert w.check(100.4) is None
    assert w.check(100.6) == pytest.approx(0.6) and w.condition is Condition.BAD
    assert w.check(101.0) is None                     # trips once
    assert w.seen(101.0) and w.condition == "OK"
    assert not w.seen(101.1) and w.age(101.3) == pytest.approx(0.2)
    assert w.age(101.0) == 0.0


# -- outbox -------------------------------------------------------------------------------

class _File:
    def __init__(self):
        self.written = []

    def write(self, kind, data, t):
        self.written.append((kind, data, t))


def test_outbox_numbers_each_kind_encodes_publishes_and_records_the_same_bytes():
    sent, f = [], _File()
    out = Outbox(LOOP, lambda name, data: sent.append((name, data)))
    ev = {"kind": "transient_aborted", "t": 1.5, "reason": "test"}
    a = out.send("transient_event", ev, [f, None])
    b = out.send("transient_event", dict(ev, t=2.0))
    m = out.send("model_update", {"t": 2.0, "direction": "both", "source": "config",
                                  "reason": "", "model": {"Kp": 1.0, "T": 20.0, "b": 0.5,
                                                          "d": 0.1, "a": 0.0}})
    assert (a["seq"], b["seq"], m["seq"]) == (1, 2, 1)
    assert list(a)[:2] == ["loop", "seq"] and a["loop"] == LOOP
    assert [n for n, _ in sent] == ["event", "event", "model"]
    assert f.written == [("transient_event", sent[0][1], 1.5)]
    assert json.loads(sent[0][1]) == a
    with pytest.raises(codec.WireError):            # checked against its schema
        out.send("transient_event", {"kind": "transient_aborted", "t": -1.0})


# -- recorder -----------------------------------------------------------------------------

def _sample(seq, t, pv=0.5, mv=0.5):
    return (t, codec.encode("pv_sample", {"loop": LOOP, "seq": seq, "t": t, "pv": pv}),
            codec.mv_command_encoder(LOOP)(seq, t, mv))


def _setpoint(r, seq=3):
    return codec.encode("setpoint", {"loop": LOOP, "seq": seq, "r": r, "source": "test"})


def test_a_record_opens_with_the_preroll_then_the_set_point_that_started_it(tmp_path):
    said = []
    rec = Recorder(tmp_path, LOOP, UNITS, said.append)
    for i in range(PREROLL + 5):
        rec.remember(_sample(i, 0.1 * i))
        assert rec.preroll_full == (i >= PREROLL - 1)
    sp = _setpoint(0.65)
    rec.setpoint(sp)
    t0 = 0.1 * (PREROLL + 5)
    lg = rec.open(0.5, 0.65, t0)
    assert rec.file is lg and rec.path == lg.path and lg.path.parent == tmp_path / LOOP
    first = _sample(PREROLL + 5, t0, mv=1.0)
    assert rec.add(first)
    rec.setpoint(_setpoint(0.7, 4))
    rec.replanned(t0 + 1.0)
    rec.replanned(t0 + 2.0)                        # written once
    assert rec.take() is lg and rec.file is None and rec.path is None
    assert not rec.add(first) and not said
    lg.close()
    msgs = list(read_messages(lg.path))
    kinds = [m.kind for m in msgs]
    assert kinds[:2 * PREROLL] == ["pv_sample", "mv_command"] * PREROLL
    assert kinds[2 * PREROLL:] == ["setpoint", "pv_sample", "mv_command", "setpoint"]
    assert msgs[0].msg["seq"] == 5                 # the last PREROLL samples
    assert msgs[2 * PREROLL].msg == json.loads(sp)
    assert [m.msg["r"] for m in msgs if m.kind == "setpoint"] == [0.65, 0.7]
    assert read_record(lg.path)["t"].size == PREROLL + 1
    assert is_complete(lg.path)


def test_a_change_without_a_set_point_message_gets_one_and_a_step_test_none(tmp_path):
    rec = Recorder(tmp_path, LOOP, UNITS, lambda text: None)
    rec.open(0.6, 0.5, 12.5)
    rec.take().close()
    step = rec.open(0.5, None, 20.0)
    assert step.path.name.split("-", 3)[3] == "steptest-0.5.mcap"
    rec.take().close()
    first, second = sorted((tmp_path / LOOP).glob("*.mcap"), key=lambda p: "steptest" in p.name)
    (sp,) = [m.msg for m in read_messages(first) if m.kind == "setpoint"]
    assert sp == {"loop": LOOP, "seq": 0, "r": 0.5, "t": 12.5, "source": "controller"}
    assert not [m for m in read_messages(second) if m.kind == "setpoint"]


def test_only_the_last_sample_of_a_record_goes_into_it_when_the_record_ends(tmp_path):
    class Tr:
        t = [1.0, 1.1]
    rec = Recorder(tmp_path, LOOP, UNITS, lambda text: None)
    rec.open(0.5, 0.6, 1.0)
    done = {"kind": "transient_done", "transient": Tr()}
    assert not rec.add_last(_sample(3, 1.2), done)
    assert rec.add_last(_sample(2, 1.1), done)
    assert not rec.add_last(_sample(2, 1.1), {"kind": "step_test_done",
                                               "record": ([], [], [])})


def test_abort_counts_and_a_failed_file_is_said_once_and_counted(tmp_path):
    said = []
    rec = Recorder(tmp_path, LOOP, UNITS, said.append)
    assert not rec.abort()
    lg = rec.open(0.5, 0.6, 1.0)
    assert rec.abort() and rec.file is None and lg.closed
    assert rec.counters == {"transients_aborted": 1, "log_errors": 0}
    (tmp_path / "blocked").write_text("")          # runs "directory" is a file
    bad = Recorder(tmp_path / "blocked", LOOP, UNITS, said.append)
    lg = bad.open(0.5, 0.6, 1.0)
    assert lg.error and bad.add(_sample(0, 1.0))   # still "open": writes are dropped
    bad.flush()
    bad.flush_idle()
    assert bad.counters["log_errors"] == 1 and len(said) == 1
    assert "given up" in said[0]
