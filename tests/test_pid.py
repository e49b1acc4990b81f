"""PID block and SIMC tuning: behaviour tests (each one can fail for a named defect)."""
import math

import pytest

from controller.models import SOPDT, ModelState, propagate
from controller.pid import AUTO, CONDITIONAL, MANUAL, PID
from controller.tuning import PARALLEL, SERIES, PIDTuning, pid_from_model, simc

NORMALIZED = SOPDT(Kp=1, T=1, b=0.5, d=0.1)


class ExactPlant:
    """Exact sampled SOPDT (a = 0): MV held for h s, dead time a whole number of samples.

    ``pv()`` is the PV now; ``step(u)`` holds ``u`` for one sample.  ``load`` is an input
    disturbance (MV units) added to the MV inside the process.
    """

    def __init__(self, model, h, m0, c0):
        self.model, self.h, self.m0, self.c0 = model, h, m0, c0
        self.n = round(model.dead_time / h)
        assert abs(self.n * h - model.dead_time) < 1e-9, "dead time must be whole samples"
        self.state = ModelState.at_rest(m0)
        self.hist = [m0] * (self.n + 1)   # undelayed outputs, newest last
        self.load = 0.0

    def pv(self):
        return self.c0 + self.model.Kp * (self.hist[-1 - self.n] - self.m0)

    def step(self, u):
        self.state = propagate(self.model, self.state, u + self.load, self.h)
        self.hist.append(self.state.x2)   # a = 0: undelayed output is the slow state
        del self.hist[0]


def run_loop(pid, plant, r, t_end, t0=0.0, on_sample=None):
    """Closed loop from t0: returns lists (t, y, u).  ``on_sample(k, t)`` may intervene."""
    ts, ys, us = [], [], []
    k = 0
    while True:
        t = t0 + k * plant.h
        if t > t_end + 1e-9:
            break
        if on_sample:
            on_sample(k, t)
        y = plant.pv()
        u = pid.update(t, y)
        ts.append(t), ys.append(y), us.append(u)
        plant.step(u)
        k += 1
    return ts, ys, us


def tuned(model=NORMALIZED, **opts):
    return pid_from_model(model, opts.pop("mv_min", 0.0), opts.pop("mv_max", 1.0), **opts)


# ---------------------------------------------------------------- (1) bumpless transfer
@pytest.mark.parametrize("r_new", [0.65, 0.80])        # 0.80: set-point step at the switch
@pytest.mark.parametrize("gamma", [0.0, 1.0])
def test_manual_to_auto_is_bumpless_after_bang_bang(r_new, gamma):
    pid = tuned(gamma=gamma, u0=0.5, setpoint=0.5)
    assert pid.Td > 0, "derivative must be on for this test"
    plant = ExactPlant(NORMALIZED, 0.01, m0=0.5, c0=0.5)
    # Bang-bang in MANUAL (times from method.md's reference table), then switch while
    # the PV is still moving (D term non-zero) at t = 0.93 < t5.
    k = 0
    while True:
        t = k * 0.01
        u = 1.0 if t < 0.72242 else (0.0 if t < 0.87509 else 0.65)
        y = plant.pv()
        if t >= 0.93 - 1e-9:
            break
        assert pid.track(t, y, u) == u
        plant.step(u)
        k += 1
    u_before = pid.output
    assert abs(pid.terms.D) > 1e-3                        # the PV is moving
    u_first = pid.set_auto(t, y, r=r_new)
    assert pid.mode == AUTO and pid.setpoint == r_new
    assert abs(u_first - u_before) <= 1e-12
    assert abs(sum(pid.terms) - u_before) <= 1e-12
    assert abs(pid.update(t, y) - u_before) <= 1e-12      # same sample again: no change
    assert pid.n_bad_dt == 0
    # The next sample moves by ordinary control action only, far less than the P step
    # Kc*(r_new - r_old) a naive switch would add.
    plant.step(u_first)
    u_next = pid.update(t + 0.01, plant.pv())
    assert abs(u_next - u_first) < 0.1


def test_bumpless_without_history_and_with_explicit_mv():
    pid = PID(3.0, 2.0, 0.5, mv_min=0.0, mv_max=10.0, setpoint=1.0)
    pid.set_manual(4.2)
    assert pid.set_auto(5.0, 0.3, r=2.0) == 4.2           # first call ever: no history
    pid2 = PID(-3.0, 2.0, 0.5, mv_min=0.0, mv_max=10.0)
    pid2.track(0.0, 1.0, 2.0)
    pid2.track(0.1, 1.1, 2.0)
    assert abs(pid2.set_auto(0.2, 1.3, r=0.7, u_now=6.54321) - 6.54321) <= 1e-12


# ---------------------------------------------------------------- (2) anti-windup
def windup_run(anti_windup):
    """At rest at r = 0.8; an input load of -0.5 during [2, 32] s makes r unreachable
    (it would need MV 1.3 > 1), then r is reachable again."""
    pid = tuned(anti_windup=anti_windup, setpoint=0.8)
    plant = ExactPlant(NORMALIZED, 0.01, m0=0.8, c0=0.8)
    pid.set_auto(0.0, plant.pv(), u_now=0.8)

    def disturb(k, t):
        plant.load = -0.5 if 2.0 <= t < 32.0 else 0.0
    ts, ys, us = run_loop(pid, plant, 0.8, 120.0, on_sample=disturb)
    after = [i for i, t in enumerate(ts) if t >= 32.0]
    overshoot = max(ys[i] for i in after) - 0.8
    cross = next(i for i in after if ys[i] > 0.8)         # error changes sign here
    leave = next(i for i in after if us[i] < 1.0)
    assert all(abs(u - 1.0) < 1e-12 for u, t in zip(us, ts) if 10 < t < 32)  # saturated
    return overshoot, ts[leave] - ts[cross], abs(ys[-1] - 0.8)


@pytest.mark.parametrize("method", ["back-calculation", CONDITIONAL])
def test_no_windup_after_long_saturation(method):
    naive_os, naive_lag, _ = windup_run(None)
    os_, lag, final = windup_run(method)
    assert naive_os > 0.15                                  # the naive block winds up
    assert naive_lag > 10.0
    assert os_ < naive_os / 5                               # several times smaller
    assert lag < 0.2                                        # leaves the limit at once
    assert final < 1e-3                                     # and settles


# ---------------------------------------------------------------- (3) derivative kick
def at_rest(gamma, beta=1.0):
    pid = PID(2.0, 10.0, 1.0, N=10, beta=beta, gamma=gamma, setpoint=0.5)
    pid.set_auto(0.0, 0.5, u_now=0.5)
    for k in range(1, 11):
        pid.update(k * 0.1, 0.5)
    return pid


@pytest.mark.parametrize("beta", [1.0, 0.5])
def test_no_derivative_kick_on_measurement(beta):
    pid = at_rest(gamma=0.0, beta=beta)
    u0 = pid.output
    pid.setpoint = 0.6
    du = pid.update(1.1, 0.5) - u0
    assert abs(du - 2.0 * beta * 0.1) <= 1e-12              # Kc*beta*dr, nothing else
    assert pid.terms.D == 0.0


def test_derivative_on_error_kicks():
    pid = at_rest(gamma=1.0)
    u0 = pid.output
    pid.setpoint = 0.6
    du = pid.update(1.1, 0.5) - u0
    # Backward-difference filter: D jumps by Kc*Td/(Td/N + dt)*dr = 2/0.2*0.1 = 1.
    assert du > 2 * 2.0 * 0.1
    assert abs(pid.terms.D - 2.0 * 1.0 / (0.1 + 0.1) * 0.1) <= 1e-12


def test_derivative_acts_against_a_rising_measurement():
    pid = at_rest(gamma=0.0)
    pid.update(1.1, 0.6)
    assert pid.terms.D < 0 < pid.Kc


# ---------------------------------------------------------------- (4) injected clock
def test_dt_comes_from_the_injected_time():
    Kc, Ti, u0 = 2.0, 5.0, 0.3

    def fresh():
        p = PID(Kc, Ti, setpoint=0.5)
        p.set_auto(0.0, 0.4, u_now=u0)
        return p
    a, b = fresh(), fresh()
    a.update(0.1, 0.4)
    ua = a.update(0.2, 0.4)
    ub = b.update(0.2, 0.4)
    assert abs(ua - ub) <= 1e-12
    # I seeded to u0 - Kc*e at t=0, then Kc/Ti * e * 0.2.
    assert abs(ua - (u0 + Kc * 0.1 * 0.2 / Ti)) <= 1e-12
    # Error held piecewise constant between samples (left rectangle).
    c = fresh()
    c.update(0.05, 0.2)                                     # e = 0.1 over [0, 0.05]
    uc = c.update(0.2, 0.2)                                 # e = 0.3 over [0.05, 0.2]
    i_expected = (u0 - Kc * 0.1) + Kc / Ti * (0.1 * 0.05 + 0.3 * 0.15)
    assert abs(uc - (Kc * 0.3 + i_expected)) <= 1e-12


def test_bad_time_and_nonfinite_inputs_are_ignored_and_counted():
    ref, pid = PID(2.0, 5.0, 1.0, setpoint=0.5), PID(2.0, 5.0, 1.0, setpoint=0.5)
    for p in (ref, pid):
        p.set_auto(0.0, 0.4, u_now=0.3)
        p.update(0.1, 0.45)
    last = pid.output
    assert pid.update(0.1, 0.9) == last                     # dt = 0
    assert pid.update(0.05, 0.9) == last                    # clock went back
    assert pid.update(0.2, math.nan) == last
    assert pid.update(math.inf, 0.4) == last
    assert pid.track(0.3, 0.4, math.nan) == last            # rejected before mode change
    assert pid.mode == AUTO
    assert pid.n_bad_dt == 2 and pid.n_nonfinite == 3
    assert pid.update(0.3, 0.5) == ref.update(0.3, 0.5)     # state untouched


# ---------------------------------------------------------------- (5) manual tracking
def test_tracking_in_manual_integrates_nothing():
    Kc, Ti = 2.0, 5.0
    pid = PID(Kc, Ti, mv_min=0.0, mv_max=1.0, setpoint=1.0)
    assert pid.mode == MANUAL
    for k in range(1000):                                   # 100 s with e = 0.5
        assert pid.track(k * 0.1, 0.5, 0.3) == 0.3
    assert abs(pid.terms.I - (0.3 - Kc * 0.5)) <= 1e-12     # back-calculated, not summed
    assert pid.update(100.0, 0.5) == 0.3                    # update in MANUAL holds
    assert pid.set_manual(0.4) == 0.4 and pid.update(100.1, 0.5) == 0.4
    assert pid.set_manual(7.0) == 1.0                       # clipped to the limits
    pid.set_manual(0.3)
    pid.track(100.2, 0.5)
    assert pid.set_auto(100.2, 0.5) == 0.3
    du = pid.update(100.3, 0.5) - 0.3
    assert abs(du - Kc * 0.1 * 0.5 / Ti) <= 1e-12           # one step, no history


def test_retuning_is_bumpless():
    pid = tuned(setpoint=0.6, mv_min=-10.0, mv_max=10.0)
    pid.set_auto(0.0, 0.5, u_now=0.5)
    for k in range(1, 20):                                  # PV ramping at 0.1/s
        pid.update(k * 0.01, 0.5 + 0.001 * k)
    u, p_old = pid.output, pid.terms.P
    pid.set_tuning(pid.Kc * 2, pid.Ti / 2, pid.Td * 3)
    assert abs(sum(pid.terms) - u) <= 1e-12
    assert abs(pid.terms.P - 2 * p_old) <= 1e-12            # the bump I had to absorb
    assert abs(pid.update(0.20, 0.520) - u) < 0.1 * abs(p_old)


@pytest.mark.parametrize("Ti", [None, math.inf])
def test_no_integral_action_keeps_a_bumpless_bias(Ti):
    pid = PID(2.0, Ti, setpoint=0.5)
    assert pid.set_auto(0.0, 0.4, u_now=0.3) == 0.3         # bias = 0.3 - 2*0.1
    assert pid.update(100.0, 0.4) == pytest.approx(0.3, abs=1e-12)   # nothing integrates
    assert pid.update(101.0, 0.5) == pytest.approx(0.1, abs=1e-12)
    assert pid.terms.I == pytest.approx(0.1, abs=1e-12)


def test_tracking_time_defaults():
    assert PID(1.0, 4.0, 1.0).Tt == pytest.approx(2.0)      # sqrt(Ti*Td)
    assert PID(1.0, 4.0).Tt == 4.0                          # Ti when Td = 0
    assert PID(1.0, 4.0, 1.0, Tt=0.5).Tt == 0.5
    for bad in (dict(Kc=0.0), dict(Kc=1.0, Ti=0.0), dict(Kc=1.0, Td=-1.0),
                dict(Kc=1.0, mv_min=1.0, mv_max=0.0), dict(Kc=1.0, anti_windup="clamp")):
        with pytest.raises(ValueError):
            PID(**bad)


# ---------------------------------------------------------------- (6) SIMC
def test_simc_matches_the_published_formulas():
    # Kp=2, tau1=20, tau2=10, theta=2; tau_c = theta = 2.
    s = simc(SOPDT(2.0, 20.0, 0.5, 0.1))
    assert s.form == SERIES
    assert s.Kc == pytest.approx(20 / (2 * (2 + 2)), rel=1e-12)
    assert s.Ti == pytest.approx(min(20, 4 * (2 + 2)), rel=1e-12)
    assert s.Td == pytest.approx(10.0, rel=1e-12)
    p = s.to_parallel()
    assert p.form == PARALLEL
    assert p.Kc == pytest.approx(2.5 * (1 + 10 / 16), rel=1e-12)
    assert p.Ti == pytest.approx(26.0, rel=1e-12)
    assert p.Td == pytest.approx(16 * 10 / 26, rel=1e-12)
    # Long delay: Ti = tau1; explicit tau_c; negative gain gives negative Kc.
    s = simc(SOPDT(-0.5, 10.0, 0.2, 0.5), tau_c=1.0)
    assert (s.Kc, s.Ti, s.Td) == pytest.approx((10 / (-0.5 * 6), 10.0, 2.0), rel=1e-12)
    # b > 1 swaps the time constants: tau1 = 20, tau2 = 10, theta = 1.
    s = simc(SOPDT(1.0, 10.0, 2.0, 0.1))
    assert (s.Kc, s.Ti, s.Td) == pytest.approx((10.0, 8.0, 10.0), rel=1e-12)


def test_simc_defaults_without_delay_and_bad_input():
    s = simc(SOPDT(1.0, 10.0, 0.3, 0.0))                   # tau_c = minor tc = 3
    assert (s.Kc, s.Ti, s.Td) == pytest.approx((10 / 3, 10.0, 3.0), rel=1e-12)
    s = simc(SOPDT(1.0, 10.0, 0.0, 0.0))                   # tau_c = 0.1*T = 1, PI
    assert (s.Kc, s.Ti, s.Td) == pytest.approx((10.0, 4.0, 0.0), rel=1e-12)
    assert PIDTuning(1.0, 4.0, 0.0).to_parallel() == PIDTuning(1.0, 4.0, 0.0, PARALLEL)
    s = simc(SOPDT(1.0, 10.0, 0.5, 0.1), dt=1.0)           # theta = 1 + 0.5
    assert s.Kc == pytest.approx(10 / 3.0, rel=1e-12)
    for bad in (SOPDT(0.0, 1.0), SOPDT(1.0, -1.0), SOPDT(1.0, 1.0, 0.1, 0.1, a=0.5)):
        with pytest.raises(ValueError):
            simc(bad)
    with pytest.raises(ValueError):
        simc(NORMALIZED, tau_c=-1.0)


WATER_TANK = SOPDT(12.09, 151.8, 81.0 / 151.8, 24.7 / 151.8)


@pytest.mark.parametrize("model, h, r0, r, m0, limits", [
    (NORMALIZED, 0.01, 0.5, 0.65, 0.5, (-10.0, 10.0)),         # linear
    (NORMALIZED, 0.01, 0.5, 0.65, 0.5, (0.0, 1.0)),            # MV saturates at first
    (SOPDT(1, 20, 0.5, 0.1), 0.1, 0.5, 0.65, 0.5, (0.0, 1.0)),
    (SOPDT(-2, 1, 0.5, 0.1), 0.01, -1.0, -1.3, 0.5, (0.0, 1.0)),
    (WATER_TANK, 0.1, 100.0, 96.84, 1.1, (0.0, 2.0)),
])
def test_simc_closed_loop_set_point_step(model, h, r0, r, m0, limits):
    pid = pid_from_model(model, *limits, dt=h)
    plant = ExactPlant(model, h, m0=m0, c0=r0)
    pid.set_auto(0.0, plant.pv(), r=r0, u_now=m0)
    pid.setpoint = r                                        # the step acts in AUTO
    slow = model.T + model.dead_time
    ts, ys, us = run_loop(pid, plant, r, 10 * slow)
    step = r - r0

    def settling(band):
        return max(t for t, y in zip(ts, ys) if abs(y - r) > band * abs(step))
    overshoot = max((y - r) / step for y in ys)
    assert overshoot < 0.25
    # SIMC's tauI = 4(tau_c + theta) < tau1 leaves a slow tail (time constant ~ tauI)
    # after the overshoot, so settling is judged against the slow time constant.
    assert settling(0.10) < 3 * slow
    assert settling(0.02) < 5 * slow
    assert abs(ys[-1] - r) < 1e-4 * abs(step)               # no offset: stable
    mf = m0 + step / model.Kp
    assert abs(us[-1] - mf) < 1e-4 * abs(step / model.Kp)   # MV at rest at the model's


def test_nonfinite_measurement_in_closed_loop_is_ignored_and_counted():
    pid = tuned()
    plant = ExactPlant(NORMALIZED, 0.01, m0=0.5, c0=0.5)
    pid.set_auto(0.0, plant.pv(), r=0.65, u_now=0.5)
    ys = []
    for k in range(1, 600):
        t = k * 0.01
        y = plant.pv()
        u = pid.update(t, math.nan if k % 50 == 0 else y)   # a bad reading now and then
        ys.append(y)
        plant.step(u)
    assert pid.n_nonfinite == 11
    assert math.isfinite(pid.output)
    assert abs(ys[-1] - 0.65) < 1e-3
