"""bench.band_tradeoff: the LP of the least 10 % settling under 2 % and rest deadlines,
checked against a closed form (first order), against plant_sim.bound's own LPs, against
the nesting of its problems (a looser deadline never gives a later figure), and against
scipy.signal's simulation of the inputs it returns."""
import math

import numpy as np
import pytest
from scipy import signal

from bench import band_tradeoff as bt
from plant_sim.bound import bound, settling
from plant_sim.catalog import make_plant
from plant_sim.linear import LinearPlant

#: How far past a band the PV may be between the LP's band instants, fraction of the
#: change (the LP imposes each band bt.MARGIN narrower).
STRAY = 1e-6


def _grid(name: str, dt: float):
    plant = make_plant(name)
    sc = plant.scenario
    lp, n_rest = bt.grid_for(plant, sc.r0, sc.r, dt)
    return plant, sc.r0, sc.r, lp, n_rest


@pytest.fixture(scope="module")
def triple():
    return _grid("triple-lag", 0.05)


@pytest.mark.parametrize("r0_mv,rf_mv", [(0.2, 0.6), (0.6, 0.2)])
def test_first_order_entry_is_the_bang_until_the_band_edge(r0_mv, rf_mv):
    # 2 exp(-1.5 s)/(8 s + 1): the fastest way into +-b is a bang at the limit on the
    # side of the change until the band's near edge, so the least entry is theta plus
    # the bang's time to (1 - b) of the change; to rest, to the whole change.
    tau, gain, theta, off, dt = 8.0, 2.0, 1.5, 0.3, 0.25
    plant = LinearPlant.lag_cascade([tau], gain, theta, pv_offset=off)
    r0, r = off + gain * r0_mv, off + gain * rf_mv
    limit = 1.0 if rf_mv > r0_mv else 0.0
    reach = (rf_mv - r0_mv) / (limit - r0_mv)
    lp, n_rest = bt.grid_for(plant, r0, r, dt)
    for band in (0.1, 0.02):
        exact = theta - tau * math.log(1.0 - (1.0 - band) * reach)
        got = theta + lp.least_entry(band)[0]
        assert exact - 1e-9 <= got <= exact + dt / bt.POINTS + 1e-9, (band, got, exact)
    exact_rest = theta - tau * math.log(1.0 - reach)
    assert exact_rest - 1e-9 <= theta + n_rest * dt <= exact_rest + dt + 1e-9


@pytest.mark.parametrize("name,dt,band", [("triple-lag", 0.05, 0.1),
                                          ("second-order", 0.5, 0.02)])
def test_free_figures_agree_with_plant_sim_bound(name, dt, band):
    # plant_sim.bound on the same step (its own LPs, the step then shortened for the
    # horizon found, so at most a step below the grid's figure); second-order has a dead
    # time of 2 s.
    plant, r0, r, lp, n_rest = _grid(name, dt)
    ref = bound(plant, r0, r, band=band, dt=dt)
    th = plant.dead_time
    got = th + lp.least_entry(band)[0]
    assert abs(got - ref.t_band) <= dt / 2, (got, ref.t_band)
    assert abs(th + n_rest * dt - ref.t_rest) <= dt, (th + n_rest * dt, ref.t_rest)


def test_a_looser_deadline_never_gives_a_later_t10(triple):
    plant, r0, r, lp, n_rest = triple
    th = plant.dead_time
    free2 = th + lp.least_entry(bt.BAND2)[0]
    rest = th + n_rest * lp.h
    t2s = [free2, free2 + 0.1, free2 + 0.3, free2 + 0.8]
    rests = [rest + 0.05, rest + 0.5, None]            # tight to free
    t10 = {(t2, tr): bt.solve_cell(lp, t2, tr).t10 for t2 in t2s for tr in rests}
    free10 = th + lp.least_entry(bt.BAND10)[0]
    for tr in rests:
        col = [t10[(t2, tr)] for t2 in t2s]
        feasible = [t for t in col if t is not None]
        assert feasible, tr
        # once feasible, feasible for every later T2, and never later
        assert col[col.index(feasible[0]):] == feasible, col
        assert all(b <= a + 1e-9 for a, b in zip(feasible, feasible[1:])), col
        assert all(t >= free10 - 1e-9 for t in feasible), (col, free10)
    for t2 in t2s:
        row = [t10[(t2, tr)] for tr in rests]
        known = [math.inf if t is None else t for t in row]
        assert all(b <= a + 1e-9 for a, b in zip(known, known[1:])), row
    # the 2 % deadline does bite: at the free 2 % bound, T10 is later than the free 10 %
    assert t10[(free2, None)] > free10


def _lsim(plant, mv, steps, r0, r, sub=20, tail=15.0):
    """The PV under ``mv`` held ``steps`` s each, then mf for ``tail`` s: scipy.signal's
    own simulation of the plant's matrices (a zero-order hold between its samples, one
    call per run of equal steps), independent of the bench and of plant_sim.  Returns
    ``(t, pv)``, t from the change."""
    sys_ = signal.StateSpace(plant.A, plant.B.reshape(-1, 1), plant.C.reshape(1, -1),
                             [[plant.D]])
    x = -np.linalg.solve(plant.A, plant.B.reshape(-1)) * plant.steady_mv(r0)
    n_tail = int(math.ceil(tail / steps[-1]))
    steps = np.r_[steps, np.full(n_tail, steps[-1])]
    mv = np.r_[mv, np.full(n_tail, plant.steady_mv(r))]
    edges = np.r_[0, np.flatnonzero(np.diff(steps)) + 1, steps.size]
    ts, ys, start = [], [], 0.0
    for i, j in zip(edges[:-1], edges[1:]):
        t = np.arange((j - i) * sub + 1) * (steps[i] / sub)
        _, y, xs = signal.lsim(sys_, np.r_[np.repeat(mv[i:j], sub), mv[j - 1]], t, X0=x,
                               interp=False)
        ts.append(start + t[:-1]), ys.append(y[:-1])
        x, start = xs[-1], start + t[-1]
    return np.concatenate(ts) + plant.dead_time, np.concatenate(ys) + plant.pv_offset


@pytest.mark.parametrize("t2_after,rest_after", [(0.2, None), (0.2, 0.3)])
def test_the_returned_input_keeps_the_bands_it_claims(triple, t2_after, rest_after):
    plant, r0, r, lp, n_rest = triple
    th = plant.dead_time
    t2 = th + lp.least_entry(bt.BAND2)[0] + t2_after
    t_rest = None if rest_after is None else th + n_rest * lp.h + rest_after
    cell = bt.solve_cell(lp, t2, t_rest)
    assert cell.t10 is not None and cell.t10 <= t2
    assert np.all((cell.mv >= plant.mv_min - 1e-9) & (cell.mv <= plant.mv_max + 1e-9))
    t, pv = _lsim(plant, cell.mv, lp.steps, r0, r)
    err = np.abs(pv - r) / abs(r - r0)
    assert err[t >= cell.t10 - 1e-12].max() <= bt.BAND10 + STRAY
    assert err[t >= t2 - 1e-12].max() <= bt.BAND2 + STRAY
    assert settling(t, pv, r0, r, bt.BAND10) <= cell.t10 + 1e-9
    assert settling(t, pv, r0, r, bt.BAND2) <= t2 + 1e-9
    # the claim is tight: the PV is outside 10 % shortly before its claimed entry
    assert err[(t > cell.t10 - 2 * lp.h) & (t < cell.t10)].max() > bt.BAND10 - 1e-3
    if t_rest is not None:
        assert err[t >= t_rest].max() <= 1e-6


@pytest.mark.parametrize("argv", [["--plant", "reactor"], ["--plant", "no-such-plant"]])
def test_a_plant_it_cannot_take_is_one_line_and_exit_2(argv, capsys):
    assert bt.main([*argv, "--no-halving"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("band_tradeoff:") and err.count("\n") == 1
