"""Refit the SOPDT model to a recorded transient (method.md section 3).

The model's exact response to the *recorded* MV (zero-order hold, fractional dead time:
:func:`controller.models.response`) is fitted to the measured PV by
``scipy.optimize.least_squares`` (trust-region reflective, the bounded relative of the
paper's Marquardt method).

Internal parameters, chosen so that the response is smooth in every one of them over the
whole feasible set (see :class:`_Problem` for why T and b themselves are not)::

    Kp (PV/MV),  ln S,  q in [0, 1],  theta >= 0 (s),  [lead (s)],  [c0 (PV)]

    S = T (1 + b)         sum of the two time constants, s
    q = 4b / (1 + b)^2    4 x their product / S^2 (q = 1 at a repeated lag, 0 at b = 0)
    theta = dT            dead time, s;   lead = aT, s

``ln S`` keeps ``S > 0`` without a bound and makes steps relative; the dead time and lead
are fitted in seconds because the data fix *them*, not ``d = theta/T`` (fitting ``d`` would
couple the dead time to every change of ``T``).  ``Kp`` and ``c0`` enter linearly, so
their Jacobian columns are exact; the others are forward differences of the unit-gain
response.  Standard errors come from ``s^2 (J^T J)^-1`` in these parameters, carried to
(Kp, T, b, d, a) by sigma points (:func:`_derived_stderr`).

Stages of :func:`refit`, each a function of its own:

1. the record: checked, its rest values and noise read (:func:`_prepare`);
2. the least-squares fit, with one restart where ``b = 0`` hides a minor lag
   (:func:`_start_point`, :func:`_fit`);
3. the quality figures: residual, condition number, standard errors (:func:`_quality`);
4. an unmeasured step load (:func:`_with_load`, :mod:`controller.loads`): the load time
   scanned with the dynamics held (those of the fit and those of the starting model),
   the fit repeated with the load's size and time as two more parameters from the
   scans' best times, and the load kept only when it earns its keep (an F test on the
   residual with its autocorrelation counted, :func:`controller.loads.load_test`).  A
   clean record keeps the fit of stage 2 exactly;
5. the verdict: :func:`judge`, a pure function of those figures (:class:`FitFigures`) and
   the limits (:class:`FitLimits`; the ``MAX_*``/``MIN_*`` constants below, each with its
   reason).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import OptimizeResult, least_squares

from . import identify, loads
from .models import PARAMS, SOPDT, response, step_response

__all__ = ["FitResult", "FitFigures", "FitLimits", "Verdict", "judge", "refit", "ACCEPTED",
           "REJECTED", "MIN_SAMPLES", "MAX_NFEV", "MAX_COND", "B_HOLD", "MAX_REL_STDERR",
           "NOISE_FACTOR", "REL_RMS_LIMIT", "NONLINEAR_REL_RMS_LIMIT", "MIN_SNR",
           "REST_DRIFT_FRACTION"]


class Verdict(enum.StrEnum):
    """A fit's verdict.  The values are those on the wire (``fit_result.verdict``)."""

    ACCEPTED = "accepted"
    REJECTED = "rejected"


ACCEPTED, REJECTED = Verdict.ACCEPTED, Verdict.REJECTED

#: Fewest samples a record may have.  Five or six parameters need many more samples than
#: unknowns before the residual RMS estimates the noise (n - p degrees of freedom) and the
#: Jacobian-based standard errors mean anything.
MIN_SAMPLES = 30

#: Function evaluations allowed (Jacobian evaluations not counted).  From a nearby model
#: the fit needs an order of magnitude fewer (README, Benchmarks); hitting the cap means it
#: wandered and is reported as not converged.
MAX_NFEV = 200

#: Largest condition number of the column-equilibrated Jacobian (each column scaled to unit
#: norm, so the number is independent of units and measures only how nearly the parameters'
#: effects on the PV are linearly dependent).  A good record of the paper's plants gives
#: a few tens at most (figures in the README); 1e4 means some combination of the
#: parameters is determined 1e4 times less well than the best one, which at 0.1-1 % noise
#: leaves it O(1) uncertain: the record cannot tell the parameters apart (as in a record
#: cut off early in the transient, where a slower T with a larger gain fits as well).
MAX_COND = 1e4

#: Below this fitted b (a minor lag under 1 % of T) an ill-conditioned fit is re-judged with
#: b held: such a lag is indistinguishable from a little extra dead time (first-order
#: equivalent), so its column duplicates the dead time's without making Kp or T uncertain.
#: b's standard error is then reported as NaN (None in ``to_dict``): undefined at the edge.
B_HOLD = 0.01

#: Largest relative standard error of Kp and T.  The switching times scale with T and the
#: final MV with 1/Kp; at 20 % (one sigma) the record hardly fixes them, and a model that
#: uncertain could give worse switching times than the one it replaces.  b and d are not
#: tested: near b = 0 or d = 0 their *relative* errors are large but harmless (switching
#: times do not depend on d, and only weakly on a small b).
MAX_REL_STDERR = 0.20

#: A fit explains the data when its residual RMS is at most max(NOISE_FACTOR x noise,
#: REL_RMS_LIMIT x excursion).  With white noise and the right structure the RMS equals the
#: noise, so 3x leaves room for coloured noise and slight nonlinearity; the 2 % floor of the
#: peak PV excursion accepts, on a nearly noise-free record, a structural mismatch as small
#: as that of the paper's third-order plant fitted by SOPDT (below it: README), which one
#: refit handles well.
#:
#: A nonlinear plant needs more: one SOPDT cannot follow a large transient of the reactor
#: (method.md section 4) as closely as that, however many refits, and the mismatch is
#: structure, not noise.  ``refit(..., rel_rms_limit=...)`` sets the
#: relative limit for such a plant (:data:`NONLINEAR_REL_RMS_LIMIT`); every other test
#: still applies, so the looser limit admits a well-determined model that reproduces the
#: kind of transient it will be used for to within that fraction, never an undetermined
#: one.  The default stays 2 %: on a linear plant a residual above it means the wrong
#: structure (an underdamped plant, an unstable one), which must be rejected.
NOISE_FACTOR = 3.0
REL_RMS_LIMIT = 0.02

#: Relative RMS limit suggested for a plant known to be nonlinear (the reactor).  It
#: admits the residual the reactor's per-direction SOPDT fits leave, once converged and on
#: a first transient made with a poor step-test model, and is still well below what the
#: model that made such a first transient leaves on it (the measured residuals: README).
NONLINEAR_REL_RMS_LIMIT = 0.05

#: The fitted model's peak PV excursion must be at least MIN_SNR x the noise: below that
#: the transient is not clearly visible on a trend, and unmodelled slow disturbances of a
#: few noise sigmas (which are not white and not in the standard errors) would dominate.
MIN_SNR = 10.0

#: The PV must be at rest over the leading rest rows: its drift along a fitted line there
#: may be at most max(NOISE_FACTOR x noise, REST_DRIFT_FRACTION x excursion).  The model
#: starts from rest, so a record that begins mid-transient (the MV already at a bound in
#: its first row, or the previous change not yet settled) would be fitted with the wrong
#: rest values and give a confidently wrong model; 5 % of the excursion is the most such
#: an offset can be before it biases the gain by about as much.
REST_DRIFT_FRACTION = 0.05

# Forward-difference step for the nonlinear parameters (ln S, q, and theta and the lead in
# units of S): near sqrt(machine eps), the optimum for a one-sided difference.
_FD_STEP = 1e-7
# Interior margin for the starting b and theta: least_squares('trf') needs a strictly
# feasible start.
_EDGE = 1e-6
# The restart from b = 0 (see refit) replaces the first fit only when it lowers the sum of
# squares by more than this fraction: equal fits keep the first, whatever round-off says.
_RESTART_GAIN = 1e-3
# Most starts of the load fit (the scans' best local minima; see _load_candidate): the
# scan with the fit's own dynamics has the load time as its best or second-best minimum
# in every loaded record tried, the one with the starting model's as its best.
_LOAD_STARTS = 3



@dataclass
class FitResult:
    """Outcome of :func:`refit`.

    Attributes
    ----------
    model : SOPDT or None
        Fitted model (``b <= 1``); None when the record was rejected before fitting.
    rms : float
        Residual RMS, PV units (NaN when not fitted).
    stderr : dict
        Standard errors of ``Kp`` (PV/MV), ``T`` (s), ``b``, ``d``, ``a`` (dimensionless),
        plus ``dead_time`` (s) and ``c0`` (PV units).  Parameters not fitted (``a``
        without ``fit_a``, a given ``c0``) have 0; ``b`` is NaN when held (see
        :data:`B_HOLD`).  Empty when rejected before fitting.
    n : int
        Samples in the record.
    nfev : int
        Residual evaluations by the optimiser (Jacobian evaluations not counted).
    converged : bool
        The optimiser met a convergence tolerance (not the evaluation cap).
    cond : float
        Condition number of the column-equilibrated Jacobian at the optimum (without b's
        column when b is held).
    verdict : Verdict
        ``"accepted"`` or ``"rejected"`` (a plain string is converted).
    reason : str
        Why (every failed test, ``"; "``-separated), or a summary when accepted.
    c0 : float
        PV at rest before the record, fitted or given, PV units.
    noise : float
        PV noise estimate from the leading rest rows, PV units.
    excursion : float
        Fitted model's peak PV excursion from ``c0``, PV units.
    message : str
        The optimiser's own message.
    extras : dict
        ``njev``, ``status`` (least_squares), ``held`` (parameters held for the
        covariance), ``cond_all`` (condition number with every column),
        ``active_bounds`` (internal parameters on a bound), ``restart`` (None, or the
        costs of the first fit and of the restart from ``b = 0``, the restart's ``nfev``
        and whether it was ``taken``; see :func:`refit`), ``residual_rho`` (lag-1
        autocorrelation of the residual, :func:`controller.loads.effective_samples`).
    disturbance : dict
        What was done about an unmeasured load: ``kind`` ``"none"`` or ``"step"``; for a
        step its time ``t`` (s, the record's clock), ``size`` (MV units, input-referred:
        the load passes through the model's lags and dead time), ``pv_size`` (its PV
        effect at rest, ``Kp * size``, PV units) and their standard errors
        ``stderr_t``, ``stderr_size``; ``scan_F`` (the load scan's best F) and ``test``
        (:meth:`controller.loads.LoadTest.to_dict`).  A load fit tried but not kept is
        the ``candidate`` of kind ``"none"``.  With a load the model and every figure
        are those of the fit with it, and ``reason`` says so.
    """

    model: SOPDT | None
    rms: float
    stderr: dict
    n: int
    nfev: int
    converged: bool
    cond: float
    verdict: Verdict
    reason: str
    c0: float = math.nan
    noise: float = math.nan
    excursion: float = math.nan
    message: str = ""
    extras: dict = field(default_factory=dict)
    disturbance: dict = field(default_factory=lambda: {"kind": "none"})

    def __post_init__(self) -> None:
        self.verdict = Verdict(self.verdict)

    @property
    def accepted(self) -> bool:
        return self.verdict == ACCEPTED

    def to_dict(self) -> dict:
        """Plain, JSON-safe dict (non-finite floats become None; the verdict a plain
        str, so the dict is plain data wherever it goes)."""
        def f(x):
            return float(x) if x is not None and math.isfinite(x) else None
        model = self.model.to_dict() if self.model else dict.fromkeys(PARAMS)
        return {**{k: f(v) for k, v in model.items()},
                "rms": f(self.rms), "stderr": {k: f(v) for k, v in self.stderr.items()},
                "verdict": str(self.verdict), "reason": self.reason, "n": self.n,
                "nfev": self.nfev, "converged": self.converged, "cond": f(self.cond),
                "c0": f(self.c0), "noise": f(self.noise), "excursion": f(self.excursion),
                "dead_time": f(self.model.dead_time) if self.model else None,
                "message": self.message, "disturbance": _plain_load(self.disturbance)}


def _plain_load(load: dict) -> dict:
    """``FitResult.disturbance`` as plain JSON data (non-finite floats to None)."""
    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        return v
    return plain(dict(load))


# ------------------------------------------------------------------ the verdict

@dataclass(frozen=True)
class FitLimits:
    """The limits a fit is judged by (:func:`judge`); defaults are the module constants,
    whose comments give the reasons.

    Attributes
    ----------
    max_cond : float
        Largest condition number of the column-equilibrated Jacobian (:data:`MAX_COND`).
    max_rel_stderr : float
        Largest relative standard error of ``Kp`` and ``T`` (:data:`MAX_REL_STDERR`).
    min_snr : float
        Smallest PV excursion in units of the noise (:data:`MIN_SNR`).
    noise_factor : float
        Residual and rest drift allowed in units of the noise (:data:`NOISE_FACTOR`).
    rel_rms : float
        Residual RMS allowed as a fraction of the excursion (:data:`REL_RMS_LIMIT`).
    rest_drift_fraction : float
        Rest drift allowed as a fraction of the excursion (:data:`REST_DRIFT_FRACTION`).
    """

    max_cond: float = MAX_COND
    max_rel_stderr: float = MAX_REL_STDERR
    min_snr: float = MIN_SNR
    noise_factor: float = NOISE_FACTOR
    rel_rms: float = REL_RMS_LIMIT
    rest_drift_fraction: float = REST_DRIFT_FRACTION

    def rms_limit(self, noise: float, excursion: float) -> float:
        """Largest acceptable residual RMS, PV units (:data:`NOISE_FACTOR`)."""
        return max(self.noise_factor * noise, self.rel_rms * excursion)

    def drift_limit(self, noise: float, excursion: float) -> float:
        """Largest acceptable PV drift over the rest rows, PV units."""
        return max(self.noise_factor * noise, self.rest_drift_fraction * excursion)


@dataclass(frozen=True)
class FitFigures:
    """What :func:`judge` needs to know of a finished fit.

    Attributes
    ----------
    converged : bool
        The optimiser met a convergence tolerance.
    message : str
        The optimiser's message (quoted when it did not converge).
    cond : float
        Condition number of the column-equilibrated Jacobian (b's column out when held).
    Kp, T : float
        Fitted gain (PV/MV, non-zero) and major time constant (s, > 0).
    stderr_Kp, stderr_T : float
        Their standard errors, same units.
    rms : float
        Residual RMS, PV units.
    noise : float
        PV noise standard deviation from the leading rest rows, PV units.
    excursion : float
        The fitted model's peak PV excursion from its rest value, PV units.
    drift : float
        PV change along a line fitted to the leading rest rows, PV units (either sign).
    n_rest : int
        Number of those rest rows.
    """

    converged: bool
    message: str
    cond: float
    Kp: float
    T: float
    stderr_Kp: float
    stderr_T: float
    rms: float
    noise: float
    excursion: float
    drift: float
    n_rest: int


# Each test returns why the fit fails it, or None.  Written as "not x <= limit" so that a
# NaN figure fails the test.

def _convergence(f: FitFigures, lim: FitLimits) -> str | None:
    return None if f.converged else f"did not converge ({f.message})"


def _conditioning(f: FitFigures, lim: FitLimits) -> str | None:
    if not f.cond <= lim.max_cond:
        return f"ill-conditioned: condition number {f.cond:.3g} > {lim.max_cond:.0e}"
    return None


def _determined(name: str, value: float, se: float, lim: FitLimits) -> str | None:
    rel = se / abs(value)
    if not rel <= lim.max_rel_stderr:
        return f"{name} poorly determined: relative stderr {rel:.3g} > {lim.max_rel_stderr:g}"
    return None


def _gain_determined(f: FitFigures, lim: FitLimits) -> str | None:
    return _determined("Kp", f.Kp, f.stderr_Kp, lim)


def _lag_determined(f: FitFigures, lim: FitLimits) -> str | None:
    return _determined("T", f.T, f.stderr_T, lim)


def _excitation(f: FitFigures, lim: FitLimits) -> str | None:
    if not f.excursion >= lim.min_snr * f.noise or f.excursion == 0.0:
        return (f"too little excitation: PV excursion {f.excursion:.3g} < "
                f"{lim.min_snr:g} x noise {f.noise:.3g}")
    return None


def _residual(f: FitFigures, lim: FitLimits) -> str | None:
    limit = lim.rms_limit(f.noise, f.excursion)
    if not f.rms <= limit:
        return (f"poor fit: RMS residual {f.rms:.3g} > limit {limit:.3g} (max of "
                f"{lim.noise_factor:g} x noise, {100 * lim.rel_rms:.3g}% of excursion)")
    return None


def _at_rest(f: FitFigures, lim: FitLimits) -> str | None:
    limit = lim.drift_limit(f.noise, f.excursion)
    if not abs(f.drift) <= limit:
        return (f"not at rest at the start: the PV drifts {f.drift:.3g} over the "
                f"{f.n_rest} leading rest rows (limit {limit:.3g}; pass m0 "
                "if the MV had already left rest)")
    return None


_TESTS = (_convergence, _conditioning, _gain_determined, _lag_determined, _excitation,
          _residual, _at_rest)


def judge(fig: FitFigures, limits: FitLimits = FitLimits()) -> tuple[Verdict, str]:
    """Accept or reject a finished fit.  Pure: no fitting, no data, no state.

    Parameters
    ----------
    fig : FitFigures
        The fit's quality figures.
    limits : FitLimits
        The limits (default: the module constants, 2 % relative RMS).

    Returns
    -------
    verdict : Verdict
        ``ACCEPTED`` when every test passes.
    reason : str
        Every failed test, ``"; "``-separated, in a fixed order (convergence,
        conditioning, Kp, T, excitation, residual, rest); or a one-line summary of the
        figures when accepted.
    """
    reasons = [why for why in (test(fig, limits) for test in _TESTS) if why is not None]
    if reasons:
        return REJECTED, "; ".join(reasons)
    return ACCEPTED, (
        f"fit accepted: RMS {fig.rms:.3g} <= {limits.rms_limit(fig.noise, fig.excursion):.3g}, "
        f"condition number {fig.cond:.3g}, "
        f"relative stderr Kp {fig.stderr_Kp / abs(fig.Kp):.2g}, T {fig.stderr_T / fig.T:.2g}")


# ------------------------------------------------------------------ the fit

class _Rejected(Exception):
    """A record refused before there is a fit to judge; :meth:`result` says so."""

    def __init__(self, n: int, reason: str, noise: float = math.nan, c0: float = math.nan):
        super().__init__(reason)
        self.n, self.reason, self.noise, self.c0 = n, reason, noise, c0

    def result(self) -> FitResult:
        return FitResult(None, math.nan, {}, self.n, 0, False, math.nan, REJECTED, self.reason,
                         c0=self.c0, noise=self.noise)


def _b_of_q(q: float) -> float:
    """Inverse of ``q = 4b/(1+b)^2`` on [0, 1], written without cancellation: the roots of
    ``q b^2 - (4 - 2q) b + q`` have product 1, so the small one is q over the large one."""
    return q / ((2.0 - q) + 2.0 * math.sqrt(max(1.0 - q, 0.0)))


class _Problem:
    """Residual and Jacobian in the internal parameters, sharing the unit response.

    Internal parameters: ``Kp, lnS, q, theta, [lead], [c0], [load, t_load]`` with
    ``S = T (1 + b)`` the sum of the time constants (s), ``q = 4b/(1+b)^2`` (4 x their
    product over the square of their sum, in [0, 1]), ``theta`` the dead time (s) and
    ``lead = aT`` (s).  These are the denominator/numerator coefficients up to smooth
    maps, so the response is smooth in them everywhere; in (T, b) it is not: the process
    is symmetric in its two lags, so at b = 1 the b and T columns of the Jacobian are
    exactly proportional and the fit of any plant whose best model has a repeated lag
    (the paper's third- and tenth-order plants) would be singular.

    With ``load`` an unmeasured step load is fitted too: ``load`` MV units added to the
    process input from ``t_load`` s on (input-referred: it passes through the same lags
    and dead time as the MV, :mod:`controller.loads`).
    """

    def __init__(self, t, m, c, m0, lead_fixed, fit_a, c0_fixed, load: bool = False):
        self.t, self.m, self.c, self.m0 = t, m, c, m0
        self.lead_fixed, self.fit_a, self.c0_fixed = lead_fixed, fit_a, c0_fixed
        self.load = bool(load)
        self.names = ["Kp", "lnS", "q", "theta"] + (["lead"] if fit_a else []) + (
            ["c0"] if c0_fixed is None else []) + (["load", "t_load"] if load else [])
        self._key, self._y = None, None

    def unpack(self, x):
        kp, lnS, q, theta = x[:4]
        i = 4
        lead = self.lead_fixed
        if self.fit_a:
            lead, i = x[i], i + 1
        c0 = x[i] if self.c0_fixed is None else self.c0_fixed
        return kp, lnS, q, theta, lead, c0

    def load_of(self, x) -> tuple[float, float]:
        """``(size, time)`` of the fitted load: MV units and s (``(0, nan)`` without)."""
        return (float(x[-2]), float(x[-1])) if self.load else (0.0, math.nan)

    def _args(self, x) -> list:
        """The arguments of :meth:`unit` at ``x``."""
        _, lnS, q, theta, lead, _ = self.unpack(x)
        return [lnS, q, theta, lead, *self.load_of(x)] if self.load else [lnS, q, theta, lead]

    @staticmethod
    def model(kp, lnS, q, theta, lead) -> SOPDT:
        b = _b_of_q(q)
        T = math.exp(min(lnS, 700.0)) / (1.0 + b)     # no OverflowError on a wild step
        return SOPDT(float(kp), T, b, float(theta) / T, float(lead) / T)

    def unit(self, lnS, q, theta, lead, load=0.0, t_load=0.0):
        """Unit-gain response to the recorded MV (and the load, with ``load``)."""
        mdl = self.model(1.0, lnS, q, theta, lead)
        y = response(mdl, self.t, self.m, self.m0, 0.0)
        if self.load:
            y = y + load * step_response(mdl, self.t - t_load)
        return y

    def load_shape(self, x) -> np.ndarray:
        """Unit-gain response to a unit load at the fitted load time (zeros without)."""
        if not self.load:
            return np.zeros_like(self.t)
        _, lnS, q, theta, lead, _ = self.unpack(x)
        return step_response(self.model(1.0, lnS, q, theta, lead), self.t - x[-1])

    def _unit_cached(self, x):
        key = x.tobytes()
        if key != self._key:
            self._key, self._y = key, self.unit(*self._args(x))
        return self._y

    def fun(self, x):
        kp, *_, c0 = self.unpack(x)
        return self.c - (c0 + kp * self._unit_cached(x))

    def jac(self, x):
        kp, lnS, q, *_ = self.unpack(x)
        args = self._args(x)
        y = self._unit_cached(x)
        cols = [-y]
        S = math.exp(min(lnS, 700.0))
        hq = _FD_STEP if q + _FD_STEP <= 1.0 else -_FD_STEP     # stay inside q <= 1
        hs = _FD_STEP * S                                        # theta + hs >= 0 always
        # (index into args, step): ln S, q, theta, [lead]
        steps = [(0, _FD_STEP), (1, hq), (2, hs)] + ([(3, hs)] if self.fit_a else [])
        for i, dx in steps:
            cols.append(-kp * (self.unit(*_bumped(args, i, dx)) - y) / dx)
        if self.c0_fixed is None:
            cols.append(-np.ones_like(y))
        if self.load:
            # The PV is linear in the load's size (an exact column); its time by a
            # forward difference, like the other nonlinear parameters.
            cols.append(-kp * self.load_shape(x))
            cols.append(-kp * (self.unit(*_bumped(args, 5, hs)) - y) / hs)
        return np.column_stack(cols)


def _bumped(args: list, i: int, dx: float) -> list:
    out = list(args)
    out[i] = out[i] + dx
    return out


def _covariance(J: np.ndarray, s2: float):
    """Covariance s^2 (J^T J)^-1 via the SVD of the column-equilibrated J, and its
    condition number (inf when a column is zero or the columns are dependent)."""
    norms = np.linalg.norm(J, axis=0)
    p = J.shape[1]
    if not np.all(norms > 0):
        return np.full((p, p), math.inf), math.inf
    _, s, vt = np.linalg.svd(J / norms, full_matrices=False)
    if s[-1] <= s[0] * np.finfo(float).eps:
        return np.full((p, p), math.inf), math.inf
    cov_n = (vt.T / s ** 2) @ vt
    return s2 * cov_n / np.outer(norms, norms), float(s[0] / s[-1])


_DERIVED = ("Kp", "T", "b", "d", "a", "dead_time", "c0")
_DERIVED_LOAD = _DERIVED + ("load", "t_load")


def _lag_for_delay_start(prob: _Problem, x):
    """A second start for a fit that stopped with ``b < B_HOLD`` and some dead time: the
    same slow lag, half the dead time ``theta`` turned into a minor lag ``theta/2`` (to
    first order the same response).  None when there is nothing to trade."""
    kp, lnS, q, theta, lead, c0 = prob.unpack(x)
    mdl = prob.model(kp, lnS, q, theta, lead)
    if not (mdl.b < B_HOLD and theta > 1e-3 * mdl.T):
        return None
    lag = 0.5 * theta
    b1 = min(lag / mdl.T, 1.0)
    x1 = np.array(x, dtype=float)
    x1[1] = math.log(mdl.T * (1.0 + b1))
    x1[2] = min(max(4.0 * b1 / (1.0 + b1) ** 2, _EDGE), 1.0 - _EDGE)
    x1[3] = theta - lag
    return x1


def _derived(prob: _Problem, x) -> np.ndarray:
    kp, lnS, q, theta, lead, c0 = prob.unpack(x)
    mdl = prob.model(kp, lnS, q, theta, lead)
    load = list(prob.load_of(x)) if prob.load else []
    return np.array([mdl.Kp, mdl.T, mdl.b, mdl.d, mdl.a, mdl.dead_time, c0, *load],
                    dtype=float)


def _derived_stderr(prob: _Problem, x, cov, lb, ub) -> dict:
    """Standard errors of the reported parameters by sigma points.

    The covariance of the internal parameters is regular everywhere, but the map to
    (T, b) has an infinite derivative at q = 1 (``b ~ 1 - 2 sqrt(1 - q)``), so the delta
    method fails exactly where the paper's higher-order plants put the optimum.  Instead
    each principal axis of the covariance is followed one sigma each way (clipped to the
    bounds) and the larger change of each reported parameter taken; the squares are summed
    over the axes.  For a map that is linear over one sigma this *is* the delta method
    (``g^T cov g``); at the cusp it gives the one-sided change that the data allow.
    """
    names = _DERIVED_LOAD if prob.load else _DERIVED
    if not np.all(np.isfinite(cov)):
        return dict.fromkeys(names, math.inf)
    w, V = np.linalg.eigh(cov)
    g0 = _derived(prob, x)
    acc = np.zeros_like(g0)
    with np.errstate(all="ignore"):
        for lam, v in zip(np.maximum(w, 0.0), V.T):
            dx = math.sqrt(lam) * v
            gp = _derived(prob, np.clip(x + dx, lb, ub))
            gm = _derived(prob, np.clip(x - dx, lb, ub))
            acc += np.maximum(np.abs(gp - g0), np.abs(gm - g0)) ** 2
    return {k: float(math.sqrt(v)) if math.isfinite(v) else math.inf
            for k, v in zip(names, acc)}


@dataclass(frozen=True)
class _Record:
    """A checked record (times s, MV, PV) with its rest values and the starting model."""

    t: np.ndarray
    m: np.ndarray
    c: np.ndarray
    rest: identify.RestValues
    model0: SOPDT          # normalized (b <= 1)
    p: int                 # fitted parameters


def _prepare(t, m, c, model0, fit_a, m0, c0) -> _Record:
    """Stage 1: check the record, read its rest values, find the starting model.

    Raises
    ------
    _Rejected
        A malformed, too short or unexcited record, or no usable starting model.
    """
    try:
        t, m, c = identify._as_record(t, m, c)
    except ValueError as exc:
        raise _Rejected(np.size(t), f"malformed record: {exc}") from None
    n = t.size
    rest = identify.rest_values(t, m, c, m0)
    p = 4 + bool(fit_a) + (c0 is None)
    if n < max(MIN_SAMPLES, 2 * p):
        raise _Rejected(n, f"too few samples: {n} < {max(MIN_SAMPLES, 2 * p)}", rest.noise)
    if rest.i_change is None:
        raise _Rejected(n, "no excitation: the MV never changes", rest.noise)
    if model0 is None:
        try:
            model0 = identify.initial_guess(t, m, c, rest.m0)
        except ValueError as exc:
            raise _Rejected(n, f"no starting model: {exc}", rest.noise) from None
    bad = model0.problem()
    if bad:
        raise _Rejected(n, f"invalid model0: {bad}", rest.noise)
    return _Record(t, m, c, rest, model0.normalized(), p)


@dataclass(frozen=True)
class _Start:
    """Starting point, bounds and scales in the internal parameters (:class:`_Problem`)."""

    x0: list
    lb: list
    ub: list
    scale: list


def _start_point(rec: _Record, fit_a: bool, c0_fixed: float | None) -> _Start:
    """Stage 2a: the starting model in the internal parameters (b and the dead time kept
    strictly inside their bounds, as 'trf' needs), with the bounds and scales."""
    model0 = rec.model0
    T0, b0 = model0.T, model0.b
    S0 = T0 * (1.0 + b0)
    x0 = [model0.Kp, math.log(S0), min(max(4.0 * b0 / (1.0 + b0) ** 2, _EDGE), 1.0 - _EDGE),
          max(model0.dead_time, _EDGE * S0)]
    lb = [-np.inf, -np.inf, 0.0, 0.0]
    ub = [np.inf, np.inf, 1.0, np.inf]
    # Explicit scales, the size of a change that matters in each parameter: they make the
    # trust region a ball in "relevant" units whatever the units of the record.
    scale = [abs(model0.Kp), 0.1, 0.1, 0.1 * S0]
    if fit_a:
        x0.append(model0.a * T0); lb.append(-np.inf); ub.append(np.inf)
        scale.append(0.1 * S0)
    if c0_fixed is None:
        x0.append(rec.rest.c0); lb.append(-np.inf); ub.append(np.inf)
        scale.append(0.01 * max(float(np.ptp(rec.c)), 1e-12))
    return _Start(x0, lb, ub, scale)


def _solve(prob: _Problem, start: _Start, x) -> OptimizeResult:
    """One bounded least-squares run from ``x`` (internal parameters)."""
    return least_squares(prob.fun, np.array(x), jac=prob.jac, bounds=(start.lb, start.ub),
                         method="trf", x_scale=np.array(start.scale), max_nfev=MAX_NFEV,
                         xtol=1e-10, ftol=1e-10, gtol=1e-10)


def _restart_from_lag(prob: _Problem, start: _Start,
                      res: OptimizeResult) -> tuple[OptimizeResult, dict | None]:
    """The restart of :func:`refit`'s Notes.

    Returns the better of the two optima and the ``restart`` report (None, and ``res``
    itself, when the fit did not stop on ``b = 0`` with dead time to trade)."""
    x1 = _lag_for_delay_start(prob, res.x)
    if x1 is None:
        return res, None
    # At b = 0 a small minor lag and the same extra dead time give the same response to
    # first order (1/(bTs+1) ~ exp(-bTs)), so the gradient along "more lag, less dead
    # time" vanishes there and the optimiser stops on the bound even when a real minor lag
    # fits far better (a step-test start with b = 0 on a plant with a lag and a shorter
    # dead time).  One more start with half the dead time turned into a minor lag; the
    # lower residual wins.
    try:
        res1 = _solve(prob, start, x1)
    except ValueError:
        res1 = None
    restart = {"cost0": float(res.cost),
               "cost1": math.nan if res1 is None else float(res1.cost),
               "nfev1": 0 if res1 is None else int(res1.nfev), "taken": False}
    if res1 is not None and res1.status > 0 and res1.cost < (1.0 - _RESTART_GAIN) * res.cost:
        res, restart["taken"] = res1, True
    return res, restart


@dataclass
class _Optimum:
    """The least-squares optimum: optimiser result, model, fitted rest PV, residual
    (PV units) and Jacobian there."""

    res: OptimizeResult
    restart: dict | None
    model: SOPDT
    c0: float
    r: np.ndarray
    J: np.ndarray


def _fit(prob: _Problem, start: _Start, n: int, noise: float, c0_rest: float) -> _Optimum:
    """Stage 2b: the least-squares fit from ``start``, with the restart from ``b = 0``.

    Raises
    ------
    _Rejected
        The optimiser could not start (e.g. a non-finite residual at the start).
    """
    with np.errstate(all="ignore"):
        try:
            res = _solve(prob, start, start.x0)
        except ValueError as exc:            # e.g. a non-finite residual at model0
            raise _Rejected(n, f"fit failed: {exc}", noise, c0_rest) from None
        res, restart = _restart_from_lag(prob, start, res)
        kp, lnS, q, theta, lead, c0_fit = prob.unpack(res.x)
        return _Optimum(res, restart, prob.model(kp, lnS, q, theta, lead), c0_fit,
                        prob.fun(res.x), prob.jac(res.x))


@dataclass
class _Quality:
    """Stage 3's figures: residual RMS (PV units), condition numbers (with b held when it
    is, and with every column), parameters held, standard errors, excursion (PV units)."""

    rms: float
    cond: float
    cond_all: float
    held: list
    stderr: dict
    excursion: float


def _held_covariance(prob: _Problem, opt: _Optimum, ssr: float, n: int, p: int):
    """Covariance of the internal parameters, its condition number, the condition number
    with every column, and the parameters held (b, when :data:`B_HOLD` applies)."""
    cov, cond = _covariance(opt.J, ssr / (n - p))
    if cond <= MAX_COND or not opt.model.b < B_HOLD:
        return cov, cond, cond, []
    # A vanishing minor lag acts like extra dead time to first order (1/(bTs+1) ~
    # exp(-bTs)): the b and dead-time columns coincide, which says nothing about T or
    # Kp.  Judge and report the rest with b held at its fitted value.
    keep = [i for i, k in enumerate(prob.names) if k != "q"]
    cov_k, cond_k = _covariance(opt.J[:, keep], ssr / (n - p + 1))
    cov = np.zeros((p, p))
    cov[np.ix_(keep, keep)] = cov_k
    return cov, cond_k, cond, ["b"]


def _quality(prob: _Problem, opt: _Optimum, start: _Start, rec: _Record) -> _Quality:
    """Stage 3: residual, conditioning, standard errors and excursion at the optimum."""
    n = rec.t.size
    ssr = float(opt.r @ opt.r)
    cov, cond, cond_all, held = _held_covariance(prob, opt, ssr, n, len(prob.names))
    stderr = _derived_stderr(prob, opt.res.x, cov, np.array(start.lb), np.array(start.ub))
    if held:
        stderr["b"] = math.nan
    if not prob.fit_a:
        stderr["a"] = 0.0
    if prob.c0_fixed is not None:
        stderr["c0"] = 0.0
    # The excursion is the MV's doing only: a fitted load's own PV effect is not
    # excitation.
    fitted = rec.c - opt.r - opt.c0
    if prob.load:
        fitted = fitted - opt.model.Kp * prob.load_of(opt.res.x)[0] * prob.load_shape(opt.res.x)
    excursion = float(np.max(np.abs(fitted)))
    return _Quality(math.sqrt(ssr / n), cond, cond_all, held, stderr, excursion)


def _figures(opt: _Optimum, q: _Quality, rest: identify.RestValues,
             drift: float | None = None) -> FitFigures:
    """What the verdict is judged on, gathered from the stages (``drift``: the rest
    rows' drift when not the record's own, PV units)."""
    return FitFigures(converged=bool(opt.res.status > 0), message=str(opt.res.message),
                      cond=q.cond, Kp=opt.model.Kp, T=opt.model.T, stderr_Kp=q.stderr["Kp"],
                      stderr_T=q.stderr["T"], rms=q.rms, noise=rest.noise,
                      excursion=q.excursion, drift=rest.drift if drift is None else drift,
                      n_rest=rest.n_rest)


# ------------------------------------------------------------------ an unmeasured load

@dataclass
class _Stage:
    """One finished least-squares fit: its problem, start, optimum and quality."""

    prob: _Problem
    start: _Start
    opt: _Optimum
    q: _Quality


def _internal(unit: SOPDT, fit_a: bool) -> list:
    """A model's dynamics in the internal parameters ``lnS, q, theta, [lead]`` (b and
    the dead time kept strictly inside their bounds, as in :func:`_start_point`)."""
    T, b = unit.T, unit.b
    S = T * (1.0 + b)
    x = [math.log(S), min(max(4.0 * b / (1.0 + b) ** 2, _EDGE), 1.0 - _EDGE),
         max(unit.dead_time, _EDGE * S)]
    return x + ([unit.a * T] if fit_a else [])


@dataclass(frozen=True)
class _LoadStart:
    """A start of the load fit from one scan (:func:`_scan_starts`): the scan's F,
    the dynamics held (unit gain), its coefficients (gain, load PV size, rest PV), the
    load time (s) and the scanned span of load times (s)."""

    F: float
    unit: SOPDT
    coef: np.ndarray
    t_load: float
    span: tuple


def _scan_starts(rec: _Record, base: _Stage) -> list[_LoadStart]:
    """Starts of the load fit: the lowest local minima of a scan of the load time with
    the dynamics of the fit without a load, and of one with those of the starting model
    (the model in use, undistorted by this record's load), each with its F statistic as
    the scan sees it (:func:`controller.loads.load_test`)."""
    prob0, x = base.prob, base.opt.res.x
    fit_unit = prob0.model(1.0, *prob0._args(x))
    units = [fit_unit]
    m0 = replace(rec.model0, Kp=1.0)
    if not _same_dynamics(m0, fit_unit):
        units.append(m0)
    p, out = len(prob0.names), []
    for unit in units:
        S = unit.T * (1.0 + unit.b)
        # A load up to two lags and a dead time before the record is still felt in it.
        taus = loads.candidate_times(rec.t, unit.dead_time + 2.0 * S, unit.dead_time)
        if taus.size < 2:
            continue
        y = response(unit, rec.t, rec.m, rec.rest.m0, 0.0)
        shapes = loads.LoadShapes(unit, rec.t, taus)
        for j in loads.local_minima(loads.scan(rec.c, y, shapes, prob0.c0_fixed)):
            coef, r = loads.fit_at(rec.c, y, shapes.column(j), prob0.c0_fixed)
            test = loads.load_test(base.opt.r, r, p, coef[1], base.q.excursion)
            F = test.F if test.fraction >= loads.MIN_LOAD_FRACTION else 0.0
            out.append(_LoadStart(F, unit, coef, float(taus[j]),
                                  (float(taus[0]), float(taus[-1]))))
    return out


def _same_dynamics(a: SOPDT, b: SOPDT) -> bool:
    """T, bT and the dead time within 0.1 % of T of each other: one scan covers both."""
    return max(abs(a.T - b.T), abs(a.minor_tc - b.minor_tc),
               abs(a.dead_time - b.dead_time)) <= 1e-3 * max(a.T, b.T)


def _load_start(base: _Stage, st: _LoadStart, h: float) -> _Start:
    """The load fit's start from scan start ``st``: its dynamics, gain and rest PV, the
    load at its time; the load time bounded to the scanned span (``h``: the sample
    spacing)."""
    start, prob = base.start, base.prob
    kp, load_pv, c0 = st.coef
    x = [kp, *_internal(st.unit, prob.fit_a)]
    if prob.c0_fixed is None:
        x.append(c0)
    size = load_pv / kp
    lo, hi = st.span[0] - h, st.span[1] + h
    return _Start(x + [size, st.t_load], start.lb + [-np.inf, lo], start.ub + [np.inf, hi],
                  start.scale + [max(abs(size), 1e-6 * abs(kp)), 0.1 * math.exp(x[1])])


def _load_fit(rec: _Record, base: _Stage, st: _LoadStart) -> _Stage | None:
    """The full fit with one step load from scan start ``st``; None when it cannot
    start."""
    prob0 = base.prob
    prob = _Problem(rec.t, rec.m, rec.c, rec.rest.m0, prob0.lead_fixed, prob0.fit_a,
                    prob0.c0_fixed, load=True)
    start = _load_start(base, st, float(np.median(np.diff(rec.t))))
    with np.errstate(all="ignore"):
        try:
            res = _solve(prob, start, start.x0)
        except ValueError:
            return None
        kp, lnS, q, theta, lead, c0 = prob.unpack(res.x)
        opt = _Optimum(res, base.opt.restart, prob.model(kp, lnS, q, theta, lead), c0,
                       prob.fun(res.x), prob.jac(res.x))
    return _Stage(prob, start, opt, _quality(prob, opt, start, rec))


def _load_candidate(rec: _Record, base: _Stage) -> tuple[_Stage | None, float]:
    """The best fit with one step load (:mod:`controller.loads`): from each scan start
    the scan already finds worth it (:data:`controller.loads.SCAN_FRACTION`), at most
    :data:`_LOAD_STARTS` of them, the lowest sum of squares kept.  Returns it (None when
    no start qualifies or none could start) and the best scan F."""
    starts = sorted(_scan_starts(rec, base), key=lambda st: -st.F)
    best_F = starts[0].F if starts else 0.0
    fits = [_load_fit(rec, base, st) for st in starts[:_LOAD_STARTS]
            if st.F > loads.SCAN_FRACTION * loads.LOAD_F]
    fits = [f for f in fits if f is not None and np.isfinite(f.opt.res.cost)]
    if not fits:
        return None, best_F
    return min(fits, key=lambda f: f.opt.res.cost), best_F


def _with_load(rec: _Record, base: _Stage) -> tuple[_Stage, dict]:
    """The fit to keep, with or without a step load, and what was done
    (``FitResult.disturbance``): the load is kept only when :func:`controller.loads.
    load_test` selects it and its fit converged."""
    cand, scan_F = _load_candidate(rec, base)
    if cand is None:
        return base, {"kind": "none", "scan_F": scan_F}
    size, t_load = cand.prob.load_of(cand.opt.res.x)
    load_pv = cand.opt.model.Kp * size
    test = loads.load_test(base.opt.r, cand.opt.r, len(base.prob.names), load_pv,
                           cand.q.excursion)
    found = {"t": t_load, "size": size, "pv_size": load_pv,
             "stderr_t": cand.q.stderr.pop("t_load"),
             "stderr_size": cand.q.stderr.pop("load"), "test": test.to_dict()}
    if not (test.selected and cand.opt.res.status > 0):
        return base, {"kind": "none", "scan_F": scan_F, "candidate": found}
    return cand, {"kind": "step", "scan_F": scan_F, **found}


def _load_drift(stage: _Stage, rest: identify.RestValues, c: np.ndarray) -> float | None:
    """The rest rows' drift with a fitted load's PV effect taken out (None without a
    load, or with too few rest rows for a line): a load that struck just before the
    record moves the "rest" PV, and the fit has explained that move."""
    prob, x = stage.prob, stage.opt.res.x
    if not prob.load or rest.n_rest < identify.MIN_REST_ROWS:
        return None
    load_pv = stage.opt.model.Kp * prob.load_of(x)[0] * prob.load_shape(x)
    return identify._rest_line(c - load_pv, rest.n_rest)[1]


def refit(t, m, c, model0: SOPDT | None = None, fit_a: bool = False,
          m0: float | None = None, c0: float | None = None, *,
          rel_rms_limit: float | None = None, disturbance: str = "step") -> FitResult:
    """Fit the SOPDT model to a record of the actual input and measured output.

    Parameters
    ----------
    t : array_like, shape (n,)
        Strictly increasing sample times, s.
    m : array_like, shape (n,)
        Recorded MV, MV units, each value held until the next sample (zero-order hold).
    c : array_like, shape (n,)
        Measured PV, PV units.  The process must be at rest before ``t[0]``.
    model0 : SOPDT, optional
        Starting model; default :func:`controller.identify.initial_guess`.
    fit_a : bool
        Also fit the numerator ``a``; otherwise ``a`` is held at ``model0.a`` (0 by
        default).
    m0 : float, optional
        MV at rest before ``t[0]``, MV units (default ``m[0]``).
    c0 : float, optional
        PV at rest before ``t[0]``, PV units.  When None it is fitted as a nuisance
        parameter, started from the mean of the leading rest rows.
    rel_rms_limit : float, optional
        Largest residual RMS as a fraction of the PV excursion (in (0, 1); default
        :data:`REL_RMS_LIMIT`, 2 %).  A nonlinear plant, whose transients no SOPDT follows
        that closely, needs more (:data:`NONLINEAR_REL_RMS_LIMIT`); the noise-based floor
        and all other tests are unchanged.
    disturbance : {"step", "none"}
        ``"step"`` (default): also try one unmeasured step load of unknown time and size
        (stage 4 of the module docstring) and keep it when it earns its keep;
        ``"none"``: the model alone.

    Returns
    -------
    FitResult
        Never raises on bad data: a malformed or uninformative record comes back
        ``rejected`` with the reason.

    Raises
    ------
    ValueError
        ``rel_rms_limit`` outside (0, 1), or an unknown ``disturbance`` (a caller's
        error, not the data's).

    Notes
    -----
    A fit that stops with ``b < B_HOLD`` and some dead time is repeated once from half
    that dead time turned into a minor lag, and the lower residual kept (see
    :func:`_restart_from_lag`; ``extras["restart"]`` reports both costs): at ``b = 0`` the
    gradient cannot tell a small lag from extra dead time, so the optimiser would
    otherwise stay on the bound.
    """
    rel_limit = REL_RMS_LIMIT if rel_rms_limit is None else float(rel_rms_limit)
    if not 0.0 < rel_limit < 1.0:
        raise ValueError(f"rel_rms_limit must be in (0, 1) (got {rel_rms_limit!r})")
    if disturbance not in loads.LOAD_KINDS:
        raise ValueError(f"disturbance must be one of {loads.LOAD_KINDS} "
                         f"(got {disturbance!r})")
    try:
        rec = _prepare(t, m, c, model0, fit_a, m0, c0)
        prob = _Problem(rec.t, rec.m, rec.c, rec.rest.m0, rec.model0.a * rec.model0.T,
                        fit_a, c0)
        start = _start_point(rec, fit_a, c0)
        opt = _fit(prob, start, rec.t.size, rec.rest.noise, rec.rest.c0)
    except _Rejected as rejected:
        return rejected.result()
    stage = _Stage(prob, start, opt, _quality(prob, opt, start, rec))
    load = {"kind": "none"}
    if disturbance == "step":
        stage, load = _with_load(rec, stage)
    return _result(rec, stage, load, FitLimits(rel_rms=rel_limit))


def _result(rec: _Record, stage: _Stage, load: dict, limits: FitLimits) -> FitResult:
    """Stage 5: the verdict on the fit kept, and the :class:`FitResult`."""
    prob, opt, q, res = stage.prob, stage.opt, stage.q, stage.opt.res
    fig = _figures(opt, q, rec.rest, _load_drift(stage, rec.rest, rec.c))
    verdict, reason = judge(fig, limits)
    if load["kind"] != "none":
        reason += (f"; with a step load of {load['size']:.4g} MV units at t = "
                   f"{load['t']:.6g} s fitted (F {load['test']['F'] or math.inf:.3g} > "
                   f"{loads.LOAD_F:g})")
    return FitResult(opt.model, q.rms, q.stderr, rec.t.size, int(res.nfev), fig.converged,
                     q.cond, verdict, reason, c0=float(opt.c0), noise=rec.rest.noise,
                     excursion=q.excursion, message=fig.message, disturbance=load,
                     extras={"njev": int(res.njev or 0), "status": int(res.status),
                             "held": q.held, "cond_all": q.cond_all, "restart": opt.restart,
                             "active_bounds": [prob.names[i] for i in
                                               np.flatnonzero(res.active_mask)],
                             "residual_rho": loads.effective_samples(
                                 opt.r, loads.RESIDUAL_FLOOR * q.excursion)[1]})



def refit_joint(records, model0: SOPDT, *, max_factor: float = 2.0,
                limits: FitLimits = FitLimits()) -> tuple[SOPDT | None, str]:
    """One SOPDT (``a`` held at ``model0``'s) fitted to records ``(t, m, c, m0)`` at
    once, each from its own rest (its rest PV a nuisance parameter).  For a transient
    cut short beside the step test that gave ``model0``: the short record alone cannot
    tell Kp from T, the small step hardly tells the dead time from the minor lag.
    ``(model, reason)``; model None unless converged, Kp and T within MAX_REL_STDERR,
    each record's residual within FitLimits.rms_limit and Kp, T within ``max_factor``."""
    m = model0.normalized()
    recs = [tuple(np.asarray(v, dtype=float) for v in r[:3]) + (float(r[3]),)
            for r in records]
    if not recs or any(r[0].size < MIN_SAMPLES for r in recs):
        return None, "too few samples"
    lead = m.a * m.T

    def fun(x):
        md = _Problem.model(1.0, x[1], x[2], x[3], lead)
        return np.concatenate([c - x[4 + i] - x[0] * response(md, t, mv, m0, 0.0)
                               for i, (t, mv, c, m0) in enumerate(recs)])

    q0 = min(max(4 * m.b / (1 + m.b) ** 2, _EDGE), 1 - _EDGE)
    x0 = [m.Kp, math.log(m.T * (1 + m.b)), q0, max(m.dead_time, _EDGE)] + [
        float(np.mean(r[2][:5])) for r in recs]
    lb = [-np.inf, -np.inf, 0.0, 0.0] + [-np.inf] * len(recs)
    ub = [np.inf, np.inf, 1.0, np.inf] + [np.inf] * len(recs)
    res = least_squares(fun, x0, bounds=(lb, ub), method="trf", x_scale="jac",
                        max_nfev=MAX_NFEV)
    if not res.success:
        return None, f"did not converge ({res.message})"
    model = _Problem.model(*res.x[:4], lead)
    s2 = 2.0 * res.cost / max(res.fun.size - res.x.size, 1)
    try:
        var = np.diag(np.linalg.inv(res.jac.T @ res.jac)) * s2
    except np.linalg.LinAlgError:
        return None, "singular"
    # ln S's SD is about T's relative one.
    if (math.sqrt(max(var[0], 0.0)) > limits.max_rel_stderr * abs(model.Kp)
            or math.sqrt(max(var[1], 0.0)) > limits.max_rel_stderr):
        return None, "Kp or T poorly determined"
    i0 = 0
    for t, _, c, _ in recs:
        r, i0 = res.fun[i0:i0 + t.size], i0 + t.size
        noise = float(np.std(np.diff(c, 2))) / math.sqrt(6.0)
        if math.sqrt(float(np.mean(r * r))) > limits.rms_limit(noise, float(np.ptp(c))):
            return None, "residual too large"
    if not (1 / max_factor <= model.Kp / m.Kp <= max_factor
            and 1 / max_factor <= model.T / m.T <= max_factor):
        return None, "too far from the model"
    return model, "accepted"
