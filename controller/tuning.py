"""PID tuning from the SOPDT model: Skogestad's SIMC rules.

S. Skogestad, "Simple analytic rules for model reduction and PID controller tuning",
J. Process Control 13 (2003) 291-309.  For a second-order-plus-dead-time process

    G(s) = k exp(-theta s) / ((tau1 s + 1)(tau2 s + 1)),   tau1 >= tau2,

the SIMC PID in *series* (interacting) form
``C(s) = Kc (1 + 1/(tauI s)) (tauD s + 1)`` is

    Kc   = tau1 / (k (tau_c + theta))
    tauI = min(tau1, 4 (tau_c + theta))
    tauD = tau2

with the closed-loop time constant ``tau_c`` the one tuning knob; ``tau_c = theta`` is the
paper's recommendation for tight control with good robustness.  In this project's model
(:mod:`controller.models`) ``k = Kp``, ``tau1 = T``, ``tau2 = b*T`` and ``theta = d*T``.
``Kc`` has the sign of ``Kp``, which is :class:`~controller.pid.PID`'s convention.

Choice of ``tau_c``: tight and robust
-------------------------------------
:func:`simc` with ``tau_c=None`` is Skogestad's tight setting ``tau_c = theta`` (nominal
gain margin about 3, Ms about 1.6-1.7).  Those margins hold for the *model*.  On a
lag-dominant model (``theta`` small against ``tau1``) the loop gain
``|Kc Kp| = tau1/(tau_c + theta)`` then grows without bound as ``theta`` shrinks, so the
robustness rests on the identified dead time being right; and a step test of a nonlinear
or higher-order plant cannot tell a short dead time plus a long minor lag from the
reverse.  The reactor (method.md section 4) is the case in point: its step-test model has
a shorter dead time and a longer minor lag than its small-signal linearisation, and
SIMC-tight on that model has a gain margin below 1 on the plant's linearisations and
limit-cycles between the coolant limits (the figures are in the README).

The controller's default (:data:`DEFAULT_TAU_C`, used by :func:`pid_from_model` and
:class:`~controller.modes.TimeOptimalController`) is therefore the *robust* rule
(``tau_c="robust"``)::

    tau_c = max(theta, ROBUST_TC_FRACTION * tau1),   ROBUST_TC_FRACTION = 0.2

i.e. Skogestad's "tau_c >= theta" with a floor that keeps the closed loop at most about
five times faster than the open loop (the loop gain ``|Kc Kp| <= 5`` whatever the
dead-time estimate), a common rule of thumb for robustness to gain variation and
unmodelled dynamics.  Where ``theta >= tau1/5`` (the paper's third-order, triple-lag and
tenth-order plants) it *is* SIMC-tight.  On the linear plants with their exact models it
costs a little set-point IAE and more load-disturbance IAE where ``theta`` is well below
``tau1/5`` (Eq 8, normalized; the water tank); on the reactor with the step-test model
above it turns the limit cycle into a response that settles, with a gain margin above 1
on the same linearisations (the figures are in the README).  ``tau_c="tight"`` (or None
with :func:`simc`) keeps the published setting, and any number sets ``tau_c`` directly.

:class:`~controller.pid.PID` uses the *parallel* (ideal ISA) form; the series form
converts exactly (:meth:`PIDTuning.to_parallel`):

    Kc' = Kc (1 + tauD/tauI),   Ti' = tauI + tauD,   Td' = tauI tauD / (tauI + tauD).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .models import SOPDT
from .pid import PID

__all__ = ["PIDTuning", "simc", "pid_from_model", "closed_loop_tc", "SERIES", "PARALLEL",
           "TIGHT", "ROBUST", "ROBUST_TC_FRACTION", "DEFAULT_TAU_C"]

SERIES, PARALLEL = "series", "parallel"

#: Named ``tau_c`` rules (module docstring): SIMC-tight ``theta``, and robust
#: ``max(theta, ROBUST_TC_FRACTION * tau1)``.
TIGHT, ROBUST = "tight", "robust"

#: Floor of the robust rule's closed-loop time constant, as a fraction of the major time
#: constant: the closed loop at most about 1/0.2 = 5 times faster than the open loop.
ROBUST_TC_FRACTION = 0.2

#: The ``tau_c`` the controller tunes with unless told otherwise.
DEFAULT_TAU_C = ROBUST


@dataclass(frozen=True)
class PIDTuning:
    """PID settings: gain ``Kc`` (MV units per PV unit, sign of the process gain), integral
    time ``Ti`` and derivative time ``Td`` (s), in the stated ``form`` (``"series"`` or
    ``"parallel"``)."""

    Kc: float
    Ti: float
    Td: float
    form: str = SERIES

    def to_parallel(self) -> PIDTuning:
        """The same controller in the parallel (ideal ISA) form used by :class:`PID`."""
        if self.form == PARALLEL:
            return self
        f = 1.0 + self.Td / self.Ti
        return PIDTuning(self.Kc * f, self.Ti + self.Td, self.Td / f, PARALLEL)


def _effective(model: SOPDT, dt: float):
    """``(m, tau1, tau2, theta)``: the normalised model, its time constants and the
    effective delay SIMC designs for (s)."""
    why = model.problem()
    if why:
        raise ValueError(f"cannot tune from this model: {why}")
    if not (math.isfinite(dt) and dt >= 0):
        raise ValueError(f"dt must be finite and >= 0 (got {dt!r})")
    m = model.normalized()
    tau1, tau2 = m.T, m.minor_tc
    theta = m.dead_time + dt / 2
    if m.a < 0:
        theta += -m.a * m.T
    elif m.a > 0:
        if m.a > m.b:
            raise ValueError(f"SIMC rules here need a <= b (got a={m.a:.4g}, b={m.b:.4g})")
        tau2 = (m.b - m.a) * m.T
    return m, tau1, tau2, theta


def _tau_c(tau_c, tau1: float, tau2: float, theta: float) -> float:
    if tau_c is None or (isinstance(tau_c, str) and tau_c in (TIGHT, ROBUST)):
        tight = theta if theta > 0 else (tau2 if tau2 > 0 else 0.1 * tau1)
        return max(tight, ROBUST_TC_FRACTION * tau1) if tau_c == ROBUST else tight
    if isinstance(tau_c, str):
        raise ValueError(f"tau_c must be a number, {TIGHT!r} or {ROBUST!r} (got {tau_c!r})")
    tau_c = float(tau_c)
    if not (math.isfinite(tau_c) and tau_c >= 0 and tau_c + theta > 0):
        raise ValueError(f"need finite tau_c >= 0 with tau_c + theta > 0 (got {tau_c!r})")
    return tau_c


def closed_loop_tc(model: SOPDT, tau_c: float | str | None = DEFAULT_TAU_C, *,
                   dt: float = 0.0) -> float:
    """The closed-loop time constant (s) that ``tau_c`` (a number, ``"tight"``/None or
    ``"robust"``, see the module docstring) means for ``model`` sampled every ``dt`` s."""
    _, tau1, tau2, theta = _effective(model, dt)
    return _tau_c(tau_c, tau1, tau2, theta)


def simc(model: SOPDT, tau_c: float | str | None = None, *, dt: float = 0.0) -> PIDTuning:
    """SIMC PID settings for ``model``, in series form (module docstring).

    Parameters
    ----------
    model : SOPDT
        Process model; ``b > 1`` is swapped so that ``tau1`` is the larger time constant.
    tau_c : float or {"tight", "robust"}, optional
        Desired closed-loop time constant, s (>= 0 and ``tau_c + theta > 0``), or a rule.
        Default (None, or ``"tight"``) ``theta`` (Skogestad's "tight control").  When the
        effective delay is zero that would give infinite gain, so the default is then the
        minor time constant ``b*T`` (as fast as the controller's derivative can make the
        loop), or ``0.1*T`` for a first-order model.  ``"robust"``: that, but at least
        ``ROBUST_TC_FRACTION * tau1`` (module docstring; the controller's default).
    dt : float
        Sample period of the loop, s.  ``dt/2`` is added to the effective delay, the usual
        allowance for the zero-order hold of a sampled controller.

    Returns
    -------
    PIDTuning
        Series form; ``Td == 0`` (a PI controller) when the model is first order.

    Notes
    -----
    The numerator ``a*T`` is approximated in the spirit of Skogestad's model-reduction
    rules (section 3 of the paper), not with his full set: an inverse response
    (``a < 0``) adds ``|a|*T`` to the effective delay; a lead (``0 < a <= b``) partly
    cancels the minor lag, leaving ``(b - a)*T`` (his simplest lead-lag rule, strictly
    meant for leads much longer than the delay).  A lead longer than the minor lag is
    outside these simple rules and raises ``ValueError``.

    Raises
    ------
    ValueError
        Invalid model (:meth:`SOPDT.problem`), invalid ``tau_c`` or ``dt``, or ``a > b``.
    """
    m, tau1, tau2, theta = _effective(model, dt)
    tau_c = _tau_c(tau_c, tau1, tau2, theta)
    Kc = tau1 / (m.Kp * (tau_c + theta))
    Ti = min(tau1, 4.0 * (tau_c + theta))
    return PIDTuning(Kc, Ti, tau2, SERIES)


def pid_from_model(model: SOPDT, mv_min: float, mv_max: float,
                   tau_c: float | str | None = DEFAULT_TAU_C, *, dt: float = 0.0,
                   **opts) -> PID:
    """A :class:`PID` tuned by :func:`simc` (converted to parallel form).

    ``mv_min``, ``mv_max`` are the MV limits; ``tau_c`` and ``dt`` go to :func:`simc`
    (default :data:`DEFAULT_TAU_C`, the robust rule of the module docstring; None or
    ``"tight"`` for SIMC-tight); other keywords (``setpoint``, ``beta``, ``gamma``, ``N``,
    ``anti_windup``, ``Tt``, ``u0``) go to :class:`PID`.  The block starts in MANUAL.
    """
    p = simc(model, tau_c, dt=dt).to_parallel()
    return PID(p.Kc, p.Ti, p.Td, mv_min=mv_min, mv_max=mv_max, **opts)
