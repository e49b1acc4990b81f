"""The fallback MV on the wire and the plant's MV-timeout policy (issue 12, item 1).

The watchdog's policies and the defaults as pure logic; then a real plant process on a
free loopback port fed ``mv_command``s that carry a ``fallback`` by a test client that
then stops: the plant goes to the fallback (policy ``fallback``, the default), the last
MV (``hold``) or the configured MV (``failsafe``) within its timeout, and says so; a
lockstep plant waits and says so; a malformed fallback is counted and never applied.
"""
from __future__ import annotations

import json
import math
import threading
import time

import pytest

from plant_sim.catalog import make_plant
from plant_sim.config import PlantServiceConfig, default_mv_timeout
from plant_sim.loop import PlantLoop
from plant_sim.mv_watchdog import Condition, MvSource, MvWatchdog, OnTimeout, timeout_policy
from runtime import sitefile
from runtime.reporting import Rejections, StatusPacer
from schemas import codec
from test_plant_service import LOOP, Controller, plant_process, zsession


# -- the watchdog, pure ------------------------------------------------------------------

def _timed_out(policy, failsafe=None, lockstep=False, fallbacks=(0.3,)) -> MvWatchdog:
    """A watchdog on MV limits [0, 1] that took MV 0.9 with each of ``fallbacks`` in turn
    (None: a command without one), then heard nothing for longer than its 0.5 s."""
    w = MvWatchdog(0.4, 0.0, 1.0, timeout=0.5, failsafe=failsafe, lockstep=lockstep,
                   on_timeout=policy)
    for i, fb in enumerate(fallbacks):
        w.valid(0.9, 10.0 + i, fb, "BANG1")
        w.held(0.9)
    assert w.check(10.0 + len(fallbacks) + 0.01)
    return w


@pytest.mark.parametrize("policy, failsafe, fallbacks, source, mv", [
    (None, None, (0.3,), MvSource.FALLBACK, 0.3),           # the default policy
    ("fallback", None, (0.3, None), MvSource.FALLBACK, 0.3),    # kept without a new one
    ("fallback", None, (0.3, 0.7), MvSource.FALLBACK, 0.7),     # the latest one
    ("fallback", None, (1.6,), MvSource.FALLBACK, 1.0),     # clipped like an MV
    ("fallback", None, (None,), MvSource.HOLD, 0.9),        # none received yet: hold
    ("hold", None, (0.3,), MvSource.HOLD, 0.9),
    ("failsafe", 0.1, (0.3,), MvSource.FAILSAFE, 0.1),
    (None, -2.0, (0.3,), MvSource.FAILSAFE, 0.0),           # --failsafe alone, clipped
])
def test_the_timeout_goes_where_the_policy_says(policy, failsafe, fallbacks, source, mv):
    w = _timed_out(policy, failsafe, fallbacks=fallbacks)
    assert (w.condition, w.source, w.mv, w.command) == (Condition.MV_TIMEOUT, source, mv, mv)
    received = [f for f in fallbacks if f is not None]
    assert w.fallback == (received[-1] if received else None)      # as received
    assert not w.waiting_for_mv and (w.timeouts, w.stalls) == (1, 0)
    assert w.valid(0.5, 20.0) and (w.condition, w.source) == (Condition.RUNNING,
                                                             MvSource.CONTROLLER)


@pytest.mark.parametrize("policy, failsafe, fallbacks, words", [
    ("fallback", None, (0.91,),
     "MV timeout after 0.5 s: fallback MV 0.91 (the controller's fallback for its plan)"),
    ("fallback", None, (None,), "holding the last MV 0.9 (policy fallback, but no fallback "
                                "received yet)"),
    ("hold", None, (0.3,), "holding the last MV 0.9 (policy hold)"),
    ("failsafe", 0.1, (0.3,), "fail-safe MV 0.1 (policy failsafe)"),
])
def test_the_timeout_says_which_mv_and_why(policy, failsafe, fallbacks, words):
    assert words in _timed_out(policy, failsafe, fallbacks=fallbacks).describe_timeout()


def test_a_lockstep_timeout_waits_and_says_so():
    w = _timed_out("fallback", lockstep=True)
    assert w.waiting_for_mv and w.stalls == 1 and w.source == MvSource.FALLBACK
    assert "simulated time stands still, waiting for an MV" in w.describe_timeout()
    w.valid(0.5, 30.0)
    assert not w.waiting_for_mv


def test_the_policy_and_its_failsafe_mv_go_together():
    assert timeout_policy(None, None) == OnTimeout.FALLBACK
    assert timeout_policy(None, 0.2) == OnTimeout.FAILSAFE       # old command lines
    for policy, failsafe, words in (("failsafe", None, "needs a fail-safe MV"),
                                    ("hold", 0.2, "only by on_timeout failsafe"),
                                    ("fallback", 0.2, "only by on_timeout failsafe"),
                                    ("panic", None, "must be one of")):
        with pytest.raises(ValueError, match=words):
            timeout_policy(policy, failsafe)


def test_the_mv_timeout_defaults():
    # Realtime: three sample periods of wall time, at least 0.5 s; at speed 20 and dt
    # 1 s an extreme MV runs on for 0.5 s of wall time (10 s of plant time), not 2 s.
    assert default_mv_timeout("realtime", 1.0, 20.0) == 0.5
    assert default_mv_timeout("realtime", 1.0, 1.0) == 3.0
    assert default_mv_timeout("realtime", 0.2, 0.1) == pytest.approx(6.0)
    assert default_mv_timeout("lockstep", 1.0, 20.0) == 2.0
    assert PlantServiceConfig("a", mode="realtime", dt=1.0, speed=20.0).mv_timeout == 0.5
    assert PlantServiceConfig("a", mode="realtime", dt=1.0, speed=20.0,
                              mv_timeout=4.0).mv_timeout == 4.0       # explicit wins
    cfg = PlantServiceConfig("a")
    assert (cfg.mv_timeout, cfg.on_timeout) == (2.0, "fallback")
    assert PlantServiceConfig("a", failsafe=0.1).on_timeout == "failsafe"


def _realtime_loop(dt, speed):
    """A realtime plant loop of the normalized plant, started at wall time 0."""
    p = make_plant("normalized")
    cfg = PlantServiceConfig(loop="t1", mode="realtime", dt=dt, speed=speed)
    loop = PlantLoop(p, cfg, p.steady_mv(p.scenario.r0), now=0.0,
                     rejections=Rejections(("mv_command",), codec.CATEGORIES),
                     pacer=StatusPacer(cfg.status_period, min_gap=0.0))
    loop.begin(0.0)
    return p, cfg, loop


def test_the_loop_passes_each_fallback_and_reports_it():
    p, cfg, loop = _realtime_loop(0.005, 2.0)
    st = codec.decode("plant_status", codec.encode("plant_status", loop.status(0.0)))
    assert (st["on_timeout"], st["fallback"], st["waiting_for_mv"]) == ("fallback", None, False)
    loop.tick(loop.deadlines.deadline)
    loop.take({"seq": 1, "mv": 1.0, "mode": "BANG1", "fallback": 0.35}, 0.01)
    assert loop.watch(0.01 + cfg.mv_timeout) is None            # exactly the timeout
    said = loop.watch(0.02 + cfg.mv_timeout)
    assert said == ("loop t1: MV timeout after 0.5 s: fallback MV 0.35 "
                    "(the controller's fallback for its plan)")
    sample = loop.tick(loop.deadlines.deadline)
    assert sample[3] == 0.35                                     # mv_applied
    st = codec.decode("plant_status", codec.encode("plant_status", loop.status(1.0)))
    assert (st["condition"], st["mv_source"], st["mv"], st["fallback"]) == (
        "mv_timeout", "fallback", 0.35, 0.35)
    assert codec.encode("plant_description", loop.description())
    assert loop.description()["on_timeout"] == "fallback"


# -- options and site keys -------------------------------------------------------------

@pytest.mark.parametrize("argv, words", [
    (["--on-timeout", "failsafe"], "--on-timeout failsafe needs --failsafe MV"),
    (["--on-timeout", "hold", "--failsafe", "0.2"], "--on-timeout failsafe only"),
    (["--on-timeout", "panic"], "invalid choice"),
])
def test_bad_policy_options_are_one_line_usage_errors(argv, words, capsys):
    from plant_sim.cli import main

    assert main(["--plant", "normalized", "--loop", "t1", *argv]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1 and "Traceback" not in err


def test_help_says_the_policy_and_the_defaults(capsys):
    from plant_sim.cli import main

    assert main(["--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    for words in ("--on-timeout {fallback,hold,failsafe}", "max(0.5, 3 dt / speed)",
                  "lockstep 2", "says it waits", "implies that policy"):
        assert words in out, words


def test_the_site_file_takes_the_policy_as_the_command_line_does():
    from ddc.common import CliError
    from ddc.up import check_site

    def site(extra: str):
        return sitefile.parse(f'[[loop]]\nname = "A"\nplant = "water-tank"\n{extra}\n',
                              "s.toml")
    spec = site('on_timeout = "hold"')
    assert "--on-timeout=hold" in spec.loops[0].args["plant"]
    check_site(spec)
    check_site(site("failsafe = 0.5"))                 # alone: policy failsafe
    for extra, words in (('on_timeout = "failsafe"', "needs --failsafe MV"),
                         ('on_timeout = "hold"\nfailsafe = 0.5', "failsafe only")):
        with pytest.raises((CliError, sitefile.SiteError), match=words):
            check_site(site(extra))


# -- a real plant process ----------------------------------------------------------------

FALLBACK = 0.37
_BAD = [b'"0.9"', b"NaN", b"1e999"]        # a string, NaN and a huge literal, raw JSON


def _bad_commands(seq: int) -> list[bytes]:
    head = f'{{"loop":"{LOOP}","seq":{seq},"t":0.0,"mv":0.9,"fallback":'.encode()
    return [head + b + b"}" for b in _BAD]


def _stop_then_wait_for_the_timeout(ctl, answering, p):
    """Stop answering, put the malformed commands, wait for the timeout's status:
    (wall s from the stop to it, the status)."""
    answering.clear()
    t_stop = time.monotonic()
    seq = max(m["seq"] for _, m in ctl.samples)
    for payload in _bad_commands(seq):
        ctl.put(payload)
    got = ctl.status_where(lambda s: s["condition"] == "mv_timeout"
                           and s["rejected"]["non_finite"] == 2, 10)
    assert got is not None, (ctl.last_status(), p.output())
    w, st = next((w, s) for w, s in ctl.statuses
                 if w > t_stop and s["condition"] == "mv_timeout")
    return w - t_stop, st


# Complexity above 15 by count only: one run's assertions, predicates and comprehensions
# over its samples, read in order.
@pytest.mark.parametrize("policy", ["fallback", "hold", "failsafe"])
def test_a_realtime_plant_goes_where_its_policy_says_when_commands_stop(policy):
    opts = {"fallback": [], "hold": ["--on-timeout", "hold"],
            "failsafe": ["--failsafe", 0.2]}[policy]
    expected, source = {"fallback": (FALLBACK, "fallback"), "hold": (1.0, "hold"),
                        "failsafe": (0.2, "failsafe")}[policy]
    # dt 0.2 s at speed 50: the default MV timeout is max(0.5, 3 * 0.2 / 50) = 0.5 s.
    with plant_process("--mode", "realtime", "--speed", 50, "--dt", 0.2,
                       "--status-period", 0.2, *opts) as p, zsession(p.endpoint) as zs:
        answering = threading.Event()
        answering.set()
        ctl = Controller(zs, lambda m: (1.0, "BANG1", FALLBACK) if answering.is_set()
                         else None)
        assert ctl.wait(lambda: sum(m.get("mv_applied") == 1.0 for _, m in ctl.samples)
                        > 50, 20), p.output()
        elapsed, st = _stop_then_wait_for_the_timeout(ctl, answering, p)
        assert elapsed <= 0.5 + 2.0, elapsed                  # generous on a loaded host
        assert st["last_mv_age"] > 0.5                         # a timeout, not a glitch
        assert (st["mv_source"], st["mv"], st["on_timeout"]) == (source, expected, policy)
        assert st["fallback"] == FALLBACK and not st["waiting_for_mv"]
        w_st = next(w for w, s in ctl.statuses if s is st)
        assert ctl.wait(lambda: sum(w > w_st for w, _ in ctl.samples) > 20, 5)
        after = [m["mv_applied"] for w, m in ctl.samples if w > w_st]
        assert set(after) == {expected}, after[:5]             # what the samples held
        final = ctl.last_status()
        assert final["rejected"]["schema"] == 1 and final["rejected"]["non_finite"] == 2
        assert final["fallback"] == FALLBACK and final["condition"] == "mv_timeout"
        answering.set()
        assert ctl.status_where(lambda s: s["condition"] == "running"
                                and s["mv_source"] == "controller", 5), p.output()
        said = {"fallback": f"fallback MV {FALLBACK} (the controller's fallback for its plan)",
                "hold": "holding the last MV 1 (policy hold)",
                "failsafe": "fail-safe MV 0.2 (policy failsafe)"}[policy]
        assert f"loop {LOOP}: MV timeout after 0.5 s: {said}" in p.output()
    assert not ctl.errors


def test_a_lockstep_plant_on_the_default_timeout_waits_for_an_mv_and_says_so():
    stop_at = 30
    with plant_process("--mode", "lockstep", "--status-period", 0.2) as p, \
            zsession(p.endpoint) as zs:
        ctl = Controller(zs, lambda m: (0.7, "REGULATING", 0.45) if m["seq"] < stop_at
                         else None)
        assert ctl.wait(lambda: any(m["seq"] == stop_at for _, m in ctl.samples), 20)
        t_stop = next(w for w, m in ctl.samples if m["seq"] == stop_at)
        got = ctl.status_where(lambda s: s["condition"] == "mv_timeout", 10)
        assert got is not None, (ctl.last_status(), p.output())
        w, st = got
        assert 2.0 - 0.05 <= w - t_stop <= 2.0 + 2.0, w - t_stop     # the default 2 s
        assert st["waiting_for_mv"] and st["counters"]["stalls"] == 1
        assert (st["mv_source"], st["fallback"], st["on_timeout"]) == (
            "fallback", 0.45, "fallback")
        assert st["t"] == pytest.approx(stop_at * 0.005)       # time stands still
        assert max(m["seq"] for _, m in ctl.samples) == stop_at
        assert ("MV timeout after 2 s: lockstep, simulated time stands still, waiting for "
                "an MV") in p.output()
    assert not ctl.errors


def test_a_command_with_a_malformed_fallback_is_rejected_whole():
    good = {"loop": "t1", "seq": 3, "t": 0.5, "mv": 0.5}
    for raw, category in zip(_BAD, ("schema", "non_finite", "non_finite")):
        data = json.dumps(good).encode()[:-1] + b',"fallback":' + raw + b"}"
        with pytest.raises(codec.WireError) as e:
            codec.decode("mv_command", data, "t1")
        assert e.value.category == category, raw
    for bad in ("0.9", math.nan, math.inf, True):
        with pytest.raises(codec.WireError):
            codec.encode("mv_command", {**good, "fallback": bad})
    # A huge but finite fallback is a number: valid on the wire, clipped by the plant.
    assert codec.decode("mv_command", codec.encode(
        "mv_command", {**good, "fallback": 1e300}))["fallback"] == 1e300


def test_a_timeout_on_a_plan_finishes_it_on_the_plants_clock():
    p, cfg, loop = _realtime_loop(0.5, 100.0)
    loop.tick(loop.deadlines.deadline)
    plan = [[0.5, 1.0], [3.0, 0.0], [4.5, 0.4]]        # bang, bang, final MV
    loop.take({"seq": 1, "mv": 1.0, "mode": "BANG1", "fallback": 0.3,
               "fallback_plan": plan}, 0.01)
    said = loop.watch(0.02 + cfg.mv_timeout)
    assert said.startswith("loop t1: MV timeout after 0.5 s: following the controller's "
                           "plan on the plant's clock (MV 1 from t 0.5 s, then 0 from t 3 s")
    applied = []
    for _ in range(12):                       # steps starting at t 0.5, 1.0, ... 6.0 s
        t0 = p.t
        applied.append((t0, loop.tick(loop.deadlines.deadline)[3]))
    want = [(t0, 1.0 if t0 < 3.0 else 0.0 if t0 < 4.5 else 0.4) for t0, _ in applied]
    assert applied == want
    st = codec.decode("plant_status", codec.encode("plant_status", loop.status(1.0)))
    assert (st["mv_source"], st["mv"]) == ("fallback", 0.4)
    # A command without a plan (regulating) ends it: the scalar fallback again.
    loop.take({"seq": loop.samples.seq, "mv": 0.5, "mode": "REGULATING",
               "fallback": 0.45}, 1.0)
    loop.watch(1.0 + 2 * cfg.mv_timeout)
    assert loop.tick(loop.deadlines.deadline)[3] == 0.45
