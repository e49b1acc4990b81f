"""The plant service's logic without Zenoh: its parts, and the loop driven by a made-up
clock (monotonic wall s passed in), checked against the wire schemas and an in-process
plant."""
from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.catalog import make_plant
from plant_sim.commands import Commands
from plant_sim.config import PlantServiceConfig
from plant_sim.loop import PlantLoop, Samples
from plant_sim.mv_watchdog import Condition, MvSource, MvWatchdog
from plant_sim.timing import LATENCY_BINS, LATENCY_WINDOW, Deadlines, Delays
from runtime.reporting import Rejections, StatusPacer
from schemas import codec

CATS = codec.CATEGORIES


def _commands() -> Commands:
    return Commands(Rejections(("mv_command",), CATS))


# -- parts ------------------------------------------------------------------------------

@pytest.mark.parametrize("failsafe,lockstep", [(None, True), (1.7, False), (-3.0, True)])
def test_watchdog_times_out_once_then_holds_or_goes_to_the_clipped_failsafe(failsafe,
                                                                           lockstep):
    w = MvWatchdog(0.4, 0.0, 1.0, timeout=0.5, failsafe=failsafe, lockstep=lockstep)
    assert (w.condition, w.source, w.mv, w.last_valid) == (
        Condition.WAITING, MvSource.INITIAL, 0.4, None)
    assert not w.check(100.0)                    # no MV yet: waiting, not a timeout
    assert w.valid(0.8, 10.0) and not w.valid(0.9, 10.2)   # a change only the first time
    assert w.held(0.9) == 0.9 and w.held(1.4) == 1.0 and w.mv == 1.0
    assert not w.check(10.7)                     # exactly the timeout: not yet
    assert w.check(10.71) and not w.check(20.0)  # once per episode
    assert w.condition == Condition.MV_TIMEOUT and w.timeouts == 1
    assert w.stalls == (1 if lockstep else 0)
    if failsafe is None:
        assert (w.source, w.mv, w.command) == (MvSource.HOLD, 1.0, 0.9)
    else:
        clipped = min(max(failsafe, 0.0), 1.0)
        assert (w.source, w.mv, w.command) == (MvSource.FAILSAFE, clipped, clipped)
    assert w.valid(0.3, 21.0) and w.condition == Condition.RUNNING
    w.stop()
    assert w.condition == Condition.STOPPED and not w.check(1e9)


def test_commands_lockstep_takes_only_the_pending_answer():
    c = _commands()
    assert c.take_lockstep(3, 3) and not c.take_lockstep(2, 3) and not c.take_lockstep(4, 3)
    c.ignore()
    assert (c.received, c.accepted, c.stale, c.late) == (4, 1, 3, 0)


def test_commands_realtime_window_late_answers_and_latency():
    c = _commands()
    assert c.take_realtime(5, 5, now=10.003, sent=10.0)          # in time
    assert not c.take_realtime(5, 6, 10.1, 10.05)               # already taken
    assert c.take_realtime(6, 7, 10.2, 10.19)                   # newer, but late
    assert not c.take_realtime(8, 7, 10.2, 10.19)               # not published yet
    assert (c.received, c.accepted, c.stale, c.late) == (4, 2, 2, 1)
    assert sum(c.latency.hist) == 1 and c.latency.hist[3] == 1  # 3 ms: (2, 5] ms


def test_commands_rejections_by_category_with_the_bare_last_reason():
    c = _commands()
    c.reject("schema", "mv: expected a number", 1.0)
    c.reject("not_json", "not UTF-8", 1.1)
    assert c.rejections.by_category() == {**dict.fromkeys(CATS, 0), "schema": 1,
                                          "not_json": 1}
    assert c.rejections.last_reason == "not UTF-8" and c.received == 2 and c.accepted == 0


def test_delays_histogram_max_and_percentile():
    d = Delays()
    assert d.p99() is None and d.max == 0.0
    for x in (0.0, 0.0005, 0.0007, 0.3, 2.0):
        d.add(x)
    assert d.hist[0] == 2 and d.hist[1] == 1 and d.hist[9] == 1 and d.hist[-1] == 1
    assert d.max == 2.0 and sum(d.hist) == 5
    assert d.p99() == pytest.approx(float(np.percentile([0, 0.0005, 0.0007, 0.3, 2.0], 99)))
    for _ in range(LATENCY_WINDOW):
        d.add(0.001)
    assert d.p99() == 0.001 and sum(d.hist) == 5 + LATENCY_WINDOW   # window vs totals
    assert len(d.hist) == len(LATENCY_BINS)


def test_deadlines_do_not_drift_and_count_missed_ones():
    dl = Deadlines(0.02)
    dl.start(100.0, phase=0.5)
    assert dl.deadline == pytest.approx(100.03)
    late = [0.001, 0.0, 0.025, 0.0003]          # the third misses (over one period)
    for k, x in enumerate(late, 1):
        assert dl.deadline == 100.0 + 0.5 * 0.02 + k * 0.02   # absolute: t0 + k period
        dl.step_started(dl.deadline + x)
    assert dl.missed == 1 and dl.lateness.max == pytest.approx(0.025)
    assert sum(dl.lateness.hist) == 4


def test_samples_offer_first_on_a_match_and_repeat_exactly():
    p = make_plant("normalized")
    s = Samples(p, now=0.0)
    assert s.offer(0.1, matching=False, period=0.2) is None     # nobody to send it to
    assert s.offer(0.2, True, 0.2) == (0, 0.0, p.pv)
    assert s.offer(0.3, True, 0.2) is None                      # within the period
    assert s.offer(0.4, True, 0.2) == (0, 0.0, p.pv, None, None, True)
    assert s.offer(0.45, False, 0.2) is None
    assert s.offer(0.46, True, 0.2) is not None                 # a subscriber appeared
    step = s.stepped(0.005, 0.51, 1.0, True, 0.5)
    assert step == (1, 0.005, 0.51, 1.0, True)
    assert s.again(0.6) == (*step, True)
    assert (s.published, s.resent, s.saturated_steps, s.sent) == (2, 3, 1, 0.6)


# -- the loop ---------------------------------------------------------------------------

def _loop(mode="lockstep", **cfg):
    p = make_plant("normalized")
    mv0 = p.steady_mv(p.scenario.r0)
    cfg = PlantServiceConfig(loop="t1", mode=mode, dt=0.005, **cfg)
    return PlantLoop(p, cfg, mv0, now=50.0, rejections=Rejections(("mv_command",), CATS),
                     pacer=StatusPacer(cfg.status_period, min_gap=0.0)), mv0


def _write(sample) -> dict:
    """The sample as it goes on the wire, read back."""
    return codec.decode("pv_sample", codec.pv_sample_encoder("t1")(*sample), "t1")


def test_lockstep_loop_matches_the_plant_and_its_messages_are_valid():
    n = 40
    loop, mv0 = _loop(duration=n * 0.005, mv_timeout=0.5, failsafe=0.2)
    ref = make_plant("normalized")
    assert loop.begin(50.0) is None and loop.pacer.due(50.0)
    assert loop.awaiting_answer and loop.offer(50.01, True) == (0, 0.0, ref.pv)
    now, out = 50.01, []
    for k in range(n):
        mv = 0.5 + 0.8 * math.sin(k / 3.0)
        assert loop.take({"seq": k + 1, "mv": mv}, now) is None          # not pending
        sample = _write(loop.take({"seq": k, "mv": mv}, now))
        assert sample["pv"] == ref.step(0.005, mv) and sample["t"] == ref.t
        assert sample["mv_applied"] == min(max(mv, 0.0), 1.0)
        assert sample["saturated"] is ref.saturated
        out.append(sample)
        now += 0.001
    assert loop.finished and loop.done and not loop.awaiting_answer
    loop.take({"seq": n, "mv": 0.5}, now)                    # after the end: stale
    st = loop.status(now)
    codec.encode("plant_status", st)
    c = st["counters"]
    assert (c["samples"], c["mv_accepted"], c["mv_stale"], c["mv_received"]) == (
        n + 1, n, n + 1, 2 * n + 1)
    assert c["saturated"] == sum(s["saturated"] for s in out)
    assert st["condition"] == "running" and st["mv_source"] == "controller"
    assert st["wall_time"] == pytest.approx(now - 50.0) and "speed" not in st
    d = loop.description()
    codec.encode("plant_description", d)
    assert d["state"] == ref.state.tolist() and d["seq"] == n and d["speed"] is None
    assert all(k not in d["extra"] for k in ("name", "t", "mv_min"))


def test_lockstep_loop_stalls_on_a_timeout_and_resumes():
    loop, mv0 = _loop(mv_timeout=0.5, failsafe=0.2, resend_period=0.2)
    loop.begin(0.0)
    loop.offer(0.0, True)
    loop.take({"seq": 0, "mv": 0.7}, 1.0)
    loop.status_sent(1.0)
    assert not loop.awaiting_answer
    loop.watch(1.5)
    assert not loop.pacer.due(1.5) and not loop.awaiting_answer
    loop.watch(1.51)
    st = loop.status(1.51)
    assert (st["condition"], st["mv_source"], st["mv"]) == ("mv_timeout", "failsafe", 0.2)
    assert st["counters"]["stalls"] == 1 and loop.pacer.due(1.51)
    assert loop.awaiting_answer
    resent = loop.offer(1.52, True)
    assert resent[0] == 1 and resent[3] == 0.7 and resent[-1] is True
    assert loop.take({"seq": 1, "mv": 0.4}, 1.6)[0] == 2
    assert loop.status(1.6)["condition"] == "running"


def test_realtime_loop_applies_the_latest_command_at_each_deadline():
    loop, mv0 = _loop("realtime", speed=2.0, mv_timeout=0.05, failsafe=0.1)
    assert loop.begin(10.0, phase=0.25) == (0, 0.0, loop.plant.pv)
    ref = make_plant("normalized")
    for k in range(1, 6):
        now = loop.deadlines.deadline + 0.0004
        expected_mv = mv0 if k == 1 else 0.9
        sample = _write(loop.tick(now))
        assert sample["mv_applied"] == expected_mv
        assert sample["pv"] == ref.step(0.005, expected_mv)
        loop.take({"seq": k, "mv": 0.9}, now + 0.002)         # answers in time
    loop.take({"seq": 4, "mv": 0.3}, now + 0.003)              # older: stale
    loop.watch(now + 0.06)                                     # silence: fail-safe
    assert _write(loop.tick(loop.deadlines.deadline))["mv_applied"] == 0.1
    st = loop.status(now + 0.07)
    codec.encode("plant_status", st)
    assert st["speed"] == 2.0 and st["counters"]["timeouts"] == 1
    assert st["counters"]["mv_late"] == 0 and sum(st["mv_latency_hist"]) == 5
    assert sum(st["lateness_hist"]) == 6 and st["lateness_p99"] >= 0
    assert st["mv_latency_p99"] == pytest.approx(0.002)


def test_a_failed_loop_stops_and_says_so_at_once():
    loop, _ = _loop()
    loop.begin(0.0)
    loop.status_sent(0.0)
    loop.stop(finished=True)
    assert loop.finished and loop.done and loop.pacer.due(0.001)
    assert loop.status(0.001)["condition"] == "stopped"
    loop.take({"seq": 0, "mv": 0.5}, 0.002)
    assert loop.counters()["mv_stale"] == 1
