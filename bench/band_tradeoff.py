"""Issue 14's two targets on one plant: how late the PV may settle to 10 % when it must
also settle to 2 % early -- the least 10 % settling of any admissible MV under a 2 %
deadline and a rest deadline, from an LP of its own.

Run: ``python -m bench.band_tradeoff [--plant tenth-order] [--dt 0.5]``.

The problem
-----------
The plant is a :class:`~plant_sim.linear.LinearPlant` from the catalogue, read only:
``x' = A x + B w(t - theta)``, ``c = C x + D w(t - theta) + c_off``, ``w = u + L`` (MV plus
input load, MV units; ``c`` in PV units, ``t`` and ``theta`` in s), ``k <= u <= K``.  At
``t = 0`` it is at rest at ``c = r0`` with ``u = m0`` and the set point changes to ``r``;
``mf`` (MV units) holds ``r`` at rest.  In deviation variables (the same normalisation
as :mod:`plant_sim.bound`, rewritten here)

    v = (w - w0) / (wf - w0),  xi = (x - x0) / (wf - w0),  xi' = A xi + B v,
    y = (c - r0) / (r - r0) = (C xi + D v) / g,  g = D - C A^-1 B,

so the change runs from ``xi = 0`` to rest at ``xi_f = -A^-1 B`` with ``v = 1``
(``u = mf``), ``y`` goes from 0 to 1, and a band of half-width ``b`` (fraction of
``|r - r0|``) is ``|y - 1| <= b``.  ``s = t - theta`` is the undelayed time: nothing the MV
does reaches the PV before ``theta``.

The input is held over steps (zero-order hold, discretised exactly with the matrix
exponential of ``[[A, B], [0, 0]]``), ``v_j`` on step ``j`` of length ``h_j``: ``n_fine``
steps of ``h = dt`` s, then :data:`COARSE_STEPS` equal coarse steps, ``J`` in all.  For a
2 % deadline ``T2`` (s from the change), an optional rest deadline ``T_rest`` (s) and a
candidate 10 % entry ``T10`` (s) the LP is the feasibility problem

    xi_0 = 0,  xi_(j+1) = Phi(h_j) xi_j + Gamma(h_j) v_j,
    v_lo <= v_j <= v_hi                        (k <= u <= K),
    |y(s) - 1| <= 0.02  at every band instant  s >= T2 - theta,
    |y(s) - 1| <= 0.10  at every band instant  s >= T10 - theta,
    xi_J = xi_f                                (at rest at r at the end, mf held after:
                                                in the bands for good),
    with T_rest:  xi_n = xi_f,  v_j = 1 for j >= n,  n = floor((T_rest - theta) / h),

where ``y`` at a band instant ``s = s_j + tau`` inside step ``j`` is the exact
intra-sample response ``(C (Phi(tau) xi_j + Gamma(tau) v_j) + D v_j) / g``.  The band
instants are :data:`POINTS` per fine step (``tau = 0, h/4, h/2, 3h/4``),
:data:`COARSE_POINTS` per coarse step, plus the deadlines ``T2`` themselves.  The fine
part covers :data:`FINE` times the grid's own minimum time to rest (``n_rest`` steps: the
least ``n`` for which the rest constraint alone is feasible) and every rest deadline of
the table; the grid ends at :data:`TAIL` times it, so "for good" is the at-rest end, not
a finite window.  The states are eliminated (``xi_j = X_j v``, ``y = H v``, one dense
sensitivity matrix per grid); each band is imposed :data:`MARGIN` narrower, so solver
tolerances and the PV between instants stay inside the band itself.  The LP minimises
the band violation plus the rest residual (always feasible) and the input is accepted
when that is below :data:`TOL` (HiGHS dual simplex via ``scipy.optimize.linprog``):
no infeasibility verdict of the solver is trusted on the ill-conditioned rest rows.

``T10`` is the least band instant for which the LP is feasible, by bisection (or by
galloping down from a feasible guess) over the instants: feasibility is monotone in
``T10`` because a later ``T10`` only drops constraints.  The table's searches are
bracketed by the nesting of its problems (a later ``T2`` or a later or no ``T_rest``
only drops constraints); the tests check that nesting on independent searches.  The
anchors are the same search without the 2 % deadline (the free 10 % bound) and with the
2 % band as the searched one (the free 2 % bound), printed beside
:func:`plant_sim.bound.bound`'s figures (its own LPs, refined grids) of the same run.

The grid
--------
Every input on the grid is admissible in continuous time, so each figure is an **upper
bound** of the continuous minimum: a continuous MV may switch between samples, and the
coarse tail, the at-rest end and the rest deadline rounded down to a step only restrict.
The resolution of ``T10`` is one band instant, ``dt / POINTS``.  The bench recomputes
the anchors and the :data:`HALVED` cells on the grid of ``dt / 2`` and prints how they
move (the finer grid holds every input of the coarser one but imposes the bands at more
instants, so the figure is not bound to fall, only expected to).  Every cell's input is
simulated on the plant itself (:meth:`~plant_sim.linear.LinearPlant.step`, its own
exact hold, :data:`SIM_SUB` samples a step, then ``mf`` held) and the bench prints how
far the simulated 10 % and 2 % settling (:func:`plant_sim.bound.settling`) fall after
the LP's claims and the largest excursion past a band after its entry.

Nothing here uses the controller's planner (:mod:`controller.mintime`).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import linprog

from plant_sim.bound import bound as plant_bound, settling, settling_scale
from plant_sim.catalog import make_plant
from plant_sim.linear import LinearPlant
from runtime.cli import Parser, positive

#: Band instants per step (at ``i dt / POINTS``, i = 0 .. POINTS - 1).
POINTS = 4
#: Length of the grid, in multiples of the grid's own minimum time to rest; the first
#: :data:`FINE` of them at ``dt``, the rest in :data:`COARSE_STEPS` equal steps with
#: :data:`COARSE_POINTS` band instants each.
TAIL, FINE = 3.0, 1.2
COARSE_STEPS, COARSE_POINTS = 20, 16
#: Largest accepted band violation plus rest residual, fraction of the change.
TOL = 1e-7
#: Each band is imposed this much narrower, fraction of the change, so that solver
#: tolerances and the PV between band instants stay inside the band itself.
MARGIN = 3e-5
BAND2, BAND10 = 0.02, 0.10
#: The owner's 10 % target, s; the 2 % target is within this factor of the bound.
TARGET_T10, TARGET_RATIO = 85.0, 1.3
#: 2 % deadlines of the table, s (None: the LP's own free 2 % bound; "x1.3": 1.3 x
#: plant_sim.bound's figure).
T2_ROWS = (None, 95.0, 98.2, 100.0, 105.0, 110.0, 115.0, "x1.3")
#: Rest deadlines of the table, s (None: at rest only at the grid's end).
REST_COLS = (None, 131.0, 170.0)
#: Cells recomputed on the grid of half the step: (T2 row index, T_rest).
HALVED = ((3, None), (3, 131.0), (3, 170.0), (7, None))
#: A band near rest (fraction of the change): how long each input keeps the PV off rest.
NEAR = 0.002
#: Samples per step when a returned input is simulated on the plant (not a multiple of
#: the LP's band instants per step, so that it sees the PV between them).
SIM_SUB = 25


@dataclass(frozen=True)
class Change:
    """One normalised set-point change (see the module docstring): ``A``, ``B``, the
    output row ``C / g`` and ``D / g``, the rest state ``xi_f``, the input bounds
    ``v_lo``, ``v_hi``, the dead time ``theta`` (s) and ``u = m0 + dm v`` (MV units)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    xi_f: np.ndarray
    v_lo: float
    v_hi: float
    theta: float
    m0: float
    dm: float

    def mv(self, v: np.ndarray) -> np.ndarray:
        """The MV of deviation inputs ``v``, MV units."""
        return self.m0 + self.dm * np.asarray(v)


def change(plant, r0: float, r: float) -> Change:
    """The change ``r0 -> r`` (PV units) of a linear plant from rest; ValueError when
    ``mf`` is not strictly inside the MV limits or ``m0`` not within them."""
    A = np.atleast_2d(np.asarray(plant.A, dtype=float))
    n = A.shape[0]
    B = np.asarray(plant.B, dtype=float).reshape(n)
    C = np.asarray(plant.C, dtype=float).reshape(n)
    xi_f = -np.linalg.solve(A, B)
    g = float(C @ xi_f) + float(plant.D)
    load = float(getattr(plant, "load", 0.0))
    w0, wf = (r0 - plant.pv_offset) / g, (r - plant.pv_offset) / g
    k, K = float(plant.mv_min), float(plant.mv_max)
    if r == r0 or not (k <= w0 - load <= K and k < wf - load < K):
        raise ValueError(f"{r0} -> {r} needs MVs {w0 - load:.4g} -> {wf - load:.4g}, "
                         f"not inside [{k}, {K}]")
    dw = wf - w0
    v_lo, v_hi = sorted(((k + load - w0) / dw, (K + load - w0) / dw))
    return Change(A, B, C / g, float(plant.D) / g, xi_f, v_lo, v_hi,
                  float(plant.dead_time), w0 - load, dw)


def _hold(A: np.ndarray, B: np.ndarray, tau: float):
    """``(Phi, Gamma)`` of holding the input ``tau`` s: exact, by the matrix exponential
    of the augmented matrix."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, B
    E = expm(M * tau)
    return E[:n, :n], E[:n, n]


class GridLP:
    """The LP of the module docstring on one grid: ``n_fine`` steps of ``dt`` s, then
    :data:`COARSE_STEPS` equal steps to ``t_end`` (undelayed s); band instants
    :data:`POINTS` per fine step, :data:`COARSE_POINTS` per coarse one, plus ``extras``
    (undelayed s).  The states are eliminated: ``H`` holds the PV at every instant as a
    row of sensitivities to the inputs, ``y_i = H_i . v``, ``xi_j = X_j v``."""

    def __init__(self, ch: Change, dt: float, n_fine: int, t_end: float | None = None,
                 extras=()) -> None:
        self.ch, self.h, self.n_fine = ch, float(dt), int(n_fine)
        steps = np.full(self.n_fine, self.h)
        if t_end is not None and t_end > self.n_fine * self.h:
            steps = np.r_[steps, np.full(COARSE_STEPS, (t_end - self.n_fine * self.h)
                                         / COARSE_STEPS)]
        self.steps, self.J = steps, steps.size
        self.start = np.r_[0.0, np.cumsum(steps)]
        self.lps = 0
        self._propagate(sorted(s for s in extras if 0.0 <= s < self.start[-1]))

    def _instants(self, j: int, extras) -> np.ndarray:
        """Offsets into step ``j`` of its band instants, s."""
        points = POINTS if j < self.n_fine else COARSE_POINTS
        taus = np.arange(points) * (self.steps[j] / points)
        inside = [s - self.start[j] for s in extras
                  if self.start[j] <= s < self.start[j + 1]]
        return np.unique(np.round(np.r_[taus, inside], 9))

    def _propagate(self, extras) -> None:
        """``H`` and ``s`` (every instant), ``X_end`` and ``X_fine[j]`` (``j <= n_fine``),
        propagated step by step with the exact hold."""
        ch, n, J = self.ch, self.ch.A.shape[0], self.J
        X = np.zeros((n, J))
        self.X_fine, rows, times, outs, holds = [X.copy()], [], [], {}, {}
        for j, length in enumerate(self.steps):
            taus = self._instants(j, extras)
            for tau in taus:
                if tau not in outs:
                    phi_t, gamma_t = _hold(ch.A, ch.B, tau)
                    outs[tau] = (ch.C @ phi_t, float(ch.C @ gamma_t) + ch.D)
            block = np.array([outs[t][0] for t in taus]) @ X
            block[:, j] += [outs[t][1] for t in taus]
            rows.append(block)
            times.append(self.start[j] + taus)
            if length not in holds:
                holds[length] = _hold(ch.A, ch.B, length)
            phi, gamma = holds[length]
            X = phi @ X
            X[:, j] += gamma
            if j < self.n_fine:
                self.X_fine.append(X.copy())
        self.H, self.s, self.X_end = np.vstack(rows), np.concatenate(times), X
        self.norm = float(np.max(np.abs(ch.xi_f)))

    def solve(self, bands, rest: int | None = None) -> np.ndarray | None:
        """Deviation inputs ``v`` (every step) with the PV in each band ``(half-width,
        from s)`` and at rest at the end -- or from step ``rest`` on with ``v = 1``, when
        given -- or None.

        The LP minimises the band violation ``sigma`` plus the rest residual
        ``|X v - xi_f| / max|xi_f|`` (so it is always feasible) and accepts the input when
        that is below :data:`TOL`, rather than trusting a solver's infeasibility verdict
        on these ill-conditioned rest rows."""
        if rest is not None and not 1 <= rest <= self.n_fine:
            return None
        J = self.J if rest is None else rest
        X_end = self.X_end if rest is None else self.X_fine[rest][:, :J]
        lo, hi = np.full(self.s.size, -np.inf), np.full(self.s.size, np.inf)
        for width, start in bands:
            later = self.s >= start - 1e-9
            inner = width - MARGIN
            lo[later] = np.maximum(lo[later], 1 - inner)
            hi[later] = np.minimum(hi[later], 1 + inner)
        keep = np.isfinite(lo) & (self.s < self.start[J] - 1e-9)
        H, n, m = self.H[keep, :J], X_end.shape[0], int(keep.sum())
        col = -np.ones((m, 1))
        pad = np.zeros((m, 2 * n))
        A_ub = np.block([[H, col, pad], [-H, col, pad]]) if m else None
        b_ub = np.r_[hi[keep], -lo[keep]] if m else None
        eye = np.eye(n)
        A_eq = np.hstack([X_end / self.norm, np.zeros((n, 1)), -eye, eye])
        cost = np.r_[np.zeros(J), np.ones(1 + 2 * n)]
        bounds = [(self.ch.v_lo, self.ch.v_hi)] * J + [(0, None)] * (1 + 2 * n)
        self.lps += 1
        res = linprog(cost, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=self.ch.xi_f / self.norm,
                      bounds=bounds, method="highs")
        if res.status != 0 or res.fun > TOL:
            return None
        return np.r_[res.x[:J], np.ones(self.J - J)]

    def least_rest(self) -> tuple[int, np.ndarray] | None:
        """The least ``n`` fine steps to rest and its input (None: not within them)."""
        return _bisect(lambda n: self.solve((), rest=n), 0, self.n_fine)

    def least_entry(self, width: float, fixed=(), rest: int | None = None,
                    lo: int = -1, hi: int | None = None, gallop: bool | None = None):
        """The least band instant ``s_q`` (undelayed s) from which the PV can stay in
        ``+- width`` with the bands ``fixed`` and the rest step ``rest`` also met:
        ``(s_q, v)``, or None when infeasible even from the last instant (or from ``hi``).
        ``lo``: an instant index known infeasible (-1: none); ``hi``, when given, one
        known or guessed feasible, galloped down from unless ``gallop`` is False."""
        gallop = hi is not None if gallop is None else gallop
        hi = self.s.size - 1 if hi is None else hi
        found = _bisect(lambda q: self.solve(((width, self.s[q]), *fixed), rest), lo, hi,
                        gallop)
        return None if found is None else (float(self.s[found[0]]), found[1])

    def index(self, s: float) -> int:
        """Index of the first band instant at or after ``s`` (undelayed s)."""
        return int(np.searchsorted(self.s, s - 1e-9))


def _bisect(solve, lo: int, hi: int, gallop: bool = False):
    """Least ``q`` in ``(lo, hi]`` with ``solve(q)`` not None, for feasibility monotone in
    ``q`` (``lo`` infeasible, or -1/0 as a sentinel): ``(q, solve(q))``, or None when
    ``solve(hi)`` is None.  With ``gallop`` (``hi`` a close guess) the steps down from
    ``hi`` double until one is infeasible before the bisection."""
    x = solve(hi)
    if x is None:
        return None
    best, step = (hi, x), 1
    while gallop and best[0] - lo > 1:
        q = max(lo + 1, best[0] - step)
        x = solve(q)
        if x is None:
            lo = q
            break
        best, step = (q, x), 2 * step
    while best[0] - lo > 1:
        q = (lo + best[0]) // 2
        x = solve(q)
        if x is None:
            lo = q
        else:
            best = (q, x)
    return best


def grid_for(plant, r0: float, r: float, dt: float, extras_t=(),
             fine_until: float = 0.0) -> tuple[GridLP, int]:
    """The grid LP (fine for :data:`FINE` rest times or to ``fine_until`` s from the
    change, to :data:`TAIL` rest times in all) and the grid's rest steps ``n_rest``;
    extra band instants at ``extras_t`` (s from the change)."""
    ch = change(plant, r0, r)
    steps = math.ceil(3.0 * settling_scale(ch.A) / dt)
    while True:                             # the rest time first, on a grid long enough
        found = GridLP(ch, dt, steps).least_rest()
        if found is not None:
            break
        steps *= 2
    n_rest = found[0]
    n_fine = max(math.ceil(FINE * n_rest), math.ceil((fine_until - ch.theta) / dt))
    lp = GridLP(ch, dt, n_fine, max(TAIL * n_rest, n_fine) * dt,
                [t - ch.theta for t in extras_t])
    return lp, n_rest


def rest_step(lp: GridLP, t_rest: float | None) -> int | None:
    """The step from which the state is at rest for the rest deadline ``t_rest`` (s from
    the change), rounded down (stricter); None without one; 0 (infeasible) before it."""
    if t_rest is None:
        return None
    return max(0, math.floor((t_rest - lp.ch.theta) / lp.h + 1e-9))


@dataclass
class Cell:
    """One cell: least 10 % entry ``t10`` (s from the change, None: infeasible) for the
    2 % deadline ``t2`` and rest deadline ``t_rest``, the MV (MV units, per step) and
    the figures of that MV simulated on the plant."""

    t2: float
    t_rest: float | None
    t10: float | None
    mv: np.ndarray | None = None
    sim10: float | None = None
    sim2: float | None = None
    sim_near: float | None = None
    excess: float | None = None


def solve_cell(lp: GridLP, t2: float, t_rest: float | None, lo: int = -1,
               hi: int | None = None) -> Cell:
    """The least 10 % entry under the 2 % deadline ``t2`` and rest deadline ``t_rest`` (s
    from the change); ``lo``/``hi`` a bracket of instant indices (infeasible/feasible)."""
    th = lp.ch.theta
    if t2 < th:
        return Cell(t2, t_rest, None)
    guess, hi = hi is not None, lp.index(t2 - th) if hi is None else hi
    found = lp.least_entry(BAND10, ((BAND2, t2 - th),), rest_step(lp, t_rest), lo, hi,
                           guess)
    if found is None:
        return Cell(t2, t_rest, None)
    return Cell(t2, t_rest, th + found[0], lp.ch.mv(found[1]))


def simulate(plant, mv: np.ndarray, steps: np.ndarray, r0: float, r: float,
             sub: int = SIM_SUB):
    """``(t, pv)``: the plant reset to rest at ``r0``, under ``mv`` (MV units) held for
    ``steps`` (s) each, then ``mf`` (holding ``r``) for three settling scales and the
    dead time more, sampled ``sub`` times per step (the last ``steps`` length), by
    :meth:`LinearPlant.step` (its own exact hold)."""
    plant.reset(plant.steady_mv(r0))
    last = float(steps[-1])
    extra = math.ceil((3.0 * settling_scale(plant.A) + plant.dead_time) / last)
    holds = np.r_[steps, np.full(extra, last)]
    u = np.r_[mv, np.full(extra, plant.steady_mv(r))]
    t, pv = [0.0], [plant.pv]
    for m, length in zip(u, holds):
        for _ in range(sub):
            pv.append(plant.step(length / sub, float(m)))
            t.append(plant.t)
    return np.array(t), np.array(pv)


def check(plant, cell: Cell, steps: np.ndarray, r0: float, r: float) -> None:
    """Fill the cell's simulated 10 %, 2 % and :data:`NEAR` settling (s) and the largest excursion
    past either band after its claimed entry (fraction of ``|r - r0|``, 0 if none)."""
    t, pv = simulate(plant, cell.mv, steps, r0, r)
    cell.sim10 = settling(t, pv, r0, r, BAND10)
    cell.sim2 = settling(t, pv, r0, r, BAND2)
    cell.sim_near = settling(t, pv, r0, r, NEAR)
    e = np.abs(pv - r) / abs(r - r0)
    over = [e[t >= start - 1e-9] - w for w, start in ((BAND10, cell.t10), (BAND2, cell.t2))]
    cell.excess = max(0.0, *(float(o.max()) for o in over))


def _deadlines(b2: float, bound_2: float) -> list[float]:
    """The table's 2 % deadlines, s: the LP's own bound ``b2``, the fixed ones, and
    ``TARGET_RATIO`` x plant_sim.bound's figure ``bound_2``."""
    return [b2 if t is None else TARGET_RATIO * bound_2 if t == "x1.3" else float(t)
            for t in T2_ROWS]


def table(lp: GridLP, t2s: list[float], rests=REST_COLS, free10: int = -1):
    """Every cell, ``{(row, t_rest): Cell}``.  Brackets from the nesting of the problems:
    a later 2 % deadline only drops constraints (the previous row's answer is feasible),
    a later or no rest deadline too (the looser column's answer minus one instant is
    infeasible); ``free10`` is the free 10 % entry's index, infeasible minus one."""
    cells: dict = {}
    for col, t_rest in enumerate(rests):
        prev_hi = None
        for row, t2 in enumerate(t2s):
            looser = [cells[(row, rests[c])] for c in range(col)
                      if cells[(row, rests[c])].t10 is not None]
            lo = max([free10 - 1, *(lp.index(c.t10 - lp.ch.theta) - 1 for c in looser)])
            cell = solve_cell(lp, t2, t_rest, lo, prev_hi)
            cells[(row, t_rest)] = cell
            if cell.t10 is not None:
                prev_hi = lp.index(cell.t10 - lp.ch.theta)
    return cells


def anchors(lp: GridLP, n_rest: int, b10, b2) -> dict:
    """The LP's free 10 % and 2 % entries and rest time, s from the change, beside
    plant_sim.bound's ``b10``, ``b2`` (its :class:`~plant_sim.bound.Bound` of each band,
    on its own refined grids, the same run)."""
    th = lp.ch.theta
    f10 = lp.least_entry(BAND10)
    f2 = lp.least_entry(BAND2, lo=lp.index(f10[0]) - 1)
    return {"free10": th + f10[0], "free2": th + f2[0], "rest": th + n_rest * lp.h,
            "bound10": b10.t_band, "bound2": b2.t_band, "bound_rest": b2.t_rest,
            "free10_index": lp.index(f10[0])}


def run(plant_name: str = "tenth-order", dt: float = 0.5, halve: bool = True) -> dict:
    """Everything the bench prints: anchors, cells, the half-step cells, timings."""
    t0 = time.monotonic()
    plant = make_plant(plant_name)
    if not isinstance(plant, LinearPlant):
        raise ValueError("not a linear plant: the LP needs its state-space matrices")
    r0, r = plant.scenario.r0, plant.scenario.r
    b10, b2 = (plant_bound(plant, r0, r, band=b) for b in (BAND10, BAND2))
    t2_extra = [t for t in _deadlines(0.0, b2.t_band) if t > 0]
    lp, n_rest = grid_for(plant, r0, r, dt, t2_extra, _latest_rest())
    t_lp = time.monotonic()
    an = anchors(lp, n_rest, b10, b2)
    t2s = _deadlines(an["free2"], an["bound2"])
    cells = table(lp, t2s, free10=an["free10_index"])
    t_lp = time.monotonic() - t_lp
    for c in cells.values():
        if c.mv is not None:
            check(plant, c, lp.steps, r0, r)
    out = {"plant": plant_name, "r0": r0, "r": r, "dt": dt, "t2s": t2s, "anchors": an,
           "cells": [{"row": row, "t2": c.t2, "t_rest": c.t_rest, "t10": c.t10,
                      "sim10": c.sim10, "sim2": c.sim2, "sim_near": c.sim_near,
                      "excess": c.excess}
                     for (row, _), c in cells.items()],
           "lps": lp.lps, "steps": lp.J, "instants": lp.s.size,
           "seconds": time.monotonic() - t0, "lp_seconds": t_lp, "halved": None}
    if halve:
        out["halved"] = _halved(plant, r0, r, dt, t2s, an, cells)
    return out


def _halved(plant, r0: float, r: float, dt: float, t2s, an: dict, cells: dict) -> dict:
    """The anchors and the :data:`HALVED` cells on the grid of ``dt / 2``: each new figure
    beside the ``dt`` one (never later: the coarse grid's inputs are on the fine one)."""
    t0 = time.monotonic()
    lp, n_rest = grid_for(plant, r0, r, dt / 2, t2s, _latest_rest())
    th = lp.ch.theta
    f10 = lp.least_entry(BAND10, hi=lp.index(an["free10"] - th))
    f2 = lp.least_entry(BAND2, lo=lp.index(f10[0]) - 1, hi=lp.index(an["free2"] - th))
    rows = [("free 10 % bound", an["free10"], th + f10[0]),
            ("free 2 % bound", an["free2"], th + f2[0]),
            ("rest time", an["rest"], th + n_rest * lp.h)]
    for row, t_rest in HALVED:
        coarse = cells[(row, t_rest)]
        hi = None if coarse.t10 is None else lp.index(coarse.t10 - th)
        fine = solve_cell(lp, t2s[row], t_rest, lp.index(f10[0]) - 1, hi)
        rows.append((f"T2 {t2s[row]:.2f}, T_rest {_rest_label(t_rest)}", coarse.t10,
                     fine.t10))
    return {"dt": dt / 2, "rows": rows, "lps": lp.lps, "seconds": time.monotonic() - t0}


def _latest_rest() -> float:
    return max((t for t in REST_COLS if t is not None), default=0.0)


def _rest_label(t_rest) -> str:
    return "none" if t_rest is None else f"{t_rest:g}"


def _fmt(v, spec=".2f") -> str:
    return "infeasible" if v is None else f"{v:{spec}}"


def print_table(res: dict) -> None:
    """The trade-off table, the anchors, the simulation check and the half-step check."""
    an, dt = res["anchors"], res["dt"]
    cells = {(c["row"], c["t_rest"]): c for c in res["cells"]}
    print(f"{res['plant']}: {res['r0']} -> {res['r']}, dt {dt} s, {res['steps']} steps "
          f"({TAIL:g} x the grid's rest time), {res['instants']} band instants, "
          f"{res['lps']} LPs in {res['lp_seconds']:.1f} s, {res['seconds']:.1f} s in all")
    print("anchors (s from the change)   this LP   plant_sim.bound")
    for label, mine, ref in (("free 10 % bound", "free10", "bound10"),
                             ("free 2 % bound", "free2", "bound2"),
                             ("minimum time to rest", "rest", "bound_rest")):
        print(f"  {label:<26} {an[mine]:8.3f}   {an[ref]:8.3f}")
    print(f"\nleast 10 % settling T10 (s) (in brackets: the 10 % settling of the LP's input "
          f"simulated on the plant), '*' = T10 <= {TARGET_T10:g} s")
    _grid_table(res, cells, lambda c: "infeasible " if c["t10"] is None else
                f"{c['t10']:6.2f} ({c['sim10']:6.2f}){'*' if c['t10'] <= TARGET_T10 + 1e-9 else ' '}")
    print(f"\nthe same inputs, simulated: settling to {NEAR:.1%} of the change (s), how long "
          "each keeps the PV off rest")
    _grid_table(res, cells, lambda c: "-" if c["t10"] is None else f"{c['sim_near']:7.1f}")
    _print_checks(res)


def _grid_table(res: dict, cells: dict, text) -> None:
    """Rows T2, columns T_rest, each cell ``text(cell)``."""
    print(f"{'T2 (2 % for good from)':<30}" + "".join(f"{'T_rest ' + _rest_label(c):>19}"
                                                     for c in REST_COLS))
    last = len(res["t2s"]) - 1
    for row, t2 in enumerate(res["t2s"]):
        label = {0: " (free 2 % bound)", last: f" ({TARGET_RATIO:g} x bound)"}.get(row, "")
        print(f"{t2:7.2f}{label:<23}" + "".join(f"{text(cells[(row, c)]):>19}"
                                                for c in REST_COLS))


def _print_checks(res: dict) -> None:
    done = [c for c in res["cells"] if c["t10"] is not None]
    if done:
        d10 = max(c["sim10"] - c["t10"] for c in done)
        d2 = max(c["sim2"] - c["t2"] for c in done)
        ex = max(c["excess"] for c in done)
        print(f"\neach cell's MV simulated on the plant (LinearPlant.step, {SIM_SUB} samples "
              f"a step): simulated 10 % settling - T10 at most {d10:+.3f} s, 2 % settling - "
              f"T2 at most {d2:+.3f} s; largest excursion past a band after its entry "
              f"{ex:.2e} of the change")
    h = res["halved"]
    if h:
        print(f"\ndt halved to {h['dt']} s ({h['lps']} LPs, {h['seconds']:.1f} s): "
              "figure at dt, at dt/2, change")
        for label, coarse, fine in h["rows"]:
            diff = "" if coarse is None or fine is None else f"{fine - coarse:+8.3f}"
            print(f"  {label:<32} {_fmt(coarse):>10} {_fmt(fine):>10} {diff}")


def summary(res: dict) -> list[tuple]:
    """Headline figures beside their anchors, for ``python -m bench``."""
    an = res["anchors"]
    out = [("free 10 % bound, band LP", an["free10"], "s", "plant_sim.bound 10 %",
            an["bound10"]),
           ("free 2 % bound, band LP", an["free2"], "s", "plant_sim.bound 2 %",
            an["bound2"])]
    for c in res["cells"]:
        if c["row"] == len(res["t2s"]) - 1 and c["t10"] is not None:
            rest = "" if c["t_rest"] is None else f", at rest by {c['t_rest']:g} s"
            out.append((f"least T10 with 2 % by {c['t2']:.1f} s{rest}", c["t10"], "s",
                        "issue 14 target", TARGET_T10))
    return out


def main(argv=None) -> int:
    p = Parser(prog="python -m bench.band_tradeoff", description=__doc__.split("\n\n")[0])
    p.add_argument("--plant", default="tenth-order", help="catalogue plant (linear)")
    p.add_argument("--dt", type=positive, default=0.5, help="grid step, s (default 0.5)")
    p.add_argument("--no-halving", action="store_true", help="skip the dt/2 check")
    args = p.parse_args(argv)
    try:
        res = run(args.plant, args.dt, not args.no_halving)
    except (KeyError, TypeError, ValueError) as e:
        print(f"band_tradeoff: {args.plant}: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    print_table(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
