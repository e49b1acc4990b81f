"""The plan to rest on a time grid: the grid's terminal condition, its LPs (feasibility,
the nearest miss and its dual's lower bound), the smallest feasible horizon, and the
certificate of a grid's minimum horizon from a polished plan.

Private to :mod:`controller.mintime` (its module docstring, Method, steps 2 and 4).
Pure: numpy and scipy only.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.sparse import diags, vstack

from ._lti import powers

__all__ = ["Grid", "miss", "lower_bound", "smallest", "certified_steps"]

#: Largest scaled distance from rest (in state rest units per MV span) taken as reached:
#: HiGHS's own primal feasibility tolerance.
_FEAS_TOL = 1e-7


class Grid:
    """The discretised problem on period ``dt``: ``z_N = Phi^N z0 + sum_j Phi^(N-1-j)
    Gamma u_j``, each terminal row in units of its state's rest value per MV span.

    ``model`` is a :class:`controller.mintime.LinearModel`; ``lp`` the LP solver every
    LP on this grid calls (:func:`scipy.optimize.linprog`'s signature): the planner
    passes its own module's ``linprog``, so that one name counts or replaces every LP
    of a plan (``bench.mintime_bench`` counts them there)."""

    def __init__(self, model, z0, mf, K, k, dt, lp):
        self.model, self.z0, self.K, self.k, self.dt = model, z0, K, k, dt
        self.lp = lp
        self.mf, self.x_ss = mf, model.rest_per_mv * mf
        self.Phi, self.Gam = model.hold(dt)
        self._cols = self.Gam[None, :]   # Phi^i Gamma, grown by doubling on demand
        self._free = z0[None, :]         # Phi^i z0
        # A state that rests at zero whatever the MV (an underdamped model's rate state)
        # in the largest state's units, which is its size in a transient.
        rest = np.abs(model.rest_per_mv)
        self.scale = np.where(rest > 1e-9 * rest.max(), rest, rest.max()) * (K - k)

    def _grow(self, N: int) -> None:
        if len(self._free) <= N:
            L = max(N + 1, 2 * len(self._free))
            self._cols = powers(self.Phi, self.Gam, L)
            self._free = powers(self.Phi, self.z0, L)

    def scaled(self, N: int) -> tuple[np.ndarray, np.ndarray]:
        """``(Ms, ds)``: the MV sequence ``u`` of ``N`` steps brings ``z`` to rest when
        ``Ms u = ds`` (rows scaled by :attr:`scale`)."""
        self._grow(N)
        M = self._cols[:N][::-1].T
        e = self._free[N] - self.x_ss
        return M / self.scale[:, None], -e / self.scale

    def solve(self, N: int, rate: float | None = None, u_prev: float | None = None):
        """A feasible MV sequence of ``N`` steps to rest, or None (with ``rate``:
        ``|u_j - u_(j-1)| <= rate dt`` from ``u_prev`` to ``mf`` after the last step)."""
        Ms, ds = self.scaled(N)
        if N == 0:
            if not np.all(np.abs(ds) <= 1e-12):
                return None
            if rate is not None and abs(self.mf - u_prev) > rate * self.dt * (1 + 1e-12):
                return None
            return np.zeros(0)
        kw = {}
        if rate is not None:
            kw = _rate_rows(N, rate * self.dt, u_prev, self.mf)
        res = self.lp(np.zeros(N), A_eq=Ms, b_eq=ds, bounds=(self.k, self.K),
                      method="highs", **kw)
        return res.x if res.status == 0 else None


def _rate_rows(N: int, step: float, u_prev: float, mf: float) -> dict:
    """``A_ub``, ``b_ub`` for ``|u_j - u_(j-1)| <= step``, ``u_(-1) = u_prev``, and
    ``|mf - u_(N-1)| <= step`` (sparse: two entries a row)."""
    Dm = diags([np.ones(N), -np.ones(N)], [0, -1], shape=(N + 1, N), format="csr")
    b = np.full(N + 1, step)
    b_lo = np.full(N + 1, step)
    b[0] += u_prev                  #  u_0 - u_prev <= step
    b_lo[0] -= u_prev               # -u_0 + u_prev <= step
    b[N] -= mf                      # -u_(N-1) <= step - mf  (row N is -u_(N-1))
    b_lo[N] += mf
    return {"A_ub": vstack([Dm, -Dm], format="csr"), "b_ub": np.concatenate((b, b_lo))}


def miss(Ms: np.ndarray, ds: np.ndarray, k: float, K: float, lp):
    """``(s, u, lam)``: the least largest scaled distance ``s = min ||Ms u - ds||_inf`` over
    ``k <= u <= K``, its ``u``, and the dual ``lam`` (``||lam||_1 = 1``) with
    ``lam . (Ms u' - ds) <= ||Ms u' - ds||_inf`` for every ``u'``, so that
    ``min_u' lam . (Ms u' - ds)`` over any set of MV sequences bounds their distance from
    below.  None for ``lam`` when the LP fails.  ``lp``: the grid's LP solver
    (:class:`Grid`)."""
    n, m = Ms.shape
    if m == 0:
        return float(np.max(np.abs(ds))), np.zeros(0), None
    A_ub = np.block([[Ms, -np.ones((n, 1))], [-Ms, -np.ones((n, 1))]])
    c = np.zeros(m + 1)
    c[-1] = 1.0
    res = lp(c, A_ub=A_ub, b_ub=np.concatenate((ds, -ds)),
                  bounds=[(k, K)] * m + [(0, None)], method="highs")
    if res.status != 0:
        return math.inf, None, None
    y = res.ineqlin.marginals                # <= 0: d objective / d b_ub
    return float(res.x[-1]), res.x[:m], y[n:] - y[:n]


def lower_bound(Ms: np.ndarray, ds: np.ndarray, lam: np.ndarray, k: float, K: float):
    """``(g, a)``: ``g = min over k <= u <= K of lam . (Ms u - ds)``, a lower bound on the
    scaled distance from rest of every MV sequence, and ``a = Ms^T lam`` (the grid
    switching function: ``u = K`` minimises where ``a < 0``)."""
    a = Ms.T @ lam
    return float(np.sum(np.minimum(k * a, K * a)) - lam @ ds), a


def smallest(grid: Grid, max_steps: int, guess: int | None = None, **rate):
    """``(N, u, N - 1)``: the smallest feasible horizon on ``grid`` and its MV sequence, or
    ``(None, None, None)``; galloping from ``guess`` (from 1 without one), then bisection.
    A bracket of more than one step would save an LP or two but cost the polish more (its
    start is the nearest miss)."""
    u = grid.solve(0, **rate)
    if u is not None:
        return 0, u, -1
    g = 1 if guess is None else min(max(int(guess), 1), max_steps)
    u = grid.solve(g, **rate)
    if u is None:
        lo, hi, d = g, None, max(1, g // 8)
        while hi is None:
            if lo >= max_steps:
                return None, None, None
            nxt = min(lo + d, max_steps)
            v = grid.solve(nxt, **rate)
            if v is None:
                lo, d = nxt, 2 * d
            else:
                hi, u = nxt, v
    else:
        hi, lo, d = g, None, max(1, g // 8)
        while lo is None:
            nxt = max(hi - d, 0)
            v = grid.solve(nxt, **rate) if nxt > 0 else None
            if v is None:
                lo = nxt
            else:
                hi, u, d = nxt, v, 2 * d
    while hi - lo > 1:
        mid = (lo + hi) // 2
        v = grid.solve(mid, **rate)
        if v is None:
            lo = mid
        else:
            hi, u = mid, v
    return hi, u, lo


def _reached(fine: Grid, N: int, segs) -> bool | None:
    """Whether ``N`` steps of ``fine`` reach rest (None: undecided), from the polished plan
    ``segs`` (:mod:`controller.mintime`'s docstring, Method, step 4).

    The samples away from the plan's switches (its times squeezed into ``N dt`` when that
    is shorter) are fixed at the plan's bound there; a small :func:`miss` over the others
    either reaches rest (feasible: those bounds and the LP's samples are a grid plan) or
    gives ``lam``, which proves ``N`` infeasible when no sample's bound beats it."""
    if N == 0:
        return bool(np.all(np.abs(fine.scaled(0)[1]) <= 1e-12))
    Ms, ds = fine.scaled(N)
    bounds = np.array([b for b, _ in segs] + [fine.mf])
    edges = np.cumsum([h for _, h in segs])
    squeeze = min(1.0, N * fine.dt / edges[-1])
    mid = (np.arange(N) + 0.5) * fine.dt / squeeze
    u = bounds[np.searchsorted(edges, mid, side="right")]
    free = np.zeros(N, dtype=bool)
    at = np.clip((edges * squeeze / fine.dt).astype(int), 0, N - 1)
    for d in (-1, 0, 1):
        free[np.clip(at + d, 0, N - 1)] = True
    for _ in range(6):
        fixed = ~free
        s, uF, lam = miss(Ms[:, free], ds - Ms[:, fixed] @ u[fixed], fine.k, fine.K,
                          fine.lp)
        if uF is None:
            return None
        if s <= _FEAS_TOL:
            return True
        g, a = lower_bound(Ms, ds, lam, fine.k, fine.K)
        if g > _FEAS_TOL:
            return False
        best = np.where(a < 0, fine.K, fine.k)
        wrong = fixed & (best != u) & (a != 0)
        if not wrong.any() or free.sum() + wrong.sum() > 8 * (len(segs) + 4):
            return None
        free |= wrong
    return None


def certified_steps(fine: Grid, segs, max_steps: int) -> int | None:
    """The minimum horizon of ``fine`` from the polished plan ``segs`` (``N >= T / dt``,
    ``T`` its length), or None when the certificates do not settle it."""
    T = sum(h for _, h in segs)
    N = max(1, math.ceil(T / fine.dt - 1e-9))
    ok = _reached(fine, N, segs)
    if ok is None:
        return None
    if ok:
        # Within the LP's tolerance a grid plan may reach rest a step below T / dt; one
        # more than half a step faster than the polished plan proves it not minimal (the
        # polish's own acceptance, as on the grid it starts from).
        while True:
            below = _reached(fine, N - 1, segs)
            if not below:
                return None if below is None else N
            N -= 1
            if N < T / fine.dt - 0.5:
                return None
    for N in range(N + 1, min(N + 3 * len(segs) + 4, max_steps) + 1):
        ok = _reached(fine, N, segs)
        if ok is None:
            return None
        if ok:
            return N
    return None
