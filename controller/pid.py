"""A PID block for a DCS loop: ISA (ideal, parallel) form with 2-DOF weights.

Control law (all in engineering units, time in s)::

    u = Kc * ( beta*r - y  +  (1/Ti) * integral(r - y) dt  +  Td * dv/dt ),
    v = gamma*r - y,  the derivative filtered by 1/((Td/N) s + 1),
    u clipped to [mv_min, mv_max].

Sign convention
---------------
The error is ``e = r - y`` (set point minus measurement) and ``Kc`` carries the sign of
the process gain ``Kp``: a process whose PV *falls* when the MV rises (Kp < 0, e.g. the
reactor's coolant flow) needs a *negative* ``Kc``.  There is no separate direct/reverse
flag; ``u`` always moves in the direction that pushes ``y`` towards ``r``.

Modes
-----
``MANUAL``: the caller sets the output (:meth:`PID.set_manual`, :meth:`PID.track`, or
:meth:`PID.update`, which then holds the last manual output).  Nothing integrates: each
sample the integral term is *back-calculated* as ``I = u - P - D``, so the block is always
ready for a bumpless return to AUTO, and the bang-bang transient of a time-optimum
set-point change leaves no wound-up integral behind.

``AUTO``: :meth:`PID.set_auto` switches over bumplessly (the first AUTO output is the
current MV exactly, also when the set point changes at that instant); then call
:meth:`PID.update` once per sample.

Time is injected: every call takes the plant's time ``t`` (s); the block never reads a
clock and does no I/O.  It is modelled on simple-pid's ``pid.py`` (one class, every option
documented where it is defined), with the DCS features that one lacks: output tracking,
2-DOF set-point weights, a filtered derivative and input guards.
"""
from __future__ import annotations

import enum
import math
from numbers import Real
from typing import NamedTuple

__all__ = ["PID", "PIDMode", "PIDTerms", "MANUAL", "AUTO", "BACK_CALCULATION", "CONDITIONAL"]


class PIDMode(enum.StrEnum):
    """The block's mode (module docstring); each member equals its value, the wire's
    ``pid_mode``."""

    MANUAL = "MANUAL"
    AUTO = "AUTO"


MANUAL, AUTO = PIDMode.MANUAL, PIDMode.AUTO
BACK_CALCULATION, CONDITIONAL = "back-calculation", "conditional"


class PIDTerms(NamedTuple):
    """The three contributions to the last output, MV units; ``u = clip(P + I + D)``."""

    P: float
    I: float
    D: float


def _finite(*xs) -> bool:
    return all(isinstance(x, Real) and math.isfinite(x) for x in xs)


class PID:
    """ISA-form PID with 2-DOF weights, filtered derivative, anti-windup and tracking.

    Parameters
    ----------
    Kc : float
        Controller gain, MV units per PV unit; same sign as the process gain (negative for
        a process whose PV falls when the MV rises).  Non-zero.
    Ti : float or None
        Integral (reset) time, s (> 0).  ``None`` or ``inf``: no integral action; the
        ``I`` term is then a constant bias (manual reset), still set by bumpless transfer.
    Td : float
        Derivative time, s (>= 0; 0 for PI).
    mv_min, mv_max : float
        Output limits, MV units (``mv_min < mv_max``; infinite means unlimited).  Plain
        attributes: the caller may change them between samples.
    setpoint : float
        Initial set point ``r``, PV units.  Plain attribute :attr:`setpoint`; a change
        acts at the next :meth:`update`.
    beta : float
        Set-point weight on the proportional term (1: P acts on the error; 0: P on the
        measurement only, the gentlest set-point response).
    gamma : float
        Set-point weight on the derivative term.  Default 0: derivative on measurement,
        so a set-point step gives no derivative kick.  1 differentiates the error.
    N : float
        Derivative filter: the D term is low-passed with time constant ``Td/N`` s, which
        caps its high-frequency gain at ``Kc*N``.  Typical 8..20; ``inf`` for none.
    anti_windup : {"back-calculation", "conditional", None}
        What the integral does while the output is clipped.  ``"back-calculation"``
        (Astrom & Hagglund): the integral is pulled towards the value that would make the
        unclipped output equal the limit, with tracking time constant ``Tt``.
        ``"conditional"``: the integral is frozen while the output is clipped and the
        error would drive it further into the limit.  ``None``: naive integrator (winds
        up; for comparison only).
    Tt : float or None
        Back-calculation tracking time constant, s (> 0).  Default ``sqrt(Ti*Td)``, or
        ``Ti`` when ``Td == 0`` (Astrom & Hagglund's rule of thumb: between ``Td`` and
        ``Ti``).  Smaller values unwind faster.
    u0 : float
        Initial output, MV units (clipped to the limits).  The block starts in MANUAL.

    Attributes
    ----------
    n_nonfinite : int
        Calls ignored because an input (t, y, r or a manual output) was NaN or infinite.
    n_bad_dt : int
        Calls ignored because ``t`` was not later than the previous call's (a repeated
        ``t`` is not counted when it is the sample at which :meth:`set_auto` was called).
    """

    def __init__(self, Kc: float, Ti: float | None = None, Td: float = 0.0, *,
                 mv_min: float = -math.inf, mv_max: float = math.inf,
                 setpoint: float = 0.0, beta: float = 1.0, gamma: float = 0.0,
                 N: float = 10.0, anti_windup: str | None = BACK_CALCULATION,
                 Tt: float | None = None, u0: float = 0.0) -> None:
        self.set_tuning(Kc, Ti, Td, Tt=Tt, _init=True)
        if not _finite(beta, gamma):
            raise ValueError("beta and gamma must be finite")
        if not (isinstance(N, Real) and N > 0):
            raise ValueError(f"N must be > 0 (got {N!r})")
        if not mv_min < mv_max:
            raise ValueError(f"need mv_min < mv_max (got {mv_min}, {mv_max})")
        if anti_windup not in (BACK_CALCULATION, CONDITIONAL, None):
            raise ValueError(f"unknown anti_windup {anti_windup!r}")
        if not _finite(setpoint, u0):
            raise ValueError("setpoint and u0 must be finite")
        self.beta, self.gamma, self.N = float(beta), float(gamma), float(N)
        self.mv_min, self.mv_max = float(mv_min), float(mv_max)
        self.anti_windup = anti_windup
        self.setpoint = float(setpoint)
        self.n_nonfinite = 0
        self.n_bad_dt = 0
        self._mode = MANUAL
        self._u = self._clip(float(u0))   # last output (clipped)
        self._v = self._u                 # last unclipped output P + I + D
        self._P = self._D = 0.0
        self._I = self._u
        self._t: float | None = None      # time of the last accepted sample
        self._y = 0.0                     # measurement at that sample
        self._r = self.setpoint           # set point at that sample
        self._allow_same_t = False

    # ------------------------------------------------------------------ tuning
    def set_tuning(self, Kc: float, Ti: float | None = None, Td: float = 0.0, *,
                   Tt: float | None = None, _init: bool = False) -> None:
        """Change ``Kc``, ``Ti``, ``Td`` (and ``Tt``) without bumping the output.

        Parameters as for the constructor.  The integral is stored in MV units, so a new
        ``Ti`` alone changes nothing at once; a new ``Kc`` or ``Td`` would step the P and
        D terms, so the integral absorbs the difference (the next output continues from
        the last one).
        """
        Ti = math.inf if Ti is None else Ti
        if not (_finite(Kc) and Kc != 0):
            raise ValueError(f"Kc must be finite and non-zero (got {Kc!r})")
        if not (isinstance(Ti, Real) and Ti > 0):
            raise ValueError(f"Ti must be > 0, inf or None (got {Ti!r})")
        if not (_finite(Td) and Td >= 0):
            raise ValueError(f"Td must be finite and >= 0 (got {Td!r})")
        if Tt is not None and not (_finite(Tt) and Tt > 0):
            raise ValueError(f"Tt must be finite and > 0 (got {Tt!r})")
        if not _init:
            old_kd = self.Kc * self.Td
            # The filter state is Kc*Td times a filtered slope: rescale to keep the slope.
            self._D = self._D * (Kc * Td) / old_kd if old_kd != 0 else 0.0
            self._P = Kc * (self.beta * self._r - self._y)
            self._I = self._v - self._P - self._D
        self.Kc, self.Ti, self.Td, self._Tt = float(Kc), float(Ti), float(Td), Tt

    @property
    def Tt(self) -> float:
        """Back-calculation tracking time constant in use, s (inf when Ti is inf)."""
        if self._Tt is not None:
            return float(self._Tt)
        return math.sqrt(self.Ti * self.Td) if self.Td > 0 else self.Ti

    # ------------------------------------------------------------------ status
    @property
    def mode(self) -> PIDMode:
        """``MANUAL`` or ``AUTO`` (equal to the strings ``"MANUAL"``, ``"AUTO"``)."""
        return self._mode

    @property
    def output(self) -> float:
        """Last output (MV units, within the limits)."""
        return self._u

    @property
    def terms(self) -> PIDTerms:
        """P, I, D contributions of the last sample, MV units (in MANUAL: P and D as the
        controller sees them, I back-calculated so that P + I + D is the manual output)."""
        return PIDTerms(self._P, self._I, self._D)

    # ------------------------------------------------------------------ modes
    def set_manual(self, u: float | None = None) -> float:
        """Switch to MANUAL and set the output to ``u`` (clipped; None keeps the current
        output).  Returns the output.  A non-finite ``u`` is ignored and counted."""
        if u is not None:
            if not _finite(u):
                self.n_nonfinite += 1
                return self._u
            self._u = self._clip(float(u))
        self._mode = MANUAL
        self._v = self._u
        self._I = self._u - self._P - self._D
        return self._u

    def track(self, t: float, y: float, u: float | None = None) -> float:
        """One MANUAL sample: output ``u`` (clipped; None holds the current output).

        Switches to MANUAL if needed.  The derivative filter keeps following the
        measurement and the integral is back-calculated (``I = u - P - D``), so nothing
        integrates and a later :meth:`set_auto` is bumpless.  Returns the output.
        """
        if u is not None and not _finite(u):
            self.n_nonfinite += 1
            return self._u
        dt = self._accept(t, y, self.setpoint)
        if dt is None:
            return self._u
        self._mode = MANUAL
        if u is not None:
            self._u = self._clip(float(u))
        self._advance_derivative(dt, y, self.setpoint)
        self._P = self.Kc * (self.beta * self.setpoint - y)
        self._I = self._u - self._P - self._D
        self._v = self._u
        self._remember(t, y, self.setpoint)
        return self._u

    def set_auto(self, t: float, y: float, r: float | None = None,
                 u_now: float | None = None) -> float:
        """Bumpless switch MANUAL -> AUTO at time ``t`` (s) with measurement ``y``.

        Parameters
        ----------
        t, y : float
            The current sample (may repeat the ``t`` of the last :meth:`track`).
        r : float, optional
            New set point, taking effect at this instant (default: keep :attr:`setpoint`).
        u_now : float, optional
            The MV actually applied now (default: the current output), clipped.

        Returns
        -------
        float
            The first AUTO output: ``u_now`` exactly.  The integral is seeded as
            ``u_now - P`` with P computed from the new set point; the derivative
            restarts from zero (so a set-point change at this instant gives no kick,
            and no leftover filter transient is frozen into the integral).  This call is the first AUTO
            sample (no integration step); the next :meth:`update` integrates from ``t``.
            A call with a non-finite input or an earlier ``t`` is ignored and counted:
            the block stays in its mode (check :attr:`mode`).
        """
        r = self.setpoint if r is None else r
        if u_now is not None and not _finite(u_now):
            self.n_nonfinite += 1
            return self._u
        same_sample = self._t is not None and t == self._t
        dt = 0.0 if same_sample and _finite(y, r) else self._accept(t, y, r)
        if dt is None:
            return self._u
        # The derivative restarts from zero at the switch.  Seeding the integral with a
        # filter value left over from the manual transient (I = u - P - D) would keep
        # that value in I while D decays, dragging the MV away from where it was put.
        self._r = r
        self._D = 0.0
        self.setpoint = float(r)
        self._u = self._clip(float(self._u if u_now is None else u_now))
        self._P = self.Kc * (self.beta * r - y)
        self._I = self._u - self._P - self._D
        self._v = self._u
        self._mode = AUTO
        self._remember(t, y, r)
        self._allow_same_t = True
        return self._u

    # ------------------------------------------------------------------ control
    def update(self, t: float, y: float) -> float:
        """One sample at plant time ``t`` (s) with measurement ``y``; returns the output.

        In AUTO the integral advances over ``dt = t - t_previous`` with the error held
        since the previous sample (so a set-point step acts only through P, and through
        D if ``gamma`` > 0, at the sample where it happens); then
        ``u = clip(P + I + D)``.  In MANUAL this is :meth:`track` with the output held.
        A non-finite ``y``, ``t`` or set point, or ``dt <= 0``, leaves the state untouched
        and returns the last output (counted in :attr:`n_nonfinite` / :attr:`n_bad_dt`).
        """
        if self._mode == MANUAL:
            return self.track(t, y)
        r = self.setpoint
        if self._allow_same_t and t == self._t and _finite(y, r):
            return self._u                 # same sample as set_auto: nothing new
        dt = self._accept(t, y, r)
        if dt is None:
            return self._u
        self._integrate(dt)
        self._advance_derivative(dt, y, r)
        self._P = self.Kc * (self.beta * r - y)
        self._v = self._P + self._I + self._D
        self._u = self._clip(self._v)
        self._remember(t, y, r)
        return self._u

    # ------------------------------------------------------------------ internals
    def _clip(self, u: float) -> float:
        return min(max(u, self.mv_min), self.mv_max)

    def _accept(self, t, y, r) -> float | None:
        """dt since the last sample (0.0 for the very first), or None to reject."""
        if not _finite(t, y, r):
            self.n_nonfinite += 1
            return None
        if self._t is None:
            return 0.0
        dt = t - self._t
        if dt <= 0:
            self.n_bad_dt += 1
            return None
        return dt

    def _remember(self, t, y, r) -> None:
        self._t, self._y, self._r = float(t), float(y), float(r)
        self._allow_same_t = False

    def _integrate(self, dt: float) -> None:
        # Error held over the interval that just ended (left rectangle): causal, exact for
        # a piecewise-constant error, and a set-point step does not leak into I at once.
        dI = self.Kc * dt / self.Ti * (self._r - self._y)
        saturated = self._v != self._u
        if self.anti_windup == CONDITIONAL and saturated and (self._v - self._u) * dI > 0:
            dI = 0.0
        self._I += dI
        if self.anti_windup == BACK_CALCULATION and saturated and math.isfinite(self.Ti):
            # dI/dt = (u - v)/Tt solved exactly over dt: stable for any dt/Tt, where the
            # explicit Euler step would overshoot for dt > Tt.
            self._I += -math.expm1(-dt / self.Tt) * (self._u - self._v)

    def _advance_derivative(self, dt: float, y: float, r: float) -> None:
        if self._t is None or self.Td == 0:
            self._D = 0.0                  # no history yet: no slope to report
            return
        if dt == 0.0:
            return                         # the same sample again: no new slope
        dv = self.gamma * (r - self._r) - (y - self._y)
        # Backward difference of Kc*Td*s/((Td/N)s + 1): stable for every dt, and the
        # unfiltered derivative Kc*Td*dv/dt when N is infinite.
        tf = self.Td / self.N
        self._D = (tf * self._D + self.Kc * self.Td * dv) / (tf + dt)
