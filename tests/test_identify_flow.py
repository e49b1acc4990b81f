"""The controller service's identification flow (``--identify``), driven sample by sample
in process: the real service class and mode logic, a fake Zenoh session that keeps what
is published, and a fit worker run by hand, so that restarts, file errors and fail-safe
trips can be put exactly between a step test and its fit."""
import json
import time
from pathlib import Path

import pytest

from controller.identification import Phase
from controller.service import ControllerService, ServiceConfig
from plant_sim.catalog import make_plant
from schemas import codec


class _Entity:
    def __init__(self, key=None, out=None):
        self.key, self.out = key, out

    def put(self, data):
        self.out.append((self.key, data))

    def declare_token(self, key):
        return self

    def undeclare(self):
        pass


class _Session:
    def __init__(self):
        self.out = []

    def declare_publisher(self, key):
        return _Entity(key, self.out)

    def declare_subscriber(self, key, cb):
        return _Entity()

    def liveliness(self):
        return _Entity()

    def get(self, *args, **kw):
        pass


class _Worker:
    """Fits queue here and run when the test says."""

    def __init__(self):
        self.jobs = []

    def submit(self, job):
        self.jobs.append(job)

    def run_all(self):
        while self.jobs:
            self.jobs.pop(0)()

    def close(self):
        self.run_all()


class _Sample:
    def __init__(self, data):
        self.payload = self
        self._data = data

    def to_bytes(self):
        return self._data


class Rig:
    """A second-order plant (Kp 1, T 20 s, b 0.5, d 0.1) answering the service's MVs."""
    DT = 0.1

    def __init__(self, tmp, **cfg):
        self.session = _Session()
        cfg = {"models": None, "identify": True, **cfg}
        self.worker = _Worker()
        self.svc = ControllerService(
            self.session, ServiceConfig(loop="L", runs=Path(tmp), **cfg),
            {"mv_min": 0.0, "mv_max": 1.0, "dt": self.DT, "pv_units": "", "mv_units": "",
             "mv": 0.5, "t": 0.0}, worker=self.worker)
        self.restart(0.5)

    def restart(self, mv):
        """The plant starts afresh at rest at ``mv`` (t and seq from 0)."""
        self.plant = make_plant("second-order")
        self.plant.reset(mv)
        self.seq, self.t, self.mv = 0, 0.0, mv

    def step(self, n=1):
        for _ in range(n):
            msg = {"loop": "L", "seq": self.seq, "t": self.t, "pv": self.plant.pv,
                   "mv_applied": self.mv}
            self.svc._on_pv(_Sample(codec.encode("pv_sample", msg)))
            self.mv = next(json.loads(d) for k, d in reversed(self.session.out)
                           if k.endswith("/mv"))["mv"]
            self.plant.step(self.DT, self.mv)
            self.seq, self.t = self.seq + 1, round(self.t + self.DT, 9)

    def until(self, pred, n=40000):
        for _ in range(n):
            if pred():
                return
            self.step()
        raise AssertionError(f"not reached (identification {self.svc.ident.phase})")

    def setpoint(self, r, seq):
        self.svc._on_setpoint(_Sample(codec.encode("setpoint", {
            "loop": "L", "seq": seq, "r": r, "t": self.t, "source": "test"})))

    def msgs(self, suffix):
        return [json.loads(d) for k, d in self.session.out if k.endswith(suffix)]

    def events(self, kind):
        return [m for m in self.msgs("/event") if m["kind"] == kind]

    def status(self):
        return self.msgs("/status/controller")[-1]


@pytest.fixture
def rig(tmp_path):
    return lambda **cfg: Rig(tmp_path, step_return="step", per_direction=True, **cfg)


def test_step_back_identifies_both_directions_and_regulates_at_the_pre_test_pv(rig):
    r = rig()
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)
    r.worker.run_all()
    r.until(lambda: r.svc.ident.phase is Phase.FITTING_BACK)
    r.worker.run_all()
    assert r.svc.ident.phase is Phase.KNOWN and r.svc.ctl.mode == "REGULATING"
    assert r.svc.ctl.setpoint == pytest.approx(r.events("step_test_done")[0]["c0"])
    assert [(m["source"], m["direction"]) for m in r.msgs("/model")] == [
        ("identify", "both"), ("identify", "down")]
    assert not r.events("transient_started")


def test_a_fit_from_before_a_plant_restart_is_dropped(rig):
    r = rig()
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)     # first fit queued, not run
    r.restart(0.8)                                          # the plant restarts elsewhere
    r.step()                                                # (seen at its first sample)
    assert r.svc.ident.phase is Phase.PREROLL
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)     # a new step test from 0.8
    r.worker.run_all()                                      # the stale fit, then the new
    r.until(lambda: r.svc.ident.phase is Phase.FITTING_BACK)
    r.worker.run_all()
    r.step(50)
    new = r.events("step_test_done")[1]
    assert new["m0"] == pytest.approx(0.8)
    backs = r.events("step_test_done")[2:]
    assert [b["dm"] for b in backs] == [pytest.approx(-new["dm"])]   # back to 0.8, once
    assert r.svc.ctl.setpoint == pytest.approx(new["c0"])           # not the old PV
    assert r.svc.ctl.mode == "REGULATING"


def test_a_file_error_on_the_step_back_keeps_the_first_model_and_regulates(rig):
    r = rig()
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)
    r.worker.run_all()
    r.step(50)
    r.svc.recorder.file.error = "disk full (test)"
    r.until(lambda: r.svc.ident.phase is not Phase.STEP_BACK)
    assert r.svc.ident.phase is Phase.KNOWN and r.svc.ctl.mode == "REGULATING"
    c0 = r.events("step_test_done")[0]["c0"]
    assert r.svc.ctl.setpoint == pytest.approx(c0)
    r.step(5)
    assert r.status()["identifying"] is False and r.status()["models"]
    r.setpoint(c0 + 0.05, 1)
    r.step(2)
    assert r.events("transient_started"), r.events("setpoint_refused")


def test_a_failsafe_trip_during_the_step_back_ends_identification(rig):
    r = rig(failsafe=0.2)
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)
    r.worker.run_all()
    r.step(100)
    r.svc.watch(time.monotonic() + 60)                     # no PV for a minute
    assert r.svc.ctl.mode == "MANUAL" and r.svc.ctl.mv == 0.2
    assert r.svc.ident.phase is Phase.KNOWN                 # the first model stays
    r.step(20)
    assert r.status()["identifying"] is False
    r.setpoint(0.4, 1)
    r.step(2)
    assert r.events("transient_started"), r.events("setpoint_refused")


def test_a_failsafe_trip_before_any_model_fails_identification_safely(rig):
    """No new step test from the fail-safe jump (its PV is still moving: the fit of such
    a record gave a gain of the wrong sign); the loop holds the fail-safe MV."""
    r = rig(failsafe=0.2)
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)
    r.svc.watch(time.monotonic() + 60)
    r.worker.run_all()                                      # the fit lands after the trip
    assert r.svc.ident.phase is Phase.FAILED and not r.msgs("/model")
    r.step(400)
    assert r.svc.ctl.mode == "MANUAL" and r.svc.ctl.mv == 0.2
    assert len(r.events("step_test_started")) == 1          # no second step test
    r.setpoint(0.4, 1)
    r.step(2)
    assert not r.events("transient_started")
    assert "identification failed" in json.dumps(r.events("setpoint_refused")[-1])


def test_a_failsafe_trip_during_the_preroll_fails_identification_too(rig):
    r = rig(failsafe=0.2)
    r.step(10)
    assert r.svc.ident.phase is Phase.PREROLL
    r.svc.watch(time.monotonic() + 60)
    r.step(400)
    assert r.svc.ident.phase is Phase.FAILED and not r.events("step_test_started")
    assert r.svc.ctl.mv == 0.2


def test_closing_while_the_first_fit_runs_starts_no_step_back(rig, tmp_path):
    r = rig()
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)
    r.svc.close()                                           # the worker finishes the fit
    assert len(r.events("step_test_started")) == 1
    assert len(list((tmp_path / "L").glob("*.mcap"))) == 1
