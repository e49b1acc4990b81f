"""The controller service end to end: real processes (plant_sim, controller) as clients
of a real Zenoh router on loopback, set points published by the test on the
supervisor's key, transients read back from their MCAP files."""
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from controller import adapt
from controller.metrics import summary
from controller.models import SOPDT
from controller.modes import TimeOptimalController
from controller.refit import FitResult, refit
from controller.tuning import pid_from_model
from plant_sim.catalog import make_plant
from schemas import codec, keys
from schemas.mcaplog import read_messages, read_record
from ddc.inprocess import run_change
from zenoh_fixtures import ROOT, client, router, services, wait_for  # noqa: F401

TRUE = SOPDT(1.0, 20.0, 0.5, 0.1)           # the second-order plant, exactly
WRONG = "1.3,28,0.3,0.2"
DT = 0.1
NAME = re.compile(r"(?P<loop>[A-Za-z0-9_-]+)-\d{8}-\d{6}-(?P<r0>[-0-9.e+]+)-to-(?P<r>[-0-9.e+]+)"
                  r"(-\d+)?\.mcap")


class Bus:
    """The test's view of one loop: every message of the loop, decoded (and so checked
    against its schema), in arrival order; ``hook(kind, msg)`` sees each as it comes."""

    KINDS = {keys.event: "transient_event", keys.fit: "fit_result",
             keys.model: "model_update", keys.controller_status: "controller_status",
             keys.mv: "mv_command", keys.plant_status: "plant_status",
             keys.pv: "pv_sample"}

    def __init__(self, zs, loop: str) -> None:
        self.loop, self.lock = loop, threading.Lock()
        self.msgs = {k: [] for k in self.KINDS.values()}
        self.errors, self.hook, self.sp_seq = [], None, 0
        self._subs = [zs.declare_subscriber(key(loop), self._cb(kind))
                      for key, kind in self.KINDS.items()]
        self.pub_sp = zs.declare_publisher(keys.setpoint(loop))
        self.pub_pv = zs.declare_publisher(keys.pv(loop))

    def _cb(self, kind):
        def cb(sample):
            try:
                msg = codec.decode(kind, sample.payload.to_bytes(), self.loop)
            except codec.WireError as e:
                if kind != "pv_sample":          # the tests' own bad samples
                    self.errors.append(f"{kind}: {e}")
                return
            with self.lock:
                self.msgs[kind].append(msg)
            if self.hook:
                self.hook(kind, msg)
        return cb

    def get(self, kind):
        with self.lock:
            return list(self.msgs[kind])

    def events(self, *kinds):
        return [e for e in self.get("transient_event") if not kinds or e["kind"] in kinds]

    def status(self):
        s = self.get("controller_status")
        return s[-1] if s else None

    def wait_status(self, pred, timeout=20.0, what="controller status"):
        def ok():
            s = self.status()
            return s if s is not None and pred(s) else None
        return wait_for(ok, timeout, what=what)

    def wait_n(self, msg_kind, n, timeout=30.0, **match):
        def ok():
            got = [m for m in self.get(msg_kind)
                   if all(m.get(k) == v for k, v in match.items())]
            return got if len(got) >= n else None
        return wait_for(ok, timeout, what=f"{n} x {msg_kind} {match}")

    def setpoint(self, r, seq=None):
        self.sp_seq = self.sp_seq + 1 if seq is None else seq
        self.pub_sp.put(codec.encode("setpoint", {"loop": self.loop, "seq": self.sp_seq,
                                                  "r": r, "source": "test"}))


def start_plant(services, router, loop, *extra):
    return services.start("-m", "plant_sim", "--plant", "second-order", "--loop", loop,
                          "--mode", "lockstep", *extra, *router.client_args, name="plant")


def start_controller(services, router, loop, runs, *extra):
    return services.start("-m", "controller", "--loop", loop, "--runs", str(runs), *extra,
                          *router.client_args, name="controller")


def file_events(path, kind=None):
    return [m.msg for m in read_messages(path) if m.kind == "transient_event"
            and (kind is None or m.msg["kind"] == kind)]


def check_file(path, done):
    """A finished transient file: complete, every sample in order, everything logged."""
    with open(path, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 0   # finished
    rec = read_record(path)
    assert np.array_equal(np.diff(rec["seq"]), np.ones(rec["seq"].size - 1))
    assert np.all(np.diff(rec["t"]) > 0) and rec["t"].size == done["samples"]
    kinds = [e["kind"] for e in rec["messages"]["transient_event"]]
    assert kinds[0] == "transient_started" and kinds[-1] == "transient_done"
    assert {"switched", "handoff"} <= set(kinds)
    for kind in ("setpoint", "controller_status", "fit_result"):
        assert rec["messages"].get(kind), kind
    return rec


# -- (a) the adaptive loop ----------------------------------------------------------------

def test_three_changes_from_a_wrong_model_reach_the_optimum_and_files_refit_alike(
        router, services, client, tmp_path):
    loop = "La"
    bus = Bus(client, loop)
    start_plant(services, router, loop)
    ctl = start_controller(services, router, loop, tmp_path, "--model", WRONG)
    bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] >= 3.0)
    for i, r in enumerate((0.65, 0.5, 0.65)):
        bus.setpoint(r)
        fit = bus.wait_n("fit_result", i + 1)[i]
        if i < 2:       # at rest for a major time constant before the next change
            bus.wait_status(lambda s: s["t"] >= fit["t"] + 20.0)
    fits = bus.get("fit_result")
    done = bus.wait_n("transient_event", 3, kind="transient_done")
    assert [f["adopted"] for f in fits[:2]] == [True, True]          # two refits

    for f, d in zip(fits, done):
        path = d["file"]
        assert NAME.fullmatch(os.path.basename(path)).group("loop") == loop
        assert os.path.dirname(path) == str(tmp_path / loop)
        rec = check_file(path, d)
        started = rec["messages"]["transient_event"][0]
        # The live refit (on the wire and in the file) is the offline refit of the file.
        offline = refit(rec["t"], rec["mv"], rec["pv"],
                        model0=SOPDT.from_dict(started["model"]), m0=started["m0"])
        (in_file,) = rec["messages"]["fit_result"]
        assert in_file == f
        for k in ("Kp", "T", "b", "d"):
            assert f[k] == pytest.approx(getattr(offline.model, k), rel=1e-9, abs=0)
        if f["adopted"]:
            (mu,) = rec["messages"]["model_update"]
            assert mu["model"]["T"] == f["T"] and mu["source"] == "refit"

    # The third transient, with the twice-refitted model, against the exact optimum.
    rec = read_record(done[2]["file"])
    started = rec["messages"]["transient_event"][0]
    assert SOPDT.from_dict(started["model"]).T == pytest.approx(TRUE.T, rel=0.01)
    r0, r = started["r0"], started["r"]
    got = summary(rec["t"], rec["pv"], r0, r, t_change=started["t_start"])
    best = run_change(make_plant("second-order"), r0, r, DT, 120.0, policy="auto",
                      model=TRUE).metrics()
    assert got["settling_2"] == pytest.approx(best["settling_2"], rel=0.05)
    assert got["overshoot_pct"] < 2.0
    # The first, with the wrong model, was visibly worse (the test has teeth).
    first = read_record(done[0]["file"])
    assert summary(first["t"], first["pv"], 0.5, 0.65, t_change=file_events(
        done[0]["file"])[0]["t_start"])["settling_2"] > 2 * best["settling_2"]

    # A stale set point (seq not above the last) is ignored.
    bus.setpoint(0.6, seq=1)
    bus.wait_status(lambda s: s["counters"]["setpoints_stale"] == 1)
    bus.wait_status(lambda s: "not above" in (s["last_reject"] or ""))   # and said why
    assert len(bus.events("transient_started")) == 3
    assert services.stop(ctl) == 0
    assert "internal error" not in services.log(ctl)
    assert not bus.errors


def test_per_direction_models_are_refitted_and_adopted_each_for_its_direction(
        router, services, client, tmp_path):
    loop = "Lp"
    bus = Bus(client, loop)
    start_plant(services, router, loop)
    wrong = SOPDT(1.3, 28, 0.3, 0.2).to_dict()
    (tmp_path / "model.json").write_text(json.dumps({"up": wrong, "down": wrong}))
    ctl = start_controller(services, router, loop, tmp_path, "--model-file",
                           str(tmp_path / "model.json"), "--per-direction")
    bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] >= 3.0)
    for i, r in enumerate((0.65, 0.5)):
        bus.setpoint(r)
        fit = bus.wait_n("fit_result", i + 1)[i]
        bus.wait_status(lambda s: s["t"] >= fit["t"] + 20.0)
    up, down = bus.get("fit_result")
    assert (up["direction"], down["direction"]) == ("up", "down")
    updates = bus.get("model_update")
    assert [m["direction"] for m in updates] == ["both", "up", "down"]
    started = bus.events("transient_started")
    # The decrease still used the initial model: only the increase had been refitted.
    assert started[1]["model"] == started[0]["model"] == SOPDT(1.3, 28, 0.3, 0.2).to_dict()
    s = bus.status()
    assert s["models"]["up"]["T"] == up["T"] and s["models"]["down"]["T"] == down["T"]
    assert services.stop(ctl) == 0 and not bus.errors


# -- (b) bad wire input -------------------------------------------------------------------

BAD_SETPOINTS = [
    (b"not json {", "not_json"),
    (b"\xff\xfe", "not_json"),
    (b'{"loop":"Lb","seq":1,"r":NaN}', "non_finite"),
    (b'{"loop":"Lb","seq":2,"r":1e400}', "non_finite"),
    (b'{"loop":"other","seq":3,"r":0.6}', "wrong_loop"),
    (b'{"loop":"Lb","seq":"4","r":"0.6"}', "schema"),
    (b'{"loop":"Lb","seq":5,"r":0.6,"extra":1}', "schema"),
    (b'[0.6]', "schema"),
]


def test_malformed_setpoints_and_samples_are_rejected_counted_and_change_nothing(
        router, services, client, tmp_path):
    loop = "Lb"
    bus = Bus(client, loop)
    start_plant(services, router, loop)
    ctl = start_controller(services, router, loop, tmp_path, "--model", "1,20,0.5,0.1")
    before = bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] >= 1.0)
    for data, _ in BAD_SETPOINTS:
        bus.pub_sp.put(data)
    bus.setpoint(5.0, seq=10)          # valid, but out of range: mf = 5 > K = 1
    bus.pub_pv.put(b"garbage")
    bus.pub_pv.put(b'{"loop":"other","seq":1,"t":0.5,"pv":0.7}')
    want = {c: sum(1 for _, k in BAD_SETPOINTS if k == c) for c in codec.CATEGORIES}
    s = bus.wait_status(lambda s: s["rejected"]["setpoint"] == want
                        and s["counters"]["setpoints_refused"] == 1
                        and sum(s["rejected"]["pv_sample"].values()) == 2)
    assert s["rejected"]["pv_sample"] == {"not_json": 1, "schema": 0, "non_finite": 0,
                                          "wrong_loop": 1}
    (refused,) = bus.wait_n("transient_event", 1, kind="setpoint_refused")
    assert refused["r"] == 5.0 and "MV limits" in refused["reason"]
    # Nothing changed: still regulating at the first PV, no transient, loop running.
    s = bus.wait_status(lambda s: s["t"] > before["t"] + 5.0)
    assert (s["mode"], s["sp"], s["condition"]) == ("REGULATING", before["sp"], "OK")
    assert s["mv"] == before["mv"] and not bus.events("transient_started")
    assert not list(tmp_path.rglob("*.mcap"))
    # A refused set point is no high-water mark, whatever its seq (issue 12: r = 1e9 put
    # on the key with an epoch-ms seq made every later one "not above" it).
    bus.setpoint(1e9, seq=int(time.time() * 1000))
    bus.wait_status(lambda s: s["counters"]["setpoints_refused"] == 2)
    bus.setpoint(0.6, seq=11)
    s = bus.wait_status(lambda s: s["sp"] == pytest.approx(0.6))
    assert s["counters"]["setpoints_stale"] == 0 and bus.events("transient_started")
    assert services.stop(ctl) == 0                                 # (f) SIGTERM -> 0
    assert "Traceback" not in services.log(ctl)
    assert not bus.errors


# -- (c) watchdog -------------------------------------------------------------------------

def test_watchdog_bad_on_lost_samples_aborts_the_transient_and_resumes_bumplessly(
        router, services, client, tmp_path):
    loop, timeout, margin = "Lc", 1.0, 1.5
    bus = Bus(client, loop)
    # Real time at 10x (0.01 s a sample): the signals below land within a few samples.
    plant = start_plant(services, router, loop, "--mode", "realtime", "--speed", "10")
    ctl = start_controller(services, router, loop, tmp_path, "--model", "1,20,0.5,0.1",
                           "--pv-timeout", str(timeout))
    bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] >= 3.0)
    stamps, act = {}, {"BANG2": signal.SIGSTOP}

    def hook(kind, msg):                # act at exact points of the transient
        if kind == "transient_event" and msg["kind"] == "switched" and msg["to"] in act:
            stamps[msg["to"]] = time.monotonic()
            os.kill(plant.pid, act.pop(msg["to"]))
    bus.hook = hook
    bus.setpoint(0.65)
    wait_for(lambda: "BANG2" in stamps, 20, what="t2")

    def frozen():                         # the sample the frozen plant waits behind,
        last = bus.get("pv_sample")[-1]   # answered already, and no newer one for 0.1 s
        time.sleep(0.1)
        answered = any(m["seq"] == last["seq"] for m in bus.get("mv_command"))
        return last if answered and bus.get("pv_sample")[-1] == last else None
    pv = wait_for(frozen, 5, interval=0, what="the plant frozen mid-transient")
    bus.pub_pv.put(codec.encode("pv_sample", dict(pv, resent=True)))
    bus.pub_pv.put(codec.encode("pv_sample", dict(pv, seq=pv["seq"] - 5, t=pv["t"] - 0.5)))
    sent = time.monotonic()
    answers = wait_for(lambda: (lambda a: a if len(a) == 2 else None)(
        [m for m in bus.get("mv_command") if m["seq"] == pv["seq"]]), 5, what="re-answer")
    assert answers[0] == answers[1]       # a re-sent sample gets the same answer
    # Every answer on a bang carries a fallback between the plan's final MV (at first)
    # and the start's (later in the bang, where mf would overshoot: controller.fallback).
    on_plan = [m for m in bus.get("mv_command") if m.get("mode") in ("BANG1", "BANG2")]
    mf = bus.events("transient_started")[0]["plan"]["mf"]
    assert on_plan and on_plan[0]["fallback"] == pytest.approx(mf)
    assert all(0.5 - 1e-9 <= m["fallback"] <= mf + 1e-9 for m in on_plan)
    # No samples: BAD within the timeout, and the plan under way is over: aborted, its
    # file closed with the reason, never refitted.
    bad = bus.wait_status(lambda s: s["condition"] == "BAD")
    # Not before the configured timeout (this plant's default is 0.1 s), and within it
    # plus a loaded host's margin.
    assert timeout - 0.05 <= time.monotonic() - sent < timeout + margin
    aborted = bus.wait_n("transient_event", 1, kind="transient_aborted")[0]
    assert "PV timeout" in aborted["reason"] and aborted["r"] == pytest.approx(0.65)
    s = bus.wait_status(lambda s: s["counters"]["transients_aborted"] == 1)
    assert s["mode"] == "REGULATING" and s["sp"] == pytest.approx(0.65)
    assert "PV timeout" in s["last_abort"]["reason"]
    assert s["last_abort"]["file"] == aborted["file"]
    assert (s["counters"]["resent_answered"], s["counters"]["stale_samples"]) == (1, 1)
    path = aborted["file"]
    assert "PV timeout" in file_events(path, "transient_aborted")[0]["reason"]
    listed = json.loads(subprocess.run(
        [sys.executable, "-m", "ddc", "log", "list", "--runs", str(tmp_path), "--json"],
        capture_output=True, text=True, check=True).stdout)["transients"]
    assert [(r["state"], "PV timeout" in r["aborted"]) for r in listed] == [("aborted", True)]
    rec = read_record(path)                      # readable, every sample up to the stop
    assert np.array_equal(rec["seq"], np.arange(rec["seq"][0], rec["seq"][-1] + 1))
    assert rec["seq"][-1] == pv["seq"]
    # Back: OK; bumpless from the MV the plant holds (its MV timeout ran out while it
    # was stopped: our fallback), held while the loop looks where the process goes.
    k = len(bus.get("mv_command"))
    os.kill(plant.pid, signal.SIGCONT)
    bus.wait_status(lambda s: s["condition"] == "OK")
    first = bus.wait_n("mv_command", k + 1)[k]
    sample = next(p for p in bus.get("pv_sample") if p["seq"] == first["seq"])
    assert first["mode"] == "MANUAL"
    assert first["mv"] == pytest.approx(sample["mv_applied"], abs=1e-9)
    s = bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] > pv["t"] + 60
                        and abs(s["pv"] - 0.65) < 0.01)
    assert s["mode"] == "REGULATING" and s["sp"] == pytest.approx(0.65)
    # Any record finished since is a new change's, begun after the abort.
    assert all(d["t_start"] > aborted["t"] for d in bus.events("transient_done"))

    # Killed mid-transient: BAD, aborted again; a new plant (its time starts again at 0):
    # re-initialised, bumpless.
    act["BANG2"] = signal.SIGKILL
    bus.setpoint(0.5)
    wait_for(lambda: not act, 20, what="t2 of the second change")
    plant.wait(5)
    s = bus.wait_status(lambda s: s["condition"] == "BAD"
                        and s["counters"]["transients_aborted"] == 2)
    assert time.monotonic() - stamps["BANG2"] < timeout + margin
    assert s["counters"]["watchdog_trips"] == 2 and s["counters"]["plant_restarts"] == 0
    k = len(bus.get("mv_command"))
    start_plant(services, router, loop)
    s = bus.wait_status(lambda s: s["condition"] == "OK" and s["counters"]["plant_restarts"])
    assert s["mode"] == "REGULATING" and s["sp"] == pytest.approx(0.5)
    first = bus.wait_n("mv_command", k + 1)[k]   # taken over at the new plant's rest MV
    assert first["seq"] == 0 and first["mv"] == pytest.approx(0.5, abs=1e-12)
    assert s["counters"]["transients_aborted"] == 2
    assert services.stop(ctl) == 0
    assert "BAD" in services.log(ctl) and not bus.errors


def test_failsafe_goes_to_manual_on_a_pv_timeout_until_the_next_setpoint(
        router, services, client, tmp_path):
    loop = "Lg"
    bus = Bus(client, loop)
    plant = start_plant(services, router, loop)
    ctl = start_controller(services, router, loop, tmp_path, "--model", "1,20,0.5,0.1",
                           "--pv-timeout", "0.5", "--failsafe", "0.2")
    before = bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] >= 3.0)
    os.kill(plant.pid, signal.SIGSTOP)
    bus.wait_status(lambda s: s["condition"] == "BAD" and s["mode"] == "MANUAL")
    n = len(bus.get("mv_command"))
    os.kill(plant.pid, signal.SIGCONT)
    wait_for(lambda: [m for m in bus.get("mv_command")[n:] if m["mv"] == 0.2
                      and m["mode"] == "MANUAL"], 10, what="the fail-safe MV")
    s = bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] > before["t"] + 2.0)
    assert s["mode"] == "MANUAL" and s["mv"] == 0.2 and s["sp"] == before["sp"]
    bus.setpoint(0.4)                          # a set point ends the MANUAL hold
    bus.wait_n("transient_event", 1, kind="transient_started")
    assert services.stop(ctl) == 0 and not bus.errors


# -- (d) controller killed and restarted --------------------------------------------------

def test_killed_controller_plant_falls_back_and_a_restarted_one_resumes_bumplessly(
        router, services, client, tmp_path):
    loop = "Ld"
    bus = Bus(client, loop)
    start_plant(services, router, loop, "--mv-timeout", "0.5", "--status-period", "0.2")
    args = (services, router, loop, tmp_path, "--model", "1,20,0.5,0.1")
    ctl = start_controller(*args)
    bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] >= 3.0)

    kill = {}

    def hook(kind, msg):                # kill while the PID regulates after the hand-off
        if kind == "transient_event" and msg["kind"] == "handoff" and not kill:
            kill["status"] = len(bus.get("plant_status"))
            os.kill(ctl.pid, signal.SIGKILL)
    bus.hook = hook
    bus.setpoint(0.65)
    assert ctl.wait(10) == -signal.SIGKILL
    # (Only statuses after the kill: a stall of a loaded host before it may have timed
    # the plant out once already.)
    held = wait_for(lambda: next((p for p in bus.get("plant_status")[kill["status"]:]
                                  if p["condition"] == "mv_timeout"
                                  and p["mv_source"] == "fallback"), None),
                    10, what="the plant's fallback after the kill")
    last = bus.get("mv_command")[-1]
    # The regulating PID's steady output (the MV holding r against the estimated load):
    # neither a bound nor the last MV's noise.
    assert held["mv"] == pytest.approx(last["fallback"], abs=1e-12)
    assert abs(held["mv"] - 0.65) < 0.05
    n = len(bus.get("mv_command"))
    ctl = start_controller(*args)
    first = bus.wait_n("mv_command", n + 1)[n]
    # Bumpless: within 1 % of the MV span (the figure) of what the plant holds.
    assert abs(first["mv"] - held["mv"]) <= 0.01 and first["t"] >= last["t"]
    # The warm restart: the adopted model and, after a crash, the set point.
    s = bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] > first["t"] + 1.0)
    assert s["mode"] == "REGULATING" and s["sp"] == pytest.approx(0.65)
    assert "resuming with the saved models" in services.log(ctl)
    k = len(bus.get("plant_status"))
    wait_for(lambda: [p for p in bus.get("plant_status")[k:] if p["condition"] == "running"
                      and p["mv_source"] == "controller"], 10, what="plant running again")
    assert not bus.errors


def test_a_controller_killed_mid_transient_resumes_with_its_models_and_no_step_test(
        router, services, client, tmp_path):
    loop = "Lk"
    bus = Bus(client, loop)
    start_plant(services, router, loop, "--mode", "realtime", "--speed", "20",
                "--mv-timeout", "0.5", "--status-period", "0.2")
    args = (services, router, loop, tmp_path, "--identify")
    ctl = start_controller(*args)
    # The step test, then the change back to the pre-test PV, refitted.
    bus.wait_n("fit_result", 1, timeout=90, source="refit")
    bus.wait_status(lambda s: s["mode"] == "REGULATING" and not s["identifying"], 30)
    armed, kill = {"on": True}, {}

    def hook(kind, msg):
        if (kind == "transient_event" and msg["kind"] == "switched" and armed["on"]
                and msg["to"] == "BANG2"):
            armed["on"] = False
            kill["status"] = len(bus.get("plant_status"))
            kill["model"] = bus.get("model_update")[-1]["model"]      # adopted last
            os.kill(ctl.pid, signal.SIGKILL)
    bus.hook = hook
    bus.setpoint(0.65, seq=int(time.time() * 1000))
    assert ctl.wait(20) == -signal.SIGKILL
    mf = bus.events("transient_started")[-1]["plan"]["mf"]
    fell = wait_for(lambda: [p for p in bus.get("plant_status")[kill["status"]:]
                             if p["condition"] == "mv_timeout"], 5, what="MV timeout")[0]
    sent = bus.get("mv_command")[-1]
    # The plant finishes the plan on its own clock (mv_command.fallback_plan): by the
    # timeout (10 s of plant time) past t4, at the plan's final MV mf.
    assert fell["mv_source"] == "fallback" and sent["fallback_plan"][-1][1] == mf
    final = wait_for(lambda: [p for p in bus.get("plant_status")[kill["status"]:]
                              if p["t"] > sent["fallback_plan"][-1][0] + 1.0], 5, what="t4")
    assert final[0]["mv"] == pytest.approx(mf, abs=1e-12), (
        [(q["t"], q["mv"], q["mv_source"]) for q in bus.get("plant_status")[kill["status"]:]],
        sent)
    fell = final[0]
    n, m = len(bus.get("mv_command")), len(bus.get("transient_event"))
    ctl = start_controller(*args)
    first = bus.wait_n("mv_command", n + 1)[n]
    assert abs(first["mv"] - fell["mv"]) <= 0.01 * 1.0   # bumpless: 1 % of the MV span
    resumed = bus.wait_n("model_update", 1, source="config")[0]
    assert "resumed" in resumed["reason"]
    # The record the killed controller left open: closed whole, marked aborted.
    killed = bus.events("transient_started")[-1]["file"]
    aborted = bus.wait_n("transient_event", 1, kind="transient_aborted")[-1]
    assert "restarted" in aborted["reason"]
    listed = json.loads(subprocess.run(
        [sys.executable, "-m", "ddc", "log", "list", "--runs", str(tmp_path), "--json"],
        capture_output=True, text=True, check=True).stdout)["transients"]
    (row,) = [r for r in listed if killed.endswith(r["file"])]
    assert row["state"] == "aborted" and "restarted" in row["aborted"]
    assert resumed["model"] == kill["model"]
    s = bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] > first["t"] + 30.0)
    assert s["models"]["up"] == kill["model"] and s["sp"] == pytest.approx(0.65)
    assert s["mode"] == "REGULATING" and not s["identifying"]
    bus.wait_status(lambda s: abs(s["pv"] - 0.65) < 0.005 and s["mode"] == "REGULATING")
    assert "step_test_started" not in [e["kind"] for e in bus.get("transient_event")[m:]]
    assert not bus.errors


# -- (e) identification -------------------------------------------------------------------

def test_identify_by_step_test_then_return_to_the_pre_test_pv(router, services, client,
                                                               tmp_path):
    loop = "Le"
    bus = Bus(client, loop)
    start_plant(services, router, loop)
    ctl = start_controller(services, router, loop, tmp_path, "--identify")
    ident = bus.wait_n("model_update", 1, timeout=40)[0]
    assert ident["source"] == "identify" and ident["direction"] == "both"
    m = SOPDT.from_dict(ident["model"])
    assert (m.Kp, m.T, m.b, m.d) == pytest.approx((1.0, 20.0, 0.5, 0.1), rel=0.05)
    (step,) = bus.wait_n("transient_event", 1, kind="step_test_done")
    assert step["dm"] == pytest.approx(0.1) and step["settled"]
    rec = read_record(step["file"])
    assert np.array_equal(np.diff(rec["seq"]), np.ones(rec["seq"].size - 1))
    # Then back to the pre-test PV by a time-optimum change, itself refitted.
    refit_ = bus.wait_n("fit_result", 1, timeout=30, source="refit")[0]
    (started,) = bus.events("transient_started")
    assert started["r"] == pytest.approx(step["c0"]) and started["model"] == ident["model"]
    assert refit_["adopted"]
    m = SOPDT.from_dict(bus.get("model_update")[-1]["model"])
    assert (m.Kp, m.T, m.b, m.d) == pytest.approx((1.0, 20.0, 0.5, 0.1), rel=0.05)
    kinds = [e["kind"] for e in bus.events()]
    assert kinds.index("step_test_started") < kinds.index("step_test_done") < \
        kinds.index("transient_started")
    modes = {c["mode"] for c in bus.get("mv_command") if "mode" in c}
    assert {"MANUAL", "STEP_TEST", "BANG1", "REGULATING"} <= modes
    assert services.stop(ctl) == 0 and not bus.errors


def test_identify_with_step_return_step_identifies_both_directions_open_loop(
        router, services, client, tmp_path):
    """``--step-return step``: the MV is stepped back and held (no minimum-time move on a
    one-direction model); the step back identifies the other direction."""
    loop = "Lf"
    bus = Bus(client, loop)
    start_plant(services, router, loop)
    ctl = start_controller(services, router, loop, tmp_path, "--identify", "--step-return",
                           "step", "--per-direction")
    first, back = bus.wait_n("model_update", 2, timeout=60)[:2]
    assert (first["source"], first["direction"]) == ("identify", "both")
    assert (back["source"], back["direction"]) == ("identify", "down")   # MV back: PV down
    for u in (first, back):
        m = SOPDT.from_dict(u["model"])
        assert (m.Kp, m.T, m.b, m.d) == pytest.approx((1.0, 20.0, 0.5, 0.1), rel=0.05)
    s1, s2 = bus.wait_n("transient_event", 2, kind="step_test_done")
    assert s1["dm"] == pytest.approx(0.1) and s2["dm"] == pytest.approx(-0.1)
    assert s2["m0"] == pytest.approx(s1["m0"] + 0.1) and s1["settled"] and s2["settled"]
    st = bus.wait_status(lambda s: s["mode"] == "REGULATING" and not s.get("identifying"))
    assert st["sp"] == pytest.approx(s1["c0"])              # regulating at the pre-test PV
    for d, u in (("up", first), ("down", back)):              # each direction its own
        assert SOPDT.from_dict(st["models"][d]) == SOPDT.from_dict(u["model"]).normalized()
    assert not bus.events("transient_started")               # no bang-bang on the way back
    modes = {c["mode"] for c in bus.get("mv_command") if "mode" in c}
    assert "BANG1" not in modes and {"STEP_TEST", "REGULATING"} <= modes
    assert services.stop(ctl) == 0 and not bus.errors


# -- (f) the command line -----------------------------------------------------------------

def _run(*args, timeout=20):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", "controller", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env)


@pytest.mark.parametrize("args", [
    [], ["--loop", "L"], ["--loop", "a b", "--identify"], ["--loop", "L", "--model", "1,2"],
    ["--loop", "L", "--model", "0,20,0.5,0.1"], ["--loop", "L", "--model", "1,x,0,0"],
    ["--loop", "L", "--identify", "--model", "1,20,0.5,0.1"],
    ["--loop", "L", "--identify", "--step-size", "2"],
    ["--loop", "L", "--identify", "--pv-timeout", "nan"],
    ["--loop", "L", "--model-file", "/nonexistent.json"],
    ["--loop", "L", "--model-file", "{bad}"],
    ["--loop", "L", "--identify", "--zmode", "client", "--listen", "tcp/127.0.0.1:1"],
])
def test_bad_arguments_exit_2_with_one_line(args, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"Kp": 1, "T": -20}')
    p = _run(*(a.format(bad=bad) for a in args))
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr


def test_no_plant_is_a_clear_error_and_sigterm_exits_0(router, services, tmp_path):
    p = _run("--loop", "Lf", "--identify", "--describe-timeout", "0.5", *router.client_args)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 1 and "did not describe itself" in lines[-1]
    assert lines[-1].startswith("python -m controller: error:") and "Traceback" not in p.stderr
    # SIGTERM while still waiting for the plant: a clean stop.
    ctl = start_controller(services, router, "Lf", tmp_path, "--identify")
    wait_for(lambda: "waiting for the plant" in services.log(ctl), 10, what="start-up")
    assert services.stop(ctl) == 0


# -- the in-process pieces the service relies on ------------------------------------------

def _fit(model, verdict="accepted"):
    return FitResult(model, 0.0, {}, 100, 5, True, 10.0, verdict, "test")


def test_adoption_checks():
    ok, why, revised = adapt.adoption(_fit(TRUE), SOPDT(1.3, 28, 0.3, 0.2), 0.5, 0.65,
                                      0.5, 1.0, 0.0)
    assert ok and revised["t2"] == pytest.approx(14.448, abs=1e-3)
    for new, text in ((SOPDT(1.0, 90.0, 0.5, 0.1), "implausible jump: T"),
                      (SOPDT(0.3, 20.0, 0.5, 0.1), "implausible jump: Kp"),
                      (SOPDT(-1.0, 20.0, 0.5, 0.1), "changed sign")):
        ok, why, _ = adapt.adoption(_fit(new), TRUE, 0.5, 0.65, 0.5, 1.0, 0.0)
        assert not ok and text in why, why
    # From m0 = 0.8 the change needs mf = 0.8 + 0.15/0.5 = 1.1 > K with Kp = 0.5.
    ok, why, revised = adapt.adoption(_fit(SOPDT(0.5, 20.0, 0.5, 0.1)), TRUE, 0.5, 0.65,
                                      0.8, 1.0, 0.0)
    assert not ok and "no revised plan" in why and revised is None
    ok, why, _ = adapt.adoption(_fit(TRUE, "rejected"), TRUE, 0.5, 0.65, 0.5, 1.0, 0.0)
    assert not ok and why.startswith("fit rejected")


def test_retune_pid_is_bumpless_and_matches_the_simc_tuning():
    # A steady error of -0.01: the PID integrates, nothing else moves (no slope, no D).
    ctl = TimeOptimalController(SOPDT(1.3, 28.0, 0.3, 0.2), 0.0, 1.0, dt=DT, mv0=0.5,
                                setpoint=0.5)
    mv = [ctl.on_sample(i * DT, 0.51) for i in range(30)]
    ctl.retune_pid(TRUE)
    ref = pid_from_model(TRUE, 0.0, 1.0, dt=DT)
    assert (ctl.pid.Kc, ctl.pid.Ti, ctl.pid.Td) == pytest.approx((ref.Kc, ref.Ti, ref.Td))
    assert ctl.pid.output == mv[-1] and sum(ctl.pid.terms) == pytest.approx(mv[-1], abs=1e-12)
    # Next sample: one step of integral action, 2.5e-4 (an unabsorbed change of Kc
    # would bump the MV by (Kc_new - Kc_old) x 0.01, about 0.05).
    assert abs(ctl.on_sample(30 * DT, 0.51) - mv[-1]) < 1e-3


@pytest.mark.parametrize("timing", ["sample", "average"])
def test_switch_timing_reaches_the_mvs_the_service_sends(tmp_path, timing):
    """``switch_timing`` (``--switch-timing``, site key ``switch_timing``) is what the
    service's MV commands do over the periods holding t2 and t4: stay on a bound, or
    hold a value between the levels there and only there (the real service class, driven
    sample by sample in process; see test_identify_flow)."""
    from test_identify_flow import Rig

    r = Rig(tmp_path, identify=False, models={"up": TRUE, "down": TRUE},
            switch_timing=timing)
    r.step(50)
    r.setpoint(0.65, 1)
    r.until(lambda: r.events("handoff"))
    (started,) = r.events("transient_started")
    plan = started["plan"]
    mvs = [m for m in r.msgs("/mv") if m.get("mode") in ("BANG1", "BANG2")]
    levels = {plan["first_bound"], plan["second_bound"], plan["mf"]}
    between = [m for m in mvs if all(abs(m["mv"] - v) > 1e-12 for v in levels)]
    assert len(mvs) > 100
    assert len(between) == (0 if timing == "sample" else 2), between
    for m in between:          # the period [t, t + dt] contains a switch
        assert any(m["t"] < started["t"] + plan[k] < m["t"] + Rig.DT for k in ("t2", "t4"))
