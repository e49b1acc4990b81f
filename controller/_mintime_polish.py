"""The continuous polish of a grid plan: the bang-bang run pattern from the LP's dual (the
switching function), then the segment lengths solved on the exact terminal condition.

Private to :mod:`controller.mintime` (its module docstring, Method, step 3).
Pure: numpy and scipy only.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from ._lti import expm, powers
from ._mintime_grid import Grid, lower_bound, miss

__all__ = ["merge_runs", "polished_plan"]

#: Relative terminal residual below which the continuous polish is accepted.
_POLISH_TOL = 1e-9


def merge_runs(bounds, lengths, eps: float) -> list[list[float]]:
    """``[bound, length]`` runs: equal neighbours merged, runs of ``eps`` or less dropped."""
    runs: list[list[float]] = []
    for b, h in zip(bounds, lengths):
        if h <= eps:
            continue
        if runs and runs[-1][0] == b:
            runs[-1][1] += h
        else:
            runs.append([b, float(h)])
    return runs


def _patterns(grid: Grid, N: int, lo: int) -> list[list[list[float]]]:
    """Bang-bang runs ``[bound, length s]`` for a plan of about ``N`` steps (``lo < N``
    steps being too few): candidates for the polish, best first.

    The LP "minimise the largest scaled distance of ``z_lo`` from rest" (:func:`miss`)
    has a dual ``lam`` whose grid switching function ``Ms^T lam`` has the sign of
    Pontryagin's ``mu^T exp(A (T - t)) B`` (``mu = lam / scale``, ``T = lo dt``), so the
    run order is clean where the feasibility vertex has stray samples.  The first
    candidate evaluates that function between the samples (a segment shorter than a
    sample is kept), the second takes its sign per sample.  The lengths are a starting
    guess for the polish: the last run is stretched to ``N - 1/2`` steps in all."""
    toward = grid.K if grid.mf > grid.z0 @ grid.scale / grid.scale.sum() else grid.k
    if lo < 1:
        return [[[toward, max(N, 1) * grid.dt]]]
    Ms, ds = grid.scaled(lo)
    _, _, lam = miss(Ms, ds, grid.k, grid.K, grid.lp)
    if lam is None:
        return [[[toward, N * grid.dt]]]
    dt, T = grid.dt, lo * grid.dt
    out = []
    # Between the samples: sigma at the midpoints of 16 sub-steps per sample, from the end.
    count = 16 * lo
    h = T / count
    mu = lam / grid.scale
    rows = powers(expm(grid.model.A * h), mu, count, rows=True)
    sigma = (rows @ (expm(grid.model.A * (0.5 * h)) @ grid.model.B))[::-1]
    for signs, step in ((sigma, h), (lower_bound(Ms, ds, lam, grid.k, grid.K)[1], dt)):
        runs = merge_runs([grid.K if s < 0 else grid.k for s in signs],
                          [step] * len(signs), 0.0)
        runs[-1][1] += (N - lo - 0.5) * dt
        if runs not in out:
            out.append(runs)
    return out


def _terminal(model, z0, bounds, h):
    """Terminal state after holding ``bounds[i]`` for ``h[i]`` s, and its Jacobian
    ``d z / d h_i = Phi(h_(i+1)) ... (A z_i + B u_i)`` (``z_i`` at the end of segment i)."""
    z, rates, maps = z0, [], []
    for u, hi in zip(bounds, h):
        Phi, Gam = model.hold(hi)
        z = Phi @ z + Gam * u
        rates.append(model.A @ z + model.B * u)
        maps.append(Phi)
    J = np.empty((z.size, len(h)))
    P = np.eye(z.size)
    for i in range(len(h) - 1, -1, -1):
        J[:, i] = P @ rates[i]
        P = P @ maps[i]
    return z, J


def _polish(grid: Grid, runs, limit: float):
    """Continuous segment lengths for the run pattern ``runs``: ``[(bound, length)]``, or
    None when the terminal condition cannot be met with that pattern or the plan is longer
    than ``limit`` s (then it is not the minimum: a grid plan is faster)."""
    bounds = [b for b, _ in runs]
    h0 = np.array([h for _, h in runs])
    memo: dict = {}

    def both(h):
        key = h.tobytes()
        if key not in memo:
            z, J = _terminal(grid.model, grid.z0, bounds, h)
            memo.clear()
            memo[key] = ((z - grid.x_ss) / grid.scale, J / grid.scale[:, None])
        return memo[key]

    h = _newton(both, h0)
    if h is None:
        # A segment that must vanish or a poor start: the bounded trust-region solver.
        h = least_squares(lambda h: both(h)[0], h0, jac=lambda h: both(h)[1],
                          bounds=(0.0, np.inf), method="trf", xtol=1e-15, ftol=1e-15,
                          gtol=1e-15, max_nfev=200).x
    if not np.all(np.abs(both(h)[0]) <= _POLISH_TOL) or h.sum() > limit:
        return None
    # Segments the solver shrank to nothing are dropped and their neighbours merged.
    return merge_runs(bounds, h, 1e-12 * max(1.0, float(h.sum())))


def _newton(both, h: np.ndarray, iters: int = 12):
    """Gauss-Newton with step halving on ``both(h) = (F, J)`` while every length stays
    positive: a few iterations from the grid's start (quadratic convergence), or None."""
    F, J = both(h)
    for _ in range(iters):
        if np.all(np.abs(F) <= 0.1 * _POLISH_TOL):
            return h
        step = np.linalg.lstsq(J, -F, rcond=None)[0]
        f0, a = np.linalg.norm(F), 1.0
        while a > 1e-3:
            hn = h + a * step
            if np.all(hn > 0):
                Fn, Jn = both(hn)
                if np.linalg.norm(Fn) < f0:
                    break
            a *= 0.5
        else:
            return None
        h, F, J = hn, Fn, Jn
    return h if np.all(np.abs(F) <= _POLISH_TOL) else None


def polished_plan(grid: Grid, N: int, lo: int):
    """The polished plan from a grid bracket ``lo < N`` (``N`` steps feasible), or None."""
    for runs in _patterns(grid, N, lo):
        segs = _polish(grid, runs, (N + 0.5) * grid.dt)
        if segs:
            return segs
    return None
