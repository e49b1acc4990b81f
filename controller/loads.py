"""Unmeasured step loads in a recorded transient: where one would be, and whether it
earns its keep (used by :func:`controller.refit.refit`).

An unmeasured load that steps during a record (a change of the inlet temperature, of a
feed) is not in the recorded MV, yet the PV answers it, and the PID after t5 answers
*it* with an MV move that the model then has to explain as a response to the MV.  Fitted
without it, a record with a load of a third of the change gives a tight fit (RMS well
under the 2 % limit) with the gain and T tens of percent wrong.

The load is modelled *input-referred*: ``load`` MV units added to the process input from
``t_load`` s on, so the PV sees ``Kp * load * S(t - t_load)`` with ``S`` the model's own
unit step response (dead time included).  That is exact for a load entering where the
MV does (the water tank's inlet temperature enters vessel 1 as the heater does) and the
natural first approximation for any other; the size is in MV units, so it reads as "the
MV it would take to cancel the load".

Two pieces live here, both pure:

* :func:`scan` -- with the dynamics held, the PV is *linear* in the gain, the load's PV
  size and the rest PV, so every candidate load time is a 3-column linear least-squares
  problem (:class:`LoadShapes` makes all of them a few convolutions); the best local
  minima start the full nonlinear fit (:func:`local_minima`).
* :func:`load_test` -- whether the load fit is better by more than chance and more than
  structure: an F test of the two extra parameters whose degrees of freedom are those of
  the residual *after* the load fit, corrected for its lag-1 autocorrelation
  (:data:`LOAD_F`, :data:`MIN_LOAD_FRACTION`).

A load that the record cannot tell from a change of the model (a small step early in
the transient, which a slightly slower, weaker model explains to within the noise) is
not found; that is what :mod:`controller.evidence` is for.

Times in s, the MV in MV units, the PV in PV units.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .models import SOPDT, step_response

__all__ = ["LoadTest", "LoadShapes", "candidate_times", "scan", "fit_at", "local_minima",
           "effective_samples", "load_test", "LOAD_KINDS", "LOAD_F", "MIN_LOAD_FRACTION",
           "RESIDUAL_FLOOR", "SCAN_FRACTION", "MAX_CANDIDATES", "MIN_LOAD_ROWS"]

#: What :func:`controller.refit.refit` may fit besides the model: nothing, or one step
#: load of unknown time and size.
LOAD_KINDS = ("none", "step")

#: Critical value of the load's F statistic (2 numerator degrees of freedom, the
#: effective residual ones in the denominator).  The load's time is chosen by a search
#: over the record, so under "no load" the statistic is the largest of many correlated
#: F(2, .) values (a change-point test), not one F(2, .), and its tail is heavier.
#: Measured: on 150 records of the exact second-order plant with white noise the
#: largest was 4.4 (99th percentile 3.6).  On 140 clean records of the linear plants,
#: the water tank and the reactor (noise 0, 0.1 and 0.5 % of the change; true and
#: 30-40 % wrong models; both directions; two noise seeds) a load was selected on two
#: or three, all reactor decreases at 0.5 % noise, where the nonlinear gain's change
#: over the transient looks like a load (without the :data:`SCAN_FRACTION` screen: on 9
#: to 15, third-order, triple-lag and reactor records).  A 1 degF inlet step in the
#: water tank scores 10^2 to 10^6.
LOAD_F = 20.0

#: A load whose PV effect ``|Kp * load|`` is under this fraction of the transient's PV
#: excursion is never fitted: a late step load biases the gain by about its own size
#: relative to the excursion, and one of 1 % moves the model by less than one refit's
#: noise; fitting it would only trade the gain against a phantom.
MIN_LOAD_FRACTION = 0.01

#: White noise, as a fraction of the transient's PV excursion, assumed on every residual
#: by :func:`load_test`: a noise-free record's residual at round-off level is strongly
#: correlated (it is smooth), which alone would make a load fit's improvement look like
#: chance; below 0.01 % of the excursion a misfit matters to no model.
RESIDUAL_FLOOR = 1e-4

#: A scan's load time is refined by the full nonlinear fit only when the scan alone
#: (dynamics held) already gives an F statistic above this fraction of :data:`LOAD_F`:
#: a load that the full fit selects shows in the scan with the dynamics of the model in
#: use, or of the fit without a load, at least that clearly (a 0.3 degF inlet step in
#: the water tank at 0.1 % noise, 10 % of the change, scans at F 9.6; 1 degF at 30 and
#: more), while clean white-noise records scan under 4.4 (the 150 above), and so cost
#: two linear scans instead of a nonlinear fit (a 2000-sample refit 7 -> 10 ms).
SCAN_FRACTION = 0.25

#: At most this many candidate load times are scanned (a regular grid of sample
#: spacings): the scan is one step response per candidate, and the nonlinear fit
#: refines the time to a fraction of a sample anyway.
MAX_CANDIDATES = 400

#: The last candidate load time leaves this many samples after the load's effect
#: arrives (one dead time after it): a load in the last few rows is indistinguishable
#: from noise on them and from the gain.
MIN_LOAD_ROWS = 10


@dataclass(frozen=True)
class LoadTest:
    """Whether a fitted load earns its keep (:func:`load_test`).

    Attributes
    ----------
    F : float
        The F statistic of the load's two parameters, effective degrees of freedom.
    n_eff : float
        Effective residual samples of the load fit (lag-1 autocorrelation corrected).
    rho : float
        Lag-1 autocorrelation of the load fit's residual (clipped to [0, 1)).
    fraction : float
        The load's PV effect as a fraction of the excursion.
    selected : bool
        ``F > LOAD_F`` and ``fraction >= MIN_LOAD_FRACTION``.
    """

    F: float
    n_eff: float
    rho: float
    fraction: float
    selected: bool

    def to_dict(self) -> dict:
        def f(x):
            return float(x) if math.isfinite(x) else None
        return {"F": f(self.F), "n_eff": f(self.n_eff), "rho": f(self.rho),
                "fraction": f(self.fraction), "threshold": LOAD_F}


def candidate_times(t: np.ndarray, before: float, dead_time: float,
                    most: int = MAX_CANDIDATES) -> np.ndarray:
    """Candidate load times, s: a regular grid on the sample times (every sample, or
    every few to keep at most ``most``, extended back past the first) from ``before`` s
    ahead of the first sample (a load that struck before the record and is still being
    felt) to :data:`MIN_LOAD_ROWS` samples before the last sample can see it
    (``dead_time`` s, the model's).  Empty when the record is too short for any."""
    h = float(np.median(np.diff(t)))
    back = math.ceil(before / h)
    last = int(math.floor((float(t[-1]) - dead_time - float(t[0])) / h)) - MIN_LOAD_ROWS
    if last <= -back:
        return np.empty(0)
    stride = max(1, math.ceil((last + back + 1) / most))
    return float(t[0]) + h * np.arange(-back, last + 1, stride)


class LoadShapes:
    """The unit-gain PV responses ``S(t - tau)`` of the model ``unit`` (its gain ignored)
    to a unit load at each candidate time ``tau`` of ``taus`` (s), at the sample times
    ``t``: the columns of an ``(n, k)`` matrix that is only ever used through inner
    products (:meth:`dot`, :meth:`sq`) and single columns (:meth:`column`).

    On a uniformly sampled record with the load times on the sample grid (as
    :func:`candidate_times` makes them) every column is one step response shifted by
    whole samples, so the products are correlations with it (one convolution each, the
    matrix never formed); otherwise the matrix is formed.
    """

    def __init__(self, unit: SOPDT, t: np.ndarray, taus: np.ndarray) -> None:
        t = np.asarray(t, dtype=float)
        self.unit, self.t, self.taus = unit, t, np.asarray(taus, dtype=float)
        h = float(np.median(np.diff(t)))
        k = np.rint((self.taus - t[0]) / h)
        tol = 1e-9 * max(1.0, abs(float(t[-1])))
        if (np.max(np.abs(np.diff(t) - h)) <= tol
                and np.max(np.abs(self.taus - t[0] - k * h), initial=0.0) <= tol):
            self.k = k.astype(int)                        # load at sample index k (< 0: before)
            # The step response at whole lags j h, j = 0 .. n - 1 - min(k).
            self.s = step_response(unit, h * np.arange(t.size - min(int(self.k.min()), 0)))
            self.matrix = None
        else:
            self.k = self.s = None
            self.matrix = step_response(unit, t[:, None] - self.taus[None, :])

    def dot(self, v: np.ndarray) -> np.ndarray:
        """``v . S(t - tau_j)`` for every candidate j (``v``: shape (n,))."""
        if self.matrix is not None:
            return v @ self.matrix
        n = self.t.size
        # sum_i v[i] s[i - k] is the convolution of reversed v with s at n - 1 - k.
        from scipy.signal import fftconvolve   # slow to import; refits only
        full = fftconvolve(v[::-1], self.s)
        return full[n - 1 - self.k]

    def sq(self) -> np.ndarray:
        """``|S(t - tau_j)|^2`` for every candidate j."""
        if self.matrix is not None:
            return np.einsum("ij,ij->j", self.matrix, self.matrix)
        cum = np.cumsum(self.s ** 2)
        idx = self.t.size - 1 - self.k
        return np.where(idx >= 0, cum[np.maximum(idx, 0)], 0.0)

    def column(self, j: int) -> np.ndarray:
        """The unit load response of candidate ``j`` at the sample times."""
        if self.matrix is not None:
            return self.matrix[:, j]
        return step_response(self.unit, self.t - self.taus[j])


def scan(c: np.ndarray, y: np.ndarray, shapes: LoadShapes,
         c0: float | None = None) -> np.ndarray:
    """Sums of squares (PV units squared) of every candidate load time with the dynamics
    held: linear least squares of the PV ``c`` on the unit-gain response ``y`` to the MV,
    the candidate's unit-gain load response and, when ``c0`` is None, a constant; inf
    where a candidate's response is (nearly) empty or in the span of the others (a load
    too late to be seen, or so early that it is only an offset)."""
    cc = c if c0 is None else c - c0
    base = np.column_stack([y, np.ones_like(y)]) if c0 is None else y[:, None]
    q, _ = np.linalg.qr(base)
    rc = cc - q @ (q.T @ cc)
    num = shapes.dot(rc)                       # rc is orthogonal to the base already
    sq = shapes.sq()
    den = sq - sum(shapes.dot(q[:, i]) ** 2 for i in range(q.shape[1]))
    usable = den > 1e-9 * np.maximum(sq, 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(usable, rc @ rc - num ** 2 / den, np.inf)


def fit_at(c: np.ndarray, y: np.ndarray, shape: np.ndarray,
           c0: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One candidate of :func:`scan` solved: ``(coef, residual)`` with ``coef = (Kp,
    Kp * load, c0)`` -- gain (PV/MV), the load's PV size (PV units) and the rest PV (the
    given ``c0`` when fixed) -- and the residual, PV units."""
    cc = c if c0 is None else c - c0
    A = np.column_stack([y, shape] + ([np.ones_like(y)] if c0 is None else []))
    coef = np.linalg.lstsq(A, cc, rcond=None)[0]
    resid = cc - A @ coef
    return (coef if c0 is None else np.append(coef, c0)), resid


def local_minima(ssr: np.ndarray, most: int = 2, gap: int = 3) -> list[int]:
    """Indices of the ``most`` lowest local minima of a scan's sums of squares (finite
    ones, at least ``gap`` candidates apart), lowest first.  The scan holds the dynamics
    of one model; when those are wrong (distorted by the very load sought) the true
    load time is often a local minimum that is not the lowest, so the fit starts from
    more than one."""
    ssr = np.asarray(ssr, dtype=float)
    padded = np.concatenate(([np.inf], ssr, [np.inf]))
    mins = np.flatnonzero((ssr <= padded[:-2]) & (ssr <= padded[2:]) & np.isfinite(ssr))
    out: list[int] = []
    for i in mins[np.argsort(ssr[mins], kind="stable")]:
        if all(abs(int(i) - j) >= gap for j in out):
            out.append(int(i))
        if len(out) == most:
            break
    return out


def effective_samples(r: np.ndarray, floor: float = 0.0) -> tuple[float, float]:
    """``(n_eff, rho)``: the residual's lag-1 autocorrelation ``rho`` (clipped to [0, 1))
    and the number of independent samples it is worth, ``n (1 - rho) / (1 + rho)`` (the
    AR(1) variance-inflation rule; Bretherton et al. 1999).  A smooth structural misfit
    (rho near 1) is worth a handful of samples, white noise all of them.  ``floor`` (PV
    units) is white noise assumed on top of ``r``: a residual at round-off level is
    white, whatever its own correlation (:data:`RESIDUAL_FLOOR`)."""
    r = np.asarray(r, dtype=float)
    ss = float(r @ r) + r.size * floor ** 2
    rho = float(r[1:] @ r[:-1]) / ss if ss > 0 else 1.0
    rho = min(max(rho, 0.0), 1.0 - 1e-12)
    return r.size * (1.0 - rho) / (1.0 + rho), rho


def load_test(r0: np.ndarray, r1: np.ndarray, p: int, load_pv: float,
              excursion: float) -> LoadTest:
    """Does the load fit (residual ``r1``, ``p + 2`` parameters) beat the fit without a
    load (residual ``r0``, ``p`` parameters)?

    ``F = ((SSR0 - SSR1) / 2) / (SSR1 / (n_eff - p - 2))`` with ``n_eff`` the effective
    samples of ``r1`` (:func:`effective_samples`).  On a record that holds a real load and
    white noise the load fit leaves white noise: ``n_eff ~ n`` and F is large.  On a
    clean record of a plant the SOPDT does not follow exactly (a third-order plant, the
    reactor) the residual is a smooth misfit that a phantom load can shave a little
    off; that residual is strongly autocorrelated, worth only a few samples, and F stays
    small.  Both sums of squares carry the :data:`RESIDUAL_FLOOR` of white noise, so a
    noise-free record is judged as one with that much noise.  ``load_pv`` is the load's
    PV effect (PV units, ``Kp * load``) and ``excursion`` the transient's (PV units):
    see :data:`MIN_LOAD_FRACTION`.
    """
    floor = RESIDUAL_FLOOR * excursion
    extra = r1.size * floor ** 2
    ssr0, ssr1 = float(r0 @ r0) + extra, float(r1 @ r1) + extra
    n_eff, rho = effective_samples(r1, floor)
    dof = n_eff - p - 2
    if dof <= 0 or not ssr0 > ssr1:
        F = 0.0
    elif ssr1 <= 0.0:
        F = math.inf
    else:
        F = (ssr0 - ssr1) / 2.0 / (ssr1 / dof)
    fraction = abs(load_pv) / excursion if excursion > 0 else math.inf
    return LoadTest(F, n_eff, rho, fraction,
                    bool(F > LOAD_F and fraction >= MIN_LOAD_FRACTION))
