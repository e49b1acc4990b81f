"""Numerical minimum-time plans for linear models with a bounded MV (issue 14, step 1).

The model is a continuous single-input single-output state space with an input dead time
(:class:`LinearModel`)::

    x'(t) = A x(t) + B u(t - theta),   y(t) = C x(t) + D u(t - theta) + offset

``u`` the MV (MV units), ``y`` the PV (PV units), ``theta`` the dead time (s).

Planning on the undelayed states
--------------------------------
As :mod:`controller.plan` explains for the SOPDT model, the plan is made on the
*undelayed* state ``z(s) = x(s + theta)``, which already includes every input applied so
far, the ones still inside the dead time too.  :func:`undelayed_state` computes it from the
delayed state ``x0`` (the state the PV shows now) and the MV history of the last dead
time.  Bringing ``z`` to rest at the steady state for ``r`` at ``t_f`` puts the PV at rest
at ``r`` at ``t_f + theta``.

Method
------
1. Exact zero-order-hold discretisation at the period ``dt``:
   ``[[Phi, Gamma], [0, 1]] = expm([[A, B], [0, 0]] dt)``.
2. For a horizon of ``N`` steps, "``z_N`` is the rest state for ``mf`` with
   ``k <= u_j <= K``" (objective ``rest``) is a linear feasibility problem, solved by
   :func:`scipy.optimize.linprog` (HiGHS).  Feasibility is monotone in ``N`` (a plan for
   ``N`` steps followed by one step at ``mf`` is a plan for ``N + 1``), so the smallest
   feasible ``N`` is found by doubling, then bisection.  Objective ``band``: the output
   inside ``r +- band |r - y0|`` at every step from ``N`` on, and at rest at ``r`` (``mf``
   held) by ``N + N_rest`` (``N_rest`` the rest objective's horizon, so the search is
   bracketed by the plan to rest); bisection on ``N``, then one more LP at that ``N``
   keeps the MV after entry as near ``mf`` as it can (least sum of ``|u - mf|``).
3. The LP's solution is bang-bang up to a few samples at the switches (a vertex has at
   most ``n`` samples off the bounds).  Its runs give the switch count and order; for the
   rest objective the segment lengths are then solved continuously
   (:func:`scipy.optimize.least_squares`, bounds ``>= 0``) on the exact terminal
   condition, so the times are not tied to the grid.  For real poles this is Feldbaum's
   plan with ``n - 1`` switches between the bounds and one to ``mf``.  The band objective
   keeps the grid plan (its continuous polish is left for issue 14).

All times are in s from now (the moment the plan starts).  Pure: numpy and scipy only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm
from scipy.optimize import least_squares, linprog

from .models import SOPDT

__all__ = ["LinearModel", "MinTimeResult", "minimum_time", "undelayed_state", "output_at"]

OBJECTIVES = ("rest", "band")
#: Relative terminal residual below which the continuous polish is accepted.
_POLISH_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class LinearModel:
    """Single-input single-output linear model with an input dead time (module docstring).

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix, 1/s; must be Hurwitz (every eigenvalue in the open left half plane).
    B, C : ndarray, shape (n,)
        Input vector (state units per MV unit per s) and output vector (PV units per state
        unit).
    D : float
        Direct feedthrough, PV units per MV unit.
    dead : float
        Input dead time ``theta`` >= 0, s.
    offset : float
        Constant added to the PV, PV units (so ``y = C x + D u + offset``).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float = 0.0
    dead: float = 0.0
    offset: float = 0.0

    @classmethod
    def from_sopdt(cls, model: SOPDT, c0: float = 0.0, m0: float = 0.0) -> LinearModel:
        """The SOPDT model in its cascade form (:mod:`controller.models`) about the rest
        point PV ``c0`` at MV ``m0``: states ``x1``, ``x2`` in MV units, ``y = c0 + Kp
        ((1 - a) x2 + a x1 - m0)``.  With ``b = 0`` the fast lag vanishes and ``a`` becomes
        direct feedthrough.  The defaults are the paper's deviation variables."""
        model = model.normalized()
        Kp, T, b, a = model.Kp, model.T, model.b, model.a
        if b == 0.0:
            A, B, C, D = [[-1.0 / T]], [1.0 / T], [Kp * (1.0 - a)], Kp * a
        else:
            A = [[-1.0 / (b * T), 0.0], [1.0 / T, -1.0 / T]]
            B, C, D = [1.0 / (b * T), 0.0], [Kp * a, Kp * (1.0 - a)], 0.0
        return cls.build(A, B, C, D, dead=model.dead_time, offset=c0 - Kp * m0)

    @classmethod
    def lag_chain(cls, taus, Kp: float = 1.0, dead: float = 0.0) -> LinearModel:
        """``Kp exp(-dead s) / prod(tau_i s + 1)`` as a bidiagonal cascade (taus in s, > 0):
        state ``i`` is the output of lag ``i``, MV units."""
        # The simulator's own cascade (plant_sim.linear): one definition of the lags.
        from plant_sim.linear import lag_chain_matrices
        return cls.build(*lag_chain_matrices(taus, Kp), dead=dead)

    @classmethod
    def build(cls, A, B, C, D=0.0, *, dead=0.0, offset=0.0) -> LinearModel:
        """From array-likes: ``A`` (n, n), ``B`` and ``C`` (n,), scalars otherwise."""
        A = np.atleast_2d(np.asarray(A, dtype=float))
        return cls(A, np.asarray(B, dtype=float).ravel(), np.asarray(C, dtype=float).ravel(),
                   float(D), float(dead), float(offset))

    @property
    def order(self) -> int:
        return self.A.shape[0]

    def problem(self) -> str | None:
        """Why the model cannot be planned with, or None."""
        n = self.A.shape[0]
        if self.A.shape != (n, n) or n == 0 or self.B.shape != (n,) or self.C.shape != (n,):
            return "need A (n, n), B (n,), C (n,) with n >= 1"
        vals = np.concatenate((self.A.ravel(), self.B, self.C, [self.D, self.dead, self.offset]))
        if not np.all(np.isfinite(vals)):
            return "A, B, C, D, dead and offset must be finite"
        if self.dead < 0:
            return f"dead time must be >= 0 (got {self.dead})"
        if not np.all(np.linalg.eigvals(self.A).real < 0):
            return "A must be stable (every eigenvalue with a negative real part)"
        if self.gain == 0:
            return "the steady-state gain D - C A^-1 B is zero"
        return None

    @property
    def rest_per_mv(self) -> np.ndarray:
        """Rest state per unit MV, ``-A^-1 B``."""
        return -np.linalg.solve(self.A, self.B)

    @property
    def gain(self) -> float:
        """Steady-state gain ``D - C A^-1 B``, PV units per MV unit."""
        return float(self.C @ self.rest_per_mv) + self.D

    def hold(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Gamma)``: holding ``u`` for ``h`` s maps ``x`` to ``Phi x + Gamma u``."""
        n = self.order
        M = np.zeros((n + 1, n + 1))
        M[:n, :n], M[:n, n] = self.A * h, self.B * h
        E = expm(M)
        return E[:n, :n], E[:n, n]


@dataclass
class MinTimeResult:
    """Outcome of :func:`minimum_time`.

    ``status`` is ``"ok"``, ``"infeasible"`` (``mf`` not strictly inside the limits, or no
    plan within ``max_steps``) or ``"invalid"`` (bad arguments); ``reason`` says why.
    ``switches`` is a list of ``(t, mv)``: the MV ``mv`` (MV units) applied from ``t`` s
    after now, the last entry being ``mf`` held for good.  ``t_rest`` (s from now) is when
    the output is at rest at ``r``: last switch plus the dead time (for the band objective,
    the rest its plan ends in, later than its band entry).  ``t_band`` (s from now) is the
    last exit of the output from ``r +- band |r - y0|``, from the exact response of the
    returned sequence.  ``steps`` is the minimum LP horizon, ``polished`` whether the
    times were solved continuously.
    """

    status: str
    switches: list[tuple[float, float]] = field(default_factory=list)
    mf: float | None = None
    t_rest: float | None = None
    t_band: float | None = None
    reason: str = ""
    steps: int | None = None
    polished: bool = False


# ------------------------------------------------------------------- the input history

def _history(model: LinearModel, u_hist) -> list[tuple[float, float]] | str:
    """``u_hist`` as pieces ``(s, u)`` on input time ``s`` in [-dead, 0), or why not.

    A number means that MV held over the whole dead time; a sequence of ``(t, mv)`` pairs
    (``t <= 0`` increasing, the first at or before ``-dead``) is a piecewise-constant MV."""
    if isinstance(u_hist, (int, float)) and not isinstance(u_hist, bool):
        u_hist = [(-model.dead, float(u_hist))]
    try:
        pieces = [(float(t), float(u)) for t, u in u_hist]
    except (TypeError, ValueError):
        return "u_hist must be a number or a sequence of (t, mv) pairs"
    bad = _history_problem(model, pieces)
    if bad:
        return bad
    kept = [(max(t, -model.dead), u) for i, (t, u) in enumerate(pieces)
            if i + 1 == len(pieces) or pieces[i + 1][0] > -model.dead]
    return kept


def _history_problem(model: LinearModel, pieces) -> str | None:
    ts = [t for t, _ in pieces]
    if not pieces or not all(math.isfinite(t) and math.isfinite(u) for t, u in pieces):
        return "u_hist must be non-empty and finite"
    if ts != sorted(ts) or ts[-1] > 0 or ts[0] > -model.dead + 1e-12 * max(1.0, model.dead):
        return "u_hist times must increase, end at or before 0 and start at or before -dead"
    return None


def _advance(model: LinearModel, x: np.ndarray, pieces, s0: float, s1: float,
             cache: dict | None = None) -> np.ndarray:
    """State at input time ``s1`` from ``x`` at ``s0`` under piecewise-constant ``pieces``
    (``(start, u)``, increasing; each held until the next).  ``cache`` keeps the holds
    by length (uniform sampling repeats them)."""
    cache = {} if cache is None else cache
    for i, (start, u) in enumerate(pieces):
        end = pieces[i + 1][0] if i + 1 < len(pieces) else math.inf
        a, b = max(start, s0), min(end, s1)
        if b > a:
            key = round(b - a, 12)
            if key not in cache:
                cache[key] = model.hold(b - a)
            Phi, Gam = cache[key]
            x = Phi @ x + Gam * u
    return x


def undelayed_state(model: LinearModel, x0, u_hist) -> np.ndarray:
    """Undelayed state ``z(0) = x(theta)``: the delayed state ``x0`` (what the PV shows
    now) carried through the MV history ``u_hist`` of the last dead time (see
    :func:`minimum_time`)."""
    pieces = _history(model, u_hist)
    if isinstance(pieces, str):
        raise ValueError(pieces)
    return _advance(model, np.asarray(x0, dtype=float), pieces, -model.dead, 0.0)


def output_at(model: LinearModel, x0, u_hist, switches, t) -> np.ndarray:
    """Exact PV at times ``t`` (s from now, >= 0) from the delayed state ``x0``, the MV
    history ``u_hist`` and the plan ``switches`` (``(t, mv)`` pairs, the first at 0).

    Right-continuous where the delayed MV jumps (this matters only when ``D != 0``)."""
    pieces = _history(model, u_hist)
    if isinstance(pieces, str):
        raise ValueError(pieces)
    pieces = pieces + [(float(s), float(u)) for s, u in switches]
    starts = np.array([p[0] for p in pieces])
    t = np.asarray(t, dtype=float)
    order = np.argsort(t)
    y = np.empty(t.size)
    x, s_prev, cache = np.asarray(x0, dtype=float), -model.dead, {}
    for i in order:
        s = t[i] - model.dead
        x = _advance(model, x, pieces, s_prev, s, cache)
        s_prev = s
        u = pieces[int(np.searchsorted(starts, s, side="right")) - 1][1]
        y[i] = model.C @ x + model.D * u + model.offset
    return y


# ------------------------------------------------------------------- the LP on the grid

class _Grid:
    """The discretised problem: ``z_N = Phi^N z0 + sum_j Phi^(N-1-j) Gamma u_j``."""

    def __init__(self, model: LinearModel, z0, mf, K, k, dt, tol):
        self.model, self.z0, self.K, self.k, self.dt = model, z0, K, k, dt
        self.mf, self.x_ss = mf, model.rest_per_mv * mf
        self.Phi, self.Gam = model.hold(dt)
        self.cols = [self.Gam]           # Phi^i Gamma, grown on demand
        self.free = [z0]                 # Phi^N z0
        # Each terminal condition in units of its state's rest value per MV span; a
        # state that rests at zero whatever the MV (an underdamped model's rate state)
        # in the largest state's units, which is its size in a transient.
        rest = np.abs(model.rest_per_mv)
        self.scale = np.where(rest > 1e-9 * rest.max(), rest, rest.max()) * (K - k)
        # The LP's band is a hair narrower: its solution touches the band edge at the
        # samples, and the solver's feasibility tolerance would put it just outside.
        self.tol = None if tol is None else tol * (1.0 - 1e-4)
        self.lead = 0                    # band objective: steps allowed after entry

    def terminal(self, N: int) -> tuple[np.ndarray, np.ndarray]:
        """``(M, e)`` with ``z_N - x_ss = M u + e``."""
        while len(self.cols) < N:
            self.cols.append(self.Phi @ self.cols[-1])
        while len(self.free) <= N:
            self.free.append(self.Phi @ self.free[-1])
        M = np.array(self.cols[:N][::-1]).T.reshape(self.model.order, N)
        return M, self.free[N] - self.x_ss

    def solve(self, N: int, tail_cost: bool = False) -> np.ndarray | None:
        """A feasible MV sequence, or None: ``N`` steps to rest (objective rest), or
        ``N + lead`` steps to rest with the output in the band from step ``N`` (band;
        ``tail_cost`` then keeps the MV after entry as near ``mf`` as it can)."""
        P = N + (self.lead if self.tol is not None else 0)
        M, e = self.terminal(P)
        if P == 0:
            return np.zeros(0) if np.all(np.abs(e) <= 1e-12 * self.scale) else None
        kw = dict(A_eq=M / self.scale[:, None], b_eq=-e / self.scale,
                  bounds=[(self.k, self.K)] * P, method="highs")
        c = np.zeros(P)
        if self.tol is not None:
            kw["A_ub"], kw["b_ub"], c = self._band(N, P, tail_cost)
            kw["A_eq"] = np.hstack((kw["A_eq"], np.zeros((M.shape[0], c.size - P))))
            kw["bounds"] += [(0, None)] * (c.size - P)
        res = linprog(c, **kw)
        return res.x[:P] if res.status == 0 else None

    def _band(self, N: int, P: int, tail_cost: bool):
        """``|y_j - r| <= tol`` for undelayed steps ``N <= j < P`` (at rest from ``P``), in
        the MV itself: ``y_j - r = C Phi^j (z0 - x_ss) + sum_i C Phi^(j-1-i) Gamma
        (u_i - mf) + D (u_j - mf)``; with ``tail_cost`` slacks ``w_i >= |u_i - mf|`` for
        ``i >= N`` and their sum as the cost."""
        C, n = self.model.C, P - N
        self.terminal(P)
        h = np.array([C @ g for g in self.cols[:P]])
        j = np.arange(N, P)[:, None]
        lag = j - 1 - np.arange(P)[None, :]
        T = np.where(lag >= 0, h[np.clip(lag, 0, None)], 0.0)
        T[np.arange(n), np.arange(N, P)] += self.model.D
        # The sum over mf folds into the rest state: Phi^j x_ss + sum Phi^.. Gamma mf = x_ss.
        f = np.array([C @ self.free[i] for i in range(N, P)]) - C @ self.x_ss
        f -= self.model.D * self.mf
        A_ub, b_ub = np.vstack((T, -T)), np.concatenate((self.tol - f, self.tol + f))
        if not tail_cost:
            return A_ub, b_ub, np.zeros(P)
        S = np.zeros((n, P))
        S[np.arange(n), np.arange(N, P)] = 1.0
        I = -np.eye(n)
        A_ub = np.block([[A_ub, np.zeros((2 * n, n))], [S, I], [-S, I]])
        b_ub = np.concatenate((b_ub, np.full(n, self.mf), np.full(n, -self.mf)))
        return A_ub, b_ub, np.concatenate((np.zeros(P), np.ones(n)))


def _smallest(grid: _Grid, max_steps: int):
    """Smallest feasible horizon and its MV sequence (doubling, then bisection)."""
    u = grid.solve(0)
    if u is not None:
        return 0, u
    lo, hi = 0, 1
    while (u := grid.solve(hi)) is None:
        if hi >= max_steps:
            return None, None
        lo, hi = hi, min(2 * hi, max_steps)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        v = grid.solve(mid)
        if v is None:
            lo = mid
        else:
            hi, u = mid, v
    return hi, u


# ------------------------------------------------------------------- the continuous polish

def _pattern(grid: _Grid, N: int) -> list[list[float]]:
    """Bang-bang runs ``[bound, length s]`` for a plan of about ``N`` steps.

    The signs come from the switching function of the nearest miss one step short: the
    LP "minimise the largest scaled distance of ``z_(N-1)`` from rest" has reduced costs
    ``-M^T y`` whose sign is the sign of ``lambda^T Phi^(N-2-j) Gamma`` (Pontryagin's
    switching function on the grid), so the run order is clean where the feasibility
    vertex has stray samples.  The lengths are a starting guess for the polish."""
    M, e = grid.terminal(N - 1)
    n, m = M.shape
    Ms = M / grid.scale[:, None]
    A_ub = np.block([[Ms, -np.ones((n, 1))], [-Ms, -np.ones((n, 1))]])
    b_ub = np.concatenate((-e / grid.scale, e / grid.scale))
    c = np.zeros(m + 1)
    c[-1] = 1.0
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=[(grid.k, grid.K)] * m + [(0, None)],
                  method="highs")
    if res.status != 0 or m == 0:
        return [[grid.K if grid.mf > grid.z0 @ grid.scale / grid.scale.sum() else grid.k,
                 N * grid.dt]]
    sigma = -(A_ub[:, :m].T @ res.ineqlin.marginals)
    runs: list[list[float]] = []
    for s in sigma:
        bound = grid.K if s < 0 else grid.k
        if runs and runs[-1][0] == bound:
            runs[-1][1] += grid.dt
        else:
            runs.append([bound, grid.dt])
    runs[-1][1] += 0.5 * grid.dt          # the miss is one step short of the plan
    return runs


def _terminal(model: LinearModel, z0, bounds, h):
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


def _polish(grid: _Grid, N: int):
    """Continuous segment lengths for the run pattern of :func:`_pattern`: ``[(bound, length)]`` or
    None when the terminal condition cannot be met with that pattern."""
    runs = _pattern(grid, N)
    bounds = [b for b, _ in runs]
    h0 = np.array([h for _, h in runs])

    def fun(h):
        return (_terminal(grid.model, grid.z0, bounds, h)[0] - grid.x_ss) / grid.scale

    def jac(h):
        return _terminal(grid.model, grid.z0, bounds, h)[1] / grid.scale[:, None]

    if N == 1:
        h0 = np.array([grid.dt])
    sol = least_squares(fun, h0, jac=jac, bounds=(0.0, np.inf), method="trf",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    if not np.all(np.abs(fun(sol.x)) <= _POLISH_TOL) or sol.x.sum() > h0.sum() + grid.dt:
        return None
    # Segments the solver shrank to nothing are dropped and their neighbours merged.
    eps = 1e-12 * max(1.0, float(sol.x.sum()))
    segs: list[list[float]] = []
    for b, h in zip(bounds, sol.x):
        if h <= eps:
            continue
        if segs and segs[-1][0] == b:
            segs[-1][1] += h
        else:
            segs.append([b, float(h)])
    return segs


def _switches_from(segments, mf: float) -> list[tuple[float, float]]:
    out, t = [], 0.0
    for u, h in segments:
        out.append((t, float(u)))
        t += h
    out.append((t, float(mf)))
    return out


def _grid_switches(u: np.ndarray, dt: float, mf: float):
    segs: list[list[float]] = []
    for v in u:
        if segs and segs[-1][0] == v:
            segs[-1][1] += dt
        else:
            segs.append([float(v), dt])
    return _switches_from(segs, mf)


# ------------------------------------------------------------------- the planner

def _check(model, x0, r, K, k, dt, objective, band, max_steps) -> str | None:
    """Why the arguments of :func:`minimum_time` are unusable, or None."""
    if not isinstance(model, LinearModel):
        return "model must be a LinearModel (LinearModel.from_sopdt for an SOPDT)"
    bad = model.problem()
    if bad:
        return bad
    for name, v in (("r", r), ("K", K), ("k", k), ("dt", dt), ("band", band)):
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            return f"{name} must be a finite number (got {v!r})"
    if not K > k:
        return f"need K > k (got K={K}, k={k})"
    if not dt > 0:
        return f"dt must be > 0 (got {dt})"
    if objective not in OBJECTIVES:
        return f"objective must be one of {OBJECTIVES} (got {objective!r})"
    if not 0 < band < 1:
        return f"band must be in (0, 1) (got {band})"
    if not isinstance(max_steps, int) or max_steps < 1:
        return f"max_steps must be an integer >= 1 (got {max_steps!r})"
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (model.order,) or not np.all(np.isfinite(x0)):
        return f"x0 must be {model.order} finite numbers"
    return None


def _t_band(model, x0, u_hist, switches, r, tol, t_end) -> float:
    """Last exit of the exact output from ``r +- tol`` up to ``t_end`` (s from now);
    sampled finely, the crossing refined by bisection."""
    t = np.linspace(0.0, t_end, 2001)
    y = output_at(model, x0, u_hist, switches, t)
    out = np.flatnonzero(np.abs(y - r) > tol)
    if out.size == 0:
        return 0.0
    i = int(out[-1])
    if i == t.size - 1:
        return float(t_end)
    lo, hi = t[i], t[i + 1]
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        outside = abs(output_at(model, x0, u_hist, switches, [mid])[0] - r) > tol
        lo, hi = (mid, hi) if outside else (lo, mid)
    return float(hi)


def minimum_time(model: LinearModel, x0, u_hist, r: float, K: float, k: float, dt: float, *,
                 objective: str = "rest", band: float = 0.02,
                 max_steps: int = 20000) -> MinTimeResult:
    """Minimum-time MV sequence that takes the model's output to ``r`` (module docstring).

    Parameters
    ----------
    model : LinearModel
    x0 : array_like, shape (n,)
        Delayed state now (the state the PV shows: ``y(0) = C x0 + D u(-theta) + offset``).
        From rest at MV ``m0``: ``model.rest_per_mv * m0``.
    u_hist : float or sequence of (t, mv)
        MV applied over the last dead time: one number (held throughout), or pairs with
        ``t <= 0`` increasing (s from now), the first at or before ``-dead``.
    r : float
        New set point, PV units.
    K, k : float
        Upper and lower MV limits, MV units (``K > k``).
    dt : float
        Grid period of the LP, s; the rest objective's times are then solved continuously.
    objective : {"rest", "band"}
        Minimum time to rest at ``r``, or into ``r +- band |r - y0|`` and staying there with
        ``mf`` held (``y0`` the output now).
    band : float
        Band half-width as a fraction of the change (0.02: the 2 % band).
    max_steps : int
        Largest LP horizon tried, steps of ``dt``.

    Returns
    -------
    MinTimeResult
    """
    bad = _check(model, x0, r, K, k, dt, objective, band, max_steps)
    pieces = _history(model, u_hist) if bad is None else None
    if bad is None and isinstance(pieces, str):
        bad = pieces
    if bad:
        return MinTimeResult("invalid", reason=bad)
    mf = (r - model.offset) / model.gain
    if not k < mf < K:
        return MinTimeResult("infeasible", mf=mf, reason=f"steady-state MV mf={mf:.6g} for "
                             f"r={r:g} is not strictly inside the MV limits ({k:g}, {K:g})")
    x0 = np.asarray(x0, dtype=float)
    z0 = _advance(model, x0, pieces, -model.dead, 0.0)
    y0 = float(output_at(model, x0, pieces, [(0.0, pieces[-1][1])], [0.0])[0])
    tol = band * abs(r - y0)
    grid = _Grid(model, z0, mf, K, k, dt, None)
    N, u = _smallest(grid, max_steps)
    if N is None:
        return MinTimeResult("infeasible", mf=mf, reason=f"no plan within max_steps="
                             f"{max_steps} steps of {dt:g} s")
    if objective == "band":
        N, u = _band_search(grid, N, u, tol)
    return _result(grid, pieces, x0, u, N, r, tol, objective)


def _band_search(grid: _Grid, n_rest: int, u_rest: np.ndarray, tol: float):
    """Smallest band-entry step, allowing ``n_rest`` steps after entry to come to rest
    (the plan to rest is then one candidate, so the search is bracketed)."""
    grid.lead = n_rest
    grid.tol = tol * (1.0 - 1e-4)
    lo, hi = -1, n_rest
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if grid.solve(mid) is None:
            lo = mid
        else:
            hi = mid
    u = grid.solve(hi, tail_cost=True)
    if u is None:                     # round-off at the bracket's end: the rest plan
        return n_rest, np.concatenate((u_rest, np.full(n_rest, grid.mf)))
    return hi, u


def _result(grid: _Grid, pieces, x0, u, N, r, tol, objective) -> MinTimeResult:
    """The plan from the grid solution: polished for the rest objective when it can be."""
    model, mf = grid.model, grid.mf
    segs = _polish(grid, N) if objective == "rest" and N > 0 else None
    switches = _switches_from(segs, mf) if segs else _grid_switches(u, grid.dt, mf)
    t_last = switches[-1][0]
    t_rest = t_last + model.dead
    t_band = _t_band(model, x0, pieces, switches, r, tol, t_rest)
    return MinTimeResult("ok", switches, mf, t_rest, t_band, steps=N, polished=bool(segs))
