"""The water temperature process (method.md section 4, paper Eq 25) from energy balances.

Two agitated vessels in series joined by a pipe; a heater of ``q`` kW (0..2) in vessel 1
heats water flowing at constant rate ``F``.  With ``G = 1/(F rho cp)`` (degF per kW),
residence times ``tau_i = V_i/F`` (s), plug flow through an insulated pipe (transport delay
``theta_p``, s) and heat loss ``UA_i (T_i - T_amb)`` from each vessel::

    tau1 T1'(t) = T_in(t) - T1(t) + G q(t) - L1 (T1(t) - T_amb(t))
    tau2 T2'(t) = T1(t - theta_p) - T2(t) - L2 (T2(t) - T_amb(t)),      L_i = G UA_i

The PV is the outlet temperature ``T2`` (degF).  Default parameters are those of Eq 25:
``G = 12.09`` degF/kW, ``tau1 = 151.8`` s, ``tau2 = 81.0`` s, ``theta_p = 24.7`` s, and no
heat loss, so that the heater-to-outlet transfer function is exactly

    12.09 exp(-24.7 s) / ((151.8 s + 1)(81.0 s + 1))   degF per kW.

With heat loss the gain becomes ``G / ((1 + L1)(1 + L2))`` and the time constants
``tau_i / (1 + L_i)``: all smaller, the mismatch a refit has to absorb.

Formulation (why it is exact)
-----------------------------
The pipe delays the *temperature* leaving vessel 1, which is continuous, not piecewise
constant.  But vessel 1 is linear and time invariant, so its output delayed by
``theta_p`` is the response of an identical copy of vessel 1 to its inputs (heater, inlet
and ambient temperature) delayed by ``theta_p``.  Those inputs are piecewise constant
(zero-order hold), so the delayed inputs are too, and the whole plant is a linear state
space driven by piecewise-constant inputs, propagated exactly with one matrix exponential
per distinct sub-interval (split where a delayed input arrives), as in
:mod:`plant_sim.linear`.  The states are

    x = [T1, T1p, T2]  (degF):  vessel 1 now, vessel 1 one pipe delay ago (the water
                                 entering vessel 2), vessel 2 (the PV)

and the inputs ``v = [q, T_in, T_amb, q(t-theta_p), T_in(t-theta_p), T_amb(t-theta_p)]``.
``T1`` is not seen by the PV; it is kept for status displays.  The delay need not be a
whole number of samples.
"""
from __future__ import annotations

import math

import numpy as np

from .base import Plant, Scenario
from .deadtime import DeadTime
from .zoh import ZOHCache

__all__ = ["WaterTank"]

_PAPER_HEATER = 1.1     # kW: the paper's operating point
_PAPER_CHANGE = -3.16   # degF: the paper's set-point change


def _check_parameters(**values: float) -> None:
    """Every value finite (the first that is not is named); gain, residence times, dt and
    duration > 0; pipe delay and heat losses >= 0."""
    for k, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"{k} must be finite (got {v})")
    positive = ("gain", "tau1", "tau2", "dt", "duration")
    if (min(values[k] for k in positive) <= 0
            or min(values[k] for k in ("pipe_delay", "ua1", "ua2")) < 0):
        raise ValueError("need gain, tau1, tau2, dt, duration > 0 and "
                         "pipe_delay, ua1, ua2 >= 0")


class WaterTank(Plant):
    """Two heated vessels in series with a pipe delay (see the module docstring).

    Parameters
    ----------
    r0, r : float, optional
        Scenario set-point change, degF.  Default ``r0`` is the outlet temperature at rest
        with the heater at 1.1 kW, and ``r = r0 - 3.16`` (the paper's change).
    dt, duration : float
        Scenario sample period and run length, s.
    mv_min, mv_max : float
        Heater power limits, kW.
    gain : float
        ``G = 1/(F rho cp)``, degF per kW (temperature rise of the through-flow).
    tau1, tau2 : float
        Residence times ``V1/F`` and ``V2/F``, s.
    pipe_delay : float
        Transport delay of the pipe, s (>= 0, any real value).
    inlet, ambient : float
        Inlet water and ambient temperatures, degF (change them with
        :meth:`set_inlet` and :meth:`set_ambient`).  ``inlet`` is also the nominal
        value of the plant's unmeasured load, the inlet temperature:
        ``set_load(v)`` makes the inlet ``inlet + v`` degF.
    ua1, ua2 : float
        Heat loss coefficients of vessels 1 and 2 to ambient, W/degF (>= 0).
    mv0 : float, optional
        Heater power at rest after construction, kW; default the one holding ``r0``.
    name : str
        Catalogue name.
    """

    pv_name, pv_units = "outlet temperature", "degF"
    mv_name, mv_units = "heater power", "kW"
    load_name, load_units = "inlet temperature", "degF"

    def __init__(self, *, r0: float | None = None, r: float | None = None,
                 dt: float = 1.0, duration: float = 1500.0,
                 mv_min: float = 0.0, mv_max: float = 2.0,
                 gain: float = 12.09, tau1: float = 151.8, tau2: float = 81.0,
                 pipe_delay: float = 24.7, inlet: float = 60.0, ambient: float = 70.0,
                 ua1: float = 0.0, ua2: float = 0.0, mv0: float | None = None,
                 name: str = "water-tank") -> None:
        super().__init__()
        _check_parameters(gain=gain, tau1=tau1, tau2=tau2, pipe_delay=pipe_delay,
                          inlet=inlet, ambient=ambient, ua1=ua1, ua2=ua2, dt=dt,
                          duration=duration)
        self._check_limits(mv_min, mv_max)
        self.name = name
        self.mv_min, self.mv_max = float(mv_min), float(mv_max)
        self.gain, self.tau1, self.tau2 = float(gain), float(tau1), float(tau2)
        self.pipe_delay = float(pipe_delay)
        self.ua1, self.ua2 = float(ua1), float(ua2)
        self._A, self._B = self._matrices()
        self._hold = ZOHCache(self._A, self._B)
        self._x_per_v = -np.linalg.solve(self._A, self._B)     # rest state per input
        self._u = (0.0, float(inlet), float(ambient))          # [q, T_in, T_amb] now
        self._inlet0 = float(inlet)                            # the load's nominal value
        if r0 is None:
            r0 = self.steady_pv(_PAPER_HEATER)
            if mv0 is None and self.mv_min <= _PAPER_HEATER <= self.mv_max:
                mv0 = _PAPER_HEATER       # exactly, not via a round trip
        r = r0 + _PAPER_CHANGE if r is None else r
        self.scenario = Scenario(float(r0), float(r), float(dt), float(duration))
        self.reset(self._rest_mv(mv0))

    # -- model --------------------------------------------------------------------------

    def _matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous ``A`` (1/s) and ``B`` for ``x' = A x + B v`` (module docstring)."""
        G, t1, t2 = self.gain, self.tau1, self.tau2
        L1, L2 = G * self.ua1 / 1000.0, G * self.ua2 / 1000.0    # W -> kW
        A = np.array([[-(1 + L1) / t1, 0.0, 0.0],
                      [0.0, -(1 + L1) / t1, 0.0],
                      [0.0, 1.0 / t2, -(1 + L2) / t2]])
        vessel1 = np.array([G, 1.0, L1]) / t1        # per (q, T_in, T_amb)
        B = np.zeros((3, 6))
        B[0, :3] = vessel1                            # vessel 1 sees inputs now
        B[1, 3:] = vessel1                            # its delayed copy, delayed inputs
        B[2, 2] = L2 / t2                             # vessel 2 loses heat to ambient now
        return A, B

    def linearization(self) -> tuple[float, float, float, float]:
        """``(Kp, T1, T2, dead_time)`` of the heater-to-outlet transfer function.

        From the model's own matrices: the DC gain and the eigenvalues of the observable
        path ``[T1p, T2]`` driven by the delayed heater power.  ``Kp`` in degF per kW,
        ``T1 >= T2`` time constants and the dead time in s.
        """
        A, b = self._A[1:, 1:], self._B[1:, 3]
        Kp = float(-np.linalg.solve(A, b)[-1])
        T1, T2 = sorted((-1.0 / np.linalg.eigvals(A).real).tolist(), reverse=True)
        return Kp, T1, T2, self.pipe_delay

    # -- Plant interface ----------------------------------------------------------------

    @property
    def inlet(self) -> float:
        """Inlet water temperature now, degF."""
        return self._u[1]

    @property
    def ambient(self) -> float:
        """Ambient temperature now, degF."""
        return self._u[2]

    @property
    def mv(self) -> float:
        """Heater power applied last (after clipping), kW."""
        return self._u[0]

    def _rest_line(self) -> tuple[float, float]:
        """``(offset, slope)``: outlet at rest = offset + slope * q, at today's T_in, T_amb."""
        per = self._x_per_v[2]
        _, tin, tamb = self._u
        slope = per[0] + per[3]
        return float(per[1] * tin + per[2] * tamb + per[4] * tin + per[5] * tamb), float(slope)

    def steady_pv(self, mv: float) -> float:
        """Outlet temperature at rest with heater power ``mv`` kW, at the present inlet and
        ambient temperatures."""
        off, slope = self._rest_line()
        return off + slope * mv

    def steady_mv(self, pv: float) -> float | None:
        """Heater power (kW) that holds the outlet at ``pv`` degF, None outside the limits."""
        off, slope = self._rest_line()
        mv = (pv - off) / slope
        return self._within_limits(mv)

    def reset(self, mv: float) -> None:
        """Rest with heater ``mv`` kW (clipped) and the present inlet and ambient
        temperatures for all past time; ``t = 0``."""
        u = (self.clip(float(mv)), self._u[1], self._u[2])
        self.t = 0.0
        self._u = u
        self._x = self._x_per_v @ np.array(u + u)
        # Inputs through the pipe: what the delayed copy of vessel 1 sees.
        self._queue = DeadTime(self.pipe_delay, u)

    @property
    def state(self) -> np.ndarray:
        """``[T1, T1p, T2]``, degF (vessel 1, water entering vessel 2, outlet)."""
        return self._x.copy()

    @property
    def pv(self) -> float:
        return float(self._x[2])

    def set_inlet(self, temperature: float) -> None:
        """Change the inlet water temperature (degF) from now on (the unmeasured load:
        :attr:`load` becomes ``temperature`` less the nominal inlet)."""
        self._apply((self._u[0], float(temperature), self._u[2]))
        self._load = self._u[1] - self._inlet0

    def _apply_load(self, value: float) -> None:
        self.set_inlet(self._inlet0 + value)

    def set_ambient(self, temperature: float) -> None:
        """Change the ambient temperature (degF) from now on (matters only with heat loss)."""
        self._apply((self._u[0], self._u[1], float(temperature)))

    def step(self, dt: float, mv: float) -> float:
        """Hold heater power ``mv`` kW (clipped) for ``dt`` s (>= 0); return the outlet
        temperature at the end, degF.  Exact: independent of how time is divided."""
        self._check_step(dt, mv)
        self._apply((self.clip(float(mv)), self._u[1], self._u[2]))
        t0, t1 = self.t, self.t + dt
        self._queue.advance(t0, t1, self._propagate)
        self.t = t1
        return self.pv

    def describe(self) -> dict:
        d = super().describe()
        Kp, T1, T2, theta = self.linearization()
        d.update(inlet=self.inlet, ambient=self.ambient, ua1=self.ua1, ua2=self.ua2,
                 Kp=Kp, T1=T1, T2=T2, dead_time=theta, vessel1=float(self._x[0]))
        return d

    # -- internals ----------------------------------------------------------------------

    def _apply(self, u: tuple) -> None:
        """Make ``u = (q, T_in, T_amb)`` the inputs from now; queue their delayed copy."""
        self._queue.apply(self.t, u)
        self._u = u

    def _propagate(self, delayed: tuple, h: float) -> None:
        if h <= 0:
            return
        hold = self._hold(h)
        self._x = hold.phi @ self._x + hold.gamma @ np.array(self._u + delayed)
