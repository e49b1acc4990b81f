"""The supervisor's steady-state optimizer and set-point schedules.

Pure computation: no I/O, no clock.  Time is the plant's simulated time in s, passed in
by the caller, so the same objects run inside a simulation, a service or a test.

Reactor economics
-----------------
On the exothermic CSTR (method.md section 4) the supervisor picks the reactor
temperature set point ``theta`` (K) that maximises the steady profit rate ($/s)::

    P(theta) = v F (E0 - E_A(theta))           product B made, v $/mol
             - c Fc(theta)                      coolant, c $/cc
             - f F E0                           feed A, f $/mol (a constant offset)
             - h exp((E_h/R)(1/theta_h - 1/theta))   temperature-dependent cost, $/s

along the *stable high-temperature branch*, where ``E_A(theta) = F E0/(F + V k(theta))``
is the steady mass balance and ``Fc(theta) = reactor.steady_mv(theta)`` the coolant flow
holding ``theta`` at rest.

Why the last term.  On the high branch a hotter reactor converts more A *and* needs
less coolant, so with product value and coolant cost alone profit rises monotonically
with temperature and the optimum is always pinned at ``theta_max`` (or at zero
coolant), whatever the prices: no price change could ever move the set point.  Real
reactors are kept below that by something that gets worse as it gets hotter:
by-products, product degradation, coil fouling, catalyst or lining life.  It is
modelled here as an Arrhenius-rate cost (``h`` $/s at ``theta_h``, activation energy
``E_h``) whose effect on the mass balance is neglected (the plant model has A -> B
only).  Conversion is already about 97.5 % at 460 K, so the marginal product from
another kelvin is small and the coolant saving is a large share of the marginal
benefit: coolant price is what moves the optimum.

Default numbers (:class:`ReactorEconomics` defaults), chosen so that the base optimum is
the paper's operating point and a plausible price move gives the paper's +6 K change:

* ``v = 2.0`` $/mol B (revenue about 0.127 $/s, 456 $/h at 460 K);
* ``c = 1.0e-3`` $/cc coolant (1 $/L: a chilled brine whose price follows the electricity
  tariff of its refrigeration plant; about 0.005 $/s at 5.1 cc/s);
* ``h = 5.4e-3`` $/s at ``theta_h = 460`` K, ``E_h = 30000`` cal/mol (a little above the
  main reaction's 28000, as a side reaction's would be);
* ``theta_max = 475`` K, coolant flow within the reactor's 0..20 cc/s, a 10 K margin above
  the end of the stable high branch (below).

Optimum: theta = 459.98 K, Fc = 5.135 cc/s, P = 0.1162 $/s.  With the coolant three times
dearer (peak tariff, 3.0e-3 $/cc) it moves to 465.78 K, Fc = 4.227 cc/s (+5.8 K, the
paper's "about +6 K from 460 K"), P = 0.1070 $/s; coolant at 1.0e-2 $/cc pins it at
``theta_max``.

Quench margin
-------------
The high branch ends at the extinction fold (``reactor.extinction``, 434.70 K at
9.896 cc/s), but with the coil's dynamics its last few kelvin are already unstable
(an oscillatory instability; for the default reactor the stable part ends near 438.8 K,
9.58 cc/s).  :func:`stable_branch_end` finds that end from the reactor's public
``steady_states`` and ``is_stable``.  Set points are kept at least ``quench_margin``
(default 10 K) above it, because a time-optimum *downward* change holds full cooling
(20 cc/s, where only the quenched steady state exists) for part of the transient: a
model in error can undershoot the target by a few K, and a set point near the end of
the branch would then leave the high branch's basin and put the reaction out.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
from scipy.optimize import minimize_scalar

__all__ = [
    "ReactorEconomics", "OptimumResult", "BranchEnd", "stable_branch_end", "profit_rate",
    "optimize_reactor", "PriceSchedule", "ReactorOptimizer", "SetpointSchedule",
]

_GRID = 241            # coarse scan of the feasible temperature interval
_XATOL = 1e-6          # K, final tolerance of the bounded scalar search
_FC_TOL = 1e-9         # cc/s, round-off allowed on a coolant limit (theta <-> Fc inversion)
_BISECT_FC = 1e-9      # cc/s, tolerance locating the end of the stable branch


def _finite(name: str, x: float) -> float:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite (got {x})")
    return x


@dataclass(frozen=True)
class ReactorEconomics:
    """Prices and operating limits for the reactor's steady-state optimum.

    Parameters
    ----------
    product_value : float
        Value of product B, $/mol (B is made at ``F (E0 - E_A)`` mol/s).
    coolant_cost : float
        Cost of coolant, $/cc (the MV ``Fc`` is in cc/s, so the cost rate is
        ``coolant_cost * Fc`` $/s).
    feed_cost : float
        Cost of reactant A fed, $/mol (``F E0`` mol/s; a constant offset of the profit
        since the feed is fixed, kept so that the reported profit is a margin).
    degradation_cost : float
        Temperature-dependent operating cost at ``degradation_theta_ref``, $/s (>= 0).
    degradation_E : float
        Its activation energy, cal/mol (>= 0; 0 makes it a constant cost).
    degradation_theta_ref : float
        Reference temperature of ``degradation_cost``, K.
    theta_max : float
        Upper limit of the reactor temperature set point, K.
    Fc_min, Fc_max : float or None
        Coolant flow limits for the steady state, cc/s; None takes the reactor's
        ``mv_min``/``mv_max``.  Narrower limits are honoured, wider ones clipped to the
        reactor's.
    quench_margin : float
        Minimum distance of the set point above the low end of the stable high branch,
        K (>= 0; see the module docstring).
    """

    product_value: float = 2.0
    coolant_cost: float = 1.0e-3
    feed_cost: float = 0.0
    degradation_cost: float = 5.4e-3
    degradation_E: float = 30000.0
    degradation_theta_ref: float = 460.0
    theta_max: float = 475.0
    Fc_min: float | None = None
    Fc_max: float | None = None
    quench_margin: float = 10.0

    def __post_init__(self) -> None:
        for name in ("product_value", "coolant_cost", "feed_cost", "degradation_cost",
                     "degradation_E", "degradation_theta_ref", "theta_max",
                     "quench_margin"):
            _finite(name, getattr(self, name))
        for name in ("Fc_min", "Fc_max"):
            v = getattr(self, name)
            if v is not None:
                _finite(name, v)
        if self.degradation_cost < 0 or self.degradation_E < 0:
            raise ValueError("degradation_cost and degradation_E must be >= 0")
        if self.degradation_theta_ref <= 0 or self.theta_max <= 0:
            raise ValueError("temperatures are absolute (K) and must be > 0")
        if self.quench_margin < 0:
            raise ValueError(f"quench_margin must be >= 0 (got {self.quench_margin})")
        if (self.Fc_min is not None and self.Fc_max is not None
                and self.Fc_min > self.Fc_max):
            raise ValueError(f"need Fc_min <= Fc_max (got {self.Fc_min}, {self.Fc_max})")

    def with_prices(self, product_value: float, coolant_cost: float) -> "ReactorEconomics":
        """A copy with new product value ($/mol) and coolant cost ($/cc)."""
        return replace(self, product_value=float(product_value),
                       coolant_cost=float(coolant_cost))


@dataclass(frozen=True)
class BranchEnd:
    """Low end of the stable high-temperature branch.

    Attributes
    ----------
    theta, Fc : float
        Lowest stable temperature on the high branch (K) and its coolant flow (cc/s).
    theta_top, Fc_top : float
        The branch's hot end, at the reactor's minimum coolant flow (K, cc/s).
    fold : tuple of float or None
        ``reactor.extinction``: ``(Fc, theta)`` of the extinction fold, or None.
    limited_by : str
        ``"fold"`` (stable up to the fold), ``"instability"`` (an unstable stretch
        before it) or ``"Fc_max"`` (the reactor's coolant limit comes first).
    """

    theta: float
    Fc: float
    theta_top: float
    Fc_top: float
    fold: tuple[float, float] | None
    limited_by: str


@dataclass(frozen=True)
class OptimumResult:
    """Outcome of :func:`optimize_reactor`.

    Attributes
    ----------
    status : str
        ``"optimal"``, ``"infeasible"`` (no admissible steady state) or ``"failed"`` (the
        search found no admissible point, or its answer failed the final stability
        check).  Only ``"optimal"`` results carry numbers below.
    reason : str
        One line saying why (the active constraint, or what is infeasible).
    theta_sp : float or None
        Reactor temperature set point, K.
    Fc : float or None
        Coolant flow at rest at ``theta_sp``, cc/s.
    E_A, thetac : float or None
        Steady reactant concentration (mol/cc) and coil outlet temperature (K).
    profit : float or None
        Profit rate, $/s.
    revenue, coolant_rate, feed_rate, degradation_rate : float or None
        Its parts, $/s (profit = revenue - coolant_rate - feed_rate - degradation_rate).
    active : str or None
        Active constraint: ``"theta_max"``, ``"Fc_min"``, ``"Fc_max"``,
        ``"quench_margin"`` or None (interior optimum).
    branch : str
        Always ``"high"``.
    stable : bool
        ``reactor.is_stable`` at the optimum (True for every ``"optimal"`` result).
    theta_bounds : tuple of float or None
        Admissible set-point interval searched, K.
    quench_distance_K, quench_distance_Fc : float or None
        Distance from the low end of the stable branch: ``theta_sp - end.theta`` (K) and
        ``end.Fc - Fc`` (cc/s).
    product_value, coolant_cost : float
        The prices used, $/mol and $/cc.
    branch_end : BranchEnd or None
        The stable branch's ends.
    """

    status: str
    reason: str
    theta_sp: float | None = None
    Fc: float | None = None
    E_A: float | None = None
    thetac: float | None = None
    profit: float | None = None
    revenue: float | None = None
    coolant_rate: float | None = None
    feed_rate: float | None = None
    degradation_rate: float | None = None
    active: str | None = None
    branch: str = "high"
    stable: bool = False
    theta_bounds: tuple[float, float] | None = None
    quench_distance_K: float | None = None
    quench_distance_Fc: float | None = None
    product_value: float = math.nan
    coolant_cost: float = math.nan
    branch_end: BranchEnd | None = None

    @property
    def ok(self) -> bool:
        """True when the result carries an admissible optimum."""
        return self.status == "optimal"


# -- the stable high branch ------------------------------------------------------------

def _high_state(reactor, Fc: float):
    """Highest steady state at ``Fc`` cc/s (the high branch while ``Fc`` is below the
    fold)."""
    return reactor.steady_states(Fc)[-1]


def stable_branch_end(reactor) -> BranchEnd | None:
    """Locate the low end of the reactor's stable high-temperature branch.

    Walks the highest steady state from the reactor's minimum coolant flow towards the
    fold (or ``mv_max`` when it comes first, or when there is no fold) and bisects in
    ``Fc`` on ``reactor.is_stable`` at the first loss of stability.  Uses only the
    reactor's public ``steady_states``, ``is_stable``, ``extinction`` and MV limits.

    Parameters
    ----------
    reactor : plant_sim.reactor.Reactor

    Returns
    -------
    BranchEnd or None
        None when the high branch is not stable even at the minimum coolant flow.
    """
    fold = getattr(reactor, "extinction", None)
    lo_fc = float(reactor.mv_min)
    top = _high_state(reactor, lo_fc)
    if not reactor.is_stable(top, lo_fc):
        return None
    if fold is not None and fold[0] <= lo_fc:
        return None                     # the reaction cannot stay lit at any allowed flow
    cap, cap_kind = float(reactor.mv_max), "Fc_max"
    if fold is not None and fold[0] < cap:
        cap, cap_kind = float(fold[0]), "fold"

    def ok(Fc: float) -> bool:
        ss = _high_state(reactor, Fc)
        on_branch = fold is None or ss.theta >= fold[1]
        return on_branch and reactor.is_stable(ss, Fc)

    # The last 1e-9 of the way to the fold the high and middle roots merge numerically,
    # so the walk stops just short of it.
    hi_fc = cap - 1e-9 * max(1.0, cap) if cap_kind == "fold" else cap
    grid = np.linspace(lo_fc, hi_fc, 65)
    a = lo_fc
    for b in grid[1:]:
        if not ok(b):
            break
        a = b
    else:
        ss = _high_state(reactor, hi_fc)
        return BranchEnd(float(ss.theta), float(hi_fc), float(top.theta), lo_fc, fold,
                         cap_kind)
    while b - a > _BISECT_FC:           # a stable, b not
        m = 0.5 * (a + b)
        if ok(m):
            a = m
        else:
            b = m
    ss = _high_state(reactor, a)
    return BranchEnd(float(ss.theta), float(a), float(top.theta), lo_fc, fold,
                     "instability")


# -- objective ------------------------------------------------------------------------

def _steady_EA(p, theta: float) -> float:
    """Steady reactant concentration at ``theta`` K (mol/cc): ``F(E0 - E_A) = V k E_A``."""
    k = p.k0 * math.exp(-p.E / (p.R * theta))
    return p.F * p.E0 / (p.F + p.V * k)


def _parts(reactor, econ: ReactorEconomics, theta: float, Fc: float):
    """Revenue, coolant, feed and degradation rates ($/s) at ``theta`` K, ``Fc`` cc/s."""
    p = reactor.p
    EA = _steady_EA(p, theta)
    revenue = econ.product_value * p.F * (p.E0 - EA)
    coolant = econ.coolant_cost * Fc
    feed = econ.feed_cost * p.F * p.E0
    degr = econ.degradation_cost * math.exp(
        econ.degradation_E / p.R * (1.0 / econ.degradation_theta_ref - 1.0 / theta))
    return EA, revenue, coolant, feed, degr


def profit_rate(reactor, econ: ReactorEconomics, theta: float) -> float | None:
    """Steady profit rate ($/s) with the reactor at rest at ``theta`` K on the stable high
    branch; None when no admissible coolant flow holds it there.

    Ignores ``theta_max`` and the quench margin (so that tests can probe past them) but
    honours the coolant limits of ``econ`` and of the reactor.
    """
    theta = float(theta)
    if not math.isfinite(theta):
        return None
    Fc = reactor.steady_mv(theta)
    if Fc is None:
        return None
    fmin, fmax = _fc_limits(reactor, econ)
    if not fmin - _FC_TOL <= Fc <= fmax + _FC_TOL:
        return None
    _, rev, cool, feed, degr = _parts(reactor, econ, theta, Fc)
    return rev - cool - feed - degr


def _fc_limits(reactor, econ: ReactorEconomics) -> tuple[float, float]:
    fmin = float(reactor.mv_min) if econ.Fc_min is None else max(econ.Fc_min, reactor.mv_min)
    fmax = float(reactor.mv_max) if econ.Fc_max is None else min(econ.Fc_max, reactor.mv_max)
    return fmin, fmax


# -- the optimum ----------------------------------------------------------------------

def optimize_reactor(reactor, econ: ReactorEconomics | None = None, *,
                     branch_end: BranchEnd | None = None) -> OptimumResult:
    """Most profitable temperature set point on the reactor's stable high branch.

    The decision variable is the temperature ``theta``; the coolant flow follows as
    ``reactor.steady_mv(theta)``.  The admissible interval is::

        max(end.theta + quench_margin, theta at Fc_max) <= theta
            <= min(theta_max, theta at Fc_min)

    (on the high branch the temperature falls as the coolant flow rises).  It is scanned
    on a grid, so a profit curve with several local maxima is still handled, and the best
    grid point is refined with scipy's bounded scalar minimisation; an end of the
    interval is taken, and its constraint reported active, when it is at least as good.
    The answer is checked against ``reactor.steady_states`` and ``reactor.is_stable``.

    Parameters
    ----------
    reactor : plant_sim.reactor.Reactor
    econ : ReactorEconomics, optional
        Prices and limits (default: :class:`ReactorEconomics()`).
    branch_end : BranchEnd, optional
        Precomputed :func:`stable_branch_end` of this reactor (saves its search).

    Returns
    -------
    OptimumResult
        Never raises for an infeasible configuration: ``status`` says what happened.
    """
    econ = econ or ReactorEconomics()
    priced = dict(product_value=econ.product_value, coolant_cost=econ.coolant_cost)
    end = branch_end if branch_end is not None else stable_branch_end(reactor)
    if end is None:
        return OptimumResult("infeasible", "the high-temperature branch is not stable "
                             "at any allowed coolant flow", **priced)
    try:
        fmin, fmax = _fc_limits(reactor, econ)
        (lo_name, lo), (hi_name, hi) = _interval(reactor, econ, end, fmin, fmax)
        best = _best_theta(reactor, econ, lo, hi)
        return _optimum(reactor, econ, end, best, (lo_name, lo), (hi_name, hi), fmin, fmax,
                        priced)
    except _NoOptimum as e:
        return OptimumResult(e.status, e.reason, branch_end=end, **e.extra, **priced)


class _NoOptimum(Exception):
    """The search ends without an optimum: ``status`` and ``reason`` of the result."""

    def __init__(self, status: str, reason: str, **extra) -> None:
        super().__init__(reason)
        self.status, self.reason, self.extra = status, reason, extra


def _interval(reactor, econ, end, fmin: float, fmax: float):
    """``((lo constraint, lo K), (hi constraint, hi K))``: the admissible temperatures
    on the stable high branch (on it the temperature falls as the coolant flow rises)."""
    if fmin > fmax:
        raise _NoOptimum("infeasible", f"coolant limits do not overlap the reactor's "
                         f"{reactor.mv_min:g}..{reactor.mv_max:g} cc/s")
    if fmin > end.Fc:
        raise _NoOptimum("infeasible", f"Fc_min = {fmin:g} cc/s is beyond the end of "
                         f"the stable high branch ({end.Fc:.4g} cc/s, {end.theta:.2f} K)")
    lows = [("quench_margin", end.theta + econ.quench_margin)]
    if fmax < end.Fc:
        lows.append(("Fc_max", float(_high_state(reactor, fmax).theta)))
    highs = [("theta_max", econ.theta_max)]
    highs.append(("Fc_min", end.theta_top if fmin <= end.Fc_top
                  else float(_high_state(reactor, fmin).theta)))
    lo_name, lo = max(lows, key=lambda c: c[1])
    hi_name, hi = min(highs, key=lambda c: c[1])
    if lo > hi + 1e-9:
        raise _NoOptimum(
            "infeasible",
            f"no admissible set point: {lo_name} needs theta >= {lo:.3f} K but "
            f"{hi_name} needs theta <= {hi:.3f} K (stable high branch "
            f"{end.theta:.2f}..{end.theta_top:.2f} K, quench margin "
            f"{econ.quench_margin:g} K)", theta_bounds=(lo, hi))
    return (lo_name, lo), (hi_name, max(hi, lo))   # equal limits meeting up to round-off


def _best_theta(reactor, econ, lo: float, hi: float) -> float:
    """The most profitable admissible temperature in [lo, hi], K: a grid scan (several
    local maxima are still handled), the best point refined by a bounded Brent search,
    an end of the interval taken when it is at least as good."""
    def neg(theta: float) -> float:
        v = profit_rate(reactor, econ, theta)
        return math.inf if v is None else -v

    if hi - lo < _XATOL:
        cands = [lo]
    else:
        grid = np.linspace(lo, hi, _GRID)
        vals = np.array([neg(t) for t in grid])
        if not np.isfinite(vals).any():
            raise _NoOptimum("failed", "no admissible steady state found on the "
                             f"interval {lo:.3f}..{hi:.3f} K", theta_bounds=(lo, hi))
        i = int(np.argmin(vals))
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, _GRID - 1)]
        res = minimize_scalar(neg, bounds=(a, b), method="bounded",
                              options={"xatol": _XATOL})
        cands = [float(res.x), float(grid[i]), lo, hi]
    # Ends last in the tie-break: an end as good as the interior point is the answer
    # (Brent's bounded search never evaluates the bounds themselves).
    best = min(cands, key=lambda t: (neg(t), 0 if t in (lo, hi) else 1))
    if not math.isfinite(neg(best)):
        raise _NoOptimum("failed", f"the optimum search found no admissible steady "
                         f"state near {best:.3f} K", theta_bounds=(lo, hi))
    return best


def _optimum(reactor, econ, end, best, low, high, fmin, fmax, priced) -> OptimumResult:
    """The result at temperature ``best``, checked against the reactor's steady state
    and its stability; ``low``/``high``: (constraint, K) of the interval's ends."""
    (lo_name, lo), (hi_name, hi) = low, high
    active = None
    if best - lo <= 10 * _XATOL:
        active = lo_name
    elif hi - best <= 10 * _XATOL:
        active = hi_name
    Fc = min(max(float(reactor.steady_mv(best)), fmin), fmax)
    ss = _high_state(reactor, Fc)
    stable = reactor.is_stable(ss, Fc)
    if not stable or abs(ss.theta - best) > 1e-5:
        raise _NoOptimum("failed", f"check failed at {best:.4f} K, {Fc:.5f} cc/s: "
                         f"steady state {ss.theta:.4f} K, stable={stable}",
                         theta_bounds=(lo, hi))
    EA, rev, cool, feed, degr = _parts(reactor, econ, best, Fc)
    why = ("interior optimum" if active is None
           else f"at the {active} constraint ({best:.3f} K)")
    return OptimumResult(
        "optimal", why, theta_sp=best, Fc=Fc, E_A=EA, thetac=float(ss.thetac),
        profit=rev - cool - feed - degr, revenue=rev, coolant_rate=cool, feed_rate=feed,
        degradation_rate=degr, active=active, stable=True, theta_bounds=(lo, hi),
        quench_distance_K=best - end.theta, quench_distance_Fc=end.Fc - Fc,
        branch_end=end, **priced)


# -- schedules ------------------------------------------------------------------------

def _check_time(t: float) -> float:
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"time must be finite (got {t})")
    return t


def _check_increasing(times: Sequence[float], what: str) -> None:
    for a, b in zip(times[:-1], times[1:]):
        if not b > a:
            raise ValueError(f"{what} times must be strictly increasing (got {a}, {b})")


class PriceSchedule:
    """Product value and coolant cost as piecewise-constant functions of simulated time.

    Parameters
    ----------
    entries : sequence of (t_start, product_value, coolant_cost)
        ``t_start`` s (strictly increasing), product value $/mol, coolant cost $/cc.
        Each entry holds from its ``t_start`` to the next one's; before the first
        ``t_start`` the first entry's prices apply (a schedule normally starts at 0).
    """

    def __init__(self, entries: Sequence[tuple[float, float, float]]) -> None:
        rows = [(_finite("t_start", t), _finite("product_value", v),
                 _finite("coolant_cost", c)) for t, v, c in entries]
        if not rows:
            raise ValueError("a price schedule needs at least one entry")
        self._t = [r[0] for r in rows]
        _check_increasing(self._t, "price schedule")
        self.entries: tuple[tuple[float, float, float], ...] = tuple(rows)

    def at(self, t: float) -> tuple[float, float]:
        """``(product_value $/mol, coolant_cost $/cc)`` in force at time ``t`` s."""
        i = max(bisect.bisect_right(self._t, _check_time(t)) - 1, 0)
        return self.entries[i][1], self.entries[i][2]

    def economics(self, base: ReactorEconomics, t: float) -> ReactorEconomics:
        """``base`` with the prices in force at ``t`` s."""
        return base.with_prices(*self.at(t))

    def __len__(self) -> int:
        return len(self.entries)


class ReactorOptimizer:
    """Periodic re-optimisation of the reactor set point as prices follow a schedule.

    Every ``period`` s of simulated time (aligned on ``t0 + k period``; the first call to
    :meth:`update` solves at once) the optimum is re-solved with the prices then in force.
    A new set point is published only when it differs from the current one by more than
    ``deadband`` K: small moves of the optimum (and numerical jitter) would otherwise
    start a bang-bang transient for a negligible gain.  The current set point is compared
    with the *published* value, so a slow drift is published once it has built up.

    Parameters
    ----------
    reactor : plant_sim.reactor.Reactor
        Its steady-state model (only public methods are used; it is not stepped).
    econ : ReactorEconomics, optional
        Limits and default prices.
    prices : PriceSchedule, optional
        Price schedule; None keeps ``econ``'s prices.
    period : float
        Re-solve period, s (> 0).
    deadband : float
        Smallest set-point move published, K (>= 0).
    current : float, optional
        Set point in force at start, K (e.g. the plant's initial one); None publishes
        the first feasible optimum whatever it is.
    t0 : float
        Origin of the re-solve grid, s.
    """

    def __init__(self, reactor, econ: ReactorEconomics | None = None,
                 prices: PriceSchedule | None = None, *, period: float = 3600.0,
                 deadband: float = 0.5, current: float | None = None,
                 t0: float = 0.0) -> None:
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be > 0 s (got {period})")
        if not (math.isfinite(deadband) and deadband >= 0):
            raise ValueError(f"deadband must be >= 0 K (got {deadband})")
        self.reactor = reactor
        self.econ = econ or ReactorEconomics()
        self.prices = prices
        self.period = float(period)
        self.deadband = float(deadband)
        self.t0 = _check_time(t0)
        self.current: float | None = None if current is None else _finite("current", current)
        self.result: OptimumResult | None = None
        self.next_due: float | None = None      # None: solve at the first update
        self.n_solves = 0
        self._last_t: float | None = None
        self.branch_end = stable_branch_end(reactor)  # the branch does not move with prices

    def economics_at(self, t: float) -> ReactorEconomics:
        """Economics in force at ``t`` s."""
        return self.econ if self.prices is None else self.prices.economics(self.econ, t)

    def solve(self, t: float) -> OptimumResult:
        """Re-solve now with the prices at ``t`` s (does not publish)."""
        self.result = optimize_reactor(self.reactor, self.economics_at(t),
                                       branch_end=self.branch_end)
        self.n_solves += 1
        return self.result

    def update(self, t: float) -> float | None:
        """Advance to simulated time ``t`` s (non-decreasing between calls).

        Returns
        -------
        float or None
            The new set point (K) when a re-solve is due and its optimum moved by more
            than the dead band; otherwise None (including an infeasible re-solve, which
            keeps the current set point; see :attr:`result`).
        """
        t = _check_time(t)
        if self._last_t is not None and t < self._last_t:
            raise ValueError(f"time went backwards ({self._last_t} -> {t} s)")
        self._last_t = t
        if self.next_due is not None and t < self.next_due:
            return None
        res = self.solve(t)
        # Next grid point strictly after t: a late call does not bunch re-solves up.
        self.next_due = self.t0 + (math.floor((t - self.t0) / self.period) + 1) * self.period
        if not res.ok:
            return None
        if self.current is not None and abs(res.theta_sp - self.current) <= self.deadband:
            return None
        self.current = res.theta_sp
        return self.current


class SetpointSchedule:
    """A list of timed set points (or, for the water tank, outlet-temperature demands).

    Parameters
    ----------
    entries : sequence of (t, value)
        Time s (strictly increasing) and value in the plant's PV units.

    Notes
    -----
    :meth:`update` returns each value once, at the first call at or after its time.
    When a call comes after several entries have come due (a coarse caller), only the
    latest is returned: the earlier ones were superseded before they could act.
    """

    def __init__(self, entries: Sequence[tuple[float, float]]) -> None:
        rows = [(_finite("t", t), _finite("value", v)) for t, v in entries]
        self._t = [r[0] for r in rows]
        _check_increasing(self._t, "set-point schedule")
        self.entries: tuple[tuple[float, float], ...] = tuple(rows)
        self._next = 0                  # index of the first entry not yet returned
        self.current: float | None = None
        self._last_t: float | None = None

    def update(self, t: float) -> float | None:
        """The value newly due at ``t`` s (non-decreasing between calls), else None."""
        t = _check_time(t)
        if self._last_t is not None and t < self._last_t:
            raise ValueError(f"time went backwards ({self._last_t} -> {t} s)")
        self._last_t = t
        j = bisect.bisect_right(self._t, t)
        if j <= self._next:
            return None
        self._next = j
        self.current = self.entries[j - 1][1]
        return self.current

    @property
    def next_time(self) -> float | None:
        """Time of the next value not yet returned, s (None when done)."""
        return self._t[self._next] if self._next < len(self._t) else None

    @property
    def done(self) -> bool:
        """True when every value has been returned (or superseded)."""
        return self._next >= len(self._t)

    def __len__(self) -> int:
        return len(self.entries)
