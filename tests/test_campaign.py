"""The adaptive loop in process: from a deliberately wrong model, refits converge."""
import pytest

from controller.models import SOPDT
from plant_sim.catalog import make_plant
from plant_sim.noise import Disturbed
from ddc.inprocess import run_campaign, run_change

TRUE = SOPDT(1.0, 20.0, 0.5, 0.1)
WRONG = SOPDT(1.3, 28.0, 0.3, 0.2)
DT = 0.1


def optimum(r0, r):
    run = run_change(make_plant("second-order"), r0, r, DT, 120.0, policy="auto", model=TRUE)
    return run.metrics()


def test_two_refits_reach_the_optimum_without_noise():
    rows = run_campaign(make_plant("second-order"), [0.65, 0.5, 0.65], WRONG, DT)
    assert len(rows) == 3 and all(r.adopted for r in rows[:2])
    best = optimum(rows[2].r0, rows[2].r)
    assert rows[0].figures["settling_2"] > 2 * best["settling_2"]   # wrong model: visibly worse
    assert rows[2].figures["settling_2"] <= 1.05 * best["settling_2"]
    assert rows[2].figures["overshoot_pct"] < 2.0
    m = SOPDT.from_dict(rows[2].fit)
    assert (m.Kp, m.T, m.b, m.d) == pytest.approx((1.0, 20.0, 0.5, 0.1), rel=0.01)


@pytest.mark.parametrize("seed", [1, 5, 9])
def test_refits_converge_with_measurement_noise(seed):
    """Noise of 0.33 % of the change: the model still converges; the 10 % settling time
    (which noise hardly moves) reaches the optimum's."""
    plant = Disturbed(make_plant("second-order"), noise_sd=0.0005, seed=seed)
    rows = run_campaign(plant, [0.65, 0.5, 0.65], WRONG, DT)
    assert all(r.adopted for r in rows)
    m = SOPDT.from_dict(rows[2].fit)
    # The noise alone moves the worst parameter by 0.1-5.7 % (seeds 1-20, measured with
    # either switch timing; the starting model is 30-100 % off): 8 % is its spread.
    assert (m.Kp, m.T, m.b, m.d) == pytest.approx((1.0, 20.0, 0.5, 0.1), rel=0.08)
    best = optimum(rows[2].r0, rows[2].r)
    assert rows[2].figures["settling_10"] <= 1.05 * best["settling_10"]
    assert rows[2].figures["overshoot_pct"] < 3.0
