"""Unmeasured loads (plant_sim.loads, Disturbed, every plant's set_load) checked against
independent truth: closed-form step responses and an ODE integration of the linear
plants, the water tank's energy balance written out by hand, the reactor's heat and
material balances; the schedule's timing in ddc.inprocess and in the plant service; the
command lines' one-line refusals."""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from controller.models import SOPDT
from controller.modes import TimeOptimalController
from ddc.inprocess import PREROLL, run_campaign, run_change
from plant_sim.catalog import make_plant
from plant_sim.config import PlantServiceConfig
from plant_sim.linear import LinearPlant
from plant_sim.loads import LoadSchedule, LoadStep, LoadWalk, parse_load, parse_loads
from plant_sim.loop import PlantLoop
from plant_sim.noise import Disturbed
from plant_sim.reactor import CSTRParams, Reactor
from plant_sim.water_tank import WaterTank
from runtime import sitefile
from runtime.reporting import Rejections, StatusPacer
from schemas import codec

from conftest import integrate_sopdt


def lag2_step(tau, T1, T2, theta=0.0):
    """Unit-step response of exp(-theta s)/((T1 s + 1)(T2 s + 1)) at ``tau`` s after the
    step (T1 != T2)."""
    x = np.maximum(np.asarray(tau, dtype=float) - theta, 0.0)
    return 1.0 - (T1 * np.exp(-x / T1) - T2 * np.exp(-x / T2)) / (T1 - T2)


def hold(plant, n, dt, mv):
    """PV after each of ``n`` steps of ``dt`` s at ``mv``, and the sample times."""
    t0 = plant.t
    return np.array([plant.step(dt, mv) for _ in range(n)]), t0 + dt * np.arange(1, n + 1)


# -- the spec ---------------------------------------------------------------------------

@pytest.mark.parametrize("text,want", [
    ("step:0:2.5:-0.1", LoadStep(0, 2.5, -0.1)),
    ("step:3:-40:1e-3", LoadStep(3, -40.0, 0.001)),
    (" step:12:0:2 ", LoadStep(12, 0.0, 2.0)),
    ("walk:0.02", LoadWalk(0.02)),
    ("walk:0", LoadWalk(0.0)),
])
def test_parse_good_specs_and_round_trip(text, want):
    got = parse_load(text)
    assert got == want and parse_load(str(got)) == got


@pytest.mark.parametrize("text,says", [
    ("", "expected step:N:OFFSET:SIZE or walk:SD"), ("step", "expected"),
    ("step:1:2", "expected"), ("step:1:2:3:4", "expected"), ("ramp:1", "expected"),
    ("walk", "expected"), ("walk:1:2", "expected"), ("STEP:1:0:1", "expected"),
    ("step:-1:0:1", "N must be an integer >= 0"), ("step:1.5:0:1", "N must be"),
    ("step:x:0:1", "N must be"), ("step:1:soon:1", "OFFSET is not a number"),
    ("step:1:inf:1", "OFFSET must be finite"), ("step:1:0:nan", "SIZE must be finite"),
    ("walk:-0.1", "SD must be >= 0"), ("walk:x", "SD is not a number"),
])
def test_parse_bad_specs_say_why_in_one_line(text, says):
    with pytest.raises(ValueError) as e:
        parse_load(text)
    assert says in str(e.value) and "\n" not in str(e.value)


def test_at_most_one_walk():
    assert len(parse_loads(["walk:1", "step:0:0:1"])) == 2
    with pytest.raises(ValueError, match="at most one walk"):
        parse_loads(["walk:1", "walk:2"])


def test_schedule_times_steps_from_the_starts_it_is_told():
    s = LoadSchedule(["step:1:2.0:0.5", "step:1:-1.0:0.25", "step:2:0:-1", "walk:0.3"])
    assert s.walk_sd == 0.3 and s.lead(1) == 1.0 and s.lead(2) == 0.0
    assert s.step_load(1e9) == 0.0                # nothing before a start is told
    assert s.change_at(1, 10.0) == [12.0, 9.0]
    assert [s.step_load(t) for t in (8.9, 9.0, 11.99, 12.0)] == [0.0, 0.25, 0.25, 0.75]
    assert s.edges(8.0, 13.0) == [9.0, 12.0] and s.edges(9.0, 12.0) == []
    # A start told late: the step already past comes at the time it became known.
    assert s.change_at(2, 3.0, now=20.0) == [20.0]
    assert s.step_load(19.9) == 0.75 and s.step_load(20.0) == -0.25
    with pytest.raises(ValueError, match="already told"):
        s.change_at(2, 30.0)
    s.restart()
    assert s.step_load(1e9) == 0.0 and s.starts == {}


# -- each plant answers a load through its own dynamics ---------------------------------

LINEAR = {
    "normalized": lambda: make_plant("normalized"),
    "third-order": lambda: make_plant("third-order"),
    "underdamped": lambda: make_plant("underdamped"),
    "feedthrough": lambda: LinearPlant.sopdt(1.5, 2.0, 0.0, 0.23, 0.3),
}


@pytest.mark.parametrize("name", sorted(LINEAR))
def test_linear_input_load_step_is_the_same_mv_step(name):
    # A step of L at ts (between samples) is the plant's response to its MV stepping by
    # L at ts: the reference plant is driven through the MV, cut at ts by hand.
    p = LINEAR[name]()
    dt, n = p.scenario.dt, 400
    ts, L, m = 37.3 * dt, -0.08, p.mv
    d = Disturbed(p, loads=[f"step:0:{ts}:{L}"])
    d.reset(m)
    d.change_at(0, 0.0)
    got, t = hold(d, n, dt, m)
    ref = LINEAR[name]()
    ref.reset(m)
    want = []
    for tk in t:
        if ref.t < ts < tk:
            ref.step(ts - ref.t, m)
            ref.step(tk - ref.t, m + L)
        else:
            ref.step(tk - ref.t, m + L if tk > ts else m)
        want.append(ref.pv)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert abs(got[-1] - got[0]) > 0.5 * abs(L * p.dc_gain)      # it did move the PV
    assert d.load == L and p.steady_pv(m) == pytest.approx(p.steady_pv(m + L) - p.dc_gain * L)


def test_sopdt_input_load_step_matches_an_ode_integration():
    model = SOPDT(1.0, 1.0, 0.5, 0.1)                # the normalized plant
    d = Disturbed(make_plant("normalized"), loads=["step:0:0.2137:0.1"])
    d.reset(0.5)
    d.change_at(0, 0.0)
    got, t = hold(d, 800, 0.005, 0.5)
    want, _ = integrate_sopdt(model, [(0.0, 0.5), (0.2137, 0.6)], t, m0=0.5, c0=0.5)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_linear_steady_relations_follow_the_load():
    p = make_plant("normalized")
    p.set_load(0.1)
    assert p.load == 0.1 and p.steady_pv(0.4) == pytest.approx(0.5)
    assert p.steady_mv(0.5) == pytest.approx(0.4)
    p.reset(0.4)                                     # at rest under the load
    assert p.pv == pytest.approx(0.5) and p.mv == 0.4
    assert (p.load_name, p.load_units) == ("input load", p.mv_units)
    with pytest.raises(ValueError):
        p.set_load(math.nan)


def test_water_tank_inlet_load_step_response_and_steady_state():
    # No heat loss: the inlet reaches the outlet as Eq 25 with unit gain, here from a
    # step at 100.4 s (between samples).
    p = WaterTank()
    r0, q = p.pv, p.mv
    d = Disturbed(p, loads=["step:0:100.4:2.5"])
    d.reset(q)
    d.change_at(0, 0.0)
    got, t = hold(d, 1500, 1.0, q)
    np.testing.assert_allclose(got, r0 + 2.5 * lag2_step(t - 100.4, 151.8, 81.0, 24.7),
                               rtol=0, atol=1e-9)
    assert (p.inlet, p.load, p.load_name, p.load_units) == (62.5, 2.5, "inlet temperature",
                                                            "degF")


def test_water_tank_inlet_load_steady_state_is_the_energy_balance():
    # With heat loss, by hand: T1 = (Tin + G q + L1 Tamb)/(1 + L1), T2 = (T1 + L2 Tamb)/(1 + L2).
    G, ua1, ua2, tin, tamb = 12.09, 40.0, 25.0, 60.0, 70.0
    p = WaterTank(ua1=ua1, ua2=ua2, inlet=tin, ambient=tamb)
    L1, L2 = G * ua1 / 1000.0, G * ua2 / 1000.0

    def outlet(inlet, q):
        return ((inlet + G * q + L1 * tamb) / (1 + L1) + L2 * tamb) / (1 + L2)

    q = p.mv
    assert p.pv == pytest.approx(outlet(tin, q), abs=1e-10)
    d = Disturbed(p, loads=["step:0:0:-4.0"])
    d.reset(q)
    d.change_at(0, 0.0)
    got, _ = hold(d, 4000, 1.0, q)
    assert got[-1] == pytest.approx(outlet(tin - 4.0, q), abs=1e-8)
    assert p.steady_pv(q) == pytest.approx(outlet(tin - 4.0, q), abs=1e-10)
    assert got[-1] - got[0] < -1.0                  # the load moved it


def test_reactor_feed_temperature_step_moves_the_steady_state():
    p = Reactor()
    Fc = p.mv
    before = p.steady_states(Fc)[-1]
    d = Disturbed(p, loads=["step:0:10.5:3.0"])
    d.reset(Fc)
    d.change_at(0, 0.0)
    hold(d, 2000, 1.0, Fc)
    assert p.p.theta0 == 353.0 and p.load == 3.0 and p.load_units == "K"
    after = p.steady_states(Fc)[-1]                 # the high branch at the new feed
    EA, th, thc = p.state[:3]
    assert th == pytest.approx(after.theta, abs=1e-6) and d.pv == pytest.approx(th, abs=1e-6)
    assert th - before.theta > 1.0                  # a hotter feed, a hotter reactor
    # The steady balances by hand at the state reached (coil: Q = Fc rho c (thc - thc0)).
    c = CSTRParams()
    k = c.k0 * math.exp(-c.E / (c.R * th))
    assert EA == pytest.approx(c.F * c.E0 / (c.F + c.V * k), rel=1e-6)
    heat = (c.F * c.rho * c.C * (c.theta0 + 3.0 - th) + c.neg_dH * c.V * k * EA
            - Fc * c.rhoc * c.cc * (thc - c.thetac0))
    assert abs(heat) < 1e-5 * c.F * c.rho * c.C * th
    assert p.steady_pv(Fc) == pytest.approx(th, abs=1e-6)


def test_every_plant_describes_its_load():
    for name in ("normalized", "water-tank", "reactor"):
        p = make_plant(name)
        p.set_load(1.0)
        d = p.describe()
        assert (d["load_name"], d["load_units"], d["load"]) == (p.load_name, p.load_units, 1.0)
        assert d["load_name"] != "load"


# -- Disturbed: seeds, the noise stream -------------------------------------------------

def test_the_noise_stream_is_the_same_with_or_without_loads():
    def noise(**kw):
        d = Disturbed(make_plant("normalized"), noise_sd=0.01, seed=7, **kw)
        d.reset(0.5)
        d.change_at(0, 0.05)
        return np.array([d.step(0.005, 0.5) - d.pv for _ in range(300)])

    plain = noise()
    # Equal to round-off (PV + noise - PV); another stream would differ by ~0.01.
    np.testing.assert_allclose(noise(loads=["walk:0.5", "step:0:0.1:0.2"]), plain,
                               rtol=0, atol=1e-15)
    assert np.std(plain) == pytest.approx(0.01, rel=0.2)


def test_a_seed_repeats_the_walk_and_another_does_not():
    def walk(seed):
        d = Disturbed(make_plant("water-tank"), seed=seed, loads=["walk:0.05"])
        d.reset(d.mv)
        return hold(d, 300, 1.0, 1.1)[0]

    np.testing.assert_array_equal(walk(4), walk(4))
    assert np.max(np.abs(walk(4) - walk(5))) > 1e-3


# -- timing in the in-process runs ------------------------------------------------------

@pytest.mark.parametrize("offset", [0.0137, -0.0251, -0.4013])
def test_run_change_lands_the_step_at_its_offset_from_the_change(offset):
    # Open loop (programmed, no hand-off): the load adds the plant's step response to
    # the load-free run, timed from the change at t = 0; -0.4 s is beyond the pre-roll.
    L, dt = 0.05, 0.005

    def run(loads, noise=0.0):
        d = Disturbed(make_plant("normalized"), noise_sd=noise, seed=3, loads=loads)
        return run_change(d, 0.5, 0.65, dt, 3.0, policy="programmed", t2=0.7, t4=0.87,
                          handoff=False)

    free = run([])
    got = run([f"step:0:{offset}:{L}"])
    assert got.t[0] <= min(-PREROLL * dt, offset - dt) + 1e-12      # rest before the step
    assert got.pv_true[0] == pytest.approx(0.5, abs=1e-12)
    np.testing.assert_array_equal(got.pv, got.pv_true)           # no noise: the same
    k = np.searchsorted(got.t, free.t[0] - 1e-12)
    np.testing.assert_array_equal(got.mv[k:], free.mv)
    delta = got.pv_true[k:] - free.pv_true
    want = L * (1 - 2 * np.exp(-(x := np.maximum(free.t - offset - 0.1, 0))) + np.exp(-2 * x))
    np.testing.assert_allclose(delta, want, rtol=0, atol=1e-12)
    noisy = run([f"step:0:{offset}:{L}"], noise=0.01)
    np.testing.assert_allclose(noisy.pv_true, got.pv_true, rtol=0, atol=1e-15)
    assert 0.005 < np.std(noisy.pv - noisy.pv_true) < 0.02


def test_run_change_repeats_on_the_same_plant():
    d = Disturbed(make_plant("normalized"), noise_sd=0.002, seed=9,
                  loads=["walk:0.05", "step:0:0.3:0.02"])
    a = run_change(d, 0.5, 0.65, 0.005, 2.0, policy="step")
    b = run_change(d, 0.5, 0.65, 0.005, 2.0, policy="step")
    np.testing.assert_array_equal(a.pv, b.pv)
    np.testing.assert_array_equal(a.pv_true, b.pv_true)
    assert a.pv_true[0] == pytest.approx(0.5, abs=1e-12)


def _spy(monkeypatch, plant):
    """Record each request's start (the sample it is applied at) and every load the
    wrapped plant is given, ``(plant time, load)``."""
    starts, loads = [], []
    req, on = TimeOptimalController.request_setpoint, TimeOptimalController.on_sample

    def request(self, r):
        self._asked_at_next = True
        return req(self, r)

    def on_sample(self, t, pv):
        if getattr(self, "_asked_at_next", False):
            starts.append(t)
            self._asked_at_next = False
        return on(self, t, pv)

    monkeypatch.setattr(TimeOptimalController, "request_setpoint", request)
    monkeypatch.setattr(TimeOptimalController, "on_sample", on_sample)
    inner = plant.plant
    set_load = inner.set_load

    def spy(v):
        loads.append((inner.t, v))
        set_load(v)
    monkeypatch.setattr(inner, "set_load", spy)
    return starts, loads


def test_run_campaign_times_steps_from_each_request(monkeypatch):
    # second-order, dt 0.1 s: the rest between changes is T/dt = 200 samples (20 s).
    # Transient 1: 35 s before (beyond the first rest: it is lengthened) and 4.05 s
    # after; transient 2: 7.3 s before; transient 3: 26 s before, more than the rest,
    # so it comes at once when the request time becomes known (the close of 2).
    specs = ["step:1:-35:0.01", "step:1:4.05:-0.02", "step:2:-7.3:0.015",
             "step:3:-26:-0.01"]
    plant = Disturbed(make_plant("second-order"), loads=specs)
    starts, loads = _spy(monkeypatch, plant)
    model = SOPDT(1.0, 20.0, 0.5, 0.1)
    rows = run_campaign(plant, [0.6, 0.5, 0.55], model, 0.1)
    assert len(rows) == len(starts) == 3
    times = [t for t, _ in loads]
    want = [starts[0] - 35.0, starts[0] + 4.05, starts[1] - 7.3, starts[2] - 20.0]
    np.testing.assert_allclose(times, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.cumsum([0.01, -0.02, 0.015, -0.01]), [v for _, v in loads],
                               atol=1e-15)
    assert starts[0] - 35.0 >= 0.1 - 1e-9          # the plant rested before the first step
    for row in rows:
        np.testing.assert_array_equal(row.pv_true, row.record[2])    # no noise


def test_campaign_rows_carry_the_noise_free_pv(monkeypatch):
    plant = Disturbed(make_plant("second-order"), noise_sd=0.0005, seed=2,
                      loads=["step:1:30:0.01"])
    starts, loads = _spy(monkeypatch, plant)
    rows = run_campaign(plant, [0.6, 0.5], SOPDT(1.0, 20.0, 0.5, 0.1), 0.1)
    assert [t for t, _ in loads] == [pytest.approx(starts[0] + 30.0, abs=1e-9)]
    for row in rows:
        t, _, c = row.record[:3]
        assert row.pv_true.shape == t.shape
        assert 0.0003 < np.std(c - row.pv_true) < 0.0008


# -- the plant service's logic ----------------------------------------------------------

def _plant_loop(plant):
    cfg = PlantServiceConfig(loop="t1", dt=0.005)
    return PlantLoop(plant, cfg, plant.mv, now=0.0, rejections=Rejections(
        ("mv_command",), codec.CATEGORIES), pacer=StatusPacer(1.0, min_gap=0.0))


def test_plant_loop_counts_new_set_points_and_starts_their_transients():
    d = Disturbed(make_plant("normalized"), loads=["step:1:0.0123:0.1", "step:2:0:-0.1"])
    d.reset(0.5)
    loop = _plant_loop(d)
    assert loop.wants_setpoints
    for _ in range(20):
        loop.step(0.5, 1.0)
    assert loop.setpoint(1700000000000) == 1
    assert loop.setpoint(1700000000000) is None and loop.setpoint(1699999999999) is None
    assert d.schedule.starts == {1: pytest.approx(0.1)}
    pv = [loop.step(0.5, 1.0)[2] for _ in range(200)]
    t = 0.1 + 0.005 * np.arange(1, 201)
    np.testing.assert_allclose(pv, 0.5 + 0.1 * lag2_step(t - 0.1123, 1.0, 0.5, 0.1),
                               rtol=0, atol=1e-12)
    assert loop.setpoint(1700000000001) == 2 and d.load == 0.0
    msg = loop.description()
    codec.encode("plant_description", msg)          # valid on the wire
    extra = msg["extra"]
    assert (extra["load_name"], extra["load"], extra["setpoints_seen"]) == ("input load",
                                                                            0.0, 2)
    assert extra["loads"] == ["step:1:0.0123:0.1", "step:2:0.0:-0.1"]


def test_a_plant_without_steps_does_not_listen_for_set_points():
    d = Disturbed(make_plant("normalized"), loads=["walk:0.1"], seed=1)
    assert not _plant_loop(d).wants_setpoints
    assert not _plant_loop(make_plant("normalized")).wants_setpoints


# -- the command lines -------------------------------------------------------------------

def _ddc(*args, env=None):
    p = subprocess.run([sys.executable, "-m", "ddc", *args], capture_output=True, text=True,
                       timeout=120, env=env)
    return p.returncode, p.stdout, p.stderr


@pytest.mark.parametrize("argv", [
    ["sim", "--plant", "normalized", "--step", "--load", "step:1:0"],
    ["sim", "--plant", "normalized", "--step", "--load", "ramp:1"],
    ["sim", "--plant", "normalized", "--step", "--load", "step:1:0:0.1"],   # no transient 1
    ["sim", "--plant", "normalized", "--step", "--load", "walk:1", "--load", "walk:2"],
    ["up", "--load", "step:1:0:x"],
    ["up", "--load", "step:1:-5:0.1"],               # a service cannot look ahead
    ["up", "--load", "step:0:5:0.1"],                # no set point 0
    ["plant", "--plant", "normalized", "--loop", "x", "--load", "step:2:-1:1"],
    ["plant", "--plant", "normalized", "--loop", "x", "--load", "walk:-1"],
])
def test_a_bad_load_is_one_line_and_exit_2(argv, tmp_path):
    code, out, err = _ddc(*argv, env={"DDC_STATE": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert code == 2, (out, err)
    assert "Traceback" not in out + err
    assert len(err.strip().splitlines()) == 1 and "load" in err, err


def test_plant_service_refuses_a_negative_offset_itself():
    p = subprocess.run([sys.executable, "-m", "plant_sim", "--plant", "normalized", "--loop",
                        "x", "--load", "step:1:-0.5:1"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "OFFSET must be >= 0" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_sim_with_a_load_runs_and_the_load_shows():
    base = ["sim", "--plant", "normalized", "--step", "--json"]
    code, out, err = _ddc(*base)
    code2, out2, err2 = _ddc(*base, "--load", "step:0:1.5:0.05")
    assert code == code2 == 0, err + err2
    # The step comes after the PV has settled at 0.65: the final PV is 0.05 above it.
    assert json.loads(out)["final_pv"] == pytest.approx(0.65, abs=1e-3)
    assert json.loads(out2)["final_pv"] == pytest.approx(0.70, abs=2e-3)


def _up_namespace(**kw):
    base = dict(plant=None, loop=None, lockstep=False, speed=None, dt=None, model=None,
                identify=False, per_direction=False, noise=None, seed=None, load=None)
    return argparse.Namespace(**{**base, **kw})


def test_up_passes_seed_and_loads_to_the_plant():
    from ddc.up import _one_loop
    from plant_sim.cli import build_parser

    for kw, seed in (({"noise": 0.1}, 1), ({"noise": 0.1, "seed": 42}, 42),
                     ({"load": ["walk:0.1", "step:1:5:0.2"], "seed": 7}, 7)):
        site = _one_loop(_up_namespace(**kw))
        args = build_parser().parse_args(site.loops[0].args["plant"])
        assert args.seed == seed
        assert [str(s) for s in args.load] == [str(parse_load(s)) for s in kw.get("load", [])]
    assert build_parser().parse_args(_one_loop(_up_namespace()).loops[0].args["plant"]).seed \
        is None


def test_site_file_load_key_is_the_plant_option_repeated():
    site = sitefile.from_dict({"loop": [
        {"name": "A", "plant": "water-tank", "load": ["step:1:60:-2", "walk:0.01"]},
        {"name": "B", "plant": "water-tank", "load": "step:2:0:1"}]})
    assert [w for w in site.loop("A").args["plant"] if w.startswith("--load")] == \
        ["--load=step:1:60:-2", "--load=walk:0.01"]
    assert "--load=step:2:0:1" in site.loop("B").args["plant"]
    with pytest.raises(sitefile.SiteError, match="load must be a spec"):
        sitefile.from_dict({"loop": [{"name": "A", "plant": "water-tank", "load": 5}]})


def test_plant_config_file_load_list_is_one_option_each(tmp_path):
    from plant_sim.cli import _config_argv, build_parser

    cfg = tmp_path / "p.json"
    cfg.write_text(json.dumps({"load": ["step:1:0:1", "walk:0.1"], "noise": 0.1}))
    argv, _ = _config_argv(str(cfg), build_parser())
    args = build_parser().parse_args(["--plant", "normalized", "--loop", "x", *argv])
    assert [str(s) for s in args.load] == ["step:1:0.0:1.0", "walk:0.1"]


# -- the plant service over Zenoh --------------------------------------------------------

def test_plant_service_steps_the_load_after_the_set_point_it_sees():
    from runtime.session import undeclare
    from schemas import keys
    from test_plant_service import DT, LOOP, Controller, describe, plant_process, zsession

    released, hold_at = [], 20

    def policy(m):
        return 0.5 if m["seq"] < hold_at or (released and m["seq"] < 400) else None

    with plant_process("--load", "step:1:0.0123:0.1", "--seed", 3) as p, \
            zsession(p.endpoint) as zs:
        ctl = Controller(zs, policy)
        pub = zs.declare_publisher(keys.setpoint(LOOP))
        try:
            assert ctl.wait(lambda: any(m["seq"] == hold_at for m in ctl.fresh()), 20), \
                p.output()
            end = time.monotonic() + 20
            while describe(zs)["extra"]["setpoints_seen"] < 1 and time.monotonic() < end:
                pub.put(codec.encode("setpoint", {"loop": LOOP, "seq": 5, "r": 0.6}))
                time.sleep(0.05)
            d = describe(zs)
            assert d["extra"]["setpoints_seen"] == 1 and d["extra"]["load"] == 0.0
            released.append(True)
            assert ctl.wait(lambda: len(ctl.fresh()) > 220, 30), p.output()
            d = describe(zs)
            assert (d["extra"]["load_name"], d["extra"]["load"]) == ("input load", 0.1)
        finally:
            undeclare(pub)
    fresh = ctl.fresh()[:221]
    t = np.array([m["t"] for m in fresh])
    pv = np.array([m["pv"] for m in fresh])
    np.testing.assert_allclose(t, DT * np.arange(221), rtol=0, atol=1e-12)
    # Transient 1 starts at the plant time of the set point's arrival: sample 20.
    want = 0.5 + 0.1 * lag2_step(t - (hold_at * DT + 0.0123), 1.0, 0.5, 0.1)
    np.testing.assert_allclose(pv, want, rtol=0, atol=1e-12)
