"""Planning models beyond the SOPDT in the controller service (issue 14, items 1 and 4):
``--plan-classes`` and model files with a ``plan_model``, on real processes (plant_sim,
controller) around a real Zenoh router, and without Zenoh on the service object; the
``model_update`` message's version 2, the site key and the command line.

The settling figures are judged against the same change made in process with the same
SOPDT and planning model (controller.modes on the catalog plant), and the third-order
plant's own time constants (e^-2s/((20s+1)(10s+1)(6s+1))) are the truth for what the
step test identifies."""
import json
import os
import subprocess
import sys
from argparse import Namespace

import numpy as np
import pytest

from controller import classes, wire
from controller.identification import Phase
from controller.metrics import summary
from controller.models import SOPDT
from controller.modes import TimeOptimalController
from controller.planlearn import same_model
from controller.recording import PREROLL
from plant_sim.catalog import make_plant
from runtime import sitefile
from schemas import codec
from schemas.mcaplog import read_record
from test_controller_service import Bus, start_controller
from test_identify_flow import Rig
from zenoh_fixtures import ROOT, client, router, services, wait_for  # noqa: F401

PLANT = "third-order"
TAUS, DEAD = (20.0, 10.0, 6.0), 2.0           # the plant's own
LAGS = {"kind": "lags", "Kp": 1.0, "taus": list(TAUS), "dead": DEAD, "zero": 0.0}
#: An SOPDT near the plant's step response (what an identification gives, rounded).
SOPDT0 = SOPDT(1.0, 16.1, 1.0, 0.366)
R0, R = 0.5, 0.65


def in_process_settling(sopdt: SOPDT, plan_model, duration: float = 150.0,
                        r0: float = R0, r: float = R) -> float:
    """2 % settling (s from the change) of r0 -> r on a fresh catalog plant at rest,
    with the mode logic the service runs (its default tuning and switch timing) on
    ``sopdt`` and ``plan_model`` (None: the closed form)."""
    plant = make_plant(PLANT)
    dt = plant.scenario.dt
    m0 = plant.steady_mv(r0)
    plant.reset(m0)
    ctl = TimeOptimalController(sopdt, plant.mv_min, plant.mv_max, dt=dt, mv0=m0,
                                setpoint=r0, preroll=PREROLL, plan_model=plan_model)
    n = PREROLL + int(round(duration / dt)) + 1
    t = (np.arange(n) - PREROLL) * dt
    pv = np.empty(n)
    for i in range(n):
        pv[i] = plant.pv
        if i == PREROLL:
            ctl.request_setpoint(r)
        plant.step(dt, ctl.on_sample(float(t[i]), pv[i]))
    return summary(t, pv, r0, r, t_change=0.0)["settling_2"]


def record_settling(path, started) -> float:
    rec = read_record(path)
    return summary(rec["t"], rec["pv"], started["r0"], started["r"],
                   t_change=started["t_start"])["settling_2"]


def start_plant3(services, router, loop):
    return services.start("-m", "plant_sim", "--plant", PLANT, "--loop", loop, "--mode",
                          "lockstep", *router.client_args, name="plant")


# -- real processes -----------------------------------------------------------------------

def test_identify_with_plan_classes_plans_the_change_on_three_lags_and_settles_as_in_process(
        router, services, client, tmp_path):
    loop = "Pc"
    bus = Bus(client, loop)
    start_plant3(services, router, loop)
    ctl = start_controller(services, router, loop, tmp_path, "--identify", "--plan-classes")
    ident = bus.wait_n("model_update", 1, timeout=60)[0]
    # The step test's class is a candidate only (controller.planlearn): the loop plans
    # on the SOPDT until a transient's record confirms a class.
    assert ident["source"] == "identify" and ident.get("plan_model") is None
    # The way back to the pre-test PV: it starts moving when the step test's fit ends
    # before the PV has settled (no evidence of a class). On a loaded host the fit can
    # end after (lockstep: plant time runs on while the fit takes wall time), and then
    # the way back starts from rest and is evidence like any change.
    way_back = bus.wait_n("transient_event", 1, timeout=60, kind="transient_started")[0]
    back = bus.wait_n("fit_result", 1, timeout=60, source="refit")[0]
    bus.wait_status(lambda s: s["mode"] == "REGULATING" and s["t"] >= back["t"] + 40.0,
                    timeout=30)
    # A first change from rest, on the closed form unless the way back was evidence;
    # the first record from rest confirms three lags.
    bus.setpoint(0.6)
    first = bus.wait_n("transient_event", 2, timeout=30, kind="transient_started")[-1]
    from_rest = way_back["start"] == "rest"
    if not from_rest:
        assert "segments" not in first["plan"] and "plan_model" not in first
    fit1 = bus.wait_n("fit_result", 2, timeout=60, source="refit")[-1]
    confirmed = back if from_rest else fit1
    bus.wait_n("model_update", 1, timeout=60, fit_seq=confirmed["seq"])
    plan_back = [m for m in bus.get("model_update") if m.get("plan_model")][-1]
    assert plan_back["version"] == 2
    pm = plan_back["plan_model"]
    assert pm["kind"] == "lags" and len(pm["taus"]) == 3
    assert pm["taus"] == pytest.approx(TAUS, rel=0.05)
    assert pm["dead"] == pytest.approx(DEAD, abs=0.2)
    bus.wait_status(lambda s: s["mode"] == "REGULATING" and s["t"] >= fit1["t"] + 40.0,
                    timeout=30)

    bus.setpoint(R)
    started = bus.wait_n("transient_event", 3, timeout=30, kind="transient_started")[-1]
    assert started["r"] == R and started["start"] == "rest"
    # The model in force: the last one published, or one no further from it than a
    # decision worth publishing (controller.planlearn.same_model).
    latest = [m for m in bus.get("model_update") if m.get("plan_model")][-1]
    assert same_model(classes.from_dict(started["plan_model"]),
                      classes.from_dict(latest["plan_model"]))
    assert len(started["plan"]["segments"]) == 4        # bang, bang, bang, final MV
    done = bus.wait_n("transient_event", 3, timeout=60, kind="transient_done")[-1]
    got = record_settling(done["file"], started)
    ref = in_process_settling(SOPDT.from_dict(started["model"]),
                              classes.from_dict(started["plan_model"]), r0=0.6)
    assert got <= 1.1 * ref, (got, ref)
    # The closed form on the same SOPDT is far slower here: the segments are the gain.
    assert in_process_settling(SOPDT.from_dict(started["model"]), None, r0=0.6) > 1.5 * got
    switched = [e for e in bus.events("switched") if e["t"] > started["t"]]
    assert [e.get("segment") for e in switched].count(2) == 1      # the third bang
    assert services.stop(ctl) == 0
    assert "internal error" not in services.log(ctl)
    assert "fit job failed" not in services.log(ctl)
    assert not bus.errors


def test_a_model_file_plan_model_is_used_from_the_first_change(router, services, client,
                                                                  tmp_path):
    loop = "Pf"
    bus = Bus(client, loop)
    start_plant3(services, router, loop)
    path = tmp_path / "model.json"
    path.write_text(json.dumps({"model": SOPDT0.to_dict(), "plan_model": LAGS}))
    ctl = start_controller(services, router, loop, tmp_path, "--model-file", str(path))
    (config,) = bus.wait_n("model_update", 1, timeout=20)
    assert config["source"] == "config" and config["version"] == 2
    assert classes.from_dict(config["plan_model"]) == classes.from_dict(LAGS)
    bus.wait_status(lambda s: s["condition"] == "OK" and s["t"] >= 3.0)
    bus.setpoint(R)
    (started,) = bus.wait_n("transient_event", 1, timeout=20, kind="transient_started")
    assert classes.from_dict(started["plan_model"]) == classes.from_dict(LAGS)
    assert len(started["plan"]["segments"]) == 4
    done = bus.wait_n("transient_event", 1, timeout=60, kind="transient_done")[0]
    got = record_settling(done["file"], started)
    assert got <= 1.1 * in_process_settling(SOPDT0, classes.from_dict(LAGS))
    assert services.stop(ctl) == 0 and not bus.errors


def _controller(*args, timeout=20):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", "controller", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env)


@pytest.mark.parametrize("plan, words", [
    ({"kind": "sopdt", "Kp": 1.0, "T": 20.0, "b": 0.5}, "kind lags, underdamped or ss"),
    ({"kind": "strejc", "Kp": 1.0}, "kind lags, underdamped or ss"),
    ({"kind": "lags", "Kp": 1.0}, "missing key(s) taus"),
    ({"kind": "lags", "Kp": 1.0, "taus": [20.0, -1.0]}, "taus must be"),
    ({"kind": "underdamped", "Kp": 1.0, "wn": 0.1, "zeta": 0.3, "lag": 1.0}, "unknown key"),
    ([1, 2], "kind lags, underdamped or ss"),
])
def test_a_bad_plan_model_in_a_model_file_is_one_usage_line(tmp_path, plan, words):
    path = tmp_path / "model.json"
    path.write_text(json.dumps({"model": SOPDT0.to_dict(), "plan_model": plan}))
    p = _controller("--loop", "L", "--model-file", str(path))
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr
    assert "plan_model" in lines[0] and words in lines[0]


# -- the service object without Zenoh (tests/test_identify_flow.Rig) ------------------------

class Rig3(Rig):
    """The service on the third-order plant, fits run when the test says."""

    DT = 0.1

    def restart(self, mv):
        self.plant = make_plant(PLANT)
        self.plant.reset(mv)
        self.seq, self.t, self.mv = 0, 0.0, mv


def test_plan_decisions_go_into_the_records_files_and_survive_a_plant_restart(tmp_path,
                                                                             monkeypatch):
    from controller import planlearn
    from controller.transient_file import read_summary
    from ddc.log import follow_line

    # Every decision is news here (a refit of the exact class moves its figures only in
    # the sixth digit, which is otherwise not published).
    monkeypatch.setattr(planlearn, "same_model", lambda a, b, rel=0.0: False)
    r = Rig3(tmp_path, plan_classes=True)
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)
    r.worker.run_all()
    (ident,) = r.msgs("/model")
    # The step test's class waits for a transient to confirm it.
    assert ident["version"] == 2 and ident["plan_model"] is None
    assert r.svc.ctl.plan_models == {"up": None, "down": None}
    r.until(lambda: r.events("transient_done"))            # the way back (moving)
    r.worker.run_all()
    r.step(300)
    r.setpoint(R, 1)                                         # from rest: evidence
    r.until(lambda: len(r.events("transient_done")) == 2)
    done = r.events("transient_done")[-1]
    r.worker.run_all()
    fit, plan = r.msgs("/fit")[-1], r.msgs("/model")[-1]
    assert fit["source"] == "refit" and plan["fit_seq"] == fit["seq"]
    assert plan["version"] == 2 and plan["plan_model"]["kind"] == "lags"
    # The decision is in the record's file, which is complete and readable.
    rec = read_record(done["file"])
    assert rec["messages"]["model_update"][-1] == plan
    info, _ = read_summary(done["file"])
    assert info["complete"] and info["fit"]["seq"] == fit["seq"]
    # A planning model's message does not make a refused SOPDT refit look adopted.
    assert info["adopted_model"] == (plan["model"] if fit["adopted"] else None)
    assert "planning on lags" in follow_line(Namespace(kind="model_update", msg=plan))

    # A plant restart re-creates the mode logic: the planning model goes on with it.
    r.restart(r.mv)
    r.step(3)
    assert r.svc.ctl.plan_models["up"] == classes.from_dict(plan["plan_model"])
    r.step(300)
    r.setpoint(R0, 2)
    r.step(2)
    started = r.events("transient_started")[-1]
    assert len(started["plan"]["segments"]) == 4


def test_without_plan_classes_nothing_changes_on_the_wire(tmp_path):
    r = Rig3(tmp_path)
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)
    r.worker.run_all()
    (ident,) = r.msgs("/model")
    assert "version" not in ident and "plan_model" not in ident
    r.step(2)
    (started,) = r.events("transient_started")
    assert "plan_model" not in started and "segments" not in started["plan"]


# -- the message ---------------------------------------------------------------------------

def _encoded(**kw):
    msg = wire.model_message(SOPDT0, t=1.0, direction="both", source="refit", **kw)
    return codec.decode("model_update", codec.encode("model_update",
                                                     {"loop": "L", "seq": 3, **msg}), "L")


def test_model_update_versions():
    v1 = _encoded()
    assert "version" not in v1 and "plan_model" not in v1
    assert set(v1) == {"loop", "seq", "t", "direction", "model", "source", "reason"}
    lags = classes.from_dict(LAGS)
    v2 = _encoded(plan_model=lags)
    assert v2["version"] == 2 and classes.from_dict(v2["plan_model"]) == lags
    assert {k: v for k, v in v2.items() if k not in ("version", "plan_model")} == v1
    back = _encoded(plan_model=None)
    assert back["version"] == 2 and back["plan_model"] is None
    for pm in (classes.Underdamped(1.0, 0.07, 0.35, 2.0),
               classes.StateSpace([[-0.1, 0.0], [0.05, -0.05]], [0.1, 0.0], [0.0, 1.0])):
        assert classes.from_dict(_encoded(plan_model=pm)["plan_model"]) == pm


@pytest.mark.parametrize("change", [
    {"plan_model": {**LAGS, "kind": "sopdt"}},
    {"plan_model": {**LAGS, "kind": "strejc"}},
    {"plan_model": {**LAGS, "taus": [20.0, 0.0]}},
    {"plan_model": {**LAGS, "lag": 1.0}},
    {"version": 3},
])
def test_a_v2_model_update_with_a_bad_plan_model_is_rejected(change):
    msg = {"loop": "L", "seq": 3, **wire.model_message(
        SOPDT0, t=1.0, direction="both", source="refit",
        plan_model=classes.from_dict(LAGS)), **change}
    with pytest.raises(codec.WireError) as e:
        codec.decode("model_update", json.dumps(msg).encode(), "L")
    assert e.value.category == "schema"


# -- configuration -------------------------------------------------------------------------

def test_the_site_key_and_ddc_up_flag_reach_the_controller():
    site = sitefile.parse('[[loop]]\nname = "A"\nplant = "third-order"\n'
                          'plan_classes = true\n', "t.toml")
    assert "--plan-classes" in site.loops[0].args["controller"]
    off = sitefile.parse('[[loop]]\nname = "A"\nplant = "sopdt"\nplan_classes = false\n', "t.toml")
    assert "--plan-classes" not in off.loops[0].args["controller"]
    with pytest.raises(sitefile.SiteError, match="true or false"):
        sitefile.parse('[[loop]]\nname = "A"\nplant = "sopdt"\nplan_classes = "yes"\n', "t.toml")

    from ddc import build_parser
    from ddc.up import _load
    args = build_parser("up").parse_args(["up", "--plant", PLANT, "--plan-classes"])
    (lp,) = _load(args).loops                              # checked as ddc up checks it
    assert "--plan-classes" in lp.args["controller"]


def test_per_direction_each_direction_learns_its_own_planning_model(tmp_path):
    """With --per-direction a change up teaches the up direction only: the down one
    keeps the closed form until a change down confirms a class of its own."""
    r = Rig3(tmp_path, plan_classes=True, per_direction=True)
    learning = r.svc.learning
    assert learning.plans["up"] is not learning.plans["down"]
    r.until(lambda: r.svc.ident.phase is Phase.FITTING)
    r.worker.run_all()
    r.until(lambda: r.events("transient_done"))            # the way back (moving)
    r.worker.run_all()
    r.step(300)
    r.setpoint(R, 1)                                         # up, from rest
    r.until(lambda: len(r.events("transient_done")) == 2)
    r.worker.run_all()
    assert r.svc.ctl.plan_models["up"] is not None and r.svc.ctl.plan_models["down"] is None
    plan = r.msgs("/model")[-1]
    assert plan["direction"] == "up" and plan["plan_model"]["kind"] == "lags"
