"""Class fitting and choice (controller.classfit) on step tests of the catalogue plants:
the true parameters recovered on noise-free records of plants in the class, the SOPDT
kept on SOPDT plants, sensible choices with 1-2 % noise."""
import math

import numpy as np
import pytest

from controller import classes, classfit
from controller.classfit import fit_class, select_class
from controller.models import SOPDT
from ddc import inprocess
from ddc.inprocess import PREROLL
from plant_sim.catalog import make_plant
from plant_sim.noise import Disturbed


def step_test(name, noise=0.0, seed=1, dm=0.05, m0=None, duration=None):
    """``(t, m, c, m0)``: from rest at the scenario's r0 (or MV ``m0``), an MV step of
    ``dm`` of the MV span at t = 0, sampled at the scenario's period, with a pre-roll."""
    plant = make_plant(name)
    if noise:
        plant = Disturbed(plant, noise, seed)
    sc = plant.scenario
    m0 = plant.steady_mv(sc.r0) if m0 is None else m0
    t, m, c = inprocess.step_test(plant, m0, dm * (plant.mv_max - plant.mv_min), sc.dt,
                                  duration or sc.duration)
    return t, m, c, m0


@pytest.mark.parametrize("name,spec,expect", [
    ("third-order", "lags-3", dict(taus=(20.0, 10.0, 6.0), dead=2.0)),
    ("tenth-order", "strejc-10", dict(taus=(10.0,) * 10, dead=0.0)),
    ("triple-lag", "strejc-3", dict(taus=(1.0,) * 3, dead=0.0)),
    ("triple-lag", "lags-3", dict(taus=(1.0,) * 3, dead=0.0)),
    ("underdamped", "underdamped", dict(wn=1 / math.sqrt(200), zeta=1 / math.sqrt(2),
                                        dead=2.0)),
    ("second-order", "sopdt", dict(T=20.0, b=0.5, d=0.1)),
])
def test_fit_recovers_the_plant_in_its_class(name, spec, expect):
    f = fit_class(spec, [step_test(name)])
    assert f.rel_rms < 1e-6 and f.model is not None
    assert classes.gain(f.model) == pytest.approx(1.0, rel=1e-3)
    for k, v in expect.items():
        got = getattr(f.model, k)
        # a zero dead time to within 1 % of the smallest lag
        assert got == pytest.approx(v, rel=0.01, abs=0.01 if k == "dead" else 0)
    assert f.c0 == [pytest.approx(0.5, abs=1e-9)]        # scenario r0


def test_records_are_fitted_jointly_each_with_its_rest_pv():
    up = step_test("third-order", dm=0.05)
    down = step_test("third-order", dm=-0.1, m0=0.7)
    f = fit_class("lags-3", [up, down])
    assert f.model.taus == pytest.approx((20.0, 10.0, 6.0), rel=1e-4)
    assert f.model.dead == pytest.approx(2.0, rel=1e-4)
    assert f.c0 == pytest.approx([0.5, 0.7], abs=1e-9)
    assert f.n_params == 5 + 2


def test_irregular_sampling_is_fitted_exactly():
    t, m, c, m0 = step_test("triple-lag", duration=12.0)
    keep = np.sort(np.random.default_rng(3).choice(t.size, 150, replace=False))
    keep = np.union1d(keep, [PREROLL])      # the step's own sample: the MV is held from it
    f = fit_class("strejc-3", [(t[keep], m[keep], c[keep], m0)])
    assert f.model.taus == pytest.approx((1.0,) * 3, rel=1e-4)


@pytest.mark.parametrize("name,kind,check", [
    ("third-order", "lags-3", lambda m: m.taus == pytest.approx((20, 10, 6), rel=0.01)),
    ("tenth-order", "strejc-10", lambda m: m.taus[0] == pytest.approx(10, rel=0.01)),
    ("underdamped", "underdamped", lambda m: m.zeta == pytest.approx(0.7071, rel=0.01)),
    ("triple-lag", "strejc-3", lambda m: m.taus == pytest.approx((1, 1, 1), rel=0.01)),
    ("second-order", "sopdt", lambda m: (m.T, m.b) == pytest.approx((20, 0.5), rel=1e-3)),
    ("water-tank", "sopdt", lambda m: m.T == pytest.approx(151.8, rel=1e-3)),
])
def test_select_on_noise_free_step_tests(name, kind, check):
    sel = select_class([step_test(name)])
    assert sel.chosen.spec == kind, sel.reason
    assert check(sel.model)
    table = sel.table()
    assert {"sopdt", "underdamped", "lags-3"} <= {r["kind"] for r in table}
    assert all({"kind", "params", "rms", "bic"} <= set(r) for r in table)
    if kind == "sopdt":
        assert sel.reason.startswith("SOPDT kept")


@pytest.mark.parametrize("name,sd", [("second-order", 0.001), ("water-tank", 0.02)])
def test_noise_keeps_the_sopdt_on_sopdt_plants(name, sd):
    """2 % (second order) and 1.7 % (water tank: 0.02 degF on 1.2 degF) of the change."""
    sel = select_class([step_test(name, noise=sd, seed=4)])
    assert sel.chosen.spec == "sopdt", sel.reason
    assert isinstance(sel.model, SOPDT)


@pytest.mark.parametrize("name,sd,allowed", [
    ("third-order", 0.0005, {"sopdt", "strejc-2", "strejc-3", "lags-3", "lags-3+zero",
                             "underdamped"}),
    ("tenth-order", 0.001, {f"strejc-{n}" for n in range(8, 13)}),
])
def test_noise_gives_a_sensible_class_that_predicts_the_plant(name, sd, allowed):
    rec = step_test(name, noise=sd, seed=2)
    sel = select_class([rec])
    assert sel.chosen.spec in allowed, sel.reason
    clean = step_test(name)
    err = classes.response(sel.model, clean[0], clean[1], clean[3], 0.5) - clean[2]
    # within the noise, and better than the SOPDT
    sop = sel.fits["sopdt"].model
    err_sop = classes.response(sop, clean[0], clean[1], clean[3], 0.5) - clean[2]
    assert np.sqrt(np.mean(err ** 2)) < 0.5 * sd
    assert np.sqrt(np.mean(err ** 2)) < np.sqrt(np.mean(err_sop ** 2))


def test_held_out_records_must_be_predicted_no_worse_than_by_the_sopdt():
    cands = ("sopdt", "lags-3", "strejc-3")
    fitted = [step_test("third-order", noise=0.0005, seed=5)]
    good = [step_test("third-order", noise=0.0005, seed=6, dm=-0.08, m0=0.6)]
    sel = select_class(fitted, held_out=good, candidates=cands)
    assert sel.chosen.spec == "lags-3" and set(sel.held_out) == set(cands)
    assert sel.held_out["lags-3"] < sel.held_out["sopdt"] and "held-out" in sel.reason
    # held-out records that the SOPDT's fit predicts exactly (made by it): vetoed
    t, m, _, m0 = good[0]
    made = [(t, m, classes.response(sel.fits["sopdt"].model, t, m, m0, 0.6), m0)]
    veto = select_class(fitted, held_out=made, candidates=cands)
    assert veto.held_out["sopdt"] < 1e-12 < veto.held_out["lags-3"]
    assert veto.chosen.spec == "sopdt" and "held-out" in veto.reason


def test_predict_is_zero_on_the_model_own_response():
    t = np.arange(500) * 0.1
    m = np.where(t < 5, 0.2, 0.7)
    model = classes.Lags(1.5, (3.0, 1.0), 0.25)
    c = 9.0 + classes.response(model, t, m, 0.2)
    assert classfit.predict(model, [(t, m, c, 0.2)]) < 1e-12
    assert classfit.predict(classes.Lags(1.5, (3.0,), 0.25), [(t, m, c, 0.2)]) > 1e-3


@pytest.mark.parametrize("records,says", [
    ([], "no records"),
    ([(np.arange(5.0), np.ones(5), np.ones(5), 1.0)], "at least 10"),
    ([(np.arange(20.0), np.ones(19), np.ones(20), 1.0)], "one length"),
    ([(np.zeros(20), np.ones(20), np.ones(20), 1.0)], "increase"),
])
def test_unusable_records_are_refused(records, says):
    with pytest.raises(ValueError, match=says):
        fit_class("sopdt", records)


def test_unknown_class_is_refused():
    rec = step_test("triple-lag", duration=5.0)
    for spec in ("pid", "strejc-0", "underdamped+zero"):
        with pytest.raises(ValueError, match="class|unknown"):
            fit_class(spec, [rec])
