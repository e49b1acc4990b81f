"""Initial SOPDT estimates from a recorded transient (method.md section 3).

Two estimators, both cheap (no optimiser; :func:`initial_guess` evaluates the model about
60 times, :func:`step_estimate` not at all):

* :func:`step_estimate` -- a step-response record: the gain from the rest values before
  and after the step, and ``T``, ``b``, ``d`` from the times at which the normalised
  response crosses 20, 50 and 80 %.  This is Smith's two-point method (t20 and t60 fix
  the two lags when the dead time is known) extended by a third point so the dead time is
  read off the same curve instead of being guessed: on the exact SOPDT step response ``t_x = dT + T s_x(b)``, so the ratio
  ``(t80 - t50)/(t50 - t20)`` depends on ``b`` alone.  Exact on a noise-free SOPDT record
  (up to sampling); on other plants it is the usual approximate graphical fit.
* :func:`initial_guess` -- any record that starts and ends at rest (a bang-bang record, a
  pulse, a step): the method of areas gives ``T_ar = T (1 + b + d - a)`` and a small grid
  over ``b`` and ``d`` picks the shape, with ``Kp`` and the PV offset solved by linear least
  squares for each grid point (they enter the model linearly).

Times are in s, the MV in MV units, the PV in PV units.  Nothing here does I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from .models import SOPDT, response, step_response

__all__ = ["RestValues", "rest_values", "noise_level", "area_time", "step_estimate",
           "initial_guess", "MV_TOL", "MIN_REST_ROWS", "TAIL_FRACTION", "MIN_TAIL_ROWS",
           "STEP_LEVELS", "STEP_SMOOTH", "STEP_SMOOTH_NOISE", "PULSE_FRACTION", "GUESS_B",
           "GUESS_D", "GUESS_T_FACTORS"]

#: Relative tolerance (of the MV range, at least 1 MV unit) under which two MV samples
#: count as equal: the MV is the controller's own output, so only round-off separates
#: "equal" values (a CSV round trip, float32 storage).
MV_TOL = 1e-9

#: Fewest leading rest rows from which the PV noise (and drift) is taken from a straight
#: line fitted to them; with fewer there are under 3 degrees of freedom about the line, too
#: few for a usable standard deviation, and the difference-based estimate over the whole
#: record is used instead.
MIN_REST_ROWS = 5

#: The final rest values are averaged over this fraction of the record (the tail), but
#: never over rows before the last MV change and never over fewer than MIN_TAIL_ROWS.
#: 5 % of a record long enough to settle is well past the transient for the paper's plants.
TAIL_FRACTION = 0.05
MIN_TAIL_ROWS = 3

#: Normalised-response levels of the three-point step method.  20 % is Smith's first
#: point; 50 % and 80 % stay clear of the flat start (where a crossing time is dominated
#: by noise) and of the slow approach to the end.
STEP_LEVELS = (0.2, 0.5, 0.8)

#: With visible noise (above STEP_SMOOTH_NOISE of the PV change) the step response is
#: smoothed by a centred moving average over STEP_SMOOTH of its 20-80 % rise time before
#: the crossings are read: that cuts the scatter of the estimated b and d (their ratio
#: method is noise sensitive) at a bias far below that scatter (figures: README).
STEP_SMOOTH = 0.1
STEP_SMOOTH_NOISE = 1e-3

#: A record whose final MV change is below this fraction of its largest MV excursion
#: "ends where it started" (a pulse): the gain then comes from the zeroth moments
#: (``Kp = int dc / int dm``) rather than from the final rest values, which carry no gain
#: information.
PULSE_FRACTION = 0.05


@dataclass(frozen=True)
class RestValues:
    """Rest values of a record.

    Attributes
    ----------
    m0, c0 : float
        MV and PV at rest before the first MV change (MV units, PV units).
    m_final, c_final : float
        MV and PV at the end of the record (tail averages; MV units, PV units).
    n_rest : int
        Leading rows with the MV still at ``m0`` (``len(t)`` when it never changes).
    i_change : int or None
        Index of the first row with the MV away from ``m0`` (None when there is none).
    noise : float
        PV noise standard deviation, PV units (see :func:`noise_level`).
    drift : float
        Change of the PV over the rest rows along a fitted straight line, PV units (0 with
        fewer than :data:`MIN_REST_ROWS` rows): a process really at rest shows only noise.
    """

    m0: float
    c0: float
    m_final: float
    c_final: float
    n_rest: int
    i_change: int | None
    noise: float
    drift: float = 0.0


def _as_record(t, m, c):
    t, m, c = (np.asarray(x, dtype=float).ravel() for x in (t, m, c))
    if not t.size == m.size == c.size:
        raise ValueError(f"t, m, c must have equal lengths (got {t.size}, {m.size}, {c.size})")
    if t.size < 2:
        raise ValueError("a record needs at least 2 samples")
    if not (np.isfinite(t).all() and np.isfinite(m).all() and np.isfinite(c).all()):
        raise ValueError("the record contains non-finite values")
    if np.any(np.diff(t) <= 0):
        raise ValueError("sample times must be strictly increasing")
    return t, m, c


def _mv_changes(m: np.ndarray) -> np.ndarray:
    """Indices i >= 1 where the MV differs from the previous sample."""
    tol = MV_TOL * max(1.0, float(np.ptp(m)))
    return np.flatnonzero(np.abs(np.diff(m)) > tol) + 1


def _rest_line(c: np.ndarray, n_rest: int):
    """Least-squares line through the rest rows: (residual std, change over the rows)."""
    k = np.arange(n_rest, dtype=float)
    coef = np.polyfit(k, c[:n_rest], 1)
    resid = c[:n_rest] - np.polyval(coef, k)
    return float(math.sqrt(resid @ resid / (n_rest - 2))), float(coef[0] * (n_rest - 1))


def noise_level(c, n_rest: int) -> float:
    """PV noise standard deviation, PV units.

    From the leading ``n_rest`` rest rows when there are at least :data:`MIN_REST_ROWS`:
    the standard deviation about a straight line (a slow drift of the "rest" PV is not
    noise).  Otherwise a robust estimate from second differences of the whole record
    (``1.4826 MAD / sqrt(6)``), which sees white noise but hardly a smooth transient
    sampled finely.
    """
    c = np.asarray(c, dtype=float)
    if n_rest >= MIN_REST_ROWS:
        return _rest_line(c, n_rest)[0]
    if c.size < 3:
        return 0.0
    d2 = np.diff(c, 2)
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def rest_values(t, m, c, m0: float | None = None) -> RestValues:
    """Initial and final rest values of a record ``(t, m, c)``.

    Parameters
    ----------
    t : array_like, shape (n,)
        Strictly increasing sample times, s.
    m : array_like, shape (n,)
        MV (zero-order hold), MV units.
    c : array_like, shape (n,)
        Measured PV, PV units.
    m0 : float, optional
        MV at rest before the record, MV units (default ``m[0]``).  Give it when the record
        starts with the MV already away from rest; then there are no rest rows.

    Returns
    -------
    RestValues
        ``c0`` the mean PV over the leading rows where the MV still equals ``m0`` (``c[0]``
        when there are none); ``m_final``/``c_final`` means over the tail window (the last
        :data:`TAIL_FRACTION` of the record, after the last MV change).

    Raises
    ------
    ValueError
        Malformed record (length mismatch, non-finite values, times not increasing).
    """
    t, m, c = _as_record(t, m, c)
    n = t.size
    changes = _mv_changes(m)
    m_rest = float(m[0]) if m0 is None else float(m0)
    if abs(m[0] - m_rest) > MV_TOL * max(1.0, float(np.ptp(m))):
        changes = np.concatenate(([0], changes))      # the MV left rest before t[0]
    i_change = int(changes[0]) if changes.size else None
    n_rest = n if i_change is None else i_change
    last = int(changes[-1]) if changes.size else 0
    start = max(last, n - max(MIN_TAIL_ROWS, int(round(TAIL_FRACTION * n))))
    return RestValues(m0=m_rest, c0=float(np.mean(c[:n_rest])) if n_rest else float(c[0]),
                      m_final=float(np.mean(m[start:])), c_final=float(np.mean(c[start:])),
                      n_rest=n_rest, i_change=i_change, noise=noise_level(c, n_rest),
                      drift=_rest_line(c, n_rest)[1] if n_rest >= MIN_REST_ROWS else 0.0)


# ------------------------------------------------------------------ step response

def _unit_crossing(b: float, x: float) -> float:
    """Time (units of T) at which the unit-T, delay-free step response reaches ``x``."""
    model = SOPDT(1.0, 1.0, b, 0.0)
    return brentq(lambda tau: float(step_response(model, np.array([tau]))[0]) - x,
                  0.0, 60.0, xtol=1e-13)


def _crossing_time(t: np.ndarray, y: np.ndarray, x: float) -> float:
    """Time at which ``y`` crosses level ``x`` upward: the mean of the first up-crossing and
    the end of the last stretch below ``x`` (they coincide on a monotone record; with noise
    the mean is less biased than either), each linearly interpolated."""
    above = y >= x
    if not above.any() or above[0]:
        raise ValueError(f"the normalised response never crosses {x:.0%} from below")
    k = int(np.argmax(above))                       # first sample at or above x
    j = int(np.flatnonzero(~above)[-1])             # last sample below x
    if j == y.size - 1:
        raise ValueError(f"the normalised response ends below {x:.0%}")

    def interp(i):                                  # crossing between samples i and i+1
        return t[i] + (x - y[i]) * (t[i + 1] - t[i]) / (y[i + 1] - y[i])

    return 0.5 * (interp(k - 1) + interp(j))


def _shape_ratio(b: float) -> float:
    s1, s2, s3 = (_unit_crossing(b, x) for x in STEP_LEVELS)
    return (s3 - s2) / (s2 - s1)


def step_estimate(t, m, c) -> SOPDT:
    """SOPDT estimate (``a = 0``) from a step-response record.

    Parameters
    ----------
    t, m, c : array_like, shape (n,)
        Record: times (s), MV (MV units), PV (PV units).  The MV must be at rest over the
        first rows, change once (a step at ``t[i]``, zero-order hold) and stay there; the
        PV should have settled by the end (the gain comes from the tail average).

    Returns
    -------
    SOPDT
        ``Kp = (c_final - c0)/(m_final - m0)``; ``T``, ``b``, ``d`` from the 20/50/80 %
        crossing times (see the module docstring).  A ratio outside the SOPDT range is
        clipped to ``b = 0`` (first order, a heavier tail) or ``b = 1`` (a higher-order,
        more S-shaped plant); a negative apparent dead time is clipped to 0.

    Raises
    ------
    ValueError
        Not a single step, no PV change, or the response does not cross the levels.
    """
    t, m, c = _as_record(t, m, c)
    rest = rest_values(t, m, c)
    changes = _mv_changes(m)
    if changes.size != 1:
        raise ValueError(f"a step record has exactly one MV change (found {changes.size})")
    dm = rest.m_final - rest.m0
    dc = rest.c_final - rest.c0
    if dc == 0.0:
        raise ValueError("the PV does not change")
    i = rest.i_change
    ts, y = t[i:] - t[i], (c[i:] - rest.c0) / dc
    # The sample at the step itself still shows the rest PV; prepend it so a response that
    # rises within the first interval still has a sample below every level.
    ts = np.concatenate(([0.0], ts))
    y = np.concatenate(([0.0], y))
    t1, t2, t3 = (_crossing_time(ts, y, x) for x in STEP_LEVELS)
    if rest.noise > STEP_SMOOTH_NOISE * abs(dc):
        w = int(round(STEP_SMOOTH * (t3 - t1) / np.median(np.diff(ts[1:])))) // 2 * 2 + 1
        if 1 < w < y.size // 4:
            y = y.copy()
            y[w // 2 + 1:y.size - w // 2] = np.convolve(y[1:], np.ones(w) / w, "valid")
            t1, t2, t3 = (_crossing_time(ts, y, x) for x in STEP_LEVELS)
    ratio = (t3 - t2) / (t2 - t1)
    lo, hi = _shape_ratio(1.0), _shape_ratio(0.0)
    if ratio >= hi:
        b = 0.0
    elif ratio <= lo:
        b = 1.0
    else:
        b = brentq(lambda bb: _shape_ratio(bb) - ratio, 0.0, 1.0, xtol=1e-10)
    s1, _, s3 = (_unit_crossing(b, x) for x in STEP_LEVELS)
    T = (t3 - t1) / (s3 - s1)
    theta = max(0.0, t1 - T * s1)
    return SOPDT(dc / dm, T, b, theta / T)


# ------------------------------------------------------------------ any record

def _trapezoid(y: np.ndarray, h: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * h))


def area_time(t, m, c, rest: RestValues | None = None) -> tuple[float, float]:
    """Gain and area time ``T_ar = T (1 + b + d - a)`` (s) by the method of moments.

    For a record that starts and ends at rest, with ``dm = m - m0`` (zero-order hold,
    integrated exactly) and ``dc = c - c0`` (trapezoidal rule):

    * final MV differs from ``m0``: ``Kp = dc_final/dm_final`` and
      ``T_ar = int(Kp dm - dc) dt / (Kp dm_final)``;
    * a pulse (final MV back at ``m0``, see :data:`PULSE_FRACTION`): ``Kp = int dc / int dm``
      and ``T_ar = (int t dc / Kp - int t dm) / int dm``.

    Returns
    -------
    (Kp, T_ar) : tuple of float
        NaN where a quantity is undefined (no MV change, zero gain).
    """
    t, m, c = _as_record(t, m, c)
    rest = rest or rest_values(t, m, c)
    dm, dc = m - rest.m0, c - rest.c0
    h = np.diff(t)
    tt = t - t[0]
    excursion = float(np.max(np.abs(dm)))
    if excursion == 0.0:
        return math.nan, math.nan
    int_dm = float(np.sum(dm[:-1] * h))
    int_dc = _trapezoid(dc, h)
    dm_f = rest.m_final - rest.m0
    with np.errstate(all="ignore"):
        if abs(dm_f) >= PULSE_FRACTION * excursion:
            kp = (rest.c_final - rest.c0) / dm_f
            return kp, (kp * int_dm - int_dc) / (kp * dm_f)
        # First moment of a zero-order-hold MV: int t dm over [t_i, t_i+1) exactly.
        m1 = float(np.sum(dm[:-1] * 0.5 * (tt[1:] ** 2 - tt[:-1] ** 2)))
        kp = int_dc / int_dm
        return kp, (_trapezoid(tt * dc, h) / kp - m1) / int_dm


#: Shape grid of :func:`initial_guess`: b and d spanning the paper's plants (b from a
#: nearly first-order lag to a repeated pole, dead time from none to about one T).
GUESS_B = (0.05, 0.25, 0.5, 1.0)
GUESS_D = (0.0, 0.05, 0.15, 0.4, 1.0)
#: T multipliers tried around the area estimate (it is biased when the record has not
#: quite settled or the plant has a numerator).
GUESS_T_FACTORS = (0.6, 1.0, 1.6)


def initial_guess(t, m, c, m0: float | None = None) -> SOPDT:
    """Starting model for :func:`controller.refit.refit` from any record.

    Parameters
    ----------
    t, m, c : array_like, shape (n,)
        Record (s, MV units, PV units) starting at rest; it should end at rest too (the
        area estimate assumes it), but a record that has not quite settled still gives a
        usable start because the grid below brackets the area time.
    m0 : float, optional
        MV at rest before ``t[0]`` (default ``m[0]``).

    Returns
    -------
    SOPDT
        The grid point (``T = f T_ar / (1 + b + d)`` for ``f`` in
        :data:`GUESS_T_FACTORS`, ``b`` in :data:`GUESS_B`, ``d`` in :data:`GUESS_D`; plus
        :func:`step_estimate` on a step record) with the least squared deviation, its
        ``Kp`` solved by linear least squares together with the PV offset.  ``a = 0``.

    Raises
    ------
    ValueError
        Malformed record, or the MV never changes (nothing to identify).
    """
    t, m, c = _as_record(t, m, c)
    rest = rest_values(t, m, c, m0)
    if rest.i_change is None:
        raise ValueError("the MV never changes: the record holds no information on the process")
    m0 = rest.m0
    _, t_ar = area_time(t, m, c, rest)
    span = t[-1] - t[rest.i_change]
    if not (math.isfinite(t_ar) and 0.0 < t_ar < 10.0 * span):
        t_ar = span / 5.0           # a record is usually a few time constants long
    shapes = [(f * t_ar / (1.0 + b + d), b, d)
              for f in GUESS_T_FACTORS for b in GUESS_B for d in GUESS_D]
    if _mv_changes(m).size == 1 and rest.i_change > 0:
        try:
            s = step_estimate(t, m, c)
            shapes.append((s.T, s.b, s.d))
        except ValueError:
            pass                    # an unusable step record: the grid still applies
    best, best_ssr = None, math.inf
    ones = np.ones_like(c)
    for T, b, d in shapes:
        y = response(SOPDT(1.0, T, b, d), t, m, m0, 0.0)
        A = np.column_stack((y, ones))
        coef, *_ = np.linalg.lstsq(A, c, rcond=None)
        ssr = float(np.sum((A @ coef - c) ** 2))
        if coef[0] != 0.0 and ssr < best_ssr:
            best, best_ssr = SOPDT(float(coef[0]), T, b, d), ssr
    if best is None:
        raise ValueError("no PV response to the MV changes")
    return best
