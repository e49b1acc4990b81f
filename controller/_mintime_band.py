"""The band objective: the last exit of a plan's exact response from the band, and the
polish of the segment lengths that minimises the band entry.

Private to :mod:`controller.mintime` (its module docstring, Objective ``band`` and
Responses).  Pure: numpy and scipy only.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq, minimize, minimize_scalar

from ._lti import Response, expm, powers
from ._mintime_polish import merge_runs

__all__ = ["decay_time", "band_polish", "band_exit"]

#: Band polish: constraint points on the output from the band entry on.
_BAND_POINTS = 600


def decay_time(model) -> float:
    """Time after which a free response has decayed below 1e-4 of its start (s): the
    horizon beyond the last switch over which the band is checked."""
    t = 1.0 / float(np.min(np.abs(np.linalg.eigvals(model.A).real)))
    for _ in range(60):
        if np.linalg.norm(expm(model.A * t), 2) <= 1e-4:
            break
        t *= 1.5
    return t


def _band_rows(model, path: Response, S, levels, t0: float, h: float, count: int, R):
    """Output at ``t0 + j h`` and its Jacobian in the segment lengths and ``t0``.

    ``d y / d S_q = g(s - S_q) (u_(q-1) - u_q)`` for ``s > S_q`` (moving switch ``q`` later
    holds the earlier MV longer; ``g`` the impulse response ``C exp(A tau) B``), and a
    length moves every later switch; ``d y / d t0`` is the output's rate."""
    y, dy, s, R = path.uniform(t0, h, count, deriv=True, R=R)
    m = len(S) - 1
    dS = np.zeros((count, m))
    for q in range(1, m + 1):
        j = int(np.searchsorted(s, S[q], side="right"))
        if j < count:
            g = R[:count - j] @ (path.expA(s[j] - S[q]) @ model.B)
            dS[j:, q - 1] = g * (levels[q - 1] - levels[q])
    J = np.empty((count, m + 1))
    J[:, :m] = np.cumsum(dS[:, ::-1], axis=1)[:, ::-1]
    J[:, m] = dy
    return y, J


def band_polish(model, x0, hist, segs, mf, r, tol, t_e0, t_end, margin):
    """Bang-bang lengths then ``mf`` held, minimising the band entry ``t_e``
    (:mod:`controller.mintime`'s docstring, Objective ``band``), from ``segs`` (``[bound,
    length]``) entering at ``t_e0``: ``(runs, t_e)`` or None.  The band, ``margin``
    narrower, is imposed at points from ``t_e`` to ``t_end``: densely up to twice the
    start's last switch (its dead time included), the slow tail more sparsely."""
    bounds = [b for b, _ in segs]
    levels = np.array(bounds + [mf])
    m = len(bounds)
    t_f0 = sum(h for _, h in segs) + model.dead
    dense = 2.0 * max(t_f0 - t_e0, 0.0) + 0.1 * t_f0
    blocks = [(0.0, dense / (_BAND_POINTS - 1), _BAND_POINTS)]
    if t_end > t_e0 + dense:
        blocks.append((dense, (t_end - t_e0 - dense) / (_BAND_POINTS // 2),
                       _BAND_POINTS // 2 + 1))
    blocks = [(o, step, n, powers(expm(model.A * step), model.C, n, rows=True))
              for o, step, n in blocks]
    tol_in = tol - margin
    memo: dict = {}

    def evaluate(x):
        key = x.tobytes()
        if key not in memo:
            h, t_e = np.maximum(x[:-1], 0.0), x[-1]
            S = np.concatenate(([0.0], np.cumsum(h)))
            path = Response(model, x0,
                            hist + [(float(v), float(u)) for v, u in zip(S, levels)])
            rows = [_band_rows(model, path, S, levels, t_e + o, step, n, R)
                    for o, step, n, R in blocks]
            memo.clear()
            memo[key] = (np.concatenate([y for y, _ in rows]) - r,
                         np.vstack([J for _, J in rows]))
        return memo[key]

    grad = np.zeros(m + 1)
    grad[-1] = 1.0
    # One smooth row a point, (tol_in^2 - e^2) / tol >= 0, rather than two linear ones:
    # half the rows for SLSQP's dense subproblem, which dominates its cost.
    cons = {"type": "ineq",
            "fun": lambda x: (tol_in ** 2 - evaluate(x)[0] ** 2) / tol,
            "jac": lambda x: (-2.0 / tol) * evaluate(x)[0][:, None] * evaluate(x)[1]}
    sol = minimize(lambda x: x[-1], np.array([h for _, h in segs] + [t_e0]),
                   jac=lambda x: grad, method="SLSQP", bounds=[(0.0, None)] * (m + 1),
                   constraints=[cons], options={"maxiter": 100, "ftol": 1e-10})
    if not np.all(np.isfinite(sol.x)):
        return None
    h = np.maximum(sol.x[:-1], 0.0)
    return merge_runs(bounds, h, 1e-12 * max(1.0, float(h.sum()))), float(sol.x[-1])


def band_exit(model, x0, pieces, switches, r, tol, t_end) -> float:
    """Last exit of the exact output from ``r +- tol`` up to ``t_end`` (s from now):
    sampled finely, local extrema near the band's edge refined (an exit between two
    samples inside the band), the crossing refined by root finding."""
    path = Response(model, x0, pieces + [(float(s), float(u)) for s, u in switches])
    n = 4001
    h = t_end / (n - 1)
    y = path.uniform(0.0, h, n) if t_end > 0 else np.array([path.y(0.0)])
    dev = np.abs(y - r) - tol
    out = np.flatnonzero(dev > 0)
    last = float(out[-1]) * h if out.size else None
    # A local extremum of |y - r| just inside the band at the samples may cross it between.
    peaks = np.flatnonzero((dev[1:-1] >= dev[:-2]) & (dev[1:-1] >= dev[2:])
                           & (dev[1:-1] > -0.05 * tol)) + 1
    f = lambda t: abs(path.y(t) - r) - tol                       # noqa: E731
    for i in peaks[::-1]:
        if last is not None and i * h <= last:
            break
        if dev[i] > 0:
            continue
        opt = minimize_scalar(lambda t: -f(t), bounds=((i - 1) * h, (i + 1) * h),
                              method="bounded", options={"xatol": 1e-9 * h})
        if -opt.fun > 0:
            last = float(opt.x)
            break
    if last is None:
        return 0.0
    if last >= t_end - 0.5 * h:
        return float(t_end)
    hi = (math.floor(last / h) + 1) * h
    while f(hi) > 0:                           # the sample after the exit is in the band
        hi += h
        if hi > t_end:
            return float(t_end)
    return float(brentq(f, last, hi, xtol=1e-12 * max(1.0, t_end), rtol=1e-15))
