"""Time-optimum switching times for a set-point change from rest (method.md section 2).

For a set-point change r0 -> r the MV is driven to the first bound ``u1`` until ``t2``,
to the other bound ``u2`` until ``t4``, then held at ``mf``; the PV is at rest at ``r`` at
``t5 = t4 + dT``.  All times are in s, measured from the set-point change.

Normalised variables (method.md)::

    w0 = (m0 - u1)/(u2 - u1),  wf = (mf - u1)/(u2 - u1),  0 < wf < w0 <= 1,  tau = t/T

``tau2`` is the unique root of the strictly increasing function

    G(tau) = [A(tau) - b A(tau/b)] / (1 - b),   A(x) = ln(1 - w0 e^-x) - ln(1 - wf)

(Eq 2 divided by 1 - b; its b -> 1 limit is Eq 3, evaluated by a Taylor series in 1 - b
so the function is continuous and loses no precision near b = 1), bracketed in
``[ln(w0/wf), ...)``; and ``tau4 = tau2 + ln[(1 - w0 e^-tau2)/(1 - wf)]`` (Eq 4).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from .models import SOPDT

__all__ = ["SwitchingResult", "SwitchStatus", "USABLE", "switching_times",
           "switching_times_batch", "g_function", "TAYLOR_EPS"]

#: Below this 1 - b the b -> 1 Taylor series replaces the divided difference.
TAYLOR_EPS = 1e-4


class SwitchStatus(enum.StrEnum):
    """Status of a switching-time request.  A ``StrEnum``: each member equals its value
    (``SwitchStatus.OK == "ok"``), which is what goes on the wire and into JSON."""

    OK = "ok"                    # times valid
    DEGENERATE = "degenerate"    # r == r0: nothing to do
    INFEASIBLE = "infeasible"    # mf not strictly inside (k, K)
    INVALID = "invalid"          # bad parameters


OK, DEGENERATE = SwitchStatus.OK, SwitchStatus.DEGENERATE
INFEASIBLE, INVALID = SwitchStatus.INFEASIBLE, SwitchStatus.INVALID

#: The statuses a controller may act on: a plan to run (ok) or nothing to do (degenerate).
#: The one definition; use :attr:`SwitchingResult.usable`.
USABLE = frozenset({OK, DEGENERATE})


@dataclass
class SwitchingResult:
    """Outcome of a switching-time request.

    ``status`` is a :class:`SwitchStatus`: ``ok`` (times valid), ``degenerate`` (r == r0:
    nothing to do), ``infeasible`` (mf not strictly inside (k, K)) or ``invalid`` (bad
    parameters); ``reason`` says why for the last three.  Times ``t2``, ``t4``, ``t5`` are
    s from the set-point change; ``first_bound`` and ``second_bound`` are the MV values
    (MV units) of the two bang-bang segments, ``m0`` the MV at rest and ``mf`` the held
    MV after ``t4``.
    """

    status: SwitchStatus
    t2: float | None = None
    t4: float | None = None
    t5: float | None = None
    first_bound: float | None = None
    second_bound: float | None = None
    m0: float | None = None
    mf: float | None = None
    reason: str = ""
    warnings: list[str] = field(default_factory=list)
    #: An N-segment plan's whole sequence, ``[(t, mv), ...]`` from the change (s, MV
    #: units; :mod:`controller.segments`); None for the two-segment closed form.
    segments: list[tuple[float, float]] | None = None

    @property
    def ok(self) -> bool:
        """Times to run (``ok``)."""
        return self.status == OK

    @property
    def usable(self) -> bool:
        """The request may be acted on: ``ok`` or ``degenerate`` (:data:`USABLE`)."""
        return self.status in USABLE

    def to_dict(self) -> dict:
        """Plain dict; ``status`` a plain ``str`` (plain data wherever it goes)."""
        out = {k: getattr(self, k) for k in (
            "status", "t2", "t4", "t5", "first_bound", "second_bound", "m0", "mf",
            "reason", "warnings")}
        out["status"] = str(self.status)
        if self.segments is not None:
            out["segments"] = [list(s) for s in self.segments]
        return out


def g_function(tau, wq, delta, wf, b, xp=math):
    """G(tau) for the mode values of any state (method.md Eq 2 / (1 - b)).

    ``wq`` is the normalised fast state ``x1``, ``delta`` = normalised ``x2 - x1`` (zero at
    rest), ``wf`` the normalised target, ``b`` a scalar in [0, 1].  ``tau`` may be a
    numpy array when ``xp`` is numpy.  Used by :mod:`controller.plan` too.
    """
    eps = 1.0 - b
    e = xp.exp(-tau)
    q = wq * e
    lwf = math.log1p(-wf)
    A = xp.log1p(-q) - lwf
    if b == 0.0:
        Q = A
    elif eps < TAYLOR_EPS:
        r = 1.0 / (1.0 - q)
        A1, A2, A3 = q * r, -q * r * r, q * (1.0 + q) * r * r * r
        t2 = tau * tau
        Q = (A - tau * A1) - 0.5 * eps * t2 * A2 + eps * eps * (-3.0 * t2 * A2 - t2 * tau * A3) / 6.0
    else:
        Q = (A - b * (xp.log1p(-wq * xp.exp(-tau / b)) - lwf)) / eps
    if delta == 0.0:
        return Q
    # Mode p (time constant T) differs from x1 by eps*delta: ln(1-wp e)-ln(1-wq e), / eps.
    z = -delta * e / (1.0 - q)
    return Q + (z if eps == 0.0 else xp.log1p(eps * z) / eps)


def _problem(model: SOPDT, r0, r, K, k, m0) -> str | None:
    for name, v in (("r0", r0), ("r", r), ("K", K), ("k", k), ("m0", m0)):
        if v is None and name == "m0":
            continue
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            return f"{name} must be a finite number (got {v!r})"
    if not K > k:
        return f"need K > k (got K={K}, k={k})"
    return model.problem()


def switching_times(model: SOPDT, r0: float, r: float, K: float, k: float,
                    m0: float | None = None) -> SwitchingResult:
    """Switching times for the change ``r0 -> r`` from rest.

    Parameters
    ----------
    model : SOPDT
        Process model (b > 1 is swapped, see :meth:`SOPDT.normalized`).
    r0, r : float
        PV at rest now and the new set point, PV units.
    K, k : float
        Upper and lower MV limits, MV units (``K > k``).
    m0 : float, optional
        MV at rest now; default ``r0/Kp`` (the paper's deviation variables).  The final
        MV is ``mf = m0 + (r - r0)/Kp``.

    Returns
    -------
    SwitchingResult
    """
    bad = _problem(model, r0, r, K, k, m0)
    if bad:
        return SwitchingResult(INVALID, reason=bad)
    model = model.normalized()
    if m0 is None:
        m0 = r0 / model.Kp
    mf = m0 + (r - r0) / model.Kp
    warnings = []
    if not k <= m0 <= K:
        warnings.append(f"m0={m0:g} is outside [k, K]=[{k:g}, {K:g}]: the process is not "
                        "where the model says")
    if r == r0:
        return SwitchingResult(DEGENERATE, m0=m0, mf=mf, reason="r == r0: nothing to do",
                               warnings=warnings)
    if not k < mf < K:
        return SwitchingResult(
            INFEASIBLE, m0=m0, mf=mf, warnings=warnings,
            reason=f"steady-state MV mf={mf:.6g} for r={r:g} is not strictly inside the "
                   f"MV limits ({k:g}, {K:g})")
    u1, u2 = (K, k) if mf > m0 else (k, K)
    w0 = (m0 - u1) / (u2 - u1)
    wf = (mf - u1) / (u2 - u1)
    tau2 = _solve_from_rest(w0, wf, model.b)
    tau4 = tau2 + math.log1p(-w0 * math.exp(-tau2)) - math.log1p(-wf)
    t2, t4 = tau2 * model.T, tau4 * model.T
    return SwitchingResult(OK, t2, t4, t4 + model.dead_time, u1, u2, m0, mf,
                           warnings=warnings)


def _solve_from_rest(w0: float, wf: float, b: float) -> float:
    lo = math.log(w0 / wf)
    if b == 0.0:
        return lo
    g_lo = g_function(lo, w0, 0.0, wf, b)
    hi, step = lo + 1.0, 1.0
    while (g_hi := g_function(hi, w0, 0.0, wf, b)) <= 0.0:   # G -> -ln(1-wf) > 0
        lo, g_lo, step = hi, g_hi, 2.0 * step
        hi = lo + step
    return bracketed_root(lambda x: g_function(x, w0, 0.0, wf, b), lo, hi, g_lo, g_hi)


def bracketed_root(f, a: float, b: float, fa: float, fb: float, xtol: float = 1e-13) -> float:
    """Root of ``f`` in [a, b] with ``fa = f(a) < 0 < fb = f(b)`` (or the reverse), by
    the Anderson-Bjorck false-position method: the bracket always holds the root (so it
    cannot fail to converge) and convergence is superlinear.  Written out because scipy's
    brentq spends more per call in argument handling than the whole solve takes (README,
    Benchmarks).
    """
    if fa == 0.0:
        return a
    for _ in range(200):
        if fb == 0.0:
            return b
        c = b - fb * (b - a) / (fb - fa)
        if not a < c < b and not b < c < a:       # round-off at convergence: bisect
            c = 0.5 * (a + b)
        fc = f(c)
        if (fc > 0.0) == (fb > 0.0):
            k = 1.0 - fc / fb
            fa *= k if k > 0.0 else 0.5
        else:
            a, fa = b, fb
        b, fb = c, fc
        if abs(b - a) <= xtol * max(1.0, abs(b)):
            break
    return b


# ---------------------------------------------------------------- vectorised batch

def _g_rest_vec(tau, w0, wf, b):
    """G(tau) from rest for arrays of every argument (b varies per element)."""
    eps = 1.0 - b
    lwf = np.log1p(-wf)
    q = w0 * np.exp(-tau)
    A = np.log1p(-q) - lwf
    safe_b = np.where(b > 0.0, b, 1.0)
    safe_eps = np.where(eps >= TAYLOR_EPS, eps, 1.0)
    exact = (A - b * (np.log1p(-w0 * np.exp(-tau / safe_b)) - lwf)) / safe_eps
    r = 1.0 / (1.0 - q)
    A2, A3 = -q * r * r, q * (1.0 + q) * r ** 3
    t2 = tau * tau
    taylor = (A - tau * q * r) - 0.5 * eps * t2 * A2 + eps * eps * (-3 * t2 * A2 - t2 * tau * A3) / 6
    return np.where(b == 0.0, A, np.where(eps < TAYLOR_EPS, taylor, exact))


def switching_times_batch(Kp, T, b, r0, r, K, k, d=0.0, a=0.0, m0=None) -> list[SwitchingResult]:
    """Switching times for many requests at once (numpy arrays or scalars, broadcast).

    ``m0`` may be None or contain NaN for "use r0/Kp".  Valid requests are solved
    together by vectorised bisection to full double precision; anything else is passed to
    :func:`switching_times` for its status and reason.  Returns one result per request.
    """
    arrs = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (
        Kp, T, b, d, a, r0, r, K, k, np.nan if m0 is None else m0)))
    Kp, T, b, d, a, r0, r, K, k, m0 = (x.ravel() for x in arrs)
    with np.errstate(all="ignore"):
        swap = b > 1.0
        T = np.where(swap, T * b, T)
        dn = np.where(swap, d / b, d)
        b = np.where(swap, 1.0 / b, b)
        m0 = np.where(np.isnan(m0), r0 / Kp, m0)
        mf = m0 + (r - r0) / Kp
        up = mf > m0
        u1, u2 = np.where(up, K, k), np.where(up, k, K)
        w0 = (m0 - u1) / (u2 - u1)
        wf = (mf - u1) / (u2 - u1)
        finite = np.isfinite(np.stack([Kp, T, b, dn, a, r0, r, K, k, m0])).all(axis=0)
        fast = (finite & (Kp != 0) & (T > 0) & (b >= 0) & (dn >= 0) & (K > k)
                & (r != r0) & (mf > k) & (mf < K) & (m0 >= k) & (m0 <= K))
        tau2 = np.full(Kp.size, np.nan)
        idx = np.flatnonzero(fast)
        if idx.size:
            tau2[idx] = _bisect_rest(w0[idx], wf[idx], b[idx])
        tau4 = tau2 + np.log1p(-w0 * np.exp(-tau2)) - np.log1p(-wf)
    out = []
    m0_given = np.asarray(arrs[9]).ravel()
    for i in range(Kp.size):
        if fast[i]:
            t4 = tau4[i] * T[i]
            out.append(SwitchingResult(OK, float(tau2[i] * T[i]), float(t4),
                                       float(t4 + dn[i] * T[i]), float(u1[i]), float(u2[i]),
                                       float(m0[i]), float(mf[i])))
        else:
            mi = None if np.isnan(m0_given[i]) else float(m0_given[i])
            out.append(switching_times(
                SOPDT(float(arrs[0].ravel()[i]), float(arrs[1].ravel()[i]),
                      float(arrs[2].ravel()[i]), float(arrs[3].ravel()[i]),
                      float(arrs[4].ravel()[i])),
                float(r0[i]), float(r[i]), float(K[i]), float(k[i]), mi))
    return out


def _bisect_rest(w0, wf, b):
    lo = np.log(w0 / wf)
    hi = lo + 1.0
    for _ in range(64):                      # expand until every bracket holds the root
        need = _g_rest_vec(hi, w0, wf, b) <= 0.0
        if not need.any():
            break
        width = hi - lo
        lo = np.where(need, hi, lo)
        hi = np.where(need, hi + 2.0 * width, hi)
    for _ in range(60):                      # 60 halvings: below double precision
        mid = 0.5 * (lo + hi)
        neg = _g_rest_vec(mid, w0, wf, b) < 0.0
        lo, hi = np.where(neg, mid, lo), np.where(neg, hi, mid)
    return np.where(b == 0.0, np.log(w0 / wf), 0.5 * (lo + hi))
