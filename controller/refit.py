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
4. the verdict: :func:`judge`, a pure function of those figures (:class:`FitFigures`) and
   the limits (:class:`FitLimits`; the ``MAX_*``/``MIN_*`` constants below, each with its
   reason).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import OptimizeResult, least_squares

from . import identify
from .models import PARAMS, SOPDT, response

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
        and whether it was ``taken``; see :func:`refit`).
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
                "message": self.message}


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

    Internal parameters: ``Kp, lnS, q, theta, [lead], [c0]`` with ``S = T (1 + b)`` the sum
    of the time constants (s), ``q = 4b/(1+b)^2`` (4 x their product over the square of
    their sum, in [0, 1]), ``theta`` the dead time (s) and ``lead = aT`` (s).  These are
    the denominator/numerator coefficients up to smooth maps, so the response is smooth in
    them everywhere; in (T, b) it is not: the process is symmetric in its two lags, so at
    b = 1 the b and T columns of the Jacobian are exactly proportional and the fit of any
    plant whose best model has a repeated lag (the paper's third- and tenth-order plants)
    would be singular.
    """

    def __init__(self, t, m, c, m0, lead_fixed, fit_a, c0_fixed):
        self.t, self.m, self.c, self.m0 = t, m, c, m0
        self.lead_fixed, self.fit_a, self.c0_fixed = lead_fixed, fit_a, c0_fixed
        self.names = ["Kp", "lnS", "q", "theta"] + (["lead"] if fit_a else []) + (
            ["c0"] if c0_fixed is None else [])
        self._key, self._y = None, None

    def unpack(self, x):
        kp, lnS, q, theta = x[:4]
        i = 4
        lead = self.lead_fixed
        if self.fit_a:
            lead, i = x[i], i + 1
        c0 = x[i] if self.c0_fixed is None else self.c0_fixed
        return kp, lnS, q, theta, lead, c0

    @staticmethod
    def model(kp, lnS, q, theta, lead) -> SOPDT:
        b = _b_of_q(q)
        T = math.exp(min(lnS, 700.0)) / (1.0 + b)     # no OverflowError on a wild step
        return SOPDT(float(kp), T, b, float(theta) / T, float(lead) / T)

    def unit(self, lnS, q, theta, lead):
        return response(self.model(1.0, lnS, q, theta, lead), self.t, self.m, self.m0, 0.0)

    def _unit_cached(self, x):
        key = x.tobytes()
        if key != self._key:
            _, lnS, q, theta, lead, _ = self.unpack(x)
            self._key, self._y = key, self.unit(lnS, q, theta, lead)
        return self._y

    def fun(self, x):
        kp, *_, c0 = self.unpack(x)
        return self.c - (c0 + kp * self._unit_cached(x))

    def jac(self, x):
        kp, lnS, q, theta, lead, c0 = self.unpack(x)
        y = self._unit_cached(x)
        cols = [-y]
        S = math.exp(min(lnS, 700.0))
        hq = _FD_STEP if q + _FD_STEP <= 1.0 else -_FD_STEP     # stay inside q <= 1
        hs = _FD_STEP * S                                        # theta + hs >= 0 always
        steps = [(_FD_STEP, (lnS + _FD_STEP, q, theta, lead)),
                 (hq, (lnS, q + hq, theta, lead)),
                 (hs, (lnS, q, theta + hs, lead))]
        if self.fit_a:
            steps.append((hs, (lnS, q, theta, lead + hs)))
        for dx, args in steps:
            cols.append(-kp * (self.unit(*args) - y) / dx)
        if self.c0_fixed is None:
            cols.append(-np.ones_like(y))
        return np.column_stack(cols)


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
    return np.array([mdl.Kp, mdl.T, mdl.b, mdl.d, mdl.a, mdl.dead_time, c0], dtype=float)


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
    if not np.all(np.isfinite(cov)):
        return dict.fromkeys(_DERIVED, math.inf)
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
            for k, v in zip(_DERIVED, acc)}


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
    cov, cond, cond_all, held = _held_covariance(prob, opt, ssr, n, rec.p)
    stderr = _derived_stderr(prob, opt.res.x, cov, np.array(start.lb), np.array(start.ub))
    if held:
        stderr["b"] = math.nan
    if not prob.fit_a:
        stderr["a"] = 0.0
    if prob.c0_fixed is not None:
        stderr["c0"] = 0.0
    excursion = float(np.max(np.abs(rec.c - opt.r - opt.c0)))
    return _Quality(math.sqrt(ssr / n), cond, cond_all, held, stderr, excursion)


def _figures(opt: _Optimum, q: _Quality, rest: identify.RestValues) -> FitFigures:
    """What the verdict is judged on, gathered from the stages."""
    return FitFigures(converged=bool(opt.res.status > 0), message=str(opt.res.message),
                      cond=q.cond, Kp=opt.model.Kp, T=opt.model.T, stderr_Kp=q.stderr["Kp"],
                      stderr_T=q.stderr["T"], rms=q.rms, noise=rest.noise,
                      excursion=q.excursion, drift=rest.drift, n_rest=rest.n_rest)


def refit(t, m, c, model0: SOPDT | None = None, fit_a: bool = False,
          m0: float | None = None, c0: float | None = None, *,
          rel_rms_limit: float | None = None) -> FitResult:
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

    Returns
    -------
    FitResult
        Never raises on bad data: a malformed or uninformative record comes back
        ``rejected`` with the reason.

    Raises
    ------
    ValueError
        ``rel_rms_limit`` outside (0, 1) (a caller's error, not the data's).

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
    try:
        rec = _prepare(t, m, c, model0, fit_a, m0, c0)
        prob = _Problem(rec.t, rec.m, rec.c, rec.rest.m0, rec.model0.a * rec.model0.T,
                        fit_a, c0)
        start = _start_point(rec, fit_a, c0)
        opt = _fit(prob, start, rec.t.size, rec.rest.noise, rec.rest.c0)
    except _Rejected as rejected:
        return rejected.result()
    q = _quality(prob, opt, start, rec)
    fig = _figures(opt, q, rec.rest)
    verdict, reason = judge(fig, FitLimits(rel_rms=rel_limit))
    res = opt.res
    return FitResult(opt.model, q.rms, q.stderr, rec.t.size, int(res.nfev), fig.converged,
                     q.cond, verdict, reason, c0=float(opt.c0), noise=rec.rest.noise,
                     excursion=q.excursion, message=fig.message,
                     extras={"njev": int(res.njev or 0), "status": int(res.status),
                             "held": q.held, "cond_all": q.cond_all, "restart": opt.restart,
                             "active_bounds": [prob.names[i] for i in
                                               np.flatnonzero(res.active_mask)]})
