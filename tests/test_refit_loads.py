"""Unmeasured loads during a transient (issue 11): the refit fits them, and the decision
on a refit (controller.evidence.Learner) holds it against a held-out record and bounds
its step.

The plant is the water tank from its energy balances (plant_sim.water_tank), whose
heater-to-outlet dynamics are exactly the SOPDT of its ``linearization()`` and whose
inlet temperature enters vessel 1 with unit gain: a step of the inlet by L degF is
exactly an input-referred load of L / 12.09 kW, whose PV effect at rest is L degF.  The
load is injected here, by ``set_inlet`` between samples, never through the code under
test; every "truth" below is that plant's.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import integrate_sopdt
from controller import adapt, loads
from controller.evidence import FIRST_STEP, STEP_MAX, STEP_MIN, Learner
from controller.models import SOPDT
from controller.refit import FitResult, refit
from ddc.inprocess import run_campaign, run_change
from plant_sim.water_tank import WaterTank

NOISE = 0.003            # degF, measurement noise: 0.1 % of the 3.16 degF change


class LoadedTank(WaterTank):
    """The water tank with inlet steps ``loads = [(plant time s, degF change), ...]``,
    an inlet random walk (degF/sqrt(s)) and white measurement noise (degF)."""

    def __init__(self, loads=(), walk=0.0, noise=0.0, seed=0, **kw):
        self.loads, self.walk, self.noise, self.seed = list(loads), walk, noise, seed
        super().__init__(**kw)
        self.base_inlet = self.inlet

    def reset(self, mv):
        super().reset(mv)
        self.todo = sorted(getattr(self, "loads", []))
        walk_ss, noise_ss = np.random.SeedSequence(getattr(self, "seed", 0)).spawn(2)
        self.walk_rng = np.random.default_rng(walk_ss)
        self.noise_rng = np.random.default_rng(noise_ss)

    def step(self, dt, mv):
        while self.todo and self.t >= self.todo[0][0] - 1e-9:
            self.set_inlet(self.base_inlet + self.todo.pop(0)[1])
        if self.walk:
            self.set_inlet(self.inlet + self.walk * math.sqrt(dt)
                           * self.walk_rng.standard_normal())
        pv = super().step(dt, mv)
        return pv + (self.noise * self.noise_rng.standard_normal() if self.noise else 0.0)


_tank = WaterTank()
_Kp, _T1, _T2, _theta = _tank.linearization()
TRUE = SOPDT(_Kp, _T1, _T2 / _T1, _theta / _T1)
SC = _tank.scenario
K, k = _tank.mv_max, _tank.mv_min
PRE = 20.0               # run_change's pre-roll (s): plant time of the change


def transient(up=False, **load):
    """One time-optimal change of the tank (down: the paper's -3.16 degF, up: back),
    made with the true model; the finished Transient (record, m_ref, model)."""
    r0, r = (SC.r, SC.r0) if up else (SC.r0, SC.r)
    run = run_change(LoadedTank(**load), r0, r, SC.dt, SC.duration, policy="auto",
                     model=TRUE)
    (tr,) = run.transients
    return tr


def fit_of(tr, **kw):
    return refit(*tr.record(), model0=tr.model, m0=tr.m_ref, **kw)


def errors(model):
    return abs(model.Kp / TRUE.Kp - 1.0), abs(model.T / TRUE.T - 1.0)


def decide(learner, fit, tr, old=TRUE):
    return learner.decide(fit, tr.record(), old, r0=tr.r0, r=tr.r, m0=tr.m_ref, K=K, k=k,
                          direction=tr.direction)


# ------------------------------------------------------------------ the refit


@pytest.mark.parametrize("noise", [0.0, NOISE])
@pytest.mark.parametrize("size", [1.0, -1.0])
def test_a_load_step_during_the_transient_is_fitted_with_the_model(size, noise):
    """Inlet +-1 degF 60 s into the change: the fit without a load is 25-45 % off in Kp
    and 40-75 % in T; with the load fitted, within 2 %, the load where and as large as
    it was."""
    tr = transient(loads=[(PRE + 60.0, size)], noise=noise)
    blind = fit_of(tr, disturbance="none")
    assert max(errors(blind.model)) > 0.2            # the failure being fixed
    fit = fit_of(tr)
    assert fit.accepted, fit.reason
    assert max(errors(fit.model)) < 0.02, fit.model
    dist = fit.to_dict()["disturbance"]
    assert dist["kind"] == "step" and "step load" in fit.reason
    assert dist["t"] == pytest.approx(60.0, abs=6.0)
    assert dist["pv_size"] == pytest.approx(size, rel=0.1)     # the inlet's unit gain
    assert dist["size"] == pytest.approx(size / _Kp, rel=0.1)  # MV units: kW
    assert dist["test"]["F"] > loads.LOAD_F


@pytest.mark.parametrize("noise", [0.0, NOISE])
def test_a_clean_record_gives_the_model_of_the_fit_without_a_load(noise):
    for up in (False, True):
        tr = transient(up=up, noise=noise)
        fit, blind = fit_of(tr), fit_of(tr, disturbance="none")
        assert fit.disturbance["kind"] == "none"
        for name in ("Kp", "T", "b", "d"):
            assert getattr(fit.model, name) == pytest.approx(getattr(blind.model, name),
                                                             rel=1e-6)
        assert (fit.rms, fit.verdict) == (blind.rms, blind.verdict)
        assert max(errors(fit.model)) < 0.02


def test_no_phantom_load_on_white_noise():
    """A load is never selected on records of the exact SOPDT with white noise: the
    load test's false-alarm rate (its F stays far below LOAD_F)."""
    tr = transient()
    t, m, c = tr.record()
    rng = np.random.default_rng(11)
    for _ in range(20):
        fit = refit(t, m, c + rng.normal(0.0, 0.01, c.size), model0=tr.model,
                    m0=tr.m_ref)
        assert fit.disturbance["kind"] == "none", fit.disturbance


def test_the_load_test_discounts_a_smooth_misfit():
    """A residual that is one smooth bump is worth a few samples, white noise all of
    them (loads.effective_samples), so removing the bump is no evidence of a load."""
    n = 1000
    x = np.linspace(0.0, 1.0, n)
    smooth = np.sin(3 * np.pi * x)
    n_eff, rho = loads.effective_samples(smooth)
    assert rho > 0.99 and n_eff < 10
    white = np.random.default_rng(3).normal(size=n)
    assert loads.effective_samples(white)[0] > 0.9 * n
    test = loads.load_test(smooth, 0.5 * smooth, p=5, load_pv=0.1, excursion=1.0)
    assert not test.selected and test.F < loads.LOAD_F
    test = loads.load_test(white + 5 * smooth, white, p=5, load_pv=0.1, excursion=1.0)
    assert test.selected


# ------------------------------------------------------------------ the decision


def learned(n=3, noise=NOISE):
    """A learner that has adopted ``n`` clean refits of alternating changes, and the
    model in use then."""
    learner, model = Learner(), TRUE
    for i in range(n):
        tr = transient(up=bool(i % 2), noise=noise, seed=100 + i)
        fit = fit_of(tr)
        d = decide(learner, fit, tr, model)
        assert d.adopt, d.reason
        learner.learn(d, True)
        model = d.model
    return learner, model


CHECKS = ("fit rejected", "held-out check failed", "outside the bounded step")


@pytest.mark.parametrize("load", [
    {"loads": [(PRE + 60.0, 1.0)]}, {"loads": [(PRE + 60.0, -1.0)]},
    {"loads": [(PRE + 60.0, 0.3)]}, {"loads": [(PRE + 60.0, -0.3)]},
    *({"walk": 0.02, "seed": s} for s in range(6))],
    ids=["+1", "-1", "+0.3", "-0.3", *(f"walk{s}" for s in range(6))])
def test_a_disturbed_refit_is_adopted_close_to_the_plant_or_refused_by_name(load):
    learner, model = learned()
    assert max(errors(model)) < 0.01
    tr = transient(noise=NOISE, **load)
    fit = fit_of(tr)
    d = decide(learner, fit, tr, model)
    if d.adopt:
        assert max(errors(d.model)) <= 0.10, (d.model, d.reason)
    else:
        assert d.reason.startswith(CHECKS), d.reason


def test_a_candidate_that_predicts_the_held_out_record_worse_is_refused():
    learner, model = learned(1)
    tr = transient(loads=[(PRE + 60.0, -1.0)], noise=NOISE)
    blind = fit_of(tr, disturbance="none")           # accepted, Kp +40 %, T +70 %
    assert blind.accepted and max(errors(blind.model)) > 0.3
    d = decide(learner, blind, tr, model)
    assert not d.adopt and d.reason.startswith("held-out check failed"), d.reason
    f = d.figures
    assert f["held_out_rms"] > f["held_out_allowed"] > f["held_out_rms_in_use"]
    # The model in use predicts its clean held-out record to the noise added to it.
    assert f["held_out_rms_in_use"] == pytest.approx(NOISE, rel=0.2)
    # Without a held-out record the same candidate is not refused by that check.
    fresh = decide(Learner(), blind, tr, model)
    assert "held-out" not in fresh.reason


def _fit(model, rms=NOISE, excursion=3.16, **kw):
    return FitResult(model, rms, {}, 1000, 10, True, 10.0, "accepted", "test",
                     noise=NOISE, excursion=excursion, **kw)


def _change():
    return {"r0": SC.r0, "r": SC.r, "m0": 1.1, "K": K, "k": k}


def test_the_step_cap_tightens_as_records_agree():
    learner = Learner()
    caps = []
    for i in range(5):
        caps.append(learner.cap())
        d = learner.decide(_fit(TRUE), _record(), TRUE, **_change())
        assert d.adopt and d.step == "free", d.reason
        learner.learn(d, True)
    assert caps == pytest.approx([FIRST_STEP, STEP_MAX, (STEP_MAX + STEP_MIN) / 2,
                                  STEP_MIN, STEP_MIN])


def _record():
    t = np.arange(300.0)
    return t, np.full(t.size, 1.1), np.full(t.size, SC.r0)


def _record_of(model):
    """A change's record (MV 1.1 -> 0.9 kW at 20 s) of the plant ``model``, integrated
    independently of the code under test."""
    t = np.arange(0.0, 1500.0)
    c, _ = integrate_sopdt(model, [(0.0, 1.1), (20.0, 0.9)], t, 1.1, SC.r0)
    return t, np.where(t < 20.0, 1.1, 0.9), c


@pytest.mark.parametrize("factor", [2.5, 0.4])
def test_a_refit_beyond_the_cap_moves_the_model_by_the_cap(factor):
    """Once a record has been adopted, a plant with Kp and T ``factor`` times the
    model's, fitted exactly from its records: each adoption moves the model by the cap,
    no more, towards it, every parameter the same fraction of the way."""
    learner, old = Learner(), TRUE
    learner.learn(learner.decide(_fit(TRUE), _record_of(TRUE), TRUE, **_change()), True)
    learner.evidence().held_out = None       # the cap alone (that record would refuse)
    far = SOPDT(TRUE.Kp * factor, TRUE.T * factor, 0.3, 20.0 / (TRUE.T * factor))
    record = _record_of(far)
    for cap in (STEP_MAX, STEP_MAX):            # bounded steps do not tighten the cap
        d = learner.decide(_fit(far), record, old, **_change())
        assert d.adopt and d.step == "bounded", d.reason
        assert "bounded step" in d.reason
        ratio = (d.model.Kp / old.Kp, d.model.T / old.T)
        assert ratio == pytest.approx(((1 + cap) ** math.copysign(1, factor - 1),) * 2)
        lam = math.log1p(cap) / abs(math.log(far.T / old.T))
        assert d.model.b == pytest.approx(old.b + lam * (far.b - old.b))
        assert d.model.dead_time == pytest.approx(
            old.dead_time + lam * (far.dead_time - old.dead_time))
        learner.learn(d, True)
        old = d.model


@pytest.mark.parametrize("factor", [2.5, 0.4])
def test_a_first_record_that_refutes_the_model_in_use_moves_it_all_the_way(factor):
    """Before anything has been learned, a record the model in use misses by more than
    REFUTED limits lifts the cap to the plausibility bound: the fit is adopted whole."""
    from controller.evidence import PLAUSIBILITY, REFUTED
    far = SOPDT(TRUE.Kp * factor, TRUE.T * factor, 0.3, 20.0 / (TRUE.T * factor))
    d = Learner().decide(_fit(far), _record_of(far), TRUE, **_change())
    assert d.adopt and d.step == "free" and d.model == far, d.reason
    assert d.figures["in_use_rms"] > REFUTED * d.figures["in_use_limit"]
    assert d.figures["cap"] == PLAUSIBILITY - 1.0
    # Refuted too, but a load was fitted: a suspicious record stays bounded.
    from controller.evidence import _within
    near = SOPDT(TRUE.Kp * 1.6, TRUE.T, TRUE.b, TRUE.d)
    loaded = _fit(near, disturbance={"kind": "step", "t": 100.0, "size": 0.05})
    d = Learner().decide(loaded, _record_of(near), TRUE, **_change())
    assert not d.adopt or _within(d.model, TRUE, STEP_MIN), d.reason


def test_a_suspicious_record_is_refused_beyond_the_tightest_step_not_clipped():
    learner = Learner()
    load = {"kind": "step", "t": 60.0, "size": 0.08, "pv_size": 1.0}
    near = SOPDT(TRUE.Kp * 1.05, TRUE.T * 1.08, TRUE.b, TRUE.d)
    d = learner.decide(_fit(near, disturbance=load), _record(), TRUE, **_change())
    assert d.adopt and d.model == near                # a load, and close: adopted
    far = SOPDT(TRUE.Kp * 1.7, TRUE.T * 1.7, TRUE.b, TRUE.d)
    d = learner.decide(_fit(far, disturbance=load), _record(), TRUE, **_change())
    assert not d.adopt and d.reason.startswith("outside the bounded step"), d.reason
    assert "load was fitted" in d.reason and "factor 1.1" in d.reason
    d = learner.decide(_fit(far), _record(), TRUE, **_change())      # no load: clipped
    assert d.adopt and d.step == "bounded"


def test_two_agreeing_refits_overrule_the_held_out_record():
    """A plant that really changed (gain and both lags +30 %): the first refit fails the
    held-out check and is remembered; the second agrees with it and is adopted, bounded,
    towards the changed plant."""
    learner, model = learned(1)
    changed = {"gain": _Kp * 1.3, "tau1": _T1 * 1.3, "tau2": _T2 * 1.3}
    trs = [transient(noise=NOISE, seed=s, **changed) for s in (1, 2)]
    d1 = decide(learner, fit_of(trs[0]), trs[0], model)
    assert not d1.adopt and d1.reason.startswith("held-out check failed"), d1.reason
    learner.learn(d1, False)
    d2 = decide(learner, fit_of(trs[1]), trs[1], model)
    assert d2.adopt and d2.step == "agreed" and "the plant has moved" in d2.reason
    moves = (d2.model.Kp / model.Kp, d2.model.T / model.T)
    assert max(moves) == pytest.approx(1.0 + learner.cap())
    assert min(moves) > 1.0


def test_evidence_is_kept_per_direction():
    learner = Learner(per_direction=True)
    d = learner.decide(_fit(TRUE), _record(), TRUE, direction="up", **_change())
    learner.learn(d, True)
    assert learner.cap("up") == STEP_MAX and learner.cap("down") == FIRST_STEP
    assert learner.evidence("up").held_out is not None
    assert learner.evidence("down").held_out is None
    shared = Learner()
    shared.learn(shared.decide(_fit(TRUE), _record(), TRUE, direction="up", **_change()),
                 True)
    assert shared.cap("down") == STEP_MAX


def test_the_service_path_decides_as_the_learner_and_never_from_a_bad_file():
    tr = transient(noise=NOISE)
    t, m, c = tr.record()
    fit = fit_of(tr)
    rec = {"t": t, "mv": m, "pv": c}
    learner = Learner()
    ok, why, revised, d = adapt.refit_decision(learner, fit, tr, rec, K, k)
    mine = Learner().decide(fit, (t, m, c), tr.model, r0=tr.r0, r=tr.r, m0=tr.m_ref,
                            K=K, k=k, direction=tr.direction)
    assert ok and (why, revised, d.model) == (mine.reason, mine.revised, mine.model)
    assert learner.evidence().adopted == 1
    short = {"t": t[:-1], "mv": m[:-1], "pv": c[:-1]}
    other = Learner()
    ok, why, _, _ = adapt.refit_decision(other, fit, tr, short, K, k)
    assert not ok and why.startswith("transient file incomplete")
    assert other.evidence().adopted == 0 and other.evidence().held_out is None


def test_adoption_checks_name_every_failure():
    old = TRUE
    for new, text in ((SOPDT(-TRUE.Kp, TRUE.T, TRUE.b, TRUE.d), "gain changed sign"),
                      (SOPDT(TRUE.Kp, TRUE.T * 4, TRUE.b, TRUE.d), "implausible jump: T")):
        d = Learner().decide(_fit(new), _record(), old, **_change())
        assert not d.adopt and text in d.reason
    rejected = FitResult(TRUE, 1.0, {}, 100, 5, True, 10.0, "rejected", "poor fit")
    d = Learner().decide(rejected, _record(), old, **_change())
    assert not d.adopt and d.reason.startswith("fit rejected: poor fit")


# ------------------------------------------------------------------ the campaign


def campaign(**load):
    return run_campaign(LoadedTank(**load), [SC.r, SC.r0, SC.r, SC.r0], TRUE, SC.dt)


@pytest.mark.parametrize("size", [1.0, -1.0])
def test_a_load_before_a_change_no_longer_spoils_the_next_transients(size):
    """Inlet +-1 degF at plant time 51 s, 100 s before the campaign's first change
    (requested after a major time constant at rest, 151 s): fitted, not learned.  The
    record starts with the PID still answering the load, so the fit sees what of it is
    left at the record's start (the MV before the record is not in it): a load of the
    right sign, before the change; the model within 1 % where the fit without it was
    15-25 % off and cost the next change 10 % overshoot."""
    rows = campaign(loads=[(51.0, size)])
    first = rows[0].fit
    t_change = rows[0].record[0][20]                  # after the 20-sample pre-roll
    assert first["disturbance"]["kind"] == "step"
    assert first["disturbance"]["t"] < t_change
    assert math.copysign(1.0, first["disturbance"]["pv_size"]) == size
    for row in rows:
        assert row.adopted, row.fit["adoption"]
        assert max(errors(SOPDT.from_dict(row.fit["adopted_model"]))) < 0.03
    for row in rows[1:]:
        assert row.figures["overshoot_pct"] < 3.0, row.figures


def test_the_campaign_takes_a_refuted_first_model_to_the_fit_at_once():
    """A model twice too slow, which the first record refutes: one refit takes the
    loop to the plant (the fit is within 2 %), and it stays there."""
    slow = SOPDT(TRUE.Kp, 2.0 * TRUE.T, TRUE.b, TRUE.d)
    rows = run_campaign(WaterTank(), [SC.r, SC.r0, SC.r, SC.r0], slow, SC.dt)
    adopted = [SOPDT.from_dict(r.fit["adopted_model"]) for r in rows]
    assert rows[0].fit["T"] == pytest.approx(TRUE.T, rel=0.02)     # the fit was right
    assert all(r.adopted for r in rows)
    assert all(max(errors(a)) < 0.02 for a in adopted)
