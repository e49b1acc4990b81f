"""The exothermic CSTR with a cooling coil (method.md section 4, paper Eqs 20-24).

First-order irreversible A -> B, ``k(theta) = k0 exp(-E/(R theta))``::

    V dE_A/dt          = F (E0 - E_A) - V k E_A
    V rho C dtheta/dt  = F rho C (theta0 - theta) + (-dH) V k E_A - Q
    Vc rhoc cc dthetac/dt = Fc rhoc cc (thetac0 - thetac) + Q
    Q = UA * LMTD(theta - thetac0, theta - thetac)

``E_A`` mol/cc, temperatures K, times s, ``Q`` cal/s, the MV ``Fc`` (coolant flow) cc/s.
The PV is the *measured* temperature: ``theta`` through the second-order Pade
approximant of a dead time ``D`` (6 s), ``(1 - D/2 s + D^2/12 s^2)/(1 + D/2 s + D^2/12 s^2)``,
realised with two states ``p1 = z``, ``p2 = z'`` where ``D^2/12 z'' + D/2 z' + z = theta``
and ``pv = theta - D p2``.  State vector: ``[E_A, theta, thetac, p1, p2]`` (mol/cc, K,
K, K, K/s).  The process gain is negative (more coolant, lower temperature).

Log-mean temperature difference
-------------------------------
``LMTD(x, y) = (x - y)/ln(x/y)`` with ``x = theta - thetac0`` (coil inlet end) and
``y = theta - thetac`` (outlet end).  :func:`lmtd` guards it:

* ``x`` close to ``y`` (the 0/0 at ``thetac = thetac0``): with ``m = (x + y)/2`` and
  ``r = (x - y)/(x + y)``, ``LMTD = m r/artanh(r) = m (1 - r^2/3 - 4 r^4/45 - ...)``, used
  for ``|r| < 1e-3`` (truncation error < 1e-19 relative); the series is even in ``r``, so
  ``x`` and ``y`` crossing each other is smooth.
* One difference near zero (coil outlet at the reactor temperature, ``y -> 0+``): the
  log mean tends to 0 but with unbounded slope, and with no coolant flow the outlet
  tracks the reactor to ~1e-17 K, below float resolution, so any integrator chatters
  across ``y = 0``.  Where ``min(x, y) <= delta max(x, y)`` (``delta = 1e-6``) the log
  mean is replaced by its chord ``kappa min(x, y)``, ``kappa = (1 - delta)/(delta
  ln(1/delta))`` (continuous at the switch).  It changes the model only while the coil
  outlet is within ``1e-6 (theta - thetac0)`` (~2e-4 K) of the reactor, i.e. for
  ``Fc`` below about 0.5 cc/s; the steady-state formulas below use the same rule.
* Opposite signs (the coil outlet hotter than the reactor, which the coil formula does
  not cover): ``kappa (x + y) x y/(x - y)^2``, which joins the chord with matching value
  and slope on both axes (heat then flows back into the reactor).  Both negative
  (reactor colder than the coolant at both ends): ``-LMTD(-x, -y)``.
* So ``Q`` is continuous and Lipschitz everywhere, symmetric in ``x, y`` and never NaN.

Integration
-----------
RODAS4 (Hairer & Wanner, Solving ODEs II, sec. IV.7): a 6-stage, order 4(3), L-stable,
stiffly accurate Rosenbrock method with the analytic Jacobian and step-size control,
carrying its step size from one :meth:`Reactor.step` to the next.  The problem is stiff
where the reaction runs hot (``k`` about 17 1/s near 525 K) and, by far the most, where
the coil outlet approaches the reactor temperature (the chord's slope makes a coil mode
of about -5600 1/s), which is what the zero-coolant half of a bang-bang sequence does.
The tests hold a 300 s bang-bang run at the default ``rtol = 1e-7`` to within 1e-4 K of
scipy's Radau at ``rtol = 1e-10`` (the agreement measured is in the README).

Steady states
-------------
At rest the coil gives ``thetac = theta - (theta - thetac0) exp(-UA/(Fc rhoc cc))``
(or the chord's equivalent when that ratio is below ``delta``) and
``E_A = F E0/(F + V k)``, so steady states are the roots of one equation in ``theta``
(heat generated = heat removed).  Every root is bracketed: the critical points of that
function split the temperature range into monotone pieces, each holding at most one root.
The *high branch* is the part of the steady-state curve above the extinction fold (the
largest coolant flow at which the reaction can stay lit); it is the operating branch.

Load
----
The plant's unmeasured load is the feed temperature ``theta0``: ``set_load(v)`` makes it
the nominal ``params.theta0 + v`` K (:attr:`Reactor.p` is then the parameters in force).
Steady states, the extinction fold and the stability checks all follow the feed
temperature now (each cached per feed temperature).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import NamedTuple

import numpy as np
from scipy.linalg.lapack import dgetrf, dgetrs
from scipy.optimize import brentq, minimize_scalar

from .base import Plant, Scenario

__all__ = ["CSTRParams", "SteadyState", "Reactor", "lmtd"]

_SERIES_R = 1e-3   # |r| below which the LMTD series is used
# LMTD taper (module docstring): chord _KAPPA * min(x, y) where min <= _DELTA * max.
_DELTA = 1e-6
_KAPPA = (1.0 - _DELTA) / (_DELTA * math.log(1.0 / _DELTA))


@dataclass(frozen=True)
class CSTRParams:
    """Physical constants of the reactor (method.md section 4), cgs-calorie units.

    ``neg_dH`` is ``-dH`` (cal/mol, > 0 for an exothermic reaction); ``pade_delay`` the
    dead time approximated in the measurement, s.
    """

    k0: float = 7.86e12        # 1/s
    E: float = 28000.0         # cal/mol
    R: float = 1.987           # cal/(mol K)
    V: float = 1000.0          # cc
    E0: float = 6.5e-3         # mol/cc, feed concentration
    F: float = 10.0            # cc/s, feed flow
    rho: float = 1.0           # g/cc
    C: float = 1.0             # cal/(g K)
    theta0: float = 350.0      # K, feed temperature
    neg_dH: float = 27000.0    # cal/mol
    UA: float = 7.0            # cal/(s K)
    thetac0: float = 300.0     # K, coolant inlet temperature
    Vc: float = 100.0          # cc, coil holdup
    rhoc: float = 1.0          # g/cc
    cc: float = 1.0            # cal/(g K)
    pade_delay: float = 6.0    # s


class SteadyState(NamedTuple):
    """A steady state: reactor and coolant temperatures (K), concentration (mol/cc)."""

    theta: float
    thetac: float
    E_A: float


def _lmtd3(x: float, y: float) -> tuple[float, float, float]:
    """Guarded log mean of ``x`` and ``y`` and its partial derivatives (module docstring)."""
    if x >= 0.0 and y >= 0.0:
        lo, hi = (x, y) if x <= y else (y, x)
        if lo <= _DELTA * hi:                     # taper (also the origin)
            return _KAPPA * lo, (_KAPPA if x <= y else 0.0), (0.0 if x <= y else _KAPPA)
        s = x + y
        r = (x - y) / s
        if abs(r) < _SERIES_R:
            r2 = r * r
            g = 1.0 - r2 / 3.0 - 4.0 * r2 * r2 / 45.0          # r / artanh(r)
            dg = -2.0 * r / 3.0 - 16.0 * r * r2 / 45.0
            return 0.5 * s * g, 0.5 * g + dg * y / s, 0.5 * g - dg * x / s
        ln = math.log(x / y)
        d = x - y
        return d / ln, 1.0 / ln - d / (x * ln * ln), -1.0 / ln + d / (y * ln * ln)
    if x <= 0.0 and y <= 0.0:
        L, Lx, Ly = _lmtd3(-x, -y)
        return -L, Lx, Ly
    d = x - y                                     # opposite signs: blend (docstring)
    d3 = d * d * d
    return (_KAPPA * (x + y) * x * y / (d * d),
            -_KAPPA * y * y * (3.0 * x + y) / d3, _KAPPA * x * x * (x + 3.0 * y) / d3)


def lmtd(x: float, y: float) -> float:
    """Guarded log-mean temperature difference of end differences ``x``, ``y`` (K)."""
    return _lmtd3(float(x), float(y))[0]


# RODAS4 in the form y_new = y + sum m_j K_j, (I/(h gamma) - J) K_i = f(y + sum a_ij K_j)
# + sum c_ij K_j / h; stiffly accurate (m = last row of a, plus K6) with error K6.
_GAMMA = 0.25
_A = ((), (1.544,),
      (0.9466785280815826, 0.2557011698983284),
      (3.314825187068521, 2.896124015972201, 0.9986419139977817),
      (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950),
      (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 1.0))
_C = ((), (-5.6688,),
      (-2.430093356833875, -0.2063599157091915),
      (-0.1073529058151375, -9.594562251023355, -20.47028614809616),
      (7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160),
      (8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
       -6.058818238834054))
# Absolute tolerance per state, in units of rtol: mol/cc, K, K, K, K/s.
_ATOL_SCALE = np.array([1e-5, 1.0, 1.0, 1.0, 0.1])


class Reactor(Plant):
    """Nonlinear exothermic CSTR with cooling coil (see the module docstring).

    Parameters
    ----------
    r0, r : float
        Scenario set-point change, K (measured reactor temperature).
    dt, duration : float
        Scenario sample period and run length, s.
    mv_min, mv_max : float
        Coolant flow limits, cc/s.
    params : CSTRParams, optional
        Physical constants (default: method.md's).
    rtol : float
        Integrator relative tolerance (absolute tolerances scale with it).
    mv0 : float, optional
        Coolant flow at rest after construction, cc/s; default the one holding ``r0`` on
        the high branch (the middle of the MV range when none does).
    name : str
        Catalogue name.
    """

    pv_name, pv_units = "reactor temperature", "K"
    mv_name, mv_units = "coolant flow", "cc/s"
    load_name, load_units = "feed temperature", "K"

    def __init__(self, *, r0: float = 460.006, r: float = 466.0, dt: float = 1.0,
                 duration: float = 600.0, mv_min: float = 0.0, mv_max: float = 20.0,
                 params: CSTRParams | None = None, rtol: float = 1e-7,
                 mv0: float | None = None, name: str = "reactor") -> None:
        super().__init__()
        self._check_limits(mv_min, mv_max)
        if not (0 <= mv_min and math.isfinite(mv_max)):
            raise ValueError("coolant flow limits must be finite and >= 0")
        if not (math.isfinite(r0) and math.isfinite(r) and 0 < dt < math.inf
                and 0 < duration < math.inf):
            raise ValueError("need finite r0, r and finite dt, duration > 0")
        if not 1e-13 <= rtol <= 1e-2:
            raise ValueError(f"rtol must be in [1e-13, 1e-2] (got {rtol})")
        self.p = p = params or CSTRParams()
        self._p0 = p                              # nominal: the load is theta0's offset
        if not (p.pade_delay > 0 and p.V > 0 and p.Vc > 0 and p.UA > 0 and p.F > 0):
            raise ValueError("need V, Vc, UA, F and pade_delay > 0")
        self.name = name
        self.mv_min, self.mv_max = float(mv_min), float(mv_max)
        self.scenario = Scenario(float(r0), float(r), float(dt), float(duration))
        self.rtol = float(rtol)
        self._atol = self.rtol * _ATOL_SCALE
        self._pade = (p.pade_delay / 2.0, p.pade_delay ** 2 / 12.0)
        self._ss_cache: dict[tuple, list[tuple[SteadyState, bool]]] = {}
        self._fold_cache: dict[float, tuple[float, float] | None] = {}
        self.n_steps = self.n_rejected = 0       # integrator statistics since reset
        self.reset(self._rest_mv(mv0))

    # -- model --------------------------------------------------------------------------

    def rhs(self, x, Fc: float) -> np.ndarray:
        """Time derivative of the state ``x = [E_A, theta, thetac, p1, p2]`` at coolant
        flow ``Fc`` cc/s (no clipping here)."""
        p = self.p
        EA, th, thc, p1, p2 = np.asarray(x, dtype=float).tolist()
        rate = p.k0 * math.exp(-p.E / (p.R * th)) * EA              # mol/(cc s)
        Q = p.UA * _lmtd3(th - p.thetac0, th - thc)[0]
        a1, a2 = self._pade
        return np.array([
            p.F / p.V * (p.E0 - EA) - rate,
            (p.F * p.rho * p.C * (p.theta0 - th) + p.neg_dH * p.V * rate - Q)
            / (p.V * p.rho * p.C),
            (Fc * p.rhoc * p.cc * (p.thetac0 - thc) + Q) / (p.Vc * p.rhoc * p.cc),
            p2,
            (th - p1 - a1 * p2) / a2])

    def jacobian(self, x, Fc: float) -> np.ndarray:
        """Analytic Jacobian of :meth:`rhs` with respect to the state, shape (5, 5)."""
        p = self.p
        EA, th, thc = float(x[0]), float(x[1]), float(x[2])
        k = p.k0 * math.exp(-p.E / (p.R * th))
        dk = k * p.E / (p.R * th * th)
        _, Lx, Ly = _lmtd3(th - p.thetac0, th - thc)
        dQ_dth, dQ_dthc = p.UA * (Lx + Ly), -p.UA * Ly
        hr, hc = p.V * p.rho * p.C, p.Vc * p.rhoc * p.cc
        a1, a2 = self._pade
        J = np.zeros((5, 5))
        J[0, 0], J[0, 1] = -p.F / p.V - k, -dk * EA
        J[1, 0] = p.neg_dH * p.V * k / hr
        J[1, 1] = (-p.F * p.rho * p.C + p.neg_dH * p.V * dk * EA - dQ_dth) / hr
        J[1, 2] = -dQ_dthc / hr
        J[2, 1] = dQ_dth / hc
        J[2, 2] = (-Fc * p.rhoc * p.cc + dQ_dthc) / hc
        J[3, 4] = 1.0
        J[4, 1], J[4, 3], J[4, 4] = 1.0 / a2, -1.0 / a2, -a1 / a2
        return J

    @property
    def extinction(self) -> tuple[float, float] | None:
        """``(Fc, theta)`` (cc/s, K) of the extinction fold at the feed temperature now,
        or None when the steady-state curve has no fold."""
        key = self.p.theta0
        if key not in self._fold_cache:
            if len(self._fold_cache) > 16:
                self._fold_cache.clear()
            self._fold_cache[key] = self._extinction()
        return self._fold_cache[key]

    def _apply_load(self, value: float) -> None:
        self.p = replace(self._p0, theta0=self._p0.theta0 + value)

    def _k(self, th):
        return self.p.k0 * np.exp(-self.p.E / (self.p.R * th))

    def _removal(self, Fc: float) -> float:
        """Steady coil heat removal per K of ``theta - thetac0``, cal/(s K):
        ``Fc rhoc cc (1 - exp(-UA/(Fc rhoc cc)))``, increasing from 0 towards UA."""
        w = Fc * self.p.rhoc * self.p.cc
        return w * (1.0 - self._coil_ratio(w))

    def _coil_ratio(self, w: float) -> float:
        """Steady ``y/x = (theta - thetac)/(theta - thetac0)`` for coolant heat capacity
        flow ``w`` cal/(s K): ``exp(-UA/w)``, or where that is below the LMTD taper, the
        taper's own steady state ``w/(w + UA kappa)`` (continuous at the switch)."""
        if w <= 0:
            return 0.0
        rho = math.exp(-self.p.UA / w)
        return rho if rho >= _DELTA else w / (w + self.p.UA * _KAPPA)

    def _balance(self, th, Fc: float):
        """Steady heat balance in ``theta`` (cal/s): generation + feed - coil removal."""
        p = self.p
        k = self._k(th)
        gen = p.neg_dH * p.V * k * p.F * p.E0 / (p.F + p.V * k)
        return p.F * p.rho * p.C * (p.theta0 - th) + gen - self._removal(Fc) * (th - p.thetac0)

    def _balance_slope(self, th, Fc: float):
        p = self.p
        k = self._k(th)
        dk = k * p.E / (p.R * th * th)
        dgen = p.neg_dH * p.V * p.F * p.E0 * p.F * dk / (p.F + p.V * k) ** 2
        return -p.F * p.rho * p.C + dgen - self._removal(Fc)

    def _range(self) -> tuple[float, float]:
        """Temperatures bracketing every steady state, K: the balance is > 0 below the
        lower end and < 0 above the upper end (adiabatic rise added to the hotter inlet)."""
        p = self.p
        rise = p.neg_dH * p.E0 / (p.rho * p.C)
        return min(p.theta0, p.thetac0), max(p.theta0, p.thetac0) + rise + 1.0

    def _extinction(self) -> tuple[float, float] | None:
        """``(Fc, theta)`` at the extinction fold (upper turning point of the steady-state
        curve), or None when the curve has no fold.  Along the curve ``Fc`` is an
        increasing function of the heat removal required per K, so the fold is the
        last interior local maximum of that requirement over ``theta``."""
        p = self.p
        lo, hi = self._range()
        th = np.linspace(max(lo, p.thetac0) + 1e-6, hi, 4001)
        req = (self._balance(th, 0.0)) / (th - p.thetac0)
        interior = np.flatnonzero((req[1:-1] > req[:-2]) & (req[1:-1] >= req[2:])) + 1
        if interior.size == 0:
            return None
        i = interior[-1]
        res = minimize_scalar(lambda t: -self._balance(t, 0.0) / (t - p.thetac0),
                              bounds=(th[i - 1], th[i + 1]), method="bounded",
                              options={"xatol": 1e-10})
        th_f = float(res.x)
        Fc = self._flow_for(float(-res.fun))
        return None if Fc is None else (Fc, th_f)

    def _flow_for(self, removal: float) -> float | None:
        """Coolant flow (cc/s) whose steady coil removes ``removal`` cal/(s K), or None."""
        UA = self.p.UA
        if not 0.0 <= removal < UA:
            return None
        if removal == 0.0:
            return 0.0
        w = UA * UA / (UA - removal)          # removal(w) > UA - UA^2/(2w) > target
        while self._removal(w) < removal:
            w *= 2.0
        w = brentq(lambda v: self._removal(v) - removal, 0.0, w, xtol=1e-14, rtol=1e-15)
        return w / (self.p.rhoc * self.p.cc)

    def steady_states(self, Fc: float) -> list[SteadyState]:
        """All steady states at coolant flow ``Fc`` cc/s, by increasing temperature."""
        return [s for s, _ in self._branches(Fc)]

    def _branches(self, Fc: float) -> list[tuple[SteadyState, bool]]:
        key = float(Fc)
        hit = self._ss_cache.get((key, self.p.theta0))
        if hit is not None:
            return hit
        lo, hi = self._range()
        grid = np.linspace(lo, hi, 2001)
        ds = self._balance_slope(grid, key)
        ends = [lo]
        for i in np.flatnonzero(np.sign(ds[:-1]) != np.sign(ds[1:])):
            ends.append(brentq(self._balance_slope, grid[i], grid[i + 1], args=(key,),
                               xtol=1e-12))
        ends.append(hi)
        roots: list[float] = []
        for a, b in zip(ends[:-1], ends[1:]):    # monotone pieces: at most one root each
            ga, gb = self._balance(a, key), self._balance(b, key)
            if ga == 0.0:
                th = a
            elif ga * gb < 0:
                th = brentq(self._balance, a, b, args=(key,), xtol=1e-12, rtol=1e-15)
            else:
                continue
            if not roots or th - roots[-1] > 1e-9:
                roots.append(th)
        out = []
        for th in roots:
            ss = self._steady(th, key)
            out.append((ss, bool(np.all(self.eigenvalues(ss, key).real < 0))))
        if len(self._ss_cache) > 64:
            self._ss_cache.clear()
        self._ss_cache[(key, self.p.theta0)] = out
        return out

    def _steady(self, th: float, Fc: float) -> SteadyState:
        p = self.p
        thc = th - (th - p.thetac0) * self._coil_ratio(Fc * p.rhoc * p.cc)
        k = float(self._k(th))
        return SteadyState(th, thc, p.F * p.E0 / (p.F + p.V * k))

    def rest_state(self, ss: SteadyState) -> np.ndarray:
        """Full state vector at rest in ``ss`` (Pade states at rest: ``p1 = theta``)."""
        return np.array([ss.E_A, ss.theta, ss.thetac, ss.theta, 0.0])

    def eigenvalues(self, ss: SteadyState, Fc: float) -> np.ndarray:
        """Eigenvalues (1/s) of the reactor's Jacobian at ``ss`` (the measurement filter's
        are left out: they are fixed and stable)."""
        return np.linalg.eigvals(self.jacobian(self.rest_state(ss), Fc)[:3, :3])

    def is_stable(self, ss: SteadyState, Fc: float) -> bool:
        """True when every eigenvalue at ``ss`` has a negative real part."""
        return bool(np.all(self.eigenvalues(ss, Fc).real < 0))

    # -- Plant interface ----------------------------------------------------------------

    def steady_pv(self, mv: float) -> float:
        """Temperature at rest (K) at coolant flow ``mv`` on the highest stable steady
        state: the operating branch when it exists, else the quenched one."""
        br = self._branches(mv)
        return max((s.theta for s, stable in br if stable), default=br[-1][0].theta)

    def steady_mv(self, pv: float) -> float | None:
        """Coolant flow (cc/s) holding the reactor at rest at ``pv`` K on the high branch;
        None when ``pv`` is not on it or the flow is outside the limits."""
        p = self.p
        pv = float(pv)
        if not math.isfinite(pv) or pv <= p.thetac0:
            return None
        if self.extinction is not None and pv < self.extinction[1]:
            return None
        Fc = self._flow_for(float(self._balance(pv, 0.0)) / (pv - p.thetac0))
        clipped = None if Fc is None else self._within_limits(Fc)
        if clipped is None or not self.is_stable(self._steady(pv, Fc), Fc):
            return None
        return clipped

    def reset(self, mv: float, branch: str = "high") -> None:
        """Rest at coolant flow ``mv`` (clipped) and the feed temperature now on the
        ``"high"`` (highest stable) or ``"low"`` (lowest stable) steady state; ``t = 0``."""
        if branch not in ("high", "low"):
            raise ValueError(f"branch must be 'high' or 'low' (got {branch!r})")
        Fc = self.clip(float(mv))
        stable = [s for s, ok in self._branches(Fc) if ok]
        ss = stable[-1] if branch == "high" else stable[0]
        self.t = 0.0
        self._Fc = Fc
        self._x = self.rest_state(ss)
        self._h = 0.5                         # first trial step, s
        self.n_steps = self.n_rejected = 0

    @property
    def state(self) -> np.ndarray:
        """``[E_A, theta, thetac, p1, p2]`` (mol/cc, K, K, K, K/s)."""
        return self._x.copy()

    @property
    def pv(self) -> float:
        """Measured reactor temperature (Pade-delayed), K."""
        return float(self._x[1] - 2.0 * self._pade[0] * self._x[4])

    @property
    def theta(self) -> float:
        """Reactor temperature now (undelayed), K."""
        return float(self._x[1])

    @property
    def thetac(self) -> float:
        """Coolant (coil outlet) temperature, K."""
        return float(self._x[2])

    @property
    def E_A(self) -> float:
        """Reactant concentration, mol/cc."""
        return float(self._x[0])

    @property
    def mv(self) -> float:
        """Coolant flow applied last (after clipping), cc/s."""
        return self._Fc

    @property
    def quenched(self) -> bool:
        """True when the reaction is out or going out under the coolant flow now applied.

        The reactor temperature is below the unstable (middle) steady state for that
        flow; when the flow has no unstable state and only a state below the extinction
        fold, below the fold temperature.  A status heuristic: the true boundary of the
        high branch's basin is a surface in the full state space.
        """
        br = self._branches(self._Fc)
        unstable = [s.theta for s, ok in br if not ok]
        if unstable:
            return self.theta < unstable[-1]
        if self.extinction is not None and br[-1][0].theta < self.extinction[1]:
            return self.theta < self.extinction[1]
        return False

    def step(self, dt: float, mv: float) -> float:
        """Hold coolant flow ``mv`` cc/s (clipped) for ``dt`` s (>= 0); return the measured
        temperature at the end, K."""
        self._check_step(dt, mv)
        self._Fc = self.clip(float(mv))
        if dt > 0:
            self._x = self._integrate(self._x, self._Fc, dt)
            self.t += dt
        return self.pv

    def describe(self) -> dict:
        d = super().describe()
        d.update(theta=self.theta, thetac=self.thetac, E_A=self.E_A,
                 quenched=self.quenched, rtol=self.rtol, params=asdict(self.p),
                 extinction=self.extinction)
        return d

    # -- integrator ---------------------------------------------------------------------

    def _integrate(self, z: np.ndarray, Fc: float, dt: float) -> np.ndarray:
        """RODAS4 with error control from ``z`` over ``dt`` s at constant ``Fc``."""
        eye, t, h = np.eye(z.size), 0.0, self._h
        h_min = 1e-12 * max(1.0, dt)
        while t < dt:
            last = h >= dt - t
            if last:
                h = dt - t
            J = self.jacobian(z, Fc)
            while True:
                z_new, err = self._rodas4(z, Fc, h, eye, J)
                en = math.inf
                if z_new is not None:
                    scale = self._atol + self.rtol * np.maximum(np.abs(z), np.abs(z_new))
                    en = math.sqrt(float(np.mean((err / scale) ** 2)))
                    if not math.isfinite(en):
                        en = math.inf
                fac = 5.0 if en == 0 else min(5.0, max(0.2, 0.9 * en ** -0.25))
                if en <= 1.0:
                    break
                self.n_rejected += 1
                h *= fac
                last = False
                if h < h_min:
                    raise RuntimeError(f"reactor integration: step size underflow at "
                                       f"t = {self.t + t:g} s, state {z}")
            self.n_steps += 1
            t = dt if last else t + h
            z = z_new
            # Keep the natural step for the next call rather than the truncated last one.
            self._h = h * fac if not last or fac < 1 else max(self._h, h * fac)
            h = self._h
        return z

    def _rodas4(self, z, Fc, h, eye, J):
        """One RODAS4 step of ``h`` s: ``(z_new, error estimate)``; ``(None, None)`` when
        the step fails (singular matrix, or a trial stage out of the RHS's domain)."""
        lu, piv, info = dgetrf(eye / (h * _GAMMA) - J)
        if info != 0:
            return None, None
        K = []
        Y = z
        for a_row, c_row in zip(_A, _C):
            Y = z.copy()
            for a, k in zip(a_row, K):
                Y += a * k
            try:
                f = self.rhs(Y, Fc)
            except (OverflowError, ValueError, ZeroDivisionError):
                return None, None     # a wild trial stage: the caller shrinks the step
            for c, k in zip(c_row, K):
                f += (c / h) * k
            k_new, info = dgetrs(lu, piv, f)
            K.append(k_new)
        # A non-finite stage shows in the error estimate, which then rejects the step.
        return Y + K[-1], K[-1]
