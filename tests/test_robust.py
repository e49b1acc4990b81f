"""Issue 11's acceptance on the true plants, in process and seeded: figures on the
noise-free PV against the exact time-optimum for the true plant from the same start and
against the SIMC PID alone (the scenarios are bench/robust_bench.py's)."""
import math
import statistics

import pytest

from bench import robust_bench as rb


@pytest.fixture(scope="module")
def noise():
    return rb.tank_campaign(seed=1)


def test_at_2_percent_noise_the_learned_changes_settle_as_fast_as_the_optimum(noise):
    """Six alternating water-tank changes at 2 % noise: the median within 1.15x the
    optimum and none over 1.5x (the first, planned with the step test's model, adapted
    within the transient), every change after the first within 1.15x."""
    ratios = [r["ratio"] for r in noise["rows"]]
    assert len(ratios) == 6
    assert statistics.median(ratios) <= 1.15, ratios
    assert max(ratios) <= 1.5, ratios
    assert max(ratios[1:]) <= 1.15, ratios
    assert all(r["true"]["overshoot_pct"] < 2.0 for r in noise["rows"][1:])
    assert max(map(abs, noise["final_err"])) < 0.05


def test_after_a_disturbed_transient_the_next_is_as_fast_as_the_optimum():
    """+1 degF inlet step 60 s into transient 2 and 100 s before transient 4: the
    transients after each disturbed one within 1.2x the optimum, and the model at the
    end within 10 % of the plant's."""
    res = rb.tank_campaign(seed=1, loads=("step:2:60:1", "step:4:-100:1"))
    rows = res["rows"]
    for i in (2, 4, 5):                       # transients 3, 5, 6
        assert rows[i]["ratio"] <= 1.2, (i + 1, rows[i])
    assert max(map(abs, res["final_err"])) < 0.10
    assert all(max(map(abs, e)) < 0.10 for e in rb.adopted_errors(res))


def test_a_random_walk_load_never_gets_a_wrong_model_adopted():
    res = rb.tank_campaign(seed=1, loads=("walk:0.02",))
    assert all(max(map(abs, e)) <= 0.15 for e in rb.adopted_errors(res)), res["rows"]


def test_a_change_asked_for_while_the_pv_moves_is_as_fast_as_the_optimum_from_there():
    res = rb.moving_change(seed=1)
    assert math.isfinite(res["optimum_2"]) and res["ratio"] <= 1.2, res


def test_a_far_off_first_model_costs_no_more_than_the_pid_and_one_refit_fixes_it():
    res = rb.eq8()
    assert res["iae_ratio"] <= 1.5, res
    for got, opt in zip(res["settling_2"][1:], res["optimum_2"][1:]):
        assert got <= 1.05 * opt, res


def test_the_reactor_with_per_direction_models_overshoots_little_and_never_quenches():
    res = rb.reactor()
    assert not res["quenched"]
    assert all(o <= 5.0 for o in res["overshoot_pct"][1:]), res
    assert all(math.isfinite(s) for s in res["settling_2"]), res
