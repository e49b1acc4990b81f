"""plant_sim.bound: the minimum-time bound of a linear plant, checked against the closed
forms known independently (first order; the SOPDT reference table of method.md section 5)
and against the plant's own simulation of the MV sequences it returns."""
import math

import numpy as np
import pytest

from controller.metrics import settling_time
from plant_sim.bound import bound, settling, settling_scale
from plant_sim.catalog import make_plant
from plant_sim.linear import LinearPlant

#: The documented accuracy: each figure is at most this fraction above the continuous
#: minimum (and, being a grid's upper bound, never below it).
GRID = 0.005
#: How far below the continuous minimum round-off and the solver's tolerances may put a
#: figure (relative).
BELOW = 1e-4
#: How far past the band the continuous PV may stray between the instants at which the
#: bound imposes it, fraction of the band's width (0.34 % at most on these plants).
BETWEEN = 0.01


def _upper_bound_of(t, exact):
    return exact * (1 - BELOW) <= t <= exact * (1 + GRID)


# -- closed forms ---------------------------------------------------------------------

@pytest.mark.parametrize("m0,mf", [(0.2, 0.6), (0.6, 0.2)])
def test_first_order_is_one_bang_then_mf(m0, mf):
    # 2 exp(-1.5 s)/(8 s + 1) with a PV offset: the fastest input is one bang at the
    # limit on the side of the change, held until the output reaches its target (rest
    # for t_rest, the band's edge for t_band), then mf.
    tau, gain, theta, off = 8.0, 2.0, 1.5, 0.3
    plant = LinearPlant.lag_cascade([tau], gain, theta, pv_offset=off)
    r0, r = off + gain * m0, off + gain * mf
    u1 = 1.0 if mf > m0 else 0.0
    edge = m0 + 0.98 * (mf - m0)                      # MV whose rest PV is the band edge
    t_rest = theta + tau * math.log((u1 - m0) / (u1 - mf))
    t_band = theta + tau * math.log((u1 - m0) / (u1 - edge))
    b = bound(plant, r0, r, dt=tau / 40)             # one grid: fast, same accuracy
    assert _upper_bound_of(b.t_rest, t_rest)
    assert _upper_bound_of(b.t_band, t_band)
    assert (b.m0, b.mf) == pytest.approx((m0, mf), abs=1e-12)
    # One bang at the limit: a vertex of the LP, so at most one step (one per state) is
    # off the limit, where the bang ends within a step.
    assert np.count_nonzero(b.rest_mv != u1) <= 1


# (plant, overrides, r0, r, t2, t4, t5, refined): method.md section 5.  One of them on
# the refined grids (the default), the others on one grid of T/50 (fast, the same
# accuracy on these plants).
TABLE = [
    ("normalized", {}, 0.5, 0.65, 0.72242, 0.87509, 0.97509, True),
    ("normalized", {}, 0.65, 0.5, 0.55480, 0.78078, 0.88078, False),
    ("second-order", {}, 0.5, 0.65, 14.4484, 17.5018, 19.5018, False),
    ("sopdt", {"Kp": -2.0}, -1.0, -1.3, 0.72242, 0.87509, 0.97509, False),
]


@pytest.mark.parametrize("name,over,r0,r,t2,t4,t5,refined", TABLE)
def test_sopdt_rest_is_the_closed_form_t4_plus_dead_time(name, over, r0, r, t2, t4, t5,
                                                         refined):
    plant = make_plant(name, **over)
    T = plant.reference_model["T"]
    b = bound(plant, r0, r, dt=None if refined else T / 50)
    if refined:
        assert b.converged
        assert b.dt < settling_scale(plant.A) / 40      # it did refine
    assert _upper_bound_of(b.t_rest, t5)
    assert b.t_band <= b.t_rest
    # The bang-bang of the closed form: first bound until t2, the other until t4.
    u1, u2 = (1.0, 0.0) if b.mf > b.m0 else (0.0, 1.0)
    t = np.arange(b.n_rest) * b.rest_step             # start of each step, from the change
    first = t + b.rest_step <= t2 - GRID * t5
    second = (t >= t2 + GRID * t5) & (t + b.rest_step <= t4 - GRID * t5)
    assert first.sum() > 0.8 * t2 / b.rest_step
    assert second.sum() > 0.5 * (t4 - t2) / b.rest_step
    # A vertex of the LP: at most one step per state off the limits.
    assert np.count_nonzero(b.rest_mv[first] != u1) + np.count_nonzero(
        b.rest_mv[second] != u2) <= 2


# -- the plant's own simulation ------------------------------------------------------

def _play(plant, steps, mvs, mf, extra, pieces=8):
    """Run ``mvs`` (each for its step, s) then ``mf`` for ``extra`` s on ``plant`` from
    rest; the PV sampled ``pieces`` times per step.  Returns ``(t, pv)``."""
    t, pv = [0.0], [plant.pv]
    hold = extra / 200.0
    for h, u in [*zip(steps, mvs), *[(hold, mf)] * 200]:
        for _ in range(pieces):
            pv.append(plant.step(h / pieces, u))
            t.append(plant.t)
    return np.array(t), np.array(pv)


@pytest.mark.parametrize("name,r0,r", [
    ("third-order", 0.5, 0.65), ("underdamped", 0.65, 0.5), ("triple-lag", 0.5, 0.65),
    ("normalized", 0.65, 0.5), ("tenth-order", 0.5, 0.65),
])
def test_the_sequences_do_on_the_plant_what_the_bound_says(name, r0, r):
    plant = make_plant(name)
    S = settling_scale(plant.A)
    b = bound(plant, r0, r, dt=S / 40)
    assert b.t_band <= b.t_rest
    change = abs(r - r0)

    plant.reset(b.m0)
    t, pv = _play(plant, np.full(b.n_rest, b.rest_step), b.rest_mv, b.mf, 3 * S)
    after = t >= b.t_rest - 1e-9
    assert np.max(np.abs(pv[after] - r)) < 1e-5 * change      # at rest at r from t_rest
    assert np.max(np.abs(pv[t < b.t_rest - b.rest_step] - r)) > 0.01 * change

    plant.reset(b.m0)
    t, pv = _play(plant, b.band_steps, b.band_mv, b.mf, 3 * S)
    inside = np.abs(pv[t >= b.t_band - 1e-9] - r) <= 0.02 * change * (1 + BETWEEN)
    assert inside.all()                                       # in the band for good
    # ... and no earlier: the minimum horizon, so the PV leaves the band within the last
    # step or two before t_band.
    reached = settling(t, pv, r0, r, 0.02 * (1 + BETWEEN))
    assert b.t_band - 2 * b.band_step <= reached <= b.t_band
    assert np.all((b.band_mv >= plant.mv_min) & (b.band_mv <= plant.mv_max))
    assert np.all((b.rest_mv >= plant.mv_min) & (b.rest_mv <= plant.mv_max))


# -- the settling measure ------------------------------------------------------------

def test_settling_is_the_metrics_definition_for_a_noise_free_pv():
    t = np.arange(-2.0, 60.0, 0.37)
    r0, r = 0.5, 0.65
    tau = 6.0
    step = np.where(t < 0, r0, r - (r - r0) * np.exp(-np.maximum(t, 0) / tau))
    ringing = np.where(t < 0, r0, r - (r - r0) * np.exp(-np.maximum(t, 0) / 9.0)
                       * np.cos(np.maximum(t, 0) / 2.0))
    short = step[t < 10]
    for c, tt in ((step, t), (ringing, t), (short, t[t < 10]), (np.full(t.size, r), t)):
        for band in (0.02, 0.10):
            assert settling(tt, c, r0, r, band) == settling_time(tt, c, r0, r, band)
    assert settling(t[t < 10], short, r0, r) == math.inf
    assert settling(t, np.full(t.size, r), r0, r) == 0.0
    # A first-order approach leaves the 2 % band at tau ln 50 (to the interpolation).
    fine = np.arange(0.0, 60.0, 0.01)
    c = r - (r - r0) * np.exp(-fine / tau)
    assert settling(fine, c, r0, r) == pytest.approx(tau * math.log(50.0), abs=1e-4)


# -- refusals ------------------------------------------------------------------------

def test_unreachable_or_meaningless_requests_are_refused():
    plant = make_plant("normalized")
    with pytest.raises(ValueError, match="strictly inside"):
        bound(plant, 0.5, 1.0)                     # mf = K: only approached
    with pytest.raises(ValueError, match="nothing to do"):
        bound(plant, 0.5, 0.5)
    with pytest.raises(ValueError, match="band"):
        bound(plant, 0.5, 0.65, band=0.0)
    with pytest.raises(ValueError, match="at rest"):
        bound(plant, 1.5, 0.65)                    # m0 = 1.5 > K
    with pytest.raises(ValueError, match="stable"):
        settling_scale([[0.1]])
