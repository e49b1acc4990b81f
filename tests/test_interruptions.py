"""The mode logic across faults: gaps in the samples, a plant that fell back to another
MV, the fallback MV it is told to use, and the warm-restart decisions."""

import numpy as np
import pytest

from controller import warmstart
from controller.arrivals import default_pv_timeout
from controller.models import SOPDT
from controller.modes import (BANG1, MANUAL, ON_PLAN, REGULATING, STEP_TEST,
                              TimeOptimalController)
from controller.segments import mv_at
from plant_sim.catalog import make_plant
from plant_sim.linear import LinearPlant

EQ8 = SOPDT(1.0, 20.0, 0.5, 0.1)
DT = 0.1


def setup(m0=0.5, **kw):
    plant = LinearPlant.sopdt(EQ8.Kp, EQ8.T, EQ8.b, EQ8.d, EQ8.a)
    plant.reset(m0)
    return plant, TimeOptimalController(EQ8, 0.0, 1.0, dt=DT, mv0=m0, **kw)


class Loop:
    """The plant and the mode logic sample by sample; the plant applies what it is told
    (``apply``: None, the controller's answers), and says what it held."""

    def __init__(self, plant, ctl):
        self.plant, self.ctl, self.t, self.events = plant, ctl, 0.0, []
        self.mv = ctl.mv

    def run(self, n, apply=None, report=True, skip=False):
        out = []
        for _ in range(n):
            held = self.mv if apply is None else apply
            if not skip:
                mv = self.ctl.on_sample(self.t, self.plant.pv, held if report else None)
                self.events += self.ctl.pop_events()
                out.append((self.t, self.plant.pv, mv, self.ctl.mode))
                self.mv = mv
            self.plant.step(DT, held)
            self.t += DT
        return out

    def kinds(self):
        return [e["kind"] for e in self.events]


def test_the_fallback_is_the_plans_final_mv_on_a_plan_and_the_steady_mv_regulating():
    loop = Loop(*setup())
    loop.run(50)
    assert loop.ctl.fallback_mv == pytest.approx(0.5, abs=1e-6)   # at rest: the rest MV
    loop.ctl.request_setpoint(0.65)
    rows = loop.run(5)
    assert rows[-1][3] == BANG1 and rows[-1][2] == 1.0            # the bound...
    mf = loop.ctl.transient.mf
    assert mf == pytest.approx(0.65) and loop.ctl.fallback_mv == mf   # ...falls back to mf
    loop.run(3000)
    assert loop.ctl.mode == REGULATING and loop.ctl.transient is None
    assert loop.ctl.fallback_mv == pytest.approx(0.65, abs=1e-3)


@pytest.mark.parametrize("how", ["gap", "fallback"])
def test_a_gap_or_a_fallen_back_plant_aborts_the_transient_and_the_pid_finishes(how):
    loop = Loop(*setup())
    loop.run(50)
    loop.ctl.request_setpoint(0.65)
    loop.run(20)                                  # into BANG1 (t2 is about 9.6 s)
    assert loop.ctl.mode in ON_PLAN
    mf = loop.ctl.fallback_mv
    if how == "gap":                              # 4 s without samples, mf applied
        loop.run(40, apply=mf, skip=True)
        first = loop.run(1, apply=mf)[0]
    else:                                         # samples arrive, the plant holds mf
        first = loop.run(1, apply=mf)[0]
    aborted = [e for e in loop.events if e["kind"] == "transient_aborted"]
    assert len(aborted) == 1 and aborted[0]["r"] == pytest.approx(0.65)
    assert ("PV gap" if how == "gap" else "fallback MV") in aborted[0]["reason"]
    # Bumpless: the MV the plant holds, held while what was in flight reaches the PV
    # (a dead time, 2 s, and 0.1 T); the fallback was mf (2 s into the bang), so the
    # process is on its way to r and the PID finishes.
    assert first[3] == MANUAL and first[2] == pytest.approx(mf, abs=1e-9)
    assert loop.ctl.setpoint == pytest.approx(0.65) and loop.ctl.transient is None
    rows = loop.run(50)
    assert [m for *_, m in rows[:38]] == [MANUAL] * 38 and rows[-1][3] == REGULATING
    assert max(abs(b[2] - a[2]) for a, b in zip(rows, rows[1:])) < 0.05     # bumpless
    rows = loop.run(3000)
    assert abs(rows[-1][1] - 0.65) < 1e-3
    assert max(rows[i][1] for i in range(len(rows))) < 0.65 + 0.05 * 0.15
    kinds = loop.kinds()
    assert kinds.count("transient_started") == 1 and "transient_done" not in kinds
    # The next change is planned afresh from rest, as usual.
    loop.ctl.request_setpoint(0.5)
    loop.run(3000)
    assert loop.kinds()[-1] == "transient_done" and abs(loop.plant.pv - 0.5) < 1e-3


def test_one_missed_sample_or_a_late_answer_is_no_interruption():
    loop = Loop(*setup())
    loop.run(50)
    loop.ctl.request_setpoint(0.65)
    loop.run(10)
    loop.run(1, skip=True)                        # one sample lost: 2 periods' spacing
    prev = loop.mv
    loop.run(1)
    # A realtime plant that took our answer one step late still holds one of ours.
    loop.ctl.on_sample(loop.t, loop.plant.pv, prev)
    loop.t += DT
    assert "transient_aborted" not in loop.kinds() and loop.ctl.mode in ON_PLAN


def test_a_gap_while_regulating_restarts_the_pid_bumplessly_without_an_event():
    loop = Loop(*setup())
    loop.run(100)
    mv = loop.mv
    # 20 s without samples while something else moves the PV off the set point: the
    # PID's integral must not take that error over the whole gap at once.
    loop.run(200, apply=mv + 0.2, skip=True)
    assert abs(loop.plant.pv - 0.5) > 0.05
    first = loop.ctl.on_sample(loop.t, loop.plant.pv, mv)
    assert first == pytest.approx(mv, abs=1e-9)
    assert loop.ctl.mode == REGULATING and not loop.events


def test_an_interrupted_step_test_stops_the_step_and_manual_stays_manual():
    loop = Loop(*setup())
    loop.run(30)
    loop.ctl.start_step_test(0.1, 100.0)
    loop.run(20)
    assert loop.ctl.mode == STEP_TEST
    loop.ctl.interrupt("no PV sample for 2 s (PV timeout)")
    ev = loop.ctl.pop_events()
    assert [e["kind"] for e in ev] == ["transient_aborted"] and ev[0]["record"] == "step_test"
    first = loop.run(1, apply=0.5)[0]             # the plant fell back to the rest MV
    assert first[3] == MANUAL and first[2] == pytest.approx(0.5)
    loop.ctl.set_manual(0.3)
    loop.ctl.interrupt("again")
    assert loop.ctl.pop_events() == []            # nothing under way: nothing aborted
    assert loop.run(1, apply=0.9)[0][2] == pytest.approx(0.3)   # the operator's MV stands


# -- warm restart --------------------------------------------------------------------

PLANT = {"name": "eq8", "mv_min": 0.0, "mv_max": 1.0, "pv_units": "", "mv_units": "",
         "t": 100.0}


def _saved(tmp_path, **over):
    state = {"models": {d: EQ8.to_dict() for d in ("up", "down")}, "plan_models": None,
             "setpoint": 0.65, "configured": None, "plant": warmstart.identity(PLANT),
             "stopped": False, "t": 90.0}
    state.update(over)
    path = tmp_path / "loop" / warmstart.STATE_FILE
    warmstart.save(path, state)
    return warmstart.load(path)[0]


def test_a_crashed_controller_resumes_its_models_and_set_point(tmp_path):
    r = warmstart.resume(_saved(tmp_path), PLANT, None)
    assert r.models == {"up": EQ8, "down": EQ8} and r.setpoint == 0.65


@pytest.mark.parametrize("over, plant, models, sp", [
    ({"stopped": True}, PLANT, True, False),                       # clean stop: the PV
    ({"t": 200.0}, PLANT, True, False),                            # a plant started afresh
    ({}, dict(PLANT, name="reactor"), False, False),               # another plant
    ({"configured": {"up": {}, "down": {}}}, PLANT, False, False),  # configuration changed
    ({"run": "a1"}, dict(PLANT, run="b2"), True, False),           # another plant run...
    ({"run": "a1"}, dict(PLANT, run="a1"), True, True),            # ...or the same one
])
def test_what_a_restart_takes_from_the_saved_state(tmp_path, over, plant, models, sp):
    r = warmstart.resume(_saved(tmp_path, **over), plant, None)
    assert (r.models is not None, r.setpoint is not None) == (models, sp) and r.note


def test_an_unreadable_state_is_said_and_ignored(tmp_path):
    path = tmp_path / warmstart.STATE_FILE
    path.write_text("{not json")
    doc, why = warmstart.load(path)
    assert doc is None and "unreadable" in why
    assert warmstart.resume(doc, PLANT, None).models is None


@pytest.mark.parametrize("dt, speed, want", [
    (1.0, 1.0, 2.0),      # real time, 1 s samples: 3 s, at most 2
    (1.0, 4.0, 0.75),     # three sample periods
    (1.0, 20.0, 0.15),    # three periods (the abort waits at least 0.5 s)
    (0.1, 20.0, 0.1),     # at least 0.1
    (0.1, None, 2.0),     # lockstep: the plant waits
])
def test_the_default_pv_timeout_is_three_sample_periods_within_bounds(dt, speed, want):
    assert default_pv_timeout(dt, speed) == pytest.approx(want)


def test_the_state_writer_writes_the_newest_state_of_a_burst(tmp_path):
    path = tmp_path / "L" / warmstart.STATE_FILE
    failed = []
    w = warmstart.StateWriter(path, failed.append)
    for i in range(2000):                         # a storm of set points
        w.put({"setpoint": float(i)})
    w.close()
    assert warmstart.load(path)[0]["setpoint"] == 1999.0 and not failed
    bad = warmstart.StateWriter(tmp_path / "file" / "x.json", failed.append)
    (tmp_path / "file").write_text("a file, not a directory")
    bad.put({"setpoint": 1.0})
    bad.close()
    assert failed and "cannot save" in failed[0]


# -- the router-kill scenario, in process ---------------------------------------

def _settled(t, pv, r, band, t0):
    """Plant s from ``t0`` until the PV stays within ``band`` of ``r`` (inf: never)."""
    out = np.flatnonzero(np.abs(pv - r) > band)
    if out.size and out[-1] == pv.size - 1:
        return float("inf")
    return (t[out[-1] + 1] if out.size else t[0]) - t0


def _water_tank_outage(at, outage, delay, backlog=False, follow=False):
    """Water tank 73.299 -> 71 degF on the issue's model, sampled at 1 s; the link lost
    ``at`` s into the change for ``outage`` s, the plant's MV timeout ``delay`` s; with
    ``backlog`` the samples of the outage are delivered in a burst when the link is
    back (Zenoh queues them), the plant taking the answers as they come; with
    ``follow`` the plant finishes the plan on its own clock after its timeout
    (``fallback_plan``), else it holds the scalar fallback.
    Returns (t, noise-free pv, change time, the fallback the plant applied, events)."""
    plant = make_plant("water-tank")
    model = SOPDT(12.09, 151.8, 0.5336, 0.1627)
    ctl = TimeOptimalController(model, plant.mv_min, plant.mv_max, dt=1.0, mv0=plant.mv,
                                fallback_delay=delay)
    ts, pvs, events, t, held = [], [], [], 0.0, plant.mv
    lost = fb = None
    queued = []
    while t < 3000.0:
        if t == 300.0:
            ctl.request_setpoint(71.0)
        t0 = next((e["t"] for e in events if e["kind"] == "transient_started"), None)
        if t0 is not None and lost is None and t >= t0 + at:
            lost, fb, last = t, ctl.fallback_mv, held
            plan = ctl.fallback_plan
        if lost is not None and t < lost + outage:      # nothing reaches either side
            applied = (last if t < lost + delay else
                       mv_at(plan, t, 1e-9) if follow else fb)
            if backlog:
                queued.append((t, plant.pv, applied))
            held = applied
        else:
            for tq, pq, hq in queued:                   # the burst, answered at once
                ctl.on_sample(tq, pq, hq, catching_up=True)
            queued = []
            held = ctl.on_sample(t, plant.pv, held)
            events += ctl.pop_events()
        ts.append(t), pvs.append(plant.pv)
        plant.step(1.0, held)
        t += 1.0
    return np.array(ts), np.array(pvs), t0, fb, events


def _open_loop_settling(mf):
    """2 % settling (s) of the water tank's open-loop step to ``mf`` from rest."""
    plant = make_plant("water-tank")
    r = plant.steady_pv(mf)
    pv = []
    for _ in range(3000):
        pv.append(plant.pv)
        plant.step(1.0, mf)
    t = np.arange(3000.0)
    return _settled(t, np.array(pv), r, 0.02 * abs(plant.scenario.r0 - r), 0.0), r


@pytest.mark.parametrize("backlog", [False, True])
def test_a_link_lost_40_s_into_the_first_bang_ends_within_5_percent_and_back_at_r(backlog):
    # The kill 2 s of wall time into the transient at 20x: 40 s of plant time,
    # the MV timeout 0.5 s wall = 10 s, the router back 20 s wall = 400 s later.
    t, pv, t0, fb, events = _water_tank_outage(40.0, 400.0, 10.0, backlog)
    r0, r = 73.299, 71.0
    change = abs(r - r0)
    after = t >= t0
    beyond = float(np.max(r - pv[after])) / change
    kinds = [e["kind"] for e in events]
    assert "transient_aborted" in kinds and kinds.count("transient_started") == 2
    assert beyond <= 0.05, f"{beyond:.1%} of the change beyond r (limit 5 %)"
    mf_settle, _ = _open_loop_settling(make_plant("water-tank").steady_mv(r))
    settle = _settled(t[after], pv[after], r, 0.02 * change, t0)
    assert settle <= 1.5 * mf_settle, (settle, mf_settle)
    # The fallback the plant applied is not mf: mf after 50 s of heater off goes 20 %
    # beyond r (the module docstring of controller.fallback).
    assert fb > make_plant("water-tank").steady_mv(r) + 0.01


@pytest.mark.parametrize("t_off, delay", [(5.0, 0.0), (30.0, 10.0), (40.0, 10.0),
                                          (50.0, 0.0)])
def test_the_fallback_of_a_bang_never_goes_beyond_r_on_an_exact_plant(t_off, delay):
    from controller.fallback import safe_fallback
    from controller.models import ModelState, propagate
    m = SOPDT(12.09, 151.8, 0.5336, 0.1627)           # the water tank's model, linear
    r0, r, m0 = 73.3, 71.0, 1.1
    mf = m0 + (r - r0) / m.Kp
    state = propagate(m, ModelState.at_rest(m0), 0.0, t_off)   # heater off t_off s
    u = safe_fallback(m, state, r0, m0, 0.0, 0.0, delay, r0, r, 0.0, 2.0)
    # Independent truth: the exact linear plant driven by the whole sequence.
    plant = LinearPlant.sopdt(m.Kp, m.T, m.b, m.d, m.a, mv_min=0.0, mv_max=2.0)
    plant.reset(m0)
    pv, t = [], 0.0
    while t < 3000.0:
        plant.step(0.5, 0.0 if t < t_off + delay else u)
        pv.append(r0 + plant.pv - m.Kp * m0)           # the plant's PV about its rest
        t += 0.5
    beyond = (r - min(pv)) / (r0 - r)
    assert beyond <= 1e-3
    if t_off <= 10.0:                                  # early: mf itself is safe
        assert u == pytest.approx(mf)
    else:                                              # later: nearer the start MV
        assert mf < u <= m0


@pytest.mark.parametrize("at", [40.0, 55.0, 75.0, 95.0])
def test_a_plant_that_finishes_the_plan_itself_ends_at_r_wherever_the_link_is_lost(at):
    # The plan is 0 kW until t2 = 71 s, 2 kW until t4 = 100 s, then mf: lost late in
    # the first bang or in the second, no constant fallback can both brake and end at
    # r (the scalar one, at most the start's MV, went 9-41 % beyond r); the plan's own
    # sequence, finished on the plant's clock, does.
    t, pv, t0, fb, events = _water_tank_outage(at, 400.0, 10.0, follow=True)
    r0, r = 73.299, 71.0
    change = abs(r - r0)
    after = t >= t0
    beyond = float(np.max(r - pv[after])) / change
    assert "transient_aborted" in [e["kind"] for e in events]
    assert beyond <= 0.05, f"{beyond:.1%} of the change beyond r (limit 5 %)"
    mf_settle, _ = _open_loop_settling(make_plant("water-tank").steady_mv(r))
    assert _settled(t[after], pv[after], r, 0.02 * change, t0) <= 1.5 * mf_settle


def test_a_plant_finishing_our_plan_after_a_gap_is_still_ours():
    from controller.arrivals import Arrival, SampleOrder
    order = SampleOrder(1e-9)
    order.answered(10, 1.0, 1.0, b"", fallback=0.62, plan=[[1.0, 1.0], [9.6, 0.0],
                                                            [12.5, 0.65]])
    # After a timeout the plant reports the plan's later MVs: ours, not a foreign MV.
    for held in (0.0, 0.65, 0.62, 1.0):
        assert order.classify(11, 30.0, held, True, 1.0) is Arrival.NEXT
    assert order.classify(11, 30.0, 0.3, True, 1.0) is Arrival.FOREIGN


def _held_after_an_outage():
    """The water tank's loop holding the plan after a 20 s outage 5 s into the change
    (the plant finished the plan meanwhile), and the plan it holds."""
    plant = make_plant("water-tank")
    ctl = TimeOptimalController(SOPDT(12.09, 151.8, 0.5336, 0.1627), 0.0, 2.0, dt=1.0,
                                mv0=plant.mv, fallback_delay=10.0)
    t, held = 0.0, plant.mv
    for _ in range(100):
        held = ctl.on_sample(t, plant.pv, held)
        plant.step(1.0, held), ctl.pop_events()
        t += 1.0
    ctl.request_setpoint(71.0)
    for _ in range(6):
        held = ctl.on_sample(t, plant.pv, held)
        plant.step(1.0, held)
        t += 1.0
    plan = ctl.fallback_plan
    for _ in range(20):                            # the plant finishes the plan itself
        held = mv_at(plan, t - 1.0, 1e-9)
        plant.step(1.0, mv_at(plan, t, 1e-9))
        t += 1.0
    mv = ctl.on_sample(t, plant.pv, mv_at(plan, t - 1.0, 1e-9))
    return ctl, plan, t, mv


def test_the_hold_after_an_outage_still_sends_the_plan_and_its_final_mv():
    ctl, plan, t, mv = _held_after_an_outage()
    assert ctl.mode == MANUAL and mv == mv_at(plan, t, 1e-9)       # following the plan
    # A second outage now: the plant is told the rest of the same plan, and mf.
    assert ctl.fallback_plan[-1] == plan[-1] and ctl.fallback_mv == plan[-1][1]
    ctl.set_manual(1.5)                            # an operator's MV stands
    assert ctl.on_sample(t + 1.0, 72.0, mv) == 1.5 and ctl.fallback_plan is None


def test_a_long_plan_keeps_its_final_mv_on_the_wire():
    ctl, plan, t, _ = _held_after_an_outage()
    ctl._hold_plan = [(t + i, float(i % 2)) for i in range(100)] + [(t + 100, 0.9)]
    pairs = ctl._plan_ahead()
    assert len(pairs) == 64 and pairs[-1] == [t + 100, 0.9]
