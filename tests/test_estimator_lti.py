"""The Kalman filter on a planning model (controller.estimator_lti) against independent
truth: the true plant simulated by plant_sim.linear (its own exact holds and dead-time
queue) with a step input load and noise, the plant's own state, and plans simulated on
the true plant with the load; in process, the moving start on the third-order plant
before (the open-loop track) and after, the re-plan still from the track, and the gate
on held-out evidence (a wrong model's filter refused on its own evidence, a near-exact
fit's kept, none without evidence)."""
import copy
import functools

import numpy as np
import pytest

from controller import classes, estimator_lti
from controller.classes import Lags, Underdamped, linear
from controller.estimator_lti import LoadFilter, plan_with_load
from controller.models import SOPDT
from controller.modes import TimeOptimalController
from controller.planlearn import model_error
from controller.segments import plan_segments, state_after
from plant_sim.catalog import make_plant
from plant_sim.linear import LinearPlant

MODELS = {
    "third-order": Lags(1.0, (20.0, 10.0, 6.0), 2.05),        # dead time 20.5 periods
    "underdamped": Underdamped(1.5, 0.2, 0.3, 3.37),
    "ten lags": Lags(0.8, (5.0,) * 10, 1.3),
}


def _plant(pm, mv0=0.5):
    lin = linear(pm)
    return LinearPlant(lin.A, lin.B, lin.C, lin.D, dead_time=lin.dead, mv_min=-10.0,
                       mv_max=10.0, mv0=mv0, pv_offset=0.2)


def _undelayed(plant):
    """The plant's state one dead time on: what the inputs already applied make it."""
    p = copy.deepcopy(plant)
    p.step(p.dead_time, 0.0)
    return p.state


def _run(pm, load, noise, spacing, n, seed=1, t_load=30.0):
    """Filter and plant side by side: an MV wandering about 0.5, the load from
    ``t_load``; returns the filter, the plant and the PV errors (filtered - true)."""
    plant = _plant(pm)
    lin = linear(pm, plant.pv, plant.mv)
    f = LoadFilter(lin, plant.mv, noise_sd=max(noise, 1e-6), t0=0.0)
    rng = np.random.default_rng(seed)
    t, errs = 0.0, []
    for i in range(n):
        h = spacing(rng)
        u = 0.5 + 0.2 * np.sin(t / 17.0) + (0.1 if (t // 40) % 2 else 0.0)
        if t >= t_load and plant.load != load:
            plant.set_load(load)
        pv = plant.step(h, u)
        t += h
        f.update(t, pv + noise * rng.standard_normal(), u)
        errs.append(f.pv_hat - pv)
    return f, plant, np.array(errs)


def _irregular(rng):
    # A few lengths drawn at random: irregular, yet the simulator's holds are cached.
    return float(rng.choice([0.05, 0.09, 0.13, 0.21]))


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("spacing", [lambda rng: 0.1, _irregular], ids=["regular", "irregular"])
def test_noise_free_the_undelayed_state_and_the_load_are_the_plants(name, spacing):
    pm = MODELS[name]
    f, plant, errs = _run(pm, -0.05, 0.0, spacing, 4000)
    assert f.d_hat == pytest.approx(-0.05, abs=1e-5)
    # In effective-input coordinates the plant's state is driven by u + load.
    np.testing.assert_allclose(f.state, _undelayed(plant), atol=1e-5)
    assert abs(errs[-1]) < 1e-6


@pytest.mark.parametrize("name", sorted(MODELS))
def test_without_a_load_the_state_is_exact_from_the_start(name):
    f, plant, errs = _run(MODELS[name], 0.0, 0.0, _irregular, 500)
    np.testing.assert_allclose(f.state, _undelayed(plant), atol=1e-9)
    assert np.max(np.abs(errs)) < 1e-9 and abs(f.d_hat) < 1e-9


@pytest.mark.parametrize("name", ["third-order", "ten lags"])
def test_with_noise_the_load_is_found_and_the_pv_estimate_is_far_below_the_noise(name):
    noise, load = 0.01, -0.05
    f, plant, errs = _run(MODELS[name], load, noise, _irregular, 6000)
    gain = linear(MODELS[name]).gain
    late = errs[-2000:]
    assert np.sqrt(np.mean(late ** 2)) < 0.3 * noise
    # d_hat within a few of its own SDs of the load, which in PV units is below the
    # noise of one sample (the default tuning follows a load fast: it averages little).
    assert abs(f.d_hat - load) < 4.0 * f.d_sd
    assert abs(gain) * f.d_sd < noise


def test_bad_arguments_are_refused():
    lin = linear(MODELS["third-order"])
    with pytest.raises(ValueError):
        LoadFilter(lin, 0.5, noise_sd=0.0)
    f = LoadFilter(lin, 0.5, noise_sd=1e-3, t0=0.0)
    with pytest.raises(ValueError):
        f.update(0.0, 0.5, 0.5)
    with pytest.raises(ValueError):
        f.update(1.0, float("nan"), 0.5)
    assert plan_with_load(f, 0.6, 0.0, 1.0).status == "invalid"


def _simulate(plant, segments, t_end, h=0.01):
    """The true plant (a copy) under ``segments`` (``[(t, mv)]`` from now): ``(t, pv)``."""
    p = copy.deepcopy(plant)
    ts, ys, t = [0.0], [p.pv], 0.0
    while t < t_end:
        u = [mv for s, mv in segments if s <= t + 1e-12][-1]
        nxt = min([s for s, _ in segments if s > t + 1e-12] + [t + h])
        ys.append(p.step(nxt - t, u))
        t = nxt
        ts.append(t)
    return np.array(ts), np.array(ys)


def test_a_plan_with_the_load_puts_the_loaded_plant_at_rest_at_r_at_t5():
    """A load, then an MV step: the process moves under the load when the change to
    0.65 is asked for.  The plan from the filter, simulated on the true plant with the
    load, is at rest at r at t5; the plan from the open-loop track misses."""
    pm = MODELS["third-order"]
    plant = _plant(pm)
    c_ref, m_ref = plant.pv, plant.mv
    lin = linear(pm, c_ref, m_ref)
    f = LoadFilter(lin, m_ref, noise_sd=1e-6, t0=0.0)
    t, dt, schedule = 0.0, 0.1, []
    plant.set_load(-0.06)
    while t < 130.0 - 1e-9:
        u = 0.5 if t < 100.0 else 0.6
        if not schedule or schedule[-1][1] != u:
            schedule.append((t, u))
        pv = plant.step(dt, u)
        t += dt
        f.update(t, pv, u)
    r, change = 0.65 + 0.2, 0.15             # the plant's PV offset is 0.2
    res = plan_with_load(f, r, 1.0, 0.0)
    assert res.ok and len(res.segments) >= 3
    assert all(0.0 <= u <= 1.0 for _, u in res.segments)
    assert res.mf == pytest.approx(0.65 + 0.06, abs=1e-4)     # gain 1: u + load = 0.65
    ts, ys = _simulate(plant, res.segments, res.t5 + 20.0)
    after = ts >= res.t5
    assert np.max(np.abs(ys[after] - r)) < 1e-3 * change
    # The open-loop track (the MV since the rest point, no load) misses by a lot.
    old = plan_segments(lin, *state_after(lin, m_ref, schedule, t), r, 1.0, 0.0)
    ts, ys = _simulate(plant, old.segments, old.t5 + 20.0)
    assert abs(ys[np.flatnonzero(ts >= old.t5)[0]] - r) > 0.2 * change


# ------------------------------------------------------------------ in process

PLANNED = {"third-order": Lags(1.0, (20.0, 10.0, 6.0), 2.0),
           "triple-lag": Lags(1.0, (1.0, 1.0, 1.0), 0.0)}     # the catalog plants' own


def _scale(name):
    """The plant's time scale over the third-order plant's (its scenario's times)."""
    return classes.time_scale(PLANNED[name]) / classes.time_scale(PLANNED["third-order"])


def _bang_record(name):
    """A noise-free record of a bang-bang change from rest on the catalog plant
    ``(t, m, c, m0)``: what a planning model's held-out evidence is measured on."""
    plant = make_plant(name)
    dt, s = plant.scenario.dt, _scale(name)
    n = lambda x: int(round(x * s / dt))
    mvs = [0.5] * n(2) + [1.0] * n(17) + [0.0] * n(6) + [0.65] * n(80)
    plant.reset(0.5)
    t, c = [], []
    for k, u in enumerate(mvs):
        t.append(k * dt), c.append(plant.pv)
        plant.step(dt, u)
    return np.array(t), np.array(mvs), np.array(c), 0.5


def _in_process(monkeypatch, old, t_req, lead, replan, load=-0.0366, r=0.6, *,
                name="third-order", pm=None, evidence=0.0, model=None):
    """The catalog plant ``name`` planned on ``pm`` (default its own model) with held-out
    ``evidence``: 0.5 -> 0.65 at 10 s; a load ``lead`` s before ``t_req``; at ``t_req``
    either a re-plan to ``r`` (``replan``) or, after a 5 s MANUAL move, a change to ``r``
    while the process moves (times scaled by the plant's time scale).  ``old``: the
    filters never trusted, so the open-loop track (or its SOPDT fallback) plans, as
    before.  Returns (PV - r at t5 over the change, 2 % settling from the request, the
    start)."""
    if old:
        monkeypatch.setattr(estimator_lti.FilterBank, "usable", lambda *a: None)
    plant = make_plant(name)
    dt, s = plant.scenario.dt, _scale(name)
    pm = PLANNED[name] if pm is None else pm
    ctl = TimeOptimalController(model or SOPDT(1.0, 22.0, 0.45, 0.3), plant.mv_min,
                                plant.mv_max, dt=dt, mv0=plant.mv, setpoint=plant.pv,
                                plan_model=pm)
    ctl.set_plan_model(pm, evidence=evidence)
    t, y, events, T, Y = 0.0, plant.pv, [], [], []
    hit = lambda x: abs(t - x * s) < dt / 2
    while t < 300.0 * s:
        if hit(10.0):
            ctl.request_setpoint(0.65)
        if load and hit(t_req - lead):
            plant.set_load(load)
        if not replan and hit(t_req - 5.0):
            ctl.set_manual(0.8)
        if hit(t_req):
            if not replan:
                ctl.set_auto(0.65)
            ctl.request_setpoint(r)
        mv = ctl.on_sample(t, y)
        events += ctl.pop_events()
        T.append(t), Y.append(plant.pv)
        y = plant.step(dt, mv)
        t += dt
    T, Y = np.array(T), np.array(Y)
    ev = [e for e in events if e["kind"] in ("transient_started", "replanned")
          and e["r"] == r][-1]
    start = [e for e in events if e["kind"] == "transient_started" and e["t"] <= ev["t"]][-1]
    t5 = start["t"] + ev["plan"]["t5"]
    change = abs(r - 0.65)
    off = (Y[np.flatnonzero(T >= t5)[0]] - r) / change
    out = np.flatnonzero(np.abs(Y - r) > 0.02 * change)
    return off, T[out[-1] + 1] - ev["t"], ev


def _evidence(pm, name="third-order"):
    return model_error(pm, [_bang_record(name)])


def test_a_moving_start_under_a_load_is_planned_from_the_filter(monkeypatch):
    evidence = _evidence(PLANNED["third-order"])              # the plant's own: ~0
    before, settle_before, _ = _in_process(monkeypatch, True, 105.0, 40.0, False)
    monkeypatch.undo()
    after, settle_after, ev = _in_process(monkeypatch, False, 105.0, 40.0, False,
                                          evidence=evidence)
    assert ev["start"] == "moving" and "segments" in ev["plan"]
    assert abs(after) < 0.05 and abs(after) < 0.5 * abs(before)
    assert settle_after < settle_before


def test_a_near_exact_fit_with_small_evidence_keeps_the_filters_gain(monkeypatch):
    """A fit of the third-order plant's class from a noisy record (its lags off by up to
    15 %): on a record it was not fitted on it predicts within the limit, and the
    moving start under a load gains as the exact model's does."""
    fit = Lags(0.99764, (20.282, 8.9611, 6.8815), 1.928)
    evidence = _evidence(fit)
    assert 0 < evidence <= estimator_lti.EVIDENCE_LIMIT
    before, settle_before, _ = _in_process(monkeypatch, True, 105.0, 40.0, False, pm=fit)
    monkeypatch.undo()
    after, settle_after, _ = _in_process(monkeypatch, False, 105.0, 40.0, False, pm=fit,
                                         evidence=evidence)
    assert abs(after) < 0.05 and abs(after) < 0.5 * abs(before)
    assert settle_after < settle_before


@pytest.mark.parametrize("bad", [float("inf"), float("nan")])
def test_an_evidence_that_is_no_number_is_none_and_the_model_still_in_force(bad):
    """A record without a PV change gives the learner an infinite error: the model it
    adopted still goes in (the learner and the controller agree), without a filter."""
    pm = PLANNED["third-order"]
    ctl = TimeOptimalController(SOPDT(1.0, 22.0, 0.45, 0.3), 0.0, 1.0, dt=0.1, mv0=0.5,
                                setpoint=0.5)
    ctl.set_plan_model(pm, evidence=bad)
    assert ctl.plan_models == {"up": pm, "down": pm}
    assert ctl.plan_evidence == {"up": None, "down": None}


def test_without_evidence_the_old_path_plans(monkeypatch):
    """A planning model no held-out record has checked (a model file's): the open-loop
    track, exactly as with the filters never trusted."""
    old = _in_process(monkeypatch, True, 105.0, 40.0, False)
    monkeypatch.undo()
    none = _in_process(monkeypatch, False, 105.0, 40.0, False, evidence=None)
    assert none[:2] == old[:2] and none[2]["plan"] == old[2]["plan"]


def test_a_wrong_models_filter_is_refused_on_its_held_out_evidence(monkeypatch):
    """The triple-lag plant planned on lags (1.2, 0.9, 0.8) s, a moving start soon after
    the first change's hand-off, without a load: its filter takes the model's error
    during the bang for a load and the change settles later than from the open-loop
    track.  Its own held-out evidence (a bang record of the plant) is over the limit,
    and with it the change is planned as on the old path."""
    wrong = Lags(1.0, (1.2, 0.9, 0.8), 0.05)
    sopdt = SOPDT(0.98555, 1.32, 1.0, 0.3482)
    evidence = _evidence(wrong, "triple-lag")
    assert evidence > estimator_lti.EVIDENCE_LIMIT
    run = functools.partial(_in_process, monkeypatch, name="triple-lag", pm=wrong,
                            model=sopdt, load=0.0)
    old = run(True, 45.0, 0.0, False)
    monkeypatch.undo()
    trusted = run(False, 45.0, 0.0, False, evidence=0.0)      # as before the gate
    gated = run(False, 45.0, 0.0, False, evidence=evidence)
    assert trusted[2]["start"] == "moving" and trusted[1] > 1.1 * old[1]   # the defect
    assert gated[:2] == old[:2] and gated[2]["plan"] == old[2]["plan"]


@pytest.mark.parametrize("load", [0.0, -0.0366])
def test_a_replan_is_planned_from_the_track_not_the_filter(monkeypatch, load):
    """A re-plan mid-bang on a near-exact fit with evidence well within the limit: the
    plan is the open-loop track's, whatever the filter says (modes._replan_of); without
    a load it puts the PV at r at t5 within the 2 % band."""
    fit = Lags(0.99764, (20.282, 8.9611, 6.8815), 1.928)
    evidence = _evidence(fit)
    assert evidence <= estimator_lti.EVIDENCE_LIMIT
    old = _in_process(monkeypatch, True, 36.0, 30.0, True, load=load, pm=fit)
    monkeypatch.undo()
    new = _in_process(monkeypatch, False, 36.0, 30.0, True, load=load, pm=fit,
                      evidence=evidence)
    assert new[2]["kind"] == "replanned" and "segments" in new[2]["plan"]
    assert new[:2] == old[:2] and new[2]["plan"] == old[2]["plan"]
    if not load:
        assert abs(new[0]) < 0.02


def _bank_on(plant_pm, pm, rival=0.0, n=600):
    """A FilterBank on ``pm`` fed by a plant that is ``plant_pm``, with the MV wandering;
    ``rival`` is the SOPDT estimator's innovation it is told each sample."""
    plant = _plant(plant_pm)
    bank = estimator_lti.FilterBank([pm, None, pm], 0.0, plant.pv, plant.mv, noise_sd=1e-3)
    for i in range(1, n + 1):
        u = 0.5 + 0.3 * np.sin(i / 40.0)
        bank.update(i * 0.1, plant.step(0.1, u), u, rival)
    return bank


def test_the_bank_trusts_a_filter_that_predicts_the_pv_and_not_one_that_does_not():
    pm = MODELS["third-order"]
    right = _bank_on(pm, pm)
    assert len(right.filters) == 1                          # one filter per model
    assert right.usable(Lags(1.0, (20.0, 10.0, 6.0), 2.05), 0.1, 0.0) is right.filters[0][1]
    assert right.usable(MODELS["underdamped"], 0.1, 0.0) is None   # no filter on that
    # Not without held-out evidence within the limit, however well it predicts.
    assert right.usable(pm, 0.1, None) is None
    assert right.usable(pm, 0.1, 1.01 * estimator_lti.EVIDENCE_LIMIT) is None
    assert right.usable(pm, 0.1, estimator_lti.EVIDENCE_LIMIT) is right.filters[0][1]
    # The same filter on a plant it does not describe: its one-step misses exceed both
    # the rival's (here none) and the floor of the change, so it is not planned from.
    wrong = _bank_on(Lags(1.0, (4.0,), 0.3), pm)
    assert wrong.usable(pm, 0.05, 0.0) is None
    # ... unless the rival predicts worse still.
    worse = _bank_on(Lags(1.0, (4.0,), 0.3), pm, rival=1.0)
    assert worse.usable(pm, 0.05, 0.0) is not None
    fresh = estimator_lti.FilterBank([pm], 0.0, 0.5, 0.5, noise_sd=1e-3)
    assert fresh.usable(pm, 0.1, 0.0) is None                # not warmed up
