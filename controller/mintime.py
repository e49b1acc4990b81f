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
   ``[[Phi, Gamma], [0, 1]] = expm([[A, B], [0, 0]] h)`` (:func:`controller._lti.expm`, in
   numpy).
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

The parts, private: :mod:`controller._lti` (the exponential and the exact responses),
:mod:`controller._mintime_grid` (steps 2 and 4: the grid's LPs and certificates),
:mod:`controller._mintime_polish` (step 3) and :mod:`controller._mintime_band` (the band
objective); this module checks the arguments and runs the steps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linprog

from ._lti import Response, expm
from ._mintime_band import band_exit, band_polish, decay_time
from ._mintime_grid import Grid, certified_steps, smallest
from ._mintime_polish import polished_plan
from .models import SOPDT

__all__ = ["LinearModel", "MinTimeResult", "minimum_time", "undelayed_state", "output_at"]

OBJECTIVES = ("rest", "band")
#: The coarse grid: the model's time scale (sum of 1/|Re lambda|) over this many steps.
COARSE_STEPS = 48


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


def output_at(model: LinearModel, x0, u_hist, switches, t) -> np.ndarray:
    """Exact PV at times ``t`` (s from now, >= 0) from the delayed state ``x0``, the MV
    history ``u_hist`` and the plan ``switches`` (``(t, mv)`` pairs, the first at 0).

    Right-continuous where the delayed MV jumps (this matters only when ``D != 0``)."""
    pieces = _history(model, u_hist)
    if isinstance(pieces, str):
        raise ValueError(pieces)
    path = Response(model, x0, pieces + [(float(s), float(u)) for s, u in switches])
    t = np.asarray(t, dtype=float).ravel()
    if t.size > 16:
        step = np.diff(t)
        if step[0] > 0 and np.allclose(step, step[0], rtol=1e-9, atol=0.0):
            return path.uniform(float(t[0]), float(step[0]), t.size)
    return np.array([path.y(float(v)) for v in t])


# ------------------------------------------------------------------- the plan to rest

def _coarse_factor(model: LinearModel, dt: float) -> int:
    scale = float(np.sum(1.0 / np.abs(np.linalg.eigvals(model.A).real)))
    return max(1, int(scale / (COARSE_STEPS * dt)))


@dataclass
class _Plan:
    N: int                          # minimum horizon on the caller's grid
    u: np.ndarray | None = None     # that grid plan, when the search found it
    segs: list | None = None        # the polished runs [bound, length], or None


def _plan_rest(fine: Grid, max_steps: int) -> _Plan | None:
    """Minimum-time plan to rest: coarse search, polish, certified fine horizon; the LP
    search on the fine grid where a step of that fails.  None: no plan in ``max_steps``."""
    if fine.solve(0) is not None:
        return _Plan(0, np.zeros(0))
    c, guess = _coarse_factor(fine.model, fine.dt), None
    while c > 1:
        coarse = Grid(fine.model, fine.z0, fine.mf, fine.K, fine.k, fine.dt * c, fine.lp)
        Nc, _, lo = smallest(coarse, max(1, max_steps // c),
                             COARSE_STEPS if guess is None else guess // c)
        if Nc is None:
            break
        guess = Nc * c
        segs = polished_plan(coarse, Nc, lo)
        if segs:
            N = certified_steps(fine, segs, max_steps)
            if N is not None:
                # N - 1 steps are certified too few: beyond max_steps there is no plan.
                return _Plan(N, None, segs) if N <= max_steps else None
            break
        c //= 4
    N, u, lo = smallest(fine, max_steps, guess)
    if N is None:
        return None
    return _Plan(N, u, polished_plan(fine, N, lo) if N > 0 else None)


# ------------------------------------------------------------------- the planner

def _check(model, x0, r, K, k, dt, objective, band, max_steps, rate) -> str | None:
    """Why the arguments of :func:`minimum_time` are unusable, or None."""
    if not isinstance(model, LinearModel):
        return "model must be a LinearModel (LinearModel.from_sopdt for an SOPDT)"
    bad = model.problem() or _check_settings(r, K, k, dt, objective, band, max_steps, rate)
    if bad:
        return bad
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (model.order,) or not np.all(np.isfinite(x0)):
        return f"x0 must be {model.order} finite numbers"
    return None


def _check_settings(r, K, k, dt, objective, band, max_steps, rate) -> str | None:
    """Why the numbers and options of :func:`minimum_time` are unusable, or None."""
    for name, v in (("r", r), ("K", K), ("k", k), ("dt", dt), ("band", band)):
        if not _finite_number(v):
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
    if rate is not None and not (_finite_number(rate) and rate > 0):
        return f"rate must be None or a finite number > 0 (got {rate!r})"
    return None


def _finite_number(v) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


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
    y0 = float(Response(model, x0, pieces).y(0.0))
    tol = band * abs(r - y0)
    # This module's linprog, looked up now: one name for every LP of the plan (Grid).
    fine = Grid(model, z0, mf, K, k, dt, linprog)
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
    best, segs, tail = rest, plan.segs, decay_time(model)
    t_end = rest.t_rest + tail
    for margin in (1e-3 * tol, 1e-2 * tol, 1e-1 * tol):
        got = band_polish(model, x0, pieces, segs, rest.mf, r, tol, best.t_band, t_end,
                          margin)
        if got is None:
            break
        new, t_e = got
        switches = _switches_from(new, rest.mf)
        t_rest = switches[-1][0] + model.dead
        t_band = band_exit(model, x0, pieces, switches, r, tol, t_rest + tail)
        if t_band < best.t_band:
            best = MinTimeResult("ok", switches, rest.mf, t_rest, t_band, steps=plan.N,
                                 polished=True)
            segs = new
        if t_band <= t_e * (1.0 + 1e-9):
            break
    return best


def _rate_limited(fine: Grid, pieces, x0, r, tol, objective, max_steps, rate):
    """The grid plan to rest under the MV rate limit (module docstring)."""
    model, mf, dt = fine.model, fine.mf, fine.dt
    kw = {"rate": rate, "u_prev": pieces[-1][1]}
    # The unlimited minimum is a lower bound (the rate limit only removes plans).
    free = _plan_rest(fine, max_steps)
    N, u, _ = (None, None, None) if free is None else smallest(fine, max_steps,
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
    t_band = band_exit(model, x0, pieces, switches, r, tol, t_rest)
    return MinTimeResult("ok", switches, switches[-1][1], t_rest, t_band, steps=N,
                         polished=polished)
