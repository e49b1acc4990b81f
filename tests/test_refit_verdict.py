"""The fit verdict on its own (controller.refit.judge): figures and limits in, verdict and
reason out, no fitting."""
from __future__ import annotations

import dataclasses
import json
import math

import pytest

from controller.identify import rest_values
from controller.refit import (ACCEPTED, MAX_COND, NONLINEAR_REL_RMS_LIMIT, REJECTED,
                              FitFigures, FitLimits, FitResult, Verdict, judge, refit)
from test_refit import WRONG, eq8_record, noisy

#: A well-determined fit of a clearly visible transient (PV units: a 0.15 change,
#: 0.1 % noise), comfortably inside every limit.
GOOD = FitFigures(converged=True, message="`xtol` termination condition is satisfied.",
                  cond=8.0, Kp=1.0, T=20.0, stderr_Kp=0.01, stderr_T=0.2, rms=7.5e-4,
                  noise=7.5e-4, excursion=0.15, drift=1e-4, n_rest=100)


def fails(**changes) -> str:
    verdict, reason = judge(dataclasses.replace(GOOD, **changes))
    assert verdict == REJECTED
    return reason


def test_good_figures_are_accepted_with_a_summary():
    verdict, reason = judge(GOOD)
    assert verdict is Verdict.ACCEPTED and verdict == "accepted"
    # The RMS limit here is the 2 % floor of the excursion (0.003), not 3 x noise.
    assert reason == ("fit accepted: RMS 0.00075 <= 0.003, condition number 8, "
                      "relative stderr Kp 0.01, T 0.01")


@pytest.mark.parametrize("changes, words", [
    ({"converged": False, "message": "The maximum number of function evaluations is exceeded."},
     "did not converge (The maximum number of function evaluations is exceeded.)"),
    ({"cond": 2e4}, "ill-conditioned: condition number 2e+04 > 1e+04"),
    ({"stderr_Kp": 0.3}, "Kp poorly determined: relative stderr 0.3 > 0.2"),
    ({"Kp": -1.0, "stderr_Kp": 0.3}, "Kp poorly determined: relative stderr 0.3 > 0.2"),
    ({"stderr_T": 5.0}, "T poorly determined: relative stderr 0.25 > 0.2"),
    ({"excursion": 5e-3}, "too little excitation: PV excursion 0.005 < 10 x noise 0.00075"),
    ({"rms": 0.01}, "poor fit: RMS residual 0.01 > limit 0.003 "
                    "(max of 3 x noise, 2% of excursion)"),
    ({"drift": -0.01}, "not at rest at the start: the PV drifts -0.01 over the 100 leading "
                       "rest rows (limit 0.0075; pass m0 if the MV had already left rest)"),
])
def test_each_test_rejects_alone_with_its_reason(changes, words):
    assert fails(**changes) == words


def test_every_failed_test_is_reported_in_a_fixed_order():
    reason = fails(converged=False, cond=1e5, stderr_Kp=1.0, stderr_T=10.0,
                   excursion=1e-3, rms=0.1, drift=0.5)
    heads = ["did not converge", "ill-conditioned", "Kp poorly determined",
             "T poorly determined", "too little excitation", "poor fit",
             "not at rest at the start"]
    where = [reason.find(h) for h in heads]
    assert reason.startswith(heads[0]) and where == sorted(where) and min(where) >= 0


@pytest.mark.parametrize("name", ["cond", "stderr_Kp", "stderr_T", "rms", "excursion", "drift"])
def test_a_nan_figure_fails_its_test(name):
    assert fails(**{name: math.nan})


def test_a_noise_free_record_needs_an_excursion():
    assert "too little excitation" in fails(noise=0.0, rms=0.0, excursion=0.0)
    verdict, _ = judge(dataclasses.replace(GOOD, noise=0.0, rms=1e-6))
    assert verdict == ACCEPTED


def test_the_limits_are_inputs():
    poor = dataclasses.replace(GOOD, rms=0.005)              # 3.3 % of the excursion
    assert judge(poor)[0] == REJECTED
    loose = FitLimits(rel_rms=NONLINEAR_REL_RMS_LIMIT)
    verdict, reason = judge(poor, loose)
    assert verdict == ACCEPTED and "<= 0.0075" in reason
    assert judge(GOOD, FitLimits(max_cond=5.0))[0] == REJECTED
    assert judge(GOOD, FitLimits(min_snr=1000.0))[0] == REJECTED
    assert FitLimits().max_cond == MAX_COND


def test_the_noise_floor_of_the_rms_and_drift_limits():
    lim = FitLimits()
    assert lim.rms_limit(noise=0.01, excursion=0.15) == pytest.approx(0.03)   # 3 x noise
    assert lim.rms_limit(noise=1e-4, excursion=0.15) == pytest.approx(0.003)  # 2 % of 0.15
    assert lim.drift_limit(noise=1e-4, excursion=0.15) == pytest.approx(0.0075)


@pytest.mark.parametrize("n, verdict", [(None, ACCEPTED), (250, REJECTED), (150, REJECTED)])
def test_refit_verdict_is_judge_of_its_figures(n, verdict):
    """Whole record, and records cut off early in the transient (poorly determined; not
    converged and ill-conditioned)."""
    t, m, c = (x[:n] for x in eq8_record(17.6, 21.5))
    record = (t, m, noisy(c, 9))
    fit = refit(*record, WRONG)
    assert fit.verdict == verdict
    rest = rest_values(*record)
    fig = FitFigures(fit.converged, fit.message, fit.cond, fit.model.Kp, fit.model.T,
                     fit.stderr["Kp"], fit.stderr["T"], fit.rms, fit.noise, fit.excursion,
                     rest.drift, rest.n_rest)
    assert judge(fig) == (fit.verdict, fit.reason)


def test_fit_result_verdict_is_an_enum_and_plain_on_the_wire():
    fit = FitResult(None, math.nan, {}, 3, 0, False, math.nan, "rejected", "too few")
    assert fit.verdict is Verdict.REJECTED and not fit.accepted
    d = fit.to_dict()
    assert type(d["verdict"]) is str and d["verdict"] == "rejected"
    assert json.loads(json.dumps(fit.to_dict()))["verdict"] == "rejected"
    with pytest.raises(ValueError):
        FitResult(None, math.nan, {}, 3, 0, False, math.nan, "maybe", "")
