"""The nonlinear reactor in process (issue 4): an increase and a decrease of about 6 K each
settle without quenching, with direction-specific models converging over repeated changes.

The plant is the CSTR of method.md section 4 (coolant flow 0..20 cc/s, Kp < 0, measured
through a 6 s Pade dead time), at its operating point 460.006 K, changing to 466 K and
back.  Everything is noise-free and deterministic; the whole module runs in a few seconds.
"""
import math

import numpy as np
import pytest

from controller.identify import step_estimate
from controller.models import SOPDT
from controller.refit import NONLINEAR_REL_RMS_LIMIT, refit
from plant_sim.catalog import make_plant
from ddc.inprocess import (identify_by_step_test, rest_mv, run_campaign, run_change,
                                  step_test)

DT = 1.0
LOW, HIGH = 460.006, 466.0
#: What the controller service's step test (+2 cc/s, towards mid-range) identifies: a
#: short dead time and a long minor lag, which SIMC-tight turned into a limit cycle.
SERVICE_MODEL = SOPDT(-4.938, 61.088, 0.2593, 0.05435)


def campaign(model0, n=8):
    plant = make_plant("reactor")
    quenched = []
    rows = run_campaign(plant, [HIGH, LOW] * (n // 2), model0, DT, per_direction=True,
                        rel_rms_limit=NONLINEAR_REL_RMS_LIMIT,
                        on_row=lambda row: quenched.append(plant.quenched))
    return plant, rows, quenched


def by_direction(rows):
    up = [r for r in rows if r.r > r.r0]
    down = [r for r in rows if r.r < r.r0]
    return up, down


@pytest.fixture(scope="module")
def from_step_test():
    model0, ident = identify_by_step_test(make_plant("reactor"), LOW, HIGH, DT, 600.0)
    return (model0, ident) + campaign(model0)


def test_step_test_is_small_and_towards_the_change(from_step_test):
    model0, ident, *_ = from_step_test
    # 5 % of the span (the paper's 1 cc/s), less coolant: the PV rises, as for 460 -> 466.
    assert ident["dm"] == pytest.approx(-1.0)
    assert ident["fit"]["verdict"] == "accepted"
    assert model0.Kp < 0 and model0.b > 0.02          # a real minor lag (see below)


def test_increase_and_decrease_settle_without_quenching(from_step_test):
    _, _, plant, rows, quenched = from_step_test
    assert len(rows) == 8 and not any(quenched) and not plant.quenched
    for row in rows:
        t, m, c = row.record
        fig = row.figures
        assert abs(abs(row.r - row.r0) - 6.0) < 0.2
        assert math.isfinite(fig["settling_2"]), (row.r0, row.r, fig)
        assert abs(c[-1] - row.r) <= 0.02 * abs(row.r - row.r0)   # ends inside the band
        assert c.min() > 455.0 and c.max() < 475.0                # far from extinction (435 K)
    up, down = by_direction(rows)
    # Once the model of each direction has been refitted, the changes are good ones.
    for row in up[1:] + down[1:]:
        fig = row.figures
        assert fig["overshoot_pct"] < 15.0, fig
        assert fig["settling_2"] < 150.0 and fig["settling_10"] < 70.0, fig
    # ... and clearly better than the first increase, made with the step-test model.
    assert max(r.figures["settling_2"] for r in up[1:]) < 0.5 * up[0].figures["settling_2"]
    assert max(r.figures["overshoot_pct"] for r in up[1:]) < 0.25 * up[0].figures["overshoot_pct"]


def test_direction_models_converge(from_step_test):
    _, _, _, rows, _ = from_step_test
    assert all(r.fit["verdict"] == "accepted" for r in rows)
    # A refit may be refused only by the held-out check (the first record of a direction,
    # made with the step test's model, is not what the plant does under a good one),
    # and the next refit that agrees with it is adopted.
    refused = [r for r in rows if not r.adopted]
    assert all(r.fit["adoption"].startswith("held-out check failed") for r in refused)
    assert len(refused) <= 2
    up, down = by_direction(rows)
    for rs in (up, down):
        # The switching times the direction's model gives settle down: the last two plans
        # of each direction agree to within one sample period.
        a, b = rs[-2].plan, rs[-1].plan
        assert abs(a["t2"] - b["t2"]) <= DT and abs(a["t4"] - b["t4"]) <= DT, (a, b)
        fits = [SOPDT.from_dict(r.fit) for r in rs[1:]]
        assert max(f.Kp for f in fits) / min(f.Kp for f in fits) < 1.15
    # Direction-specific: cooling down is answered much more slowly than heating up.
    m_up, m_down = (SOPDT.from_dict(rs[-1].fit) for rs in (up, down))
    assert m_down.T > 2.0 * m_up.T
    # The controller really uses them: the last change of each direction was planned with
    # the model adopted after the previous change of that direction.
    for rs in (up, down):
        assert rs[-2].adopted
        assert rs[-1].model_used == SOPDT.from_dict(rs[-2].fit["adopted_model"]).normalized()


def test_from_the_service_step_test_model_no_limit_cycle_and_it_learns():
    """The model the service's +2 cc/s step test gives: the first increase overshoots
    (the model is wrong), but the PID after the hand-off settles it and the refit is
    adopted; from the second change of each direction on the changes are good."""
    plant, rows, quenched = campaign(SERVICE_MODEL)
    assert not any(quenched) and all(r.adopted for r in rows)
    assert all(math.isfinite(r.figures["settling_2"]) for r in rows)
    up, down = by_direction(rows)
    for row in up[1:] + down[1:]:
        assert row.figures["overshoot_pct"] < 15.0 and row.figures["settling_2"] < 150.0


@pytest.mark.parametrize("r0, r", [(LOW, HIGH), (HIGH, LOW)])
def test_pid_alone_from_the_service_model_settles(r0, r):
    """SIMC-tight on this model limit-cycled between the coolant limits (about 3 K peak to
    peak for ever); the default robust tuning settles both ways."""
    run = run_change(make_plant("reactor"), r0, r, DT, 900.0, policy="pid",
                     model=SERVICE_MODEL)
    fig = run.metrics()
    assert math.isfinite(fig["settling_2"]) and fig["settling_2"] < 300.0, fig
    assert fig["overshoot_pct"] < 20.0
    assert np.ptp(run.pv[-300:]) < 0.01
    tight = run_change(make_plant("reactor"), r0, r, DT, 900.0, policy="pid",
                       model=SERVICE_MODEL, tau_c="tight")
    assert np.ptp(tight.pv[-300:]) > 1.0                 # the failure this guards against


def test_refit_leaves_the_first_order_corner_of_a_step_test():
    """The heating step's response is not SOPDT-shaped, so the step estimate clips to
    b = 0 with a long dead time; at b = 0 a minor lag and extra dead time look alike to
    the gradient, and the refit used to stop there.  It must find the lag."""
    plant = make_plant("reactor")
    t, m, c = step_test(plant, rest_mv(plant, LOW), -1.0, DT, 600.0)
    first = step_estimate(t, m, c)
    assert first.b == 0.0 and first.dead_time > 12.0
    fit = refit(t, m, c, model0=first)
    assert fit.accepted and fit.extras["restart"]["taken"]
    assert fit.model.b > 0.05 and 5.0 < fit.model.dead_time < 10.0
    assert fit.extras["restart"]["cost1"] < 0.2 * fit.extras["restart"]["cost0"]


def test_robust_tuning_rule_and_refit_limit_option():
    """The controller's default tau_c is max(theta, T/5): SIMC-tight wherever the dead
    time is at least a fifth of T, slower only on lag-dominant models; the relaxed fit
    limit is an explicit option, the 2 % default is unchanged."""
    from controller.tuning import ROBUST_TC_FRACTION, closed_loop_tc, pid_from_model, simc
    lag_dominant = SOPDT(2.0, 20.0, 0.5, 0.1)                       # theta = 2 s < T/5 = 4 s
    assert closed_loop_tc(lag_dominant, "tight") == pytest.approx(2.0)
    assert closed_loop_tc(lag_dominant) == pytest.approx(ROBUST_TC_FRACTION * 20.0)
    assert simc(lag_dominant).Kc == pytest.approx(20.0 / (2.0 * 4.0))   # published default
    assert simc(lag_dominant, "robust").Kc == pytest.approx(20.0 / (2.0 * 6.0))
    assert pid_from_model(lag_dominant, 0.0, 1.0).Kc == pytest.approx(
        simc(lag_dominant, "robust").to_parallel().Kc)
    delay_dominant = SOPDT(1.0, 10.0, 0.2, 0.5)                     # theta = 5 s >= T/5
    assert simc(delay_dominant, "robust") == simc(delay_dominant, "tight")
    with pytest.raises(ValueError):
        simc(lag_dominant, "smooth")
    plant = make_plant("reactor")
    t, m, c = step_test(plant, rest_mv(plant, LOW), -1.0, DT, 600.0)
    with pytest.raises(ValueError):
        refit(t, m, c, rel_rms_limit=0.0)
    strict = refit(t, m, c, rel_rms_limit=1e-4)
    assert not strict.accepted and "0.01% of excursion" in strict.reason, strict.reason
    assert refit(t, m, c).reason.startswith("fit accepted")                # 2 %: fine here


def test_a_model_identified_in_the_direction_of_the_change_overshoots_less():
    """Why ``--step-return step`` with ``--per-direction``: a step test that cooled the
    reactor gives a model too slow for heating, and the first increase planned with it
    overshoots about twice as far as one planned with the model of a heating step."""
    over = {}
    for sign in (-1, 1):                          # coolant down (heats), coolant up (cools)
        model, _ = identify_by_step_test(make_plant("reactor"), LOW, HIGH, DT, 3000.0,
                                         size=0.05, direction=sign,
                                         rel_rms_limit=NONLINEAR_REL_RMS_LIMIT)
        (row,) = run_campaign(make_plant("reactor"), [HIGH], model, DT, per_direction=True,
                              rel_rms_limit=NONLINEAR_REL_RMS_LIMIT)
        over[sign] = row.figures["overshoot_pct"]
    assert over[-1] < 0.7 * over[1], over
