"""Issue 14's acceptance in process: from a step test, changes alternating 0.5 <-> 0.65
(K 1, k 0), the loop learns a planning model beyond the SOPDT and plans on it; judged on
the true plant against its minimum-time bound, computed independently of the planner
(plant_sim.bound: its own discretisation and LPs), and on SOPDT plants against the closed
form on the true model (no regression)."""
import functools

import numpy as np
import pytest

from controller.classes import Lags
from controller.models import SOPDT
from controller.metrics import summary
from controller.planlearn import PlanLearner, prediction_error
from ddc.demo_rows import true_model
from ddc.inprocess import PREROLL, identify_by_step_test, run_campaign, run_change
from plant_sim.bound import bound
from plant_sim.catalog import make_plant
from plant_sim.noise import Disturbed


@functools.lru_cache(maxsize=None)
def _bound(name, r0, r):
    return bound(make_plant(name), r0, r).t_band


def _campaign(name, changes, noise=0.0, seed=1):
    plant = make_plant(name)
    sc = plant.scenario
    probe = make_plant(name) if noise == 0 else Disturbed(make_plant(name), noise, seed + 100)
    model0, ident = identify_by_step_test(probe, sc.r0, sc.r, sc.dt, sc.duration)
    run_plant = plant if noise == 0 else Disturbed(plant, noise, seed)
    return run_campaign(run_plant, changes, model0, sc.dt, step_test=ident, plan_classes=True)


def _true_settling(row, band=0.02):
    t, _, c = row.record
    pv = c if row.pv_true is None else row.pv_true
    fig = summary(t, pv, row.r0, row.r, t_change=t[PREROLL], noise=0.0)
    return fig["settling_2" if band == 0.02 else "settling_10"]


@pytest.mark.parametrize("name", ["third-order", "tenth-order", "underdamped", "triple-lag"])
def test_by_the_third_transient_the_2pc_settling_is_within_1p3x_the_bound(name):
    changes = [0.65, 0.5, 0.65]
    rows = _campaign(name, changes)
    # The first is the paper's (the step test's class waits for a transient to confirm
    # it: controller.planlearn), planned on the SOPDT and far slower.
    assert rows[0].plan_model is None and "segments" not in rows[0].plan
    assert _true_settling(rows[0]) > 1.3 * _bound(name, 0.5, 0.65)
    third = rows[2]
    assert third.plan_model is not None and "segments" in third.plan
    assert abs(third.r0 - 0.5) < 1e-2 * 0.15                 # from rest at 0.5
    assert _true_settling(third) <= 1.3 * _bound(name, 0.5, 0.65)


def test_tenth_order_10pc_settling_beats_the_papers_sopdt_plan():
    """The paper's own figure of merit on its tenth-order example: 10 % settling.  The
    loop on the SOPDT (the paper's method, the same step test and changes) against the
    one that learns the class (the minimum time to rest on it: 88.0 s against 90.9 s;
    the README says why the issue's 85 s is not the product's default)."""
    plant = make_plant("tenth-order")
    sc = plant.scenario
    model0, ident = identify_by_step_test(make_plant("tenth-order"), sc.r0, sc.r, sc.dt,
                                          sc.duration)
    paper = run_campaign(make_plant("tenth-order"), [0.65, 0.5, 0.65], model0, sc.dt,
                         step_test=ident)
    ours = _campaign("tenth-order", [0.65, 0.5, 0.65])
    assert _true_settling(ours[2], band=0.10) < 0.98 * _true_settling(paper[2], band=0.10)
    assert _true_settling(ours[2]) < 0.5 * _true_settling(paper[2])


@pytest.mark.parametrize("name", ["third-order", "triple-lag"])
def test_with_2pc_noise_the_learnt_plan_still_comes_near_the_bound(name):
    """2 % PV noise (SD 2 % of the change) on the step test and the loop: the class is
    learnt from the first transient's record at the latest; the third transient's
    noise-free PV settles within 1.3x the bound."""
    rows = _campaign(name, [0.65, 0.5, 0.65], noise=0.02 * 0.15)
    assert rows[2].plan_model is not None
    assert _true_settling(rows[2]) <= 1.3 * _bound(name, 0.5, 0.65)


@pytest.mark.parametrize("name", ["second-order", "water-tank"])
def test_on_sopdt_plants_the_closed_form_stays_and_settles_as_before(name):
    """The class selection keeps the SOPDT (Eq 8's plant; the water tank, nonlinear but
    SOPDT-like), so each change is the closed form's, within 1.02x of the exact optimum
    for the true model from the same rest point."""
    plant = make_plant(name)
    sc = plant.scenario
    changes = [sc.r, sc.r0, sc.r]
    rows = _campaign(name, changes)
    true = true_model(make_plant(name))
    for row in rows:
        assert row.plan_model is None and "segments" not in row.plan
        opt = run_change(make_plant(name), row.r0, row.r, sc.dt, 2 * row.plan["t5"] + true.T,
                         policy="auto", model=true).metrics()["settling_2"]
        assert _true_settling(row) <= 1.02 * opt


def _record(plant, mvs, dt, m0):
    plant.reset(m0)
    t, m, c = [], [], []
    for k, u in enumerate(mvs):
        t.append(k * dt), m.append(u), c.append(plant.pv)
        plant.step(dt, u)
    return np.array(t), np.array(m), np.array(c), m0


class _Fixed:
    """A selection that proposes ``model``."""

    def __init__(self, model):
        self.model, self.reason = model, "proposed"


def test_a_candidate_that_predicts_the_held_out_records_worse_is_not_adopted():
    plant = make_plant("third-order")
    step = _record(plant, [0.5] * 20 + [0.55] * 1500, 0.1, 0.5)
    bang = _record(plant, [0.5] * 20 + [1.0] * 170 + [0.0] * 60 + [0.65] * 800, 0.1, 0.5)
    right, wrong = Lags(1.0, (20.0, 10.0, 6.0), 2.0), Lags(1.0, (30.0, 4.0, 2.0), 1.0)
    assert prediction_error(right, [step]) < 1e-6 < prediction_error(wrong, [step])
    sopdt = SOPDT(1.0, 25.0, 0.6, 0.2)
    proposals = iter([_Fixed(right), _Fixed(right), _Fixed(wrong)])
    learner = PlanLearner(select=lambda records: next(proposals))
    # The step test's class is a candidate only; the first transient's fit, which
    # predicts the step test (held out) better than the SOPDT, is adopted.
    assert learner.identified(step).model is None
    d = learner.learn(bang, sopdt)
    assert d.model == right and d.changed
    # A later fit that predicts the held-out records worse is not.
    d = learner.learn(bang, sopdt)
    assert d.model == right and not d.changed and "worse" in d.reason
    # Nor is a record that starts moving any evidence.
    assert learner.learn(bang, sopdt, usable=False).model == right
