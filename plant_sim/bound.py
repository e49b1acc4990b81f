"""Minimum-time bounds of a linear plant's set-point change, from the plant's own matrices.

The yardstick of issue 14: how fast *any* admissible MV could move a
:class:`~plant_sim.linear.LinearPlant` from rest at ``r0`` to ``r``.  It is written on
the simulator's side, independently of the controller's planner (its own discretisation,
its own linear programmes), so that a controller can be judged against it.

The problem
-----------
The plant is ``x' = A x + B w(t - theta)``, ``c = C x + D w(t - theta) + c_off`` with
``w = u + L`` (MV plus the plant's input load, MV units) and ``k <= u <= K``.  At ``t = 0``
(the set-point change) it is at rest at ``c = r0`` with ``u = m0``; ``mf`` holds ``r`` at
rest.  Nothing the MV does reaches the PV before ``theta``, so each minimum time is
``theta`` plus that of the undelayed plant.  In the deviation variables used throughout,

    v = (w - w0) / (wf - w0),   xi = (x - x0) / (wf - w0),   xi' = A xi + B v,

the change starts at ``xi = 0`` and is at rest at ``r`` at ``xi_f = -A^-1 B`` with
``v = 1``, and ``(c - r0) / (r - r0) = (C xi + D v) / g`` with ``g = D - C A^-1 B``: every
quantity is of order 1 whatever the size or sign of the change or the gain, so the
solver's tolerances are fractions of the change.  The input is held over steps of ``h``
s (zero-order hold, discretised exactly with the matrix exponential).

* **t_rest**: the smallest ``N`` such that inputs ``v_0 .. v_(N-1)`` within the MV
  limits bring ``xi_N = xi_f`` exactly; ``mf`` held from then on keeps the PV at rest
  at ``r``.  ``t_rest = theta + N h``.  (For a state space that is not minimal,
  requiring the whole state at rest is stricter than requiring the PV at rest; the
  catalogue's plants are minimal.)
* **t_band**: the smallest ``N`` such that some admissible input keeps the PV within
  ``r +- band |r - r0|`` from ``N h`` on, the MV free after entry (not ``mf`` held).
  "For good" is a tail: the grid runs on at ``h`` for :data:`FINE_TAIL` settling scales
  (:func:`settling_scale`) past the rest horizon, then in :data:`COARSE_STEPS` steps to
  :data:`TAIL_SCALES` scales past it, and the state must be at rest at its end.  The
  band is imposed at :data:`BAND_POINTS` instants per step (:data:`COARSE_POINTS` per
  coarse step) from the exact intra-sample response, so the continuous PV and not only
  its samples is in the band -- to a small fraction of the band's width: between those
  instants the PV can stray past the band by up to about 0.3 % of its width on the
  catalogue's plants at ``dt = settling_scale / 40`` (less on finer grids), and the
  figure is, by as little, optimistic in that respect.  The grid is the same for every
  ``N`` (only the constraints before step ``N`` are dropped), so feasibility is
  monotone in ``N``.  Of the many inputs that reach the band by ``t_band``, the one
  returned brings the MV back to ``mf`` as soon as it can (least time-weighted
  ``|v - 1|``) rather than riding the band's edges.

Each feasibility test is a linear programme (HiGHS) that minimises a slack -- the rest
residual, the band violation -- and accepts it below :data:`REST_TOL` /
:data:`BAND_TOL`, fractions of the change, rather than trusting a solver's
infeasibility verdict.  The smallest ``N`` is found by galloping and bisection.

The grid
--------
Every input on a grid is admissible in continuous time, so each figure is an **upper
bound** of the continuous minimum time: a continuous MV may switch between samples.  Two
things keep the over-estimate small.  The whole-step rounding of ``N`` is removed by
shortening the step for the horizon found (the smallest ``h <= dt`` for which ``N`` steps
are feasible, by bisection to :data:`POLISH_REL` of ``dt``): each figure is ``N h`` on a
uniform grid of its own.  And unless ``dt`` is given, ``dt`` starts at
``settling_scale / 40`` and is halved, each objective until its figure moves by less
than :data:`REFINE_REL` (0.2 %) from one grid to the next (at most
:data:`MAX_HALVINGS` times; the rest LP is cheap and is usually refined further than
the band one).  What remains is the effect of switches tied to the grid, which
shrinks faster than ``dt``: the figures are the grid's slight over-estimates of the
continuous minimum, within about ``REFINE_REL`` of it.  If a band grid coarser than the
rest one gives ``t_band > t_rest``, the rest solution (in the band from ``t_rest`` on)
is returned as the band one, so ``t_band <= t_rest`` always.

Nothing here does I/O or imports the controller; nothing is cached between calls.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import linprog

__all__ = ["Bound", "bound", "settling", "settling_scale", "REFINE_REL", "MAX_HALVINGS",
           "POLISH_REL", "TAIL_SCALES", "FINE_TAIL", "COARSE_STEPS", "BAND_POINTS",
           "COARSE_POINTS", "REST_TOL", "BAND_TOL"]

#: Stop halving ``dt`` for an objective when its figure moves by less than this fraction.
REFINE_REL = 0.002
#: At most this many halvings of the first grid (``settling_scale / 40``).
MAX_HALVINGS = 4
#: The step shortened for a horizon is found to this fraction of the grid step.
POLISH_REL = 1e-4
#: Length of the band problem's tail past the rest horizon, in settling scales.
TAIL_SCALES = 5.0
#: The tail's first part, this many settling scales, is at the grid step; the rest is in
#: :data:`COARSE_STEPS` equal steps (the plant is nearly at rest there: a coarse input
#: only restricts the choice, so the figure stays an upper bound).  On the catalogue's
#: plants a fine part of 0.25, 0.5 or 1 scale and 20 or 80 coarse steps give the same
#: t_band to 1e-5 relative.
FINE_TAIL = 0.5
COARSE_STEPS = 20
#: Instants per step at which the band is imposed (at 0, 1/4, 1/2, 3/4 of each step).
BAND_POINTS = 4
#: The same in each coarse step of the tail.
COARSE_POINTS = 16
#: Largest accepted rest residual (sum of |xi_N - xi_f| in units of the largest rest
#: state): about 1e-4 s of time on the catalogue's tenth-order plant.
REST_TOL = 1e-8
#: Largest accepted band violation, fraction of ``|r - r0|`` (HiGHS's own primal
#: tolerance is 1e-7).
BAND_TOL = 1e-6

_FIRST_DIVS = 40


@dataclass(frozen=True)
class Bound:
    """Minimum times of one set-point change (see the module docstring).

    Attributes
    ----------
    t_rest : float
        Minimum time from the change until the PV is at rest at ``r``, dead time
        included, s (the grid's upper bound of it).
    t_band : float
        Minimum time from the change until the PV is within ``r +- band |r - r0|`` for
        good, any admissible MV after entry, dead time included, s.
    dt : float
        The finest grid step tried, s (the given ``dt`` when one was given).
    rest_step, band_step : float
        The steps of the two figures, s (each ``<= dt`` of its grid):
        ``t_rest = dead_time + n_rest rest_step``, ``t_band = dead_time + n_band
        band_step``.
    n_rest, n_band : int
        The horizons, in steps.
    n_tail : int
        Steps of the band solution after ``n_band`` (fine and coarse).
    m0, mf : float
        MV at rest at ``r0`` and at ``r``, MV units.
    dead_time : float
        The plant's dead time, s.
    rest_mv : ndarray, shape (n_rest,)
        A minimum-time MV to rest: ``rest_mv[j]`` held over ``[j, j + 1) rest_step``
        from the change; ``mf`` after.
    band_mv, band_steps : ndarray, shape (n_band + n_tail,)
        A minimum-time MV into the band: ``band_mv[j]`` held for ``band_steps[j]`` s,
        consecutively from the change; ``mf`` after.
    converged : bool
        Both figures met :data:`REFINE_REL` (False when ``dt`` was given, or when
        :data:`MAX_HALVINGS` ran out first).
    """

    t_rest: float
    t_band: float
    dt: float
    rest_step: float
    band_step: float
    n_rest: int
    n_band: int
    n_tail: int
    m0: float
    mf: float
    dead_time: float
    rest_mv: np.ndarray
    band_mv: np.ndarray
    band_steps: np.ndarray
    converged: bool


def settling_scale(A) -> float:
    """Sum of ``1 / |Re lambda|`` over the eigenvalues of ``A``, s: the mean residence
    time of a lag chain (the sum of its time constants), the plant's settling scale
    here.  Raises ValueError for a plant that is not asymptotically stable."""
    lam = np.linalg.eigvals(np.atleast_2d(np.asarray(A, dtype=float)))
    if np.any(lam.real >= 0):
        raise ValueError("the plant must be asymptotically stable")
    return float(np.sum(1.0 / np.abs(lam.real)))


def settling(t, pv, r0: float, r: float, band: float = 0.02) -> float:
    """Last exit from ``r +- band |r - r0|``, s from the change (``t = 0``).

    The same definition as :func:`controller.metrics.settling_time` for a noise-free PV:
    samples before the change are ignored, the exit is interpolated linearly between the
    last sample outside and the next one; 0 when the PV never leaves the band, ``inf``
    when it is outside at the end of the record.

    Parameters
    ----------
    t, pv : array_like
        Sample times (s, 0 at the change) and PV samples (PV units).
    r0, r : float
        The change, PV units.
    band : float
        Half-width as a fraction of ``|r - r0|``.
    """
    t, c = np.asarray(t, dtype=float), np.asarray(pv, dtype=float)
    keep = t >= 0.0
    t, c = t[keep], c[keep]
    tol = band * abs(r - r0)
    out = np.abs(c - r) > tol
    if not out.any():
        return 0.0
    i = int(np.flatnonzero(out)[-1])
    if i == c.size - 1:
        return math.inf
    e0, e1 = abs(c[i] - r), abs(c[i + 1] - r)
    frac = (e0 - tol) / (e0 - e1) if e0 != e1 else 0.0
    return float(t[i] + frac * (t[i + 1] - t[i]))


# -- the plant in deviation variables ---------------------------------------------------

@dataclass(frozen=True)
class _Problem:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray            # scaled by 1/g: PV deviation in units of r - r0
    D: float                 # likewise
    xi_f: np.ndarray         # rest at r
    v_lo: float              # MV limits in units of the change
    v_hi: float
    w0: float                # plant input (MV + load) at rest at r0, and its change
    dw: float
    load: float
    band: float
    scale: float             # settling scale, s

    def mv(self, v: np.ndarray) -> np.ndarray:
        """MV (MV units) of deviation inputs ``v``, clipped back onto the limits that
        round-off may have crossed."""
        u = self.w0 + self.dw * np.asarray(v, dtype=float) - self.load
        lo, hi = sorted((self.w0 + self.dw * self.v_lo - self.load,
                         self.w0 + self.dw * self.v_hi - self.load))
        return np.clip(u, lo, hi)


def _hold(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Gamma)`` of holding the input for ``h`` s: ``expm([[A, B], [0, 0]] h)``."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, B
    E = expm(M * h)
    return E[:n, :n], E[:n, n]


def _problem(plant, r0: float, r: float, band: float) -> _Problem:
    A = np.atleast_2d(np.asarray(plant.A, dtype=float))
    n = A.shape[0]
    B = np.asarray(plant.B, dtype=float).reshape(n)
    C = np.asarray(plant.C, dtype=float).reshape(n)
    D = float(plant.D)
    x_per_w = -np.linalg.solve(A, B)
    g = float(C @ x_per_w) + D
    if g == 0.0:
        raise ValueError("the plant has no steady-state gain")
    load = float(getattr(plant, "load", 0.0))
    k, K = float(plant.mv_min), float(plant.mv_max)
    w0 = (r0 - plant.pv_offset) / g
    wf = (r - plant.pv_offset) / g
    m0, mf = w0 - load, wf - load
    if not k <= m0 <= K:
        raise ValueError(f"r0 = {r0} is not at rest within the MV limits (m0 = {m0})")
    if not k < mf < K:
        raise ValueError(f"r = {r} needs mf = {mf}, not strictly inside ({k}, {K}): "
                         "it is only approached asymptotically")
    dw = wf - w0
    v_lo, v_hi = sorted(((k + load - w0) / dw, (K + load - w0) / dw))
    return _Problem(A, B, C / g, D / g, x_per_w, v_lo, v_hi, w0, dw, load, band,
                    settling_scale(A))


# -- minimum time to rest (dense: n equations in the N inputs) ------------------------

class _Rest:
    """Feasibility of "at rest at r after N steps of h s" for any N, one step length."""

    def __init__(self, p: _Problem, h: float) -> None:
        self.p = p
        self.phi, self.gamma = _hold(p.A, p.B, h)
        self.norm = float(np.max(np.abs(p.xi_f)))
        # powers[k] = Phi^k Gamma: the effect on xi_N of the input k steps before N.
        self.powers = [self.gamma]

    def __call__(self, N: int) -> np.ndarray | None:
        """Deviation inputs ``v_0 .. v_(N-1)`` at rest at step ``N``, or None."""
        n = self.p.A.shape[0]
        if N == 0:
            return None                      # r != r0: the start is not the end
        while len(self.powers) < N:
            self.powers.append(self.phi @ self.powers[-1])
        G = np.column_stack(self.powers[N - 1::-1]) / self.norm
        # Minimise sum |xi_N - xi_f| (split as s+ - s-): always feasible, so the verdict
        # is the residual's size, not the solver's infeasibility detection.
        eye = np.eye(n)
        res = linprog(np.r_[np.zeros(N), np.ones(2 * n)], A_eq=np.hstack([G, eye, -eye]),
                      b_eq=self.p.xi_f / self.norm,
                      bounds=[(self.p.v_lo, self.p.v_hi)] * N + [(0, None)] * (2 * n),
                      method="highs")
        if res.status != 0 or res.fun > REST_TOL:
            return None
        return res.x[:N]


# -- minimum time into the band (dense: the PV at every band instant) -----------------

class _Band:
    """Feasibility of "within the band from step N on" on one grid fixed for all N:
    ``n_fine`` steps of ``h`` s, then :data:`COARSE_STEPS` coarse ones, at rest at the
    end (the module docstring); ``coarse_maps`` keeps the coarse step's maps between
    grids."""

    def __init__(self, p: _Problem, h: float, n_fine: int, coarse_maps: dict) -> None:
        self.p = p
        n = p.A.shape[0]
        self.steps = _band_steps(p, h, n_fine)
        coarse = self.steps[-1]
        J = self.steps.size
        if coarse not in coarse_maps:       # the same for every grid of one bound()
            coarse_maps[coarse] = self._maps(coarse, COARSE_POINTS)
        maps = {h: self._maps(h, BAND_POINTS), coarse: coarse_maps[coarse]}
        # X = d xi_j / d v (n x J), propagated step by step; each band instant's row is
        # the PV's sensitivity to every input, (c - r0)/(r - r0) = row . v.  The rows of
        # fine step j start at BAND_POINTS j (the band horizon is always a fine step).
        X = np.zeros((n, J))
        rows = []
        for j, s in enumerate(self.steps):
            phi, gamma, out = maps[s]
            for a, b in out:
                row = a @ X
                row[j] += b
                rows.append(row)
            X = phi @ X
            X[:, j] += gamma
        self.H = np.array(rows)
        self.X_end = X
        self.norm = float(np.max(np.abs(p.xi_f)))

    def _maps(self, h: float, points: int):
        """``(Phi, Gamma, out)`` of a step of ``h`` s; ``out`` the ``(a, b)`` of the PV at
        the band instants ``i h / points`` into the step: ``a . xi_j + b v_j`` (the exact
        intra-sample response, built up from the hold of one sub-interval)."""
        phi_q, gamma_q = _hold(self.p.A, self.p.B, h / points)
        phi, gamma = np.eye(len(gamma_q)), np.zeros_like(gamma_q)
        out = []
        for _ in range(points):
            out.append((self.p.C @ phi, float(self.p.C @ gamma) + self.p.D))
            phi, gamma = phi_q @ phi, phi_q @ gamma + gamma_q
        return phi, gamma, out

    def __call__(self, N: int, calm: bool = False) -> np.ndarray | None:
        """Deviation inputs of every step, within the band from step ``N`` on, or None
        (see :meth:`_lp`)."""
        return self._lp(self.H[BAND_POINTS * N:], calm)

    def _lp(self, H: np.ndarray, calm: bool) -> np.ndarray | None:
        """Deviation inputs with the PV in the band at the instants of rows ``H``.

        Feasibility minimises the band violation ``sigma`` plus the residual of the rest
        at the end, ``xi_J - xi_f = s+ - s-`` (so the LP is always feasible, see the rest
        LP, and a near-collinear ``X_end`` cannot make an exact end condition fail
        numerically).  Any solution it returns tends to ride the band's edges in the
        tail, which the band instants alone do not see between them; with ``calm`` the
        violation and residual are bounded by :data:`BAND_TOL` instead and the
        time-weighted ``sum |v_j - 1|`` (MV away from ``mf``) is minimised, so the MV
        returns to ``mf`` as soon as it can.
        """
        p, J, n = self.p, self.steps.size, self.X_end.shape[0]
        m = H.shape[0]
        # Variables: v (J), sigma, s+, s- (n each), and with calm d_j >= |v_j - 1| (J).
        extra = J if calm else 0
        nv = J + 1 + 2 * n + extra
        ones = np.ones((m, 1))
        A_ub = np.zeros((2 * m + 2 * extra, nv))
        A_ub[:2 * m, :J + 1] = np.block([[H, -ones], [-H, -ones]])
        b_ub = [np.full(m, 1.0 + p.band), np.full(m, -(1.0 - p.band))]
        eye = np.eye(n)
        A_eq = np.hstack([self.X_end / self.norm, np.zeros((n, 1)), -eye, eye,
                          np.zeros((n, extra))])
        if calm:
            eye_J = np.eye(J)
            A_ub[2 * m:2 * m + J, :J], A_ub[2 * m:2 * m + J, J + 1 + 2 * n:] = eye_J, -eye_J
            A_ub[2 * m + J:, :J], A_ub[2 * m + J:, J + 1 + 2 * n:] = -eye_J, -eye_J
            b_ub += [np.ones(J), -np.ones(J)]
            bounds = ([(p.v_lo, p.v_hi)] * J + [(0, BAND_TOL)] * (1 + 2 * n)
                      + [(0, None)] * J)
            cost = np.r_[np.zeros(J + 1 + 2 * n), self.steps / self.steps.sum()]
        else:
            bounds = [(p.v_lo, p.v_hi)] * J + [(0, None)] * (1 + 2 * n)
            cost = np.r_[np.zeros(J), np.ones(1 + 2 * n)]
        res = linprog(cost, A_ub=A_ub, b_ub=np.concatenate(b_ub), A_eq=A_eq,
                      b_eq=p.xi_f / self.norm, bounds=bounds, method="highs")
        if res.status != 0 or (not calm and res.fun > BAND_TOL):
            return None
        return res.x[:J]


# -- search ---------------------------------------------------------------------------

def _smallest(solve, guess: int, hi: int | None = None, limit: int = 1_000_000):
    """Smallest ``N >= 1`` with ``solve(N)`` not None, for feasibility monotone in
    ``N``: gallop from ``guess`` (down when feasible, up when not; never past ``hi``,
    known feasible), then bisect.  Returns ``(N, solve(N))``."""
    guess = max(1, guess if hi is None else min(guess, hi))
    lo, best = 0, None                      # lo: largest N known infeasible
    x = solve(guess)
    if x is not None:
        best, step = (guess, x), 1
        while best[0] > lo + 1:
            N = max(lo + 1, best[0] - step)
            x = solve(N)
            if x is None:
                lo = N
                break
            best, step = (N, x), 2 * step
    else:
        lo, step = guess, 1
        while best is None:
            N = lo + step if hi is None else min(lo + step, hi)
            if N > limit:
                raise RuntimeError(f"no feasible horizon up to {limit} steps")
            x = solve(N)
            if x is not None:
                best = (N, x)
            elif N == hi:
                raise RuntimeError(f"horizon {hi} should be feasible but is not")
            else:
                lo, step = N, 2 * step
    while best[0] - lo > 1:                 # lo infeasible, best feasible
        N = (lo + best[0]) // 2
        x = solve(N)
        if x is None:
            lo = N
        else:
            best = (N, x)
    return best


def _shortest_step(solve_h, N: int, dt: float, x_dt: np.ndarray):
    """Smallest step ``h <= dt`` for which ``solve_h(h)`` (N steps of h) is not None,
    to :data:`POLISH_REL` of ``dt``, galloping down from ``dt`` (feasible, solution
    ``x_dt``) then bisecting.  Only steps found feasible are returned:
    ``(h, solve_h(h))``."""
    hi, x_hi, k = dt, x_dt, 1
    lo = 0.0
    while k < N:
        h = dt * (N - k) / N
        x = solve_h(h)
        if x is None:
            lo = h
            break
        hi, x_hi, k = h, x, 2 * k
    while hi - lo > POLISH_REL * dt:
        h = 0.5 * (lo + hi)
        x = solve_h(h)
        if x is None:
            lo = h
        else:
            hi, x_hi = h, x
    return hi, x_hi


def _band_steps(p: _Problem, h: float, n_fine: int) -> np.ndarray:
    """Step lengths of the band grid, s: ``n_fine`` of ``h``, then the coarse tail."""
    coarse = (TAIL_SCALES - FINE_TAIL) * p.scale / COARSE_STEPS
    return np.r_[np.full(n_fine, h), np.full(COARSE_STEPS, coarse)]


class _Objective:
    """One objective's figures on the grids tried so far (finest last) and the solution
    on the finest, ``(N, step, v, more)``: ``more`` the step lengths (rest) or the
    number of fine steps of the band grid (band)."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.result = None

    @property
    def converged(self) -> bool:
        t = self.t
        return len(t) >= 2 and abs(t[-1] - t[-2]) <= REFINE_REL * t[-1]


def bound(plant, r0: float, r: float, *, band: float = 0.02,
          dt: float | None = None) -> Bound:
    """Minimum times of the change ``r0 -> r`` (PV units) from rest, within the plant's
    MV limits (see the module docstring).

    Parameters
    ----------
    plant : LinearPlant
        Read only (``A``, ``B``, ``C``, ``D``, ``dead_time``, ``pv_offset``, ``mv_min``,
        ``mv_max``, ``load``); asymptotically stable, at least one state.
    r0, r : float
        The change, PV units (``r != r0``); the MV at rest at ``r`` must lie strictly
        inside the limits.
    band : float
        Half-width of the settling band, fraction of ``|r - r0|`` (0 < band < 1).
    dt : float, optional
        Grid step, s, used without refinement (the step is still shortened for the
        horizon found); default: refined from ``settling_scale / 40``.

    Returns
    -------
    Bound

    Raises
    ------
    ValueError
        Invalid arguments, ``mf`` not strictly inside the limits, ``r0`` not at rest
        within them, or an unstable or stateless plant.
    """
    if not 0.0 < band < 1.0:
        raise ValueError(f"band must be in (0, 1) (got {band})")
    if r == r0:
        raise ValueError("r == r0: nothing to do")
    if np.atleast_2d(plant.A).size == 0:
        raise ValueError("the plant needs at least one state")
    p = _problem(plant, float(r0), float(r), float(band))
    theta = float(plant.dead_time)
    refine = dt is None
    h = p.scale / _FIRST_DIVS if refine else float(dt)
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"dt must be finite and > 0 (got {dt})")
    rest, into, finest, coarse_maps = _refined(p, theta, h, refine)
    return _assemble(p, theta, rest, into, finest, coarse_maps)


def _refined(p: _Problem, theta: float, h: float, refine: bool):
    """Both objectives on grids halved from ``h`` until each has converged (one grid
    without ``refine``): ``(rest, into, finest step, the band grids' coarse maps)``."""
    rest, into = _Objective(), _Objective()
    coarse_maps: dict = {}
    finest = h
    for _ in range(MAX_HALVINGS + 1 if refine else 1):
        # The rest horizon on this grid is needed by both objectives (it bounds the band
        # horizon and sets the band grid's length); the rest LP is cheap.
        n_rest, v = _smallest(_Rest(p, h), math.ceil((rest.t[-1] - theta) / h)
                              if rest.t else 1)
        if not rest.converged:
            step, v = _shortest_step(lambda s: _Rest(p, s)(n_rest), n_rest, h, v)
            rest.t.append(theta + n_rest * step)
            rest.result = (n_rest, step, v, np.full(n_rest, step))
        if not into.converged:
            n_fine = n_rest + int(math.ceil(FINE_TAIL * p.scale / h))
            # The figure of the coarser grid is close to this grid's: start there.
            guess = (math.ceil((into.t[-1] - theta) / h) if into.t
                     else int(0.7 * n_rest))
            N, v = _smallest(_Band(p, h, n_fine, coarse_maps), guess, hi=n_rest)
            step, v = _shortest_step(lambda s: _Band(p, s, n_fine, coarse_maps)(N), N, h, v)
            into.t.append(theta + N * step)
            into.result = (N, step, v, n_fine)
        finest = h
        if rest.converged and into.converged:
            break
        h /= 2.0
    return rest, into, finest, coarse_maps


def _assemble(p: _Problem, theta: float, rest, into, finest: float,
              coarse_maps: dict) -> Bound:
    """The :class:`Bound` of the finest grids' figures."""
    n_rest, rest_step, v_rest, _ = rest.result
    t_rest, t_band = rest.t[-1], into.t[-1]
    if t_band > t_rest:
        # The rest solution is in the band from t_rest on, so t_rest bounds t_band; a
        # band grid coarser than the rest one can miss that.
        n_band, band_step, v_band, band_steps = rest.result
        t_band = t_rest
    else:
        n_band, band_step, v_band, n_fine = into.result
        calm = _Band(p, band_step, n_fine, coarse_maps)(n_band, calm=True)
        v_band = v_band if calm is None else calm
        band_steps = _band_steps(p, band_step, n_fine)
    return Bound(t_rest=t_rest, t_band=t_band, dt=finest, rest_step=rest_step,
                 band_step=band_step, n_rest=n_rest, n_band=n_band,
                 n_tail=band_steps.size - n_band, m0=p.w0 - p.load,
                 mf=p.w0 + p.dw - p.load, dead_time=theta, rest_mv=p.mv(v_rest),
                 band_mv=p.mv(v_band), band_steps=band_steps,
                 converged=rest.converged and into.converged)
