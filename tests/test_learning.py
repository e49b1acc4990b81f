"""controller.learning without Zenoh: a transient recorded in process by the recorder,
refitted from its file by a worker run by hand, the fit and model sent through an
outbox into a list, then the file read back by controller.transient_file."""
import json
from types import SimpleNamespace

import pytest

from controller import adapt, wire
from controller.identification import Identification
from controller.learning import Learning
from controller.models import SOPDT
from controller.modes import TimeOptimalController
from controller.outbox import Outbox
from controller.recording import PREROLL, Recorder
from controller.refit import FitResult
from controller.transient_file import read_summary
from plant_sim.catalog import make_plant
from runtime.reporting import StatusPacer
from schemas import codec
from test_identify_flow import _Worker        # fits queue and run when the test says

LOOP, DT = "L", 0.1
TRUE = SOPDT(1.0, 20.0, 0.5, 0.1)
WRONG = SOPDT(1.3, 28.0, 0.3, 0.2)


def record_change(runs, r=0.65):
    """A change 0.5 -> ``r`` with the wrong model on the second-order plant, recorded as
    the service records it (samples and events); returns the mode logic, the
    ``transient_done`` event and the file (flushed, open)."""
    events = Outbox(LOOP, lambda name, data: None)
    ctl = TimeOptimalController(WRONG, 0.0, 1.0, dt=DT, preroll=PREROLL, mv0=0.5)
    plant = make_plant("second-order")
    plant.reset(0.5)
    rec = Recorder(runs, LOOP, {"pv_units": "", "mv_units": ""}, print)
    write_mv = codec.mv_command_encoder(LOOP)
    for seq in range(5000):
        t = round(seq * DT, 9)
        if seq == 50:
            ctl.request_setpoint(r)
        mv = ctl.on_sample(t, plant.pv)
        sample = (t, codec.encode("pv_sample", {"loop": LOOP, "seq": seq, "t": t,
                                                "pv": plant.pv}),
                  write_mv(seq, t, mv, ctl.mode))
        for ev in ctl.pop_events():
            if ev["kind"] == "transient_started":
                rec.open(ev["r0"], ev["r"], ev["t"])
            elif ev["kind"] == "transient_done":
                rec.add_last(sample, ev)
            events.send("transient_event", wire.event_message(ev, rec.path), [rec.file])
            if ev["kind"] == "transient_done":
                return ctl, ev, rec.take()
        rec.add(sample)
        rec.remember(sample)
        plant.step(DT, mv)
    raise AssertionError("the transient did not finish")


def learning(**kw):
    sent, said, delivered = [], [], []
    out = Outbox(LOOP, lambda name, data: sent.append((name, json.loads(data))))
    pacer = StatusPacer(0.5)
    ctl_box = {}

    def deliver(apply):
        delivered.extend(apply(ctl_box["ctl"]))
    kw = {"per_direction": False, **kw}
    ln = Learning(LOOP, ident=Identification(False, dt=DT, mv_min=0.0, mv_max=1.0),
                  outbox=out, pacer=pacer, say=said.append, deliver=deliver, mv_min=0.0,
                  mv_max=1.0, worker=_Worker(), **kw)
    return SimpleNamespace(ln=ln, sent=sent, said=said, delivered=delivered, pacer=pacer,
                           ctl_box=ctl_box)


def test_a_refit_from_the_file_is_adopted_published_and_written_into_the_file(tmp_path):
    ctl, done, lg = record_change(tmp_path)
    t = learning(per_direction=True)
    t.ctl_box["ctl"] = ctl
    assert t.ln.finished(ctl, done, {"seq": 7}, lg) == []
    assert len(t.ln.worker.jobs) == 1 and not t.sent      # the fit waits for the worker
    t.ln.close()
    (fit_name, fit), (model_name, model) = t.sent
    assert (fit_name, model_name) == ("fit", "model")
    assert fit["adopted"] and fit["event_seq"] == 7 and fit["source"] == "refit"
    assert fit["direction"] == "up" and fit["file"] == str(lg.path)
    assert (model["fit_seq"], model["direction"]) == (fit["seq"], "up")
    assert SOPDT.from_dict(model["model"]).T == pytest.approx(TRUE.T, rel=0.02)
    assert ctl.models["up"] == SOPDT.from_dict(model["model"]).normalized()
    assert ctl.models["down"] == WRONG.normalized()       # per direction
    assert t.ln.last_fit == {"seq": 1, "source": "refit", "verdict": fit["verdict"],
                             "adopted": True, "adoption": fit["adoption"]}
    assert t.ln.counters == {"refits": 1, "refits_accepted": 1, "models_adopted": 1,
                             "identifications": 0}
    assert t.pacer.early and lg.closed
    # The same fit and model are in the file, which reads back as the transient it was.
    info, rec = read_summary(lg.path)
    assert rec["messages"]["fit_result"] == [fit]
    assert rec["messages"]["model_update"] == [model]
    assert (info["kind"], info["r0"], info["r"], info["direction"]) == (
        "transient", 0.5, 0.65, "up")
    assert info["model"] == WRONG.to_dict() and info["fit"] == fit
    assert info["plan"]["t2"] == pytest.approx(done["transient"].plan_dict()["t2"])
    assert info["metrics"]["settling_2"] == pytest.approx(
        wire.event_message(done)["metrics"]["settling_2"])
    assert info["adopted_model"] == model["model"] and info["adopted_direction"] == "up"
    assert info["finished"] and info["complete"] and info["state"] == "complete"
    assert info["samples"] == len(done["transient"].t)       # pre-roll included


def test_no_fit_from_a_failed_file(tmp_path):
    ctl, done, lg = record_change(tmp_path)
    lg.error = "disk full (test)"
    t = learning()
    assert t.ln.finished(ctl, done, {"seq": 1}, lg) == []
    assert not t.ln.worker.jobs and t.said == ["no fit: disk full (test)"]


def test_a_refit_is_never_adopted_from_an_incomplete_file():
    fit = FitResult(TRUE, 0.0, {}, 100, 5, True, 10.0, "accepted", "test")
    tr = SimpleNamespace(model=WRONG, r0=0.5, r=0.65, m_ref=0.5, t=[0.0] * 10)
    ok, _, _ = adapt.refit_adoption(fit, tr, {"t": SimpleNamespace(size=10)}, 1.0, 0.0)
    assert ok
    ok, why, _ = adapt.refit_adoption(fit, tr, {"t": SimpleNamespace(size=9)}, 1.0, 0.0)
    assert not ok and why.startswith("transient file incomplete (9 of 10 samples); ")
    ok, why, _ = adapt.refit_adoption(fit, tr, {"t": SimpleNamespace(size=10)}, 1.0, 0.0,
                                      "disk full")
    assert not ok and "(10 of 10 samples; disk full)" in why


def test_the_config_model_is_published_but_not_counted_as_adopted():
    t = learning()
    t.ln.publish_model(TRUE, "both", "config", "initial model", 0.0)
    ((name, msg),) = t.sent
    assert name == "model" and msg["source"] == "config" and "file" not in msg
    assert t.ln.counters["models_adopted"] == 0
