"""Minimum-time plans from any model state (re-planning mid-transient).

When a set point changes during a transient, the process is not at rest: the model's two
lags hold energy and the inputs applied in the last dead time are still on their way to
the output.  Planning on the *undelayed* cascade states (:class:`controller.models.
ModelState`, which already include every input applied so far, the ones inside the dead
time too) makes the dead time irrelevant to the plan: the output follows the undelayed
output exactly one dead time later, so bringing the undelayed states to rest at ``mf`` by
``t4`` puts the PV at rest at ``r`` at ``t5 = t4 + dT``.

For this overdamped second-order model with a bounded input, the time-optimal control to
an interior rest point is bang-bang with at most one switch (Feldbaum's n - 1 theorem for
real poles), then a hold at ``mf``.  Writing both mode equations for a first bound ``u1``
held ``t2`` then ``u2`` held ``t4 - t2`` and eliminating ``t4 - t2`` gives method.md's
Eq 2 with separate start values for the two modes; :func:`controller.switching.
g_function` evaluates it in cascade coordinates so that b -> 1 stays exact.  Both first
bounds are tried, every root found, and the admissible plan that ends first is returned.
A plan always exists for a valid model and an mf strictly inside the limits (a stable
linear system can reach any interior rest point); otherwise the reason is given.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from .models import SOPDT, ModelState
from .switching import INFEASIBLE, INVALID, OK, SwitchingResult, g_function

__all__ = ["plan_from_state"]

# tau grid (units of T) on which roots of G are bracketed before brentq refines them.
_GRID = np.concatenate(([0.0], np.geomspace(1e-7, 60.0, 600)))


def plan_from_state(model: SOPDT, state: ModelState, mf: float, K: float,
                    k: float) -> SwitchingResult:
    """Time-optimal plan that brings the model from ``state`` to rest at MV ``mf``.

    Parameters
    ----------
    model : SOPDT
        Process model (b > 1 is swapped, see :meth:`SOPDT.normalized`).
    state : ModelState
        Undelayed cascade states now, MV units.
    mf : float
        MV at the new rest point (``m_ref + (r - c_ref)/Kp``), MV units.
    K, k : float
        Upper and lower MV limits, MV units (``K > k``).

    Returns
    -------
    SwitchingResult
        ``ok`` with ``t2``, ``t4``, ``t5`` in s from now (all but ``t5`` zero when the
        state is already at rest at ``mf``); ``infeasible`` when ``mf`` is not strictly
        inside the limits or no one-switch plan reaches it; ``invalid`` for bad
        arguments.  ``m0`` is not set: there is no rest point to start from.
    """
    bad = _problem(model, state, mf, K, k)
    if bad:
        return SwitchingResult(INVALID, reason=bad)
    if not k < mf < K:
        return SwitchingResult(INFEASIBLE, mf=mf, reason=f"steady-state MV mf={mf:.6g} is not "
                    f"strictly inside the MV limits ({k:g}, {K:g})")
    model = model.normalized()
    tol = 1e-12 * (K - k)
    if abs(state.x1 - mf) <= tol and abs(state.x2 - mf) <= tol:
        return SwitchingResult(OK, 0.0, 0.0, model.dead_time, mf, mf, mf=mf)
    # The admissible plan that ends first; on a tie the first found (K first).
    best = min(((tau4, tau2, u1, u2) for u1, u2 in ((K, k), (k, K))
                for tau2, tau4 in _candidates(model.b, state, mf, u1, u2)),
               key=lambda plan: plan[0], default=None)
    if best is None:
        return SwitchingResult(INFEASIBLE, mf=mf, reason="no one-switch bang-bang plan reaches the "
                    "target from this state (is the state outside the MV limits?)")
    tau4, tau2, u1, u2 = best
    t2, t4 = tau2 * model.T, tau4 * model.T
    return SwitchingResult(OK, t2, t4, t4 + model.dead_time, u1, u2, mf=mf)


def _problem(model: SOPDT, state: ModelState, mf: float, K: float, k: float) -> str | None:
    """Why the arguments of :func:`plan_from_state` cannot be planned with, or None."""
    bad = model.problem()
    if bad is None and not all(math.isfinite(v) for v in (state.x1, state.x2, mf, K, k)):
        bad = "state, mf and limits must be finite"
    if bad is None and not K > k:
        bad = f"need K > k (got K={K}, k={k})"
    return bad


def _candidates(b: float, state: ModelState, mf: float, u1: float, u2: float):
    """Admissible (tau2, tau4) with first bound u1: roots of G with t4 >= t2 >= 0."""
    span = u2 - u1
    wq = (state.x1 - u1) / span
    delta = (state.x2 - state.x1) / span
    wp = wq + (1.0 - b) * delta            # normalised slow mode z1 = (1-b) x2 + b x1
    wf = (mf - u1) / span
    lwf = math.log1p(-wf)
    if b == 0.0:
        # First order: one segment at u1 until the mode reaches wf (needs wp >= wf).
        if wp >= wf > 0.0 and wp > 0.0:
            tau = math.log(wp / wf)
            yield tau, tau
        return
    with np.errstate(all="ignore"):
        g = g_function(_GRID, wq, delta, wf, b, xp=np)
    ok = np.isfinite(g)
    roots = []
    if ok[0] and abs(g[0]) < 1e-12:
        roots.append(0.0)
    sign_change = ok[:-1] & ok[1:] & (np.sign(g[:-1]) * np.sign(g[1:]) < 0)
    args = (wq, delta, wf, b)
    for i in np.flatnonzero(sign_change):
        lo, hi = _GRID[i], _GRID[i + 1]
        glo, ghi = g_function(lo, *args), g_function(hi, *args)
        if glo * ghi > 0.0:
            # numpy and math round differently: the root sits on a grid point.
            roots.append(lo if abs(glo) < abs(ghi) else hi)
        else:
            roots.append(brentq(g_function, lo, hi, args=args, xtol=1e-14, rtol=1e-14))
    for tau2 in roots:
        arg = 1.0 - wp * math.exp(-tau2)
        if arg <= 0.0:
            continue
        hold = math.log(arg) - lwf            # (t4 - t2)/T from the slow mode's equation
        if hold >= -1e-12:
            yield tau2, tau2 + max(hold, 0.0)
