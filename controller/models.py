"""The process model: second order plus dead time with an optional numerator.

    C(s)/M(s) = Kp (aT s + 1) exp(-dT s) / ((T s + 1)(bT s + 1)),   0 <= b <= 1, d >= 0

Units and conventions
---------------------
* ``Kp`` is in PV units per MV unit and may be negative.
* ``T`` (s) is the major time constant; ``b``, ``d`` and ``a`` are *dimensionless*, as in
  Latour et al. (1967): the minor time constant is ``b*T`` s, the dead time ``d*T`` s and
  the numerator time constant ``a*T`` s.
* The model is linear about a rest point: with the process at rest at PV ``c0`` and MV
  ``m0``, ``c(t) - c0 = G * (m(t) - m0)``.

State representation
--------------------
The model is kept in *cascade* form, which stays well conditioned for every ``b`` in
[0, 1] (the partial-fraction form blows up as b -> 1)::

    bT x1' = u - x1          (fast lag, MV units)
     T x2' = x1 - x2         (slow lag, MV units)
     y     = (1 - a) x2 + a x1

and the output is ``c(t) = c0 + Kp * (y(t - dT) - m0)``.  The states are *undelayed*: they
respond to the MV at once and the output sees them one dead time later.  At rest,
``x1 = x2 = y = u``.  Every response here is exact for piecewise-constant input.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

__all__ = ["PARAMS", "SOPDT", "ModelState", "step_response", "response", "response_from_state",
           "propagate", "output", "free_response"]


#: The model parameters, in the order of every file, message and command line.
PARAMS = ("Kp", "T", "b", "d", "a")


@dataclass(frozen=True)
class SOPDT:
    """Overdamped second-order-plus-dead-time model (see the module docstring).

    Parameters
    ----------
    Kp : float
        Process gain, PV units per MV unit (sign matters: negative for reverse acting).
    T : float
        Major time constant, s (> 0).
    b : float
        Minor time constant as a fraction of ``T`` (0 <= b; values above 1 are accepted by
        :meth:`normalized`, which swaps the two time constants).
    d : float
        Dead time as a fraction of ``T`` (>= 0).
    a : float
        Numerator (lead) time constant as a fraction of ``T``; 0 for no numerator.
    """

    Kp: float
    T: float
    b: float = 0.0
    d: float = 0.0
    a: float = 0.0

    @property
    def dead_time(self) -> float:
        """Dead time ``d*T`` in s."""
        return self.d * self.T

    @property
    def minor_tc(self) -> float:
        """Minor time constant ``b*T`` in s."""
        return self.b * self.T

    def problem(self) -> str | None:
        """Why the parameters are unusable, or None when they are valid.

        Valid means finite, ``Kp != 0``, ``T > 0``, ``b >= 0``, ``d >= 0``.
        """
        for name in PARAMS:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                return f"{name} must be a finite number (got {v!r})"
        if self.Kp == 0:
            return "Kp must be non-zero"
        if self.T <= 0:
            return f"T must be > 0 (got {self.T})"
        if self.b < 0:
            return f"b must be >= 0 (got {self.b})"
        if self.d < 0:
            return f"d must be >= 0 (got {self.d})"
        return None

    def normalized(self) -> SOPDT:
        """The same process with ``b <= 1``: for b > 1 the time constants are swapped.

        The dead time and numerator keep their values in seconds, so ``d`` and ``a`` are
        rescaled by ``1/b``.
        """
        if self.b <= 1.0:
            return self
        b = self.b
        return replace(self, T=self.T * b, b=1.0 / b, d=self.d / b, a=self.a / b)

    def to_dict(self) -> dict:
        return {"Kp": self.Kp, "T": self.T, "b": self.b, "d": self.d, "a": self.a}

    @classmethod
    def from_dict(cls, d: dict) -> SOPDT:
        return cls(float(d["Kp"]), float(d["T"]), float(d.get("b", 0.0)),
                   float(d.get("d", 0.0)), float(d.get("a", 0.0)))

    @classmethod
    def parse(cls, text: str) -> SOPDT:
        """``"KP,T,B,D"`` or ``"KP,T,B,D,A"`` (gain in PV/MV units, T in s, b, d, a as
        fractions of T) -> a valid model; ValueError saying why otherwise."""
        parts = [p.strip() for p in str(text).split(",")]
        if len(parts) not in (4, 5):
            raise ValueError(f"expected KP,T,B,D[,A], got {text!r}")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"not a number in KP,T,B,D[,A]: {text!r}") from None
        model = cls(*vals)
        bad = model.problem()
        if bad:
            raise ValueError(f"invalid model {text!r}: {bad}")
        return model

    def __str__(self) -> str:
        s = f"Kp={self.Kp:.5g} T={self.T:.5g}s b={self.b:.4g} d={self.d:.4g}"
        return s + (f" a={self.a:.4g}" if self.a else "")


@dataclass
class ModelState:
    """Undelayed cascade states ``x1`` (fast) and ``x2`` (slow), in MV units."""

    x1: float
    x2: float

    @classmethod
    def at_rest(cls, m: float) -> ModelState:
        return cls(m, m)


def _lag_terms(model: SOPDT, tau):
    """``e1 = exp(-tau/T)``, ``eb = exp(-tau/bT)`` and the coupling term
    ``phi = b/(1-b) (e1 - eb)`` (its limit ``(tau/T) e1`` at b = 1), for tau >= 0 (s).

    Works on floats and numpy arrays; written so that b -> 1 and b -> 0 lose no precision.
    """
    T, b = model.T, model.b
    x = tau / T
    if isinstance(x, np.ndarray):
        e1 = np.exp(-x)
        if b == 0.0:
            return e1, np.zeros_like(x), np.zeros_like(x)
        eb = np.exp(-x / b)
        eps = 1.0 - b
        ratio = x / b if eps == 0.0 else -np.expm1(-x * eps / b) / eps
        return e1, eb, b * e1 * ratio
    e1 = math.exp(-x)
    if b == 0.0:
        return e1, 0.0, 0.0
    eb = math.exp(-x / b)
    eps = 1.0 - b
    ratio = x / b if eps == 0.0 else -math.expm1(-x * eps / b) / eps
    return e1, eb, b * e1 * ratio


def step_response(model: SOPDT, t) -> np.ndarray:
    """Unit step response of ``G/Kp`` (no gain), with dead time, at times ``t`` (s) after
    the step. Zero for ``t <= dT``."""
    t = np.asarray(t, dtype=float)
    tau = np.maximum(t - model.dead_time, 0.0)
    e1, eb, phi = _lag_terms(model, tau)
    s = 1.0 - (1.0 - model.a) * (e1 + phi) - model.a * eb
    # Left-continuous at the arrival instant (S = 0 there), with a round-off margin so
    # that t - tu - dT computed as a difference of sample times gives the same value as
    # j*h - dT: it matters where S jumps (b = 0 with a numerator).
    edge = model.dead_time + 1e-9 * max(model.T, model.dead_time)
    return np.where(t > edge, s, 0.0)


def propagate(model: SOPDT, state: ModelState, u: float, h: float) -> ModelState:
    """Exact cascade state after holding MV ``u`` for ``h`` s (no dead time: undelayed)."""
    e1, eb, phi = _lag_terms(model, h)
    d1 = state.x1 - u
    return ModelState(u + d1 * eb, u + (state.x2 - u) * e1 + d1 * phi)


def output(model: SOPDT, state: ModelState) -> float:
    """Undelayed model output ``y`` in MV units (the PV sees it ``dT`` s later)."""
    return (1.0 - model.a) * state.x2 + model.a * state.x1


def free_response(model: SOPDT, state: ModelState, u: float, tau) -> np.ndarray:
    """Undelayed output ``y`` (MV units) ``tau`` s after ``state`` with MV held at ``u``."""
    e1, eb, phi = _lag_terms(model, np.asarray(tau, dtype=float))
    d1, d2 = state.x1 - u, state.x2 - u
    return u + (1.0 - model.a) * (d2 * e1 + d1 * phi) + model.a * d1 * eb


def response_from_state(model: SOPDT, state: ModelState, tau, tu, u) -> np.ndarray:
    """Undelayed output ``y`` (MV units) at times ``tau`` (s, >= 0) after ``state``, with
    the MV ``u[j]`` applied from ``tu[j]`` (s, increasing, ``tu[0] = 0``) until the next.

    The PV sees this one dead time later: ``c(t0 + dT + tau) = c_ref + Kp (y(tau) - m_ref)``
    for the rest point ``(c_ref, m_ref)`` the state is measured from.  Vectorised:
    zero-input response of the state plus delayed-free step responses of the input.
    """
    model = model.normalized()
    tau = np.asarray(tau, dtype=float)
    tu = np.asarray(tu, dtype=float)
    du = np.diff(np.asarray(u, dtype=float), prepend=0.0)
    undelayed = SOPDT(model.Kp, model.T, model.b, 0.0, model.a)
    y = free_response(model, state, 0.0, tau)
    return y + step_response(undelayed, tau[:, None] - tu[None, :]) @ du


def _uniform_step(t: np.ndarray) -> float | None:
    if t.size < 3:
        return None
    h = (t[-1] - t[0]) / (t.size - 1)
    if h > 0 and np.max(np.abs(np.diff(t) - h)) <= 1e-9 * max(1.0, abs(t[-1])):
        return h
    return None


def response(model: SOPDT, t, m, m0: float | None = None, c0: float = 0.0) -> np.ndarray:
    """Model PV at the sample times of a record, from rest.

    Parameters
    ----------
    model : SOPDT
    t : array_like, shape (n,)
        Increasing sample times, s.
    m : array_like, shape (n,)
        MV, each value held from its own sample time until the next (zero-order hold),
        the record convention of the controller and the CSV files.
    m0 : float, optional
        MV at rest before ``t[0]`` (default ``m[0]``).
    c0 : float
        PV at rest before ``t[0]``.

    Returns
    -------
    numpy.ndarray, shape (n,)
        ``c0 + Kp * (y(t - dT) - m0)``, exact for this piecewise-constant input.
    """
    model = model.normalized()
    t = np.asarray(t, dtype=float)
    m = np.asarray(m, dtype=float)
    if m0 is None:
        m0 = float(m[0])
    v = m - m0
    dv = np.diff(v, prepend=0.0)
    changes = np.flatnonzero(dv)
    h = _uniform_step(t)
    if h is not None and changes.size > 64:
        y = _response_uniform(model, h, v)
    else:
        y = _response_superposed(model, t - t[0], (t - t[0])[changes], dv[changes])
    return c0 + model.Kp * y


def _response_superposed(model: SOPDT, t, tu, du) -> np.ndarray:
    """Sum of delayed step responses: sum_j du_j S(t - tu_j); chunked to bound memory."""
    y = np.zeros(t.size)
    step = max(1, 2_000_000 // max(1, t.size))
    for j in range(0, tu.size, step):
        y += step_response(model, t[:, None] - tu[None, j:j + step]) @ du[j:j + step]
    return y


def _response_uniform(model: SOPDT, h: float, v: np.ndarray) -> np.ndarray:
    """Uniformly sampled record: the exact pulse transfer function (ZOH, fractional dead
    time) as an IIR filter, O(n)."""
    n = int(model.dead_time // h)
    j = np.arange(n + 8, dtype=float)
    s = step_response(model, j * h)
    g = np.diff(s, prepend=0.0)            # pulse response, g[0] = S(0) = 0
    p1 = math.exp(-h / model.T)
    p2 = math.exp(-h / model.minor_tc) if model.b > 0 else 0.0
    den = np.array([1.0, -(p1 + p2), p1 * p2])
    # Beyond index n+3 the pulse response obeys the two-pole recurrence exactly, so the
    # numerator g * den is finite; truncating it there drops only round-off.
    num = np.convolve(g, den)[: n + 4]
    # Imported here: scipy.signal is slow to import, and only refits need it.
    from scipy.signal import lfilter
    return lfilter(num, den, v)
