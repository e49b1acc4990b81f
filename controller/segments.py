"""N-segment minimum-time plans on a planning model beyond the SOPDT (issue 14).

The closed form (:mod:`controller.switching`, :mod:`controller.plan`) plans two bang
segments on the SOPDT model.  A process the SOPDT does not describe well (a lag chain of
higher order, an underdamped one) needs as many switches as its model has states
(Feldbaum), and its plan is numerical: :func:`controller.mintime.minimum_time` on the
planning model's linear form (:func:`controller.classes.linear`).  This module turns that
plan into the :class:`~controller.switching.SwitchingResult` the mode logic runs, with the
whole sequence in ``segments``:

``segments``
    ``[(t, mv), ...]``: MV ``mv`` (MV units) from ``t`` s after the change, the first at
    0, the last the final MV ``mf`` held for good.  ``t2`` is the second entry's time (the
    end of the first bang), ``t4`` the last one's (the start of the hold), ``t5`` the
    output at rest at ``r`` (``t4`` plus the dead time); ``first_bound`` and
    ``second_bound`` are the first two MVs, as the two-segment plan has them.

The LP grid is the model's time scale over :data:`GRID_STEPS`; the rest objective's
switch times are solved continuously, so the grid sets only the switch order it finds.

Pure: numpy and the planner; time is s relative to the change.
"""
from __future__ import annotations

import math

import numpy as np

from .classes import time_scale
from .mintime import LinearModel, _advance, minimum_time
from .switching import INFEASIBLE, INVALID, OK, SwitchingResult

__all__ = ["GRID_STEPS", "plan_segments", "rest_start", "state_after", "mean_mv",
           "mv_at"]

#: LP grid: the planning model's time scale (sum of its lags and dead time) over this.
GRID_STEPS = 200


def rest_start(lin: LinearModel, m_ref: float) -> tuple[np.ndarray, float]:
    """``(x0, u_hist)`` of the model at rest under MV ``m_ref``."""
    return lin.rest_per_mv * m_ref, float(m_ref)


def state_after(lin: LinearModel, m_ref: float, schedule, tau: float):
    """``(x0, u_hist)`` at ``tau`` s after a change made from rest under ``m_ref``, the MV
    having followed ``schedule`` (``[(t, mv), ...]``, s from the change, increasing, the
    first at 0): the delayed state now and the MV of the last dead time, as
    :func:`controller.mintime.minimum_time` takes them."""
    pieces = [(-math.inf, float(m_ref))] + [(float(t), float(u)) for t, u in schedule
                                           if t < tau]
    x = lin.rest_per_mv * m_ref
    s = tau - lin.dead                            # the input time the PV shows now
    if s > 0:
        x = _advance(lin, x, [(0.0 if p[0] == -math.inf else p[0], p[1])
                              for p in pieces], 0.0, s)
    hist = [(max(t - tau, -lin.dead), u) for i, (t, u) in enumerate(pieces)
            if i + 1 == len(pieces) or pieces[i + 1][0] > s]
    return x, hist


def plan_segments(lin: LinearModel, x0, u_hist, r: float, K: float, k: float,
                  m0: float | None = None, objective: str = "rest",
                  band: float = 0.02) -> SwitchingResult:
    """The minimum-time plan to rest at ``r`` from ``(x0, u_hist)`` (module docstring).

    Parameters
    ----------
    lin : LinearModel
        The planning model, linear about the rest point (its ``offset``).
    x0, u_hist
        Delayed state now and the MV of the last dead time (:func:`rest_start`,
        :func:`state_after`).
    r : float
        New set point, PV units.
    K, k : float
        Upper and lower MV limits, MV units.
    m0 : float, optional
        The rest MV the change starts from, reported in the result.
    objective : {"rest", "band"}
        :func:`controller.mintime.minimum_time`'s: at rest at ``r`` at ``t5`` soonest, or
        into ``r +- band |r - y0|`` soonest and staying there with ``mf`` held (then the
        PV at ``t5`` is inside the band, converging to ``r``).
    band : float
        The band objective's half-width, fraction of the change.

    Returns
    -------
    SwitchingResult
        ``ok`` with ``segments``; ``infeasible``/``invalid`` with the planner's reason.
    """
    dt = time_scale(lin) / GRID_STEPS
    res = minimum_time(lin, x0, u_hist, r, K, k, dt, objective=objective, band=band)
    if res.status != "ok":
        status = INFEASIBLE if res.status == "infeasible" else INVALID
        return SwitchingResult(status, m0=m0, mf=res.mf, reason=res.reason)
    segs = [(float(t), float(u)) for t, u in res.switches]
    if len(segs) == 1:                            # already at rest at mf: hold it
        segs = [(0.0, segs[0][1])]
    t2 = segs[1][0] if len(segs) > 1 else 0.0
    t4 = segs[-1][0]
    second = segs[1][1] if len(segs) > 2 else segs[-1][1]
    return SwitchingResult(OK, t2, t4, res.t_rest, segs[0][1], second, m0, res.mf,
                           segments=segs)


def mv_at(schedule, t: float, eps: float = 0.0) -> float:
    """The scheduled MV at ``t`` (same time base as ``schedule``): the last entry whose
    time is at or before ``t + eps``."""
    u = schedule[0][1]
    for ts, v in schedule:
        if ts <= t + eps:
            u = v
        else:
            break
    return u


def mean_mv(schedule, t: float, h: float) -> float:
    """Time-average of the scheduled MV over ``[t, t + h]``."""
    total, n = 0.0, len(schedule)
    for i, (ts, u) in enumerate(schedule):
        end = schedule[i + 1][0] if i + 1 < n else math.inf
        a, b = max(ts if i else -math.inf, t), min(end, t + h)
        if b > a:
            total += (b - a) * u
    return total / h
