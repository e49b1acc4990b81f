"""Numerical minimum-time plans for linear models with a bounded MV (issue 14).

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

Method (objective ``rest``)
---------------------------
1. Exact zero-order-hold discretisation at a period ``h``:
   ``[[Phi, Gamma], [0, 1]] = expm([[A, B], [0, 0]] h)`` (:func:`_expm`, in numpy).
2. For a horizon of ``N`` steps, "``z_N`` is the rest state for ``mf`` with
   ``k <= u_j <= K``" is a linear feasibility problem (:func:`scipy.optimize.linprog`,
   HiGHS).  Feasibility is monotone in ``N`` (a plan for ``N`` steps followed by one step
   at ``mf`` is a plan for ``N + 1``), so the smallest feasible ``N`` is bracketed by
   galloping from a guess and found by bisection.  This runs first on a *coarse* grid,
   ``h`` about the model's time scale over :data:`COARSE_STEPS` (a few dozen small LPs),
   unless the caller's ``dt`` is that coarse already.
3. The LP "minimise the largest scaled distance of ``z_(N-1)`` from rest" one step short
   has a dual ``lambda`` that is the costate of Pontryagin's principle on the grid; the
   switching function ``lambda^T exp(A (T - t)) B``, evaluated between the samples, gives
   the switch count and order.  The segment lengths are then solved continuously on the
   exact terminal condition (Gauss-Newton from the grid's lengths, converging in a few
   steps; :func:`scipy.optimize.least_squares` with bounds ``>= 0`` where a segment must
   vanish), so the times are not tied to any grid.  For real poles this is Feldbaum's
   plan with ``n - 1`` switches between the bounds and one to ``mf``.
4. The minimum horizon on the caller's grid ``dt`` (``steps``) is then certified without
   an LP over the whole horizon: every continuous plan is at least as fast as a grid plan,
   so ``N >= T / dt`` for the polished time ``T``; the grid samples away from the
   polished switches are fixed at their bounds and a small LP over the few samples next
   to the switches shows ``N`` feasible, while at ``N - 1`` its dual ``lambda`` proves
   infeasibility over *all* samples (weak duality: no MV sequence gets nearer to rest
   than ``min_u lambda . (M u - d)``).  Samples whose bound disagrees with ``lambda`` are
   freed and the LP solved again.  Where the certificate or the polish fails, the plan
   falls back to the LP search on the caller's grid itself.

Objective ``band``
------------------
Minimum time into ``r +- band |r - y0|`` and staying there with the final MV held: the plan
is bang-bang segments, then ``mf`` held for good, whose lengths minimise the band entry
``t_e`` subject to the output being inside the band at every point of a fine grid from
``t_e`` on (:func:`scipy.optimize.minimize`, SLSQP, exact Jacobians from the impulse
response; the rest plan's segments as the start).  The output then converges to ``r``
inside the band; it is at rest only asymptotically, so ``t_rest`` is the last switch plus
the dead time (the final MV reaches the output).  When the band polish does not beat the
rest plan's own band exit, the rest plan is returned: the band objective is never slower
into the band than the plan to rest.

MV rate limit
-------------
With ``rate`` (MV units per s), ``|u_j - u_(j-1)| <= rate dt`` on the grid, from the MV
now (``u_hist``'s last value) to ``mf`` after the last sample.  The plan is then not
bang-bang: it is the grid sequence itself (one switch per changed sample, ``polished``
False), from the LP search on the caller's grid with the rate rows added, galloping up
from the unlimited minimum (a lower bound).  The band objective then plans to rest (a
band LP over every sample after entry costs seconds at a few hundred steps, and its band
holds only at the samples); ``reason`` says so.

Responses
---------
``t_band`` and the band polish use the exact response in closed form per piece of the
input, ``xs + exp(A tau) (x_i - xs)``, sampled uniformly by one row sequence
``C exp(A h)^j`` (built by doubling) per grid; local extrema near the band's edge are
refined between the samples, the last exit by root finding.

All times are in s from now (the moment the plan starts).  Pure: numpy and scipy only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq, least_squares, linprog, minimize, minimize_scalar
from scipy.sparse import diags, vstack

from .models import SOPDT

__all__ = ["LinearModel", "MinTimeResult", "minimum_time", "undelayed_state", "output_at"]

OBJECTIVES = ("rest", "band")
#: Relative terminal residual below which the continuous polish is accepted.
_POLISH_TOL = 1e-9
#: The coarse grid: the model's time scale (sum of 1/|Re lambda|) over this many steps.
COARSE_STEPS = 48
#: Largest scaled distance from rest (in state rest units per MV span) taken as reached:
#: HiGHS's own primal feasibility tolerance.
_FEAS_TOL = 1e-7
#: Band polish: constraint points on the output from the band entry on.
_BAND_POINTS = 600


#: Higham's degree-13 Pade coefficients and the 1-norm up to which it needs no scaling.
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0,
           1187353796428800.0, 129060195264000.0, 10559470521600.0, 670442572800.0,
           33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152


def _expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with the degree-13 Pade approximant
    (Higham 2005, the algorithm of :func:`scipy.linalg.expm` without its lower degrees).

    In numpy's own products: scipy's expm calls its bundled BLAS, whose thread pool stalls
    on a loaded machine even for 11 x 11 matrices (measured with both cores busy: 20 us
    median at best, phases of 8 ms median per call; this one 32-60 us mean throughout),
    and a plan takes hundreds of them.  Agrees with scipy's to 1e-12 relative or better on
    matrices of norm up to a few (the planner's), a few 1e-11 at norm 300."""
    M = np.asarray(M, dtype=float)
    norm = float(np.max(np.sum(np.abs(M), axis=0))) if M.size else 0.0
    s = max(0, int(math.ceil(math.log2(norm / _THETA13)))) if norm > _THETA13 else 0
    A = M / 2.0 ** s
    b = _PADE13
    I = np.eye(A.shape[0])
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4
             + b[3] * A2 + b[1] * I)
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 \
        + b[0] * I
    E = np.linalg.solve(V - U, V + U)
    for _ in range(s):
        E = E @ E
    return E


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
        E = _expm(M)
        return E[:n, :n], E[:n, n]


@dataclass
class MinTimeResult:
    """Outcome of :func:`minimum_time`.

    ``status`` is ``"ok"``, ``"infeasible"`` (``mf`` not strictly inside the limits, or no
    plan within ``max_steps``) or ``"invalid"`` (bad arguments); ``reason`` says why.
    ``switches`` is a list of ``(t, mv)``: the MV ``mv`` (MV units) applied from ``t`` s
    after now, the last entry being ``mf`` held for good.  ``t_rest`` (s from now) is when
    the output is at rest at ``r``: last switch plus the dead time (for a polished band
    plan the output is then inside the band and converging to ``r``, at rest only
    asymptotically).  ``t_band`` (s from now) is the last exit of the output from
    ``r +- band |r - y0|``, from the exact response of the returned sequence.  ``steps``
    is the minimum LP horizon to rest on the grid ``dt``, ``polished`` whether the times
    were solved continuously (False: the grid sequence itself).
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


# ------------------------------------------------------------------- exact responses

def _powers(P: np.ndarray, v: np.ndarray, count: int, rows: bool = False) -> np.ndarray:
    """``[P^j v]`` (or the rows ``[v P^j]``) for ``j < count``, shape ``(count, n)``, by
    doubling: the block for ``m <= j < 2m`` is the one for ``j < m`` times ``P^m``, so
    the cost is ``log2(count)`` products instead of ``count`` Python-level ones."""
    out = np.empty((max(count, 1), v.size))
    out[0] = v
    m, Pm = 1, P
    while m < count:
        k = min(m, count - m)
        out[m:m + k] = out[:k] @ (Pm if rows else Pm.T)
        m *= 2
        if m < count:
            Pm = Pm @ Pm
    return out[:count]


class _Path:
    """The exact response to a piecewise-constant input ``pieces`` (``(s, u)`` on input
    time, the first at ``-dead`` where the delayed state is ``x0``).

    Within piece ``i`` the state is ``xs_i + exp(A (s - S_i)) (X_i - xs_i)`` (``xs_i`` the
    rest state of ``u_i``, ``X_i`` the state at its start), so the output at uniformly
    spaced times is one row sequence ``C exp(A h)^j`` (:func:`_powers`) times one vector per
    piece: no Python loop over the times."""

    def __init__(self, model: LinearModel, x0, pieces):
        self.model = model
        self.S = np.array([p[0] for p in pieces], dtype=float)
        self.U = np.array([p[1] for p in pieces], dtype=float)
        self.rest = model.rest_per_mv
        self._exp: dict = {}
        cache: dict = {}
        x = np.asarray(x0, dtype=float)
        X = [x]
        for i in range(len(pieces) - 1):
            h = self.S[i + 1] - self.S[i]
            if h > 0:
                key = round(h, 12)
                if key not in cache:
                    cache[key] = model.hold(h)
                Phi, Gam = cache[key]
                x = Phi @ x + Gam * self.U[i]
            X.append(x)
        self.X = np.array(X)

    def expA(self, tau: float) -> np.ndarray:
        key = round(tau, 13)
        if key not in self._exp:
            self._exp[key] = _expm(self.model.A * tau)
        return self._exp[key]

    def piece(self, s) -> np.ndarray:
        """Index of the piece holding input time ``s`` (right-continuous at the starts)."""
        return np.clip(np.searchsorted(self.S, s, side="right") - 1, 0, None)

    def state(self, s: float) -> tuple[np.ndarray, float]:
        """Delayed state and input at input time ``s``."""
        i = int(self.piece(s))
        xs = self.rest * self.U[i]
        return xs + self.expA(s - self.S[i]) @ (self.X[i] - xs), self.U[i]

    def y(self, t: float) -> float:
        """Output at ``t`` (s from now, >= 0)."""
        x, u = self.state(t - self.model.dead)
        m = self.model
        return float(m.C @ x + m.D * u + m.offset)

    def uniform(self, t0: float, h: float, count: int, deriv: bool = False, R=None):
        """Output at ``t0 + j h`` (``j < count``); with ``deriv`` ``(y, its time
        derivative C A (x - xs), the input times, the rows R)``.  ``R`` (the rows
        ``C exp(A h)^j``) may be passed in when several paths share the grid."""
        m = self.model
        s = (t0 - m.dead) + h * np.arange(count)
        idx = self.piece(s)
        if R is None:
            R = _powers(_expm(m.A * h), m.C, count, rows=True)
        y = np.empty(count)
        dy = np.empty(count) if deriv else None
        cuts = np.flatnonzero(np.diff(idx)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, count]):
            i = idx[a]
            xs = self.rest * self.U[i]
            w = self.expA(s[a] - self.S[i]) @ (self.X[i] - xs)
            y[a:b] = R[:b - a] @ w + (m.gain * self.U[i] + m.offset)
            if deriv:
                dy[a:b] = R[:b - a] @ (m.A @ w)
        return (y, dy, s, R) if deriv else y


def output_at(model: LinearModel, x0, u_hist, switches, t) -> np.ndarray:
    """Exact PV at times ``t`` (s from now, >= 0) from the delayed state ``x0``, the MV
    history ``u_hist`` and the plan ``switches`` (``(t, mv)`` pairs, the first at 0).

    Right-continuous where the delayed MV jumps (this matters only when ``D != 0``)."""
    pieces = _history(model, u_hist)
    if isinstance(pieces, str):
        raise ValueError(pieces)
    path = _Path(model, x0, pieces + [(float(s), float(u)) for s, u in switches])
    t = np.asarray(t, dtype=float).ravel()
    if t.size > 16:
        step = np.diff(t)
        if step[0] > 0 and np.allclose(step, step[0], rtol=1e-9, atol=0.0):
            return path.uniform(float(t[0]), float(step[0]), t.size)
    return np.array([path.y(float(v)) for v in t])


# ------------------------------------------------------------------- the LP on a grid

class _Grid:
    """The discretised problem on period ``dt``: ``z_N = Phi^N z0 + sum_j Phi^(N-1-j)
    Gamma u_j``, each terminal row in units of its state's rest value per MV span."""

    def __init__(self, model: LinearModel, z0, mf, K, k, dt):
        self.model, self.z0, self.K, self.k, self.dt = model, z0, K, k, dt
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
            self._cols = _powers(self.Phi, self.Gam, L)
            self._free = _powers(self.Phi, self.z0, L)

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
        res = linprog(np.zeros(N), A_eq=Ms, b_eq=ds, bounds=(self.k, self.K),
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


def _miss(Ms: np.ndarray, ds: np.ndarray, k: float, K: float):
    """``(s, u, lam)``: the least largest scaled distance ``s = min ||Ms u - ds||_inf`` over
    ``k <= u <= K``, its ``u``, and the dual ``lam`` (``||lam||_1 = 1``) with
    ``lam . (Ms u' - ds) <= ||Ms u' - ds||_inf`` for every ``u'``, so that
    ``min_u' lam . (Ms u' - ds)`` over any set of MV sequences bounds their distance from
    below.  None for ``lam`` when the LP fails."""
    n, m = Ms.shape
    if m == 0:
        return float(np.max(np.abs(ds))), np.zeros(0), None
    A_ub = np.block([[Ms, -np.ones((n, 1))], [-Ms, -np.ones((n, 1))]])
    c = np.zeros(m + 1)
    c[-1] = 1.0
    res = linprog(c, A_ub=A_ub, b_ub=np.concatenate((ds, -ds)),
                  bounds=[(k, K)] * m + [(0, None)], method="highs")
    if res.status != 0:
        return math.inf, None, None
    y = res.ineqlin.marginals                # <= 0: d objective / d b_ub
    return float(res.x[-1]), res.x[:m], y[n:] - y[:n]


def _lower_bound(Ms: np.ndarray, ds: np.ndarray, lam: np.ndarray, k: float, K: float):
    """``(g, a)``: ``g = min over k <= u <= K of lam . (Ms u - ds)``, a lower bound on the
    scaled distance from rest of every MV sequence, and ``a = Ms^T lam`` (the grid
    switching function: ``u = K`` minimises where ``a < 0``)."""
    a = Ms.T @ lam
    return float(np.sum(np.minimum(k * a, K * a)) - lam @ ds), a


def _smallest(grid: _Grid, max_steps: int, guess: int | None = None, **rate):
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


# ------------------------------------------------------------------- the continuous polish

def _runs(bounds, lengths, eps: float) -> list[list[float]]:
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


def _patterns(grid: _Grid, N: int, lo: int) -> list[list[list[float]]]:
    """Bang-bang runs ``[bound, length s]`` for a plan of about ``N`` steps (``lo < N``
    steps being too few): candidates for the polish, best first.

    The LP "minimise the largest scaled distance of ``z_lo`` from rest" (:func:`_miss`)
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
    _, _, lam = _miss(Ms, ds, grid.k, grid.K)
    if lam is None:
        return [[[toward, N * grid.dt]]]
    dt, T = grid.dt, lo * grid.dt
    out = []
    # Between the samples: sigma at the midpoints of 16 sub-steps per sample, from the end.
    count = 16 * lo
    h = T / count
    mu = lam / grid.scale
    rows = _powers(_expm(grid.model.A * h), mu, count, rows=True)
    sigma = (rows @ (_expm(grid.model.A * (0.5 * h)) @ grid.model.B))[::-1]
    for signs, step in ((sigma, h), (_lower_bound(Ms, ds, lam, grid.k, grid.K)[1], dt)):
        runs = _runs([grid.K if s < 0 else grid.k for s in signs], [step] * len(signs), 0.0)
        runs[-1][1] += (N - lo - 0.5) * dt
        if runs not in out:
            out.append(runs)
    return out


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


def _polish(grid: _Grid, runs, limit: float):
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
    return _runs(bounds, h, 1e-12 * max(1.0, float(h.sum())))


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


def _polished(grid: _Grid, N: int, lo: int):
    """The polished plan from a grid bracket ``lo < N`` (``N`` steps feasible), or None."""
    for runs in _patterns(grid, N, lo):
        segs = _polish(grid, runs, (N + 0.5) * grid.dt)
        if segs:
            return segs
    return None


# ------------------------------------------------------------------- the grid minimum

def _reached(fine: _Grid, N: int, segs) -> bool | None:
    """Whether ``N`` steps of ``fine`` reach rest (None: undecided), from the polished plan
    ``segs`` (module docstring, step 4).

    The samples away from the plan's switches (its times squeezed into ``N dt`` when that
    is shorter) are fixed at the plan's bound there; a small :func:`_miss` over the others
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
        s, uF, lam = _miss(Ms[:, free], ds - Ms[:, fixed] @ u[fixed], fine.k, fine.K)
        if uF is None:
            return None
        if s <= _FEAS_TOL:
            return True
        g, a = _lower_bound(Ms, ds, lam, fine.k, fine.K)
        if g > _FEAS_TOL:
            return False
        best = np.where(a < 0, fine.K, fine.k)
        wrong = fixed & (best != u) & (a != 0)
        if not wrong.any() or free.sum() + wrong.sum() > 8 * (len(segs) + 4):
            return None
        free |= wrong
    return None


def _certified_steps(fine: _Grid, segs, max_steps: int) -> int | None:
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


def _coarse_factor(model: LinearModel, dt: float) -> int:
    scale = float(np.sum(1.0 / np.abs(np.linalg.eigvals(model.A).real)))
    return max(1, int(scale / (COARSE_STEPS * dt)))


@dataclass
class _Plan:
    N: int                          # minimum horizon on the caller's grid
    u: np.ndarray | None = None     # that grid plan, when the search found it
    segs: list | None = None        # the polished runs [bound, length], or None


def _plan_rest(fine: _Grid, max_steps: int) -> _Plan | None:
    """Minimum-time plan to rest: coarse search, polish, certified fine horizon; the LP
    search on the fine grid where a step of that fails.  None: no plan in ``max_steps``."""
    if fine.solve(0) is not None:
        return _Plan(0, np.zeros(0))
    c, guess = _coarse_factor(fine.model, fine.dt), None
    while c > 1:
        coarse = _Grid(fine.model, fine.z0, fine.mf, fine.K, fine.k, fine.dt * c)
        Nc, _, lo = _smallest(coarse, max(1, max_steps // c),
                              COARSE_STEPS if guess is None else guess // c)
        if Nc is None:
            break
        guess = Nc * c
        segs = _polished(coarse, Nc, lo)
        if segs:
            N = _certified_steps(fine, segs, max_steps)
            if N is not None:
                # N - 1 steps are certified too few: beyond max_steps there is no plan.
                return _Plan(N, None, segs) if N <= max_steps else None
            break
        c //= 4
    N, u, lo = _smallest(fine, max_steps, guess)
    if N is None:
        return None
    return _Plan(N, u, _polished(fine, N, lo) if N > 0 else None)


# ------------------------------------------------------------------- the band objective

def _tail(model: LinearModel) -> float:
    """Time after which a free response has decayed below 1e-4 of its start (s): the
    horizon beyond the last switch over which the band is checked."""
    t = 1.0 / float(np.min(np.abs(np.linalg.eigvals(model.A).real)))
    for _ in range(60):
        if np.linalg.norm(_expm(model.A * t), 2) <= 1e-4:
            break
        t *= 1.5
    return t


def _band_rows(model, path: _Path, S, levels, t0: float, h: float, count: int, R):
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


def _band_polish(model, x0, hist, segs, mf, r, tol, t_e0, t_end, margin):
    """Bang-bang lengths then ``mf`` held, minimising the band entry ``t_e`` (module
    docstring), from ``segs`` (``[bound, length]``) entering at ``t_e0``: ``(runs, t_e)``
    or None.  The band, ``margin`` narrower, is imposed at points from ``t_e`` to
    ``t_end``: densely up to twice the start's last switch (its dead time included),
    the slow tail more sparsely."""
    bounds = [b for b, _ in segs]
    levels = np.array(bounds + [mf])
    m = len(bounds)
    t_f0 = sum(h for _, h in segs) + model.dead
    dense = 2.0 * max(t_f0 - t_e0, 0.0) + 0.1 * t_f0
    blocks = [(0.0, dense / (_BAND_POINTS - 1), _BAND_POINTS)]
    if t_end > t_e0 + dense:
        blocks.append((dense, (t_end - t_e0 - dense) / (_BAND_POINTS // 2),
                       _BAND_POINTS // 2 + 1))
    blocks = [(o, step, n, _powers(_expm(model.A * step), model.C, n, rows=True))
              for o, step, n in blocks]
    tol_in = tol - margin
    memo: dict = {}

    def evaluate(x):
        key = x.tobytes()
        if key not in memo:
            h, t_e = np.maximum(x[:-1], 0.0), x[-1]
            S = np.concatenate(([0.0], np.cumsum(h)))
            path = _Path(model, x0, hist + [(float(v), float(u)) for v, u in zip(S, levels)])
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
    return _runs(bounds, h, 1e-12 * max(1.0, float(h.sum()))), float(sol.x[-1])


# ------------------------------------------------------------------- the planner

def _check(model, x0, r, K, k, dt, objective, band, max_steps, rate) -> str | None:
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
    if rate is not None and (not isinstance(rate, (int, float)) or isinstance(rate, bool)
                             or not math.isfinite(rate) or not rate > 0):
        return f"rate must be None or a finite number > 0 (got {rate!r})"
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (model.order,) or not np.all(np.isfinite(x0)):
        return f"x0 must be {model.order} finite numbers"
    return None


def _t_band(model, x0, pieces, switches, r, tol, t_end) -> float:
    """Last exit of the exact output from ``r +- tol`` up to ``t_end`` (s from now):
    sampled finely, local extrema near the band's edge refined (an exit between two
    samples inside the band), the crossing refined by root finding."""
    path = _Path(model, x0, pieces + [(float(s), float(u)) for s, u in switches])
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


def minimum_time(model: LinearModel, x0, u_hist, r: float, K: float, k: float, dt: float, *,
                 objective: str = "rest", band: float = 0.02,
                 max_steps: int = 20000, rate: float | None = None) -> MinTimeResult:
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
        Grid period of the LP, s: ``steps`` counts it; the polished times do not depend on
        it (it must resolve the plan's shortest segment for the switch order), the
        rate-limited plan is made on it.
    objective : {"rest", "band"}
        Minimum time to rest at ``r``, or into ``r +- band |r - y0|`` and staying there with
        ``mf`` held (``y0`` the output now).
    band : float
        Band half-width as a fraction of the change (0.02: the 2 % band).
    max_steps : int
        Largest LP horizon tried, steps of ``dt``.
    rate : float, optional
        MV rate limit, MV units per s (``> 0``): ``|u_j - u_(j-1)| <= rate dt`` on the grid,
        from the MV now (``u_hist``'s last value) to ``mf``; the plan is then the grid
        sequence (``polished`` False).

    Returns
    -------
    MinTimeResult
    """
    bad = _check(model, x0, r, K, k, dt, objective, band, max_steps, rate)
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
    y0 = float(_Path(model, x0, pieces).y(0.0))
    tol = band * abs(r - y0)
    fine = _Grid(model, z0, mf, K, k, dt)
    if rate is not None:
        return _rate_limited(fine, pieces, x0, r, tol, objective, max_steps, rate)
    plan = _plan_rest(fine, max_steps)
    if plan is None:
        return MinTimeResult("infeasible", mf=mf, reason=f"no plan within max_steps="
                             f"{max_steps} steps of {dt:g} s")
    if plan.segs:
        res = _result(model, pieces, x0, _switches_from(plan.segs, mf), plan.N, r, tol, True)
    else:
        res = _result(model, pieces, x0, _grid_switches(plan.u, dt, mf), plan.N, r, tol,
                      False)
    if objective == "band" and plan.segs:
        res = _best_band(model, pieces, x0, plan, res, r, tol)
    return res


def _best_band(model, pieces, x0, plan: _Plan, rest: MinTimeResult, r, tol) -> MinTimeResult:
    """The band-polished plan when it enters the band sooner than the rest plan ``rest``,
    else ``rest``.  The band holds at the polish's points only: where the exact response
    leaves it between them (its last exit after the polish's entry), the polish is run
    again with a wider margin."""
    best, segs, tail = rest, plan.segs, _tail(model)
    t_end = rest.t_rest + tail
    for margin in (1e-3 * tol, 1e-2 * tol, 1e-1 * tol):
        got = _band_polish(model, x0, pieces, segs, rest.mf, r, tol, best.t_band, t_end,
                           margin)
        if got is None:
            break
        new, t_e = got
        switches = _switches_from(new, rest.mf)
        t_rest = switches[-1][0] + model.dead
        t_band = _t_band(model, x0, pieces, switches, r, tol, t_rest + tail)
        if t_band < best.t_band:
            best = MinTimeResult("ok", switches, rest.mf, t_rest, t_band, steps=plan.N,
                                 polished=True)
            segs = new
        if t_band <= t_e * (1.0 + 1e-9):
            break
    return best


def _rate_limited(fine: _Grid, pieces, x0, r, tol, objective, max_steps, rate):
    """The grid plan to rest under the MV rate limit (module docstring)."""
    model, mf, dt = fine.model, fine.mf, fine.dt
    kw = {"rate": rate, "u_prev": pieces[-1][1]}
    # The unlimited minimum is a lower bound (the rate limit only removes plans).
    free = _plan_rest(fine, max_steps)
    N, u, _ = (None, None, None) if free is None else _smallest(fine, max_steps,
                                                                 max(free.N, 1), **kw)
    if N is None:
        return MinTimeResult("infeasible", mf=mf, reason=f"no plan within max_steps="
                             f"{max_steps} steps of {dt:g} s at rate {rate:g}/s")
    res = _result(model, pieces, x0, _grid_switches(u, dt, mf), N, r, tol, False,
                  t_rest=N * dt + model.dead)
    if objective == "band":
        res.reason = "with a rate limit the band objective plans to rest (t_band its exit)"
    return res


def _switches_from(segments, mf: float) -> list[tuple[float, float]]:
    out, t = [], 0.0
    for u, h in segments:
        out.append((t, float(u)))
        t += h
    out.append((t, float(mf)))
    return out


def _grid_switches(u: np.ndarray, dt: float, mf: float):
    """One switch per changed sample, then ``mf`` after the last sample."""
    out = []
    for j, v in enumerate(np.append(u, mf)):
        if not out or out[-1][1] != float(v):
            out.append((j * dt, float(v)))
    return out


def _result(model, pieces, x0, switches, N, r, tol, polished, t_rest=None) -> MinTimeResult:
    t_rest = switches[-1][0] + model.dead if t_rest is None else t_rest
    t_band = _t_band(model, x0, pieces, switches, r, tol, t_rest)
    return MinTimeResult("ok", switches, switches[-1][1], t_rest, t_band, steps=N,
                         polished=polished)
