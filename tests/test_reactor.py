"""Exothermic CSTR, checked against independent truth: method.md's operating point, the
balances transcribed afresh from method.md, a dense scan for steady states, scipy's
Radau at tight tolerance, quadrature for the log mean and the Pade transfer function."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_sim.catalog import make_plant, plant_names
from plant_sim.reactor import _DELTA, _KAPPA, Reactor, _lmtd3, lmtd

FC0 = 5.13


def method_md_rhs(x, Fc):
    """The three balances exactly as method.md writes them (naive log mean)."""
    EA, th, thc = x[:3]
    k = 7.86e12 * math.exp(-28000.0 / (1.987 * th))
    Q = 7.0 * (thc - 300.0) / math.log((th - 300.0) / (th - thc))
    return np.array([(10.0 * (6.5e-3 - EA) - 1000.0 * k * EA) / 1000.0,
                     (10.0 * (350.0 - th) + 27000.0 * 1000.0 * k * EA - Q) / 1000.0,
                     (Fc * (300.0 - thc) + Q) / 100.0])


def method_md_heat_balance(th, Fc):
    """Steady heat generation + feed - removal for a steady coil, cal/s (vectorised)."""
    k = 7.86e12 * np.exp(-28000.0 / (1.987 * th))
    EA = 10.0 * 6.5e-3 / (10.0 + 1000.0 * k)
    return 10.0 * (350.0 - th) + 27000.0 * 1000.0 * k * EA \
        - Fc * (1 - np.exp(-7.0 / Fc)) * (th - 300.0)


def fd_eigs(ss, Fc):
    """Eigenvalues of a central-difference Jacobian of method_md_rhs."""
    x = np.array([ss.E_A, ss.theta, ss.thetac])
    J = np.zeros((3, 3))
    for i, h in enumerate((1e-10, 1e-5, 1e-5)):
        e = np.zeros(3)
        e[i] = h
        J[:, i] = (method_md_rhs(x + e, Fc) - method_md_rhs(x - e, Fc)) / (2 * h)
    return np.linalg.eigvals(J)


def log_mean_quadrature(x, y):
    """Log mean as the integral of x^t y^(1-t) over [0, 1] (smooth, exact to rounding)."""
    t, w = np.polynomial.legendre.leggauss(30)
    t = 0.5 * (t + 1.0)
    return 0.5 * float(np.sum(w * x ** t * y ** (1.0 - t)))


# -- model ---------------------------------------------------------------------------------

def test_operating_point_reproduces_method_md():
    p = Reactor()
    ss = p.steady_states(FC0)[-1]
    assert ss.theta == pytest.approx(460.006, abs=1e-3)
    assert ss.thetac == pytest.approx(419.124, abs=1e-3)
    assert ss.E_A == pytest.approx(1.6236e-4, rel=1e-3)
    scale = np.array([1e-6, 1e-2, 1e-2])       # per-state rates that would matter
    assert np.all(np.abs(method_md_rhs(p.rest_state(ss), FC0)) < 1e-9 * scale)
    assert p.is_stable(ss, FC0)


def test_rhs_is_method_md():
    p = Reactor()
    rng = np.random.default_rng(11)
    for _ in range(200):
        th = rng.uniform(330.0, 520.0)
        thc = rng.uniform(300.5, th - 0.5)
        x = [rng.uniform(1e-6, 6.5e-3), th, thc, th, 0.0]
        Fc = rng.uniform(0.0, 20.0)
        np.testing.assert_allclose(p.rhs(x, Fc)[:3], method_md_rhs(x, Fc), rtol=1e-9,
                                   atol=1e-15)


def test_jacobian_matches_finite_differences():
    p = Reactor()
    for x, Fc in (([1.6e-4, 460.0, 419.0, 459.0, 0.1], 5.13),
                  ([3e-3, 360.0, 300.0001, 361.0, -0.2], 20.0),    # series branch
                  ([1e-5, 510.0, 470.0, 505.0, 0.3], 0.0)):
        x = np.array(x)
        J = p.jacobian(x, Fc)
        step = np.array([1e-10, 1e-6, 1e-6, 1e-6, 1e-6])
        for i in range(5):
            e = np.zeros(5)
            e[i] = step[i]
            fd = (p.rhs(x + e, Fc) - p.rhs(x - e, Fc)) / (2 * step[i])
            np.testing.assert_allclose(J[:, i], fd, rtol=1e-5, atol=1e-9 * np.abs(J).max())


def test_lmtd_derivatives_in_every_region():
    for x, y in ((160.0, 40.0), (100.0, 100.0 + 1e-4), (160.0, 1e-5), (160.0, -3.0),
                 (-2.0, 50.0), (-40.0, -160.0)):
        _, Lx, Ly = _lmtd3(x, y)
        h = 1e-7 * max(abs(x), abs(y)) if abs(y) > 1e-3 else 1e-9
        assert Lx == pytest.approx((lmtd(x + h, y) - lmtd(x - h, y)) / (2 * h), rel=1e-5)
        assert Ly == pytest.approx((lmtd(x, y + h) - lmtd(x, y - h)) / (2 * h), rel=1e-5)


def test_pade_realises_the_transfer_function():
    p = Reactor()
    J = p.jacobian(p.state, FC0)
    A, b, c = J[3:, 3:], J[3:, 1], np.array([0.0, -6.0])
    for w in (0.01, 0.1, 0.3, 1.0, 3.0):
        s = 1j * w
        H = c @ np.linalg.solve(s * np.eye(2) - A, b) + 1.0
        assert H == pytest.approx((1 - 3 * s + 3 * s * s) / (1 + 3 * s + 3 * s * s), abs=1e-12)
        assert abs(H) == pytest.approx(1.0, abs=1e-12)     # all-pass, like a delay
    assert p.pv == p.theta                                  # at rest: output = input
    for _ in range(50):
        p.step(2.0, p.mv)
    assert p.pv == pytest.approx(p.theta, abs=1e-9)


# -- LMTD guard ----------------------------------------------------------------------------

def test_lmtd_matches_quadrature_including_near_equal():
    for x in (1e-3, 1.0, 160.0):
        for ratio in (1 + 1e-14, 1 + 1e-9, 1 + 1e-4, 1 + 9.99e-4 * 2, 1.01, 2.0, 50.0,
                      1e5, 1 - 1e-12, 0.3):
            y = x * ratio
            assert lmtd(x, y) == pytest.approx(log_mean_quadrature(x, y), rel=1e-13)
            assert lmtd(y, x) == lmtd(x, y)
        assert lmtd(x, x) == x


# Complexity above 15 by count only: every branch is an assertion's comprehension.
def test_lmtd_crossing_arguments_is_smooth_and_finite():
    # x and y crossing each other (thetac crossing thetac0): smooth through x = y.
    y = 100.0 + np.linspace(-1e-2, 1e-2, 2001)
    L = np.array([lmtd(100.0, v) for v in y])
    assert np.all(np.isfinite(L))
    d2 = np.diff(L, 2)
    assert np.max(np.abs(d2)) < 1e-10                     # no kink at the series switch
    # Either difference tending to zero: the log mean falls to 0 (slowly), then the
    # taper continues it linearly through 0 to the crossed side.
    vals = [lmtd(160.0, 160.0 * 10.0 ** -k) for k in range(1, 6)]
    assert all(a > b > 0 for a, b in zip(vals, vals[1:]))
    edge = _DELTA * 160.0
    assert lmtd(160.0, edge * (1 + 1e-9)) == pytest.approx(lmtd(160.0, edge * (1 - 1e-9)),
                                                          rel=1e-8)
    for eps in (1e-3, 1e-9, 1e-15, 0.0):
        assert abs(lmtd(160.0, eps)) <= _KAPPA * eps + 1e-300
        assert abs(lmtd(160.0, -eps)) <= _KAPPA * eps + 1e-300
        assert abs(lmtd(-eps, -50.0)) <= _KAPPA * eps + 1e-300
    # Continuous Q on a path through every region, never NaN.
    ys = np.linspace(-200.0, 200.0, 40001)
    for x in (160.0, 0.0, -30.0):
        L = np.array([lmtd(x, v) for v in ys])
        assert np.all(np.isfinite(L))
        assert np.max(np.abs(np.diff(L))) <= _KAPPA * (ys[1] - ys[0]) * 1.0001
    assert lmtd(0.0, 0.0) == 0.0
    assert lmtd(-160.0, -40.0) == -lmtd(160.0, 40.0)


# -- steady states -------------------------------------------------------------------------

@pytest.mark.parametrize("Fc, count", [(FC0, 3), (2.0, 3), (20.0, 1), (12.0, 1)])
def test_steady_states_all_found(Fc, count):
    p = Reactor()
    ss = p.steady_states(Fc)
    th = np.linspace(300.5, 530.0, 200001)
    g = method_md_heat_balance(th, Fc)
    assert np.count_nonzero(np.sign(g[1:]) != np.sign(g[:-1])) == count == len(ss)
    for s in ss:
        assert np.all(np.abs(method_md_rhs(p.rest_state(s), Fc)) < [1e-14, 1e-10, 1e-10])
        assert p.is_stable(s, Fc) == bool(np.all(fd_eigs(s, Fc).real < 0))
    if count == 3:
        assert [p.is_stable(s, Fc) for s in ss] == [True, False, True]
    else:
        assert p.is_stable(ss[0], Fc) and ss[0].theta < 340.0      # the low one


def test_steady_mv_and_pv_on_the_high_branch():
    p = Reactor()
    assert p.steady_mv(460.006) == pytest.approx(FC0, abs=1e-3)
    Fc_ext, th_ext = p.extinction
    assert 9.0 < Fc_ext < 10.0 and 430.0 < th_ext < 440.0
    for th in (440.0, 455.0, 466.0, 490.0, 520.0):
        Fc = p.steady_mv(th)
        assert 0 < Fc < 20 and p.steady_pv(Fc) == pytest.approx(th, abs=1e-8)
    for th in (336.0, 400.0, 425.0, 430.0, 530.0):   # low, middle, below the fold, too hot
        assert p.steady_mv(th) is None
    assert p.steady_pv(20.0) == pytest.approx(p.steady_states(20.0)[0].theta)
    assert Reactor(mv_max=5.0).steady_mv(460.006) is None


# -- dynamics ------------------------------------------------------------------------------

def reference(p, x0, segments, t_eval):
    """Radau at rtol 1e-10 through the plant's RHS, restarted at each input change."""
    out, x = [], np.array(x0, dtype=float)
    edges = [s for s, _ in segments] + [t_eval[-1]]
    for (a, u), b in zip(segments, edges[1:]):
        te = t_eval[(t_eval > a) & (t_eval <= b)]
        sol = solve_ivp(lambda t, z: p.rhs(z, u), (a, b), x, method="Radau", rtol=1e-10,
                        atol=[1e-16, 1e-10, 1e-10, 1e-10, 1e-11], t_eval=te,
                        jac=lambda t, z: p.jacobian(z, u))
        out.append(sol.y)
        x = sol.y[:, -1]
    return np.hstack(out)


def test_bang_bang_trajectory_matches_tight_reference():
    p = make_plant("reactor")
    x0 = p.state
    segments = [(0.0, 20.0), (10.0, 0.0), (25.0, 5.0), (120.0, 20.0), (140.0, 0.0),
                (150.0, 6.0)]
    t = np.arange(1, 301.0)
    sim = []
    for tk in t:
        u = [v for s, v in segments if s <= tk - 1.0][-1]
        p.step(1.0, u)
        sim.append(np.append(p.state, p.pv))
    sim = np.array(sim).T
    ref = reference(p, x0, segments, t)
    assert np.max(np.abs(sim[1:4] - ref[1:4])) < 1e-4                  # K
    assert np.max(np.abs(sim[5] - (ref[1] - 6.0 * ref[4]))) < 1e-4     # measured, K
    assert np.max(np.abs(sim[0] - ref[0])) < 1e-6 * 6.5e-3
    assert np.ptp(sim[1]) > 5.0                                         # it did move


def test_split_steps_agree():
    a, b = Reactor(), Reactor()
    for _ in range(40):
        a.step(0.25, 0.0)
    b.step(10.0, 0.0)
    np.testing.assert_allclose(a.state[1:4], b.state[1:4], rtol=0, atol=1e-5)


def test_full_cooling_quenches_and_brief_pulse_does_not():
    p = make_plant("reactor")
    assert not p.quenched
    for _ in range(30):
        p.step(1.0, 20.0)
    for _ in range(1500):
        p.step(1.0, FC0)
    assert p.theta == pytest.approx(460.006, abs=2e-3) and not p.quenched
    p.reset(FC0)
    for _ in range(1500):
        p.step(1.0, 20.0)
    low20 = p.steady_states(20.0)[0]
    assert p.theta == pytest.approx(low20.theta, abs=1e-3) and p.quenched
    for _ in range(1500):                   # hysteresis: back at 5.13 it stays out
        p.step(1.0, FC0)
    low = p.steady_states(FC0)[0]
    assert p.theta == pytest.approx(low.theta, abs=1e-3) and p.quenched
    p.reset(FC0, branch="low")
    assert p.theta == low.theta and p.quenched


def test_no_coolant_runs_away_to_the_adiabatic_state_without_nan():
    p = Reactor()
    for _ in range(900):
        p.step(2.0, 0.0)
        assert np.all(np.isfinite(p.state))
    hot = p.steady_states(0.0)[-1]
    assert hot.theta == pytest.approx(350.0 + 27000.0 * 6.5e-3 * (1 - hot.E_A / 6.5e-3),
                                      rel=1e-12)       # adiabatic: all heat to the stream
    assert p.theta == pytest.approx(hot.theta, abs=1e-2)


def test_step_model_sign_gain_and_lag():
    # Literature: 6.1 exp(-11 s)/(70 s + 1) K per cc/s, gain negative.  Loose checks.
    for dm in (1.0, -1.0):
        p = Reactor()
        m0, c0 = p.mv, p.pv
        dpv = np.array([p.step(1.0, m0 + dm) for _ in range(600)]) - c0
        gain = dpv[-1] / dm
        assert -10.0 < gain < -3.0
        t10 = np.argmax(np.abs(dpv) > 0.1 * abs(dpv[-1])) + 1
        t63 = np.argmax(np.abs(dpv) > 0.632 * abs(dpv[-1])) + 1
        assert 8 < t10 < 40 and 50 < t63 < 150
        assert np.max(np.abs(dpv[:5])) < 0.01 * abs(dpv[-1])    # dead-time-like start


def test_saturation_catalogue_and_scenario():
    assert "reactor" in plant_names()
    p = make_plant("reactor")
    assert p.name == "reactor" and p.pv == pytest.approx(460.006, abs=1e-9)
    sc = p.scenario
    assert (sc.r0, sc.r, sc.dt, sc.duration) == (460.006, 466.0, 1.0, 600.0)
    assert (p.pv_units, p.mv_units, p.mv_min, p.mv_max) == ("K", "cc/s", 0.0, 20.0)
    assert 0 < p.steady_mv(sc.r) < p.mv < 20
    p.step(1.0, 25.0)
    assert p.saturated and p.mv == 20.0
    p.step(1.0, -1.0)
    assert p.saturated and p.mv == 0.0
    p.step(1.0, 5.0)
    assert not p.saturated
    q = make_plant("reactor", r0=455.0, r=450.0, dt=0.5, duration=300.0, mv_min=1.0,
                   mv_max=15.0)
    assert (q.scenario.r0, q.scenario.r, q.scenario.dt, q.scenario.duration) == (
        455.0, 450.0, 0.5, 300.0)
    assert (q.mv_min, q.mv_max) == (1.0, 15.0) and q.pv == pytest.approx(455.0, abs=1e-8)
    with pytest.raises(TypeError):
        make_plant("reactor", Kp=2.0)
    d = p.describe()
    assert d["name"] == "reactor" and d["quenched"] is False
