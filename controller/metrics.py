"""Measures of a set-point transient (method.md section 6), honest under measurement noise.

All times are in s from the set-point change; ``t`` may start before the change (a
pre-roll at rest), samples before ``t_change`` are ignored by the figures and used only
to measure the noise.  ``r0 -> r`` is the change, PV units; "past r" means beyond ``r``
in the direction of the change.

The noise rule
--------------
Measurement noise alone must read neither as "not settled" nor as overshoot, and a
noise-free record must give exactly the figures of the plain definitions.  With ``sigma``
the PV noise standard deviation (PV units) measured at rest on the pre-roll
(:func:`rest_noise`, which is :func:`controller.identify.noise_level` on the rows before
the change), or given:

* **settling** (:func:`settling_time`): the last time the PV is outside the band
  ``r +- max(band |r - r0|, 3 sigma)`` (:func:`band_width`).  With ``sigma > 0`` the PV
  is first smoothed by a centred (zero-phase) moving average over :data:`SMOOTH_SAMPLES`
  samples (the loop samples evenly; the two samples at each end take the nearest full
  window).  Why both: white noise leaves a 3-sigma band on 0.27 % of the samples, so
  over the hundreds of samples of a settled tail the raw PV *would* step out, and the
  last such sample -- often the very last, "never settled" -- would be read as the
  settling time.  The average divides the noise by ``sqrt(5)``, so the band is 6.7 of
  the smoothed noise's SDs: one false exit in about 5 x 10^10 samples, and still only
  one in 4 x 10^5 when the 20-sample pre-roll happened to read sigma 30 % low.  The
  centred average has no lag, and on a response that is smooth over 5 samples it moves
  the band crossing by a small fraction of a sample (a first-order approach with ``T =
  5 dt``: 0.2 sample).  The noise left still moves the crossing, by about ``(sigma /
  sqrt 5) / |slope of the PV there|`` (``(sigma / sqrt 5) T / band`` on a first-order
  approach): no rule reads a slow approach through heavy noise to the sample.
* **overshoot** (:func:`overshoot_pct`): the largest excursion past ``r`` of the same
  smoothed PV, minus ``3 sigma``, floored at 0, in % of ``|r - r0|``: the part of the
  excursion noise cannot explain.  Subtracting 3 sigma from the raw PV's peak would not
  do -- the peak of hundreds of settled noisy samples reaches past 3 sigma -- but the
  smoothed noise reaches 3 sigma about once in 10^11 samples, so a monotone response reads
  0.  The price: a true overshoot reads low by up to 3 sigma (overshoots smaller than
  that read 0); it is never read high by more than the smoothed noise at its peak.
  Filtering alone (no discount) would leave noise-sized "overshoots" on every record.
* **IAE** (:func:`iae`) stays the plain integral of ``|c - r|`` of the raw PV: noise
  adds about ``0.8 sigma`` per s to it, which is what the loop really had.

A measured ``sigma`` counts as 0 under :data:`ROUNDOFF` of the PV's scale (a simulated
rest PV is constant up to round-off, which a line fit reports as ~1e-16) or under
:data:`NEGLIGIBLE` of ``|r - r0|`` (noise that small moves no figure visibly: the
overshoot by 0.03 points at most, the bands not at all; but a noise-free pre-roll still
settling along a curve reads its curvature as "noise" of that order, 1e-7 to 1e-4 of
the change in the noise-free water-tank and reactor demos).  With fewer than
:data:`~controller.identify.MIN_REST_ROWS` pre-roll rows there is no rest to measure it
on: it is then 0 unless given.  With ``sigma = 0`` there is no smoothing and no
discount, and every figure is bit for bit the plain definition's.

Whether the change started at rest is :func:`start_state`.  Nothing here does I/O.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["settling_time", "overshoot_pct", "iae", "summary", "rest_noise", "band_width",
           "start_state", "NOISE_BANDS", "SMOOTH_SAMPLES", "ROUNDOFF", "NEGLIGIBLE",
           "REST_DRIFT"]

#: The noise floor of the settling band and the overshoot discount, in noise SDs.
NOISE_BANDS = 3.0

#: Width of the centred moving average applied to a noisy PV (odd, samples).
SMOOTH_SAMPLES = 5

#: A measured noise SD below this fraction of the PV's scale (the larger of the largest
#: pre-roll |PV| and |r - r0|) is round-off, not noise.
ROUNDOFF = 1e-9

#: A measured noise SD below this fraction of ``|r - r0|`` is taken as 0: its 3 sigma is
#: under 1.5 % of the 2 % band, and a still-settling noise-free pre-roll reads that much.
NEGLIGIBLE = 1e-4

#: :func:`start_state`: a pre-roll drift beyond its noise and beyond this fraction of
#: ``|r - r0|`` (a tenth of the 2 % band: less cannot move a reported figure visibly) is
#: a PV still moving at the change.
REST_DRIFT = 0.002


def _arrays(t, c):
    return np.asarray(t, dtype=float), np.asarray(c, dtype=float)


def _after(t, c, t_change):
    t, c = _arrays(t, c)
    keep = t >= t_change
    return t[keep], c[keep]


def _sigma(noise) -> float:
    """``noise`` checked: a finite SD >= 0, PV units."""
    s = float(noise)
    if not (math.isfinite(s) and s >= 0.0):
        raise ValueError(f"noise must be a finite SD >= 0 (got {noise!r})")
    return s


def _seen(c: np.ndarray, sigma: float) -> np.ndarray:
    """The PV the figures read: as recorded without noise, else its centred moving
    average over :data:`SMOOTH_SAMPLES` samples (the first and last full windows serve
    the samples within half a window of the ends; a record shorter than the window is
    read as recorded)."""
    w = SMOOTH_SAMPLES
    if sigma <= 0.0 or c.size < w:
        return c
    mean = np.convolve(c, np.ones(w) / w, "valid")          # centred on c[h:n-h]
    h = w // 2
    return np.concatenate((np.full(h, mean[0]), mean, np.full(h, mean[-1])))


def rest_noise(t, c, r0: float, r: float, t_change: float = 0.0) -> float:
    """PV noise SD measured at rest on the pre-roll (the samples before ``t_change``),
    PV units.

    :func:`controller.identify.noise_level` of those rows (the SD about a fitted straight
    line, so a slow drift is not noise); 0 with fewer than
    :data:`~controller.identify.MIN_REST_ROWS` of them, or when below :data:`ROUNDOFF` of
    the PV's scale or :data:`NEGLIGIBLE` of ``|r - r0|``.
    """
    from .identify import MIN_REST_ROWS, noise_level   # scipy: only when measuring

    t, c = _arrays(t, c)
    pre = c[t < t_change]
    if pre.size < MIN_REST_ROWS or not np.isfinite(pre).all():
        return 0.0
    sigma = noise_level(pre, pre.size)
    scale = max(float(np.abs(pre).max()), abs(r - r0))
    return sigma if sigma > max(ROUNDOFF * scale, NEGLIGIBLE * abs(r - r0)) else 0.0


def band_width(band: float, r0: float, r: float, noise: float = 0.0) -> float:
    """Half-width of the settling band, PV units: ``max(band |r - r0|, 3 noise)``
    (``band`` a fraction, ``noise`` the PV noise SD)."""
    return max(band * abs(r - r0), NOISE_BANDS * _sigma(noise))


def settling_time(t, c, r0: float, r: float, band: float = 0.10, t_change: float = 0.0,
                  noise: float = 0.0) -> float:
    """Last time the PV is outside ``r +- band_width(band, r0, r, noise)``, from the
    change, in s.

    With ``noise > 0`` the PV is smoothed first (module docstring).  The exit is linearly
    interpolated between the last sample outside the band and the next one, so the figure
    does not jump by a whole sample period.  Returns 0 if the PV never leaves the band and
    ``inf`` if it is outside at the end of the record.
    """
    t, c = _after(t, c, t_change)
    sigma = _sigma(noise)
    c = _seen(c, sigma)
    tol = band_width(band, r0, r, sigma)
    out = np.abs(c - r) > tol
    if not out.any():
        return 0.0
    i = int(np.flatnonzero(out)[-1])
    if i == c.size - 1:
        return float("inf")
    # Interpolate the crossing of |c - r| = tol between samples i (outside) and i+1.
    e0, e1 = abs(c[i] - r), abs(c[i + 1] - r)
    frac = (e0 - tol) / (e0 - e1) if e0 != e1 else 0.0
    return float(t[i] + frac * (t[i + 1] - t[i]) - t_change)


def overshoot_pct(t, c, r0: float, r: float, t_change: float = 0.0,
                  noise: float = 0.0) -> float:
    """Largest excursion past ``r`` in the direction of the change, % of ``|r - r0|``
    (0 when the PV never passes ``r``); with ``noise > 0`` of the smoothed PV and less
    ``3 noise`` (module docstring)."""
    _, c = _after(t, c, t_change)
    if r == r0:
        return 0.0
    sigma = _sigma(noise)
    past = (_seen(c, sigma) - r) * np.sign(r - r0)
    peak = past.max() - NOISE_BANDS * sigma if sigma > 0.0 else past.max()
    return float(max(0.0, peak) / abs(r - r0) * 100.0)


def iae(t, c, r: float, t_change: float = 0.0) -> float:
    """Integral of ``|c - r|`` dt from the change to the end of the record (trapezoid),
    PV units x s; the raw PV, noise included."""
    t, c = _after(t, c, t_change)
    e = np.abs(c - r)
    return float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(t)))


def summary(t, c, r0: float, r: float, t_change: float = 0.0,
            noise: float | None = None) -> dict:
    """The figures of one transient under the noise rule (module docstring).

    Parameters
    ----------
    t, c : array_like
        Sample times (s) and PV (PV units), a pre-roll before ``t_change`` allowed.
    r0, r : float
        The change, PV units.
    t_change : float
        Time of the set-point change, s.
    noise : float, optional
        PV noise SD, PV units.  Default: measured on the pre-roll (:func:`rest_noise`).
        0 gives the plain definitions (a noise-free PV: the "true" figures).

    Returns
    -------
    dict
        ``settling_10``, ``settling_2`` (s from the change, ``inf`` never settled),
        ``overshoot_pct`` (% of ``|r - r0|``), ``iae`` (PV units x s), ``final_pv`` (the
        last sample, PV units), ``noise_sd`` (the SD used, PV units) and ``band_10``,
        ``band_2`` (the half-widths of the bands used, PV units).
    """
    sigma = rest_noise(t, c, r0, r, t_change) if noise is None else _sigma(noise)
    return {
        "settling_10": settling_time(t, c, r0, r, 0.10, t_change, sigma),
        "settling_2": settling_time(t, c, r0, r, 0.02, t_change, sigma),
        "overshoot_pct": overshoot_pct(t, c, r0, r, t_change, sigma),
        "iae": iae(t, c, r, t_change),
        "final_pv": float(np.asarray(c)[-1]),
        "noise_sd": sigma,
        "band_10": band_width(0.10, r0, r, sigma),
        "band_2": band_width(0.02, r0, r, sigma),
    }


def start_state(t, c, r0: float, r: float, t_change: float = 0.0,
                noise: float | None = None) -> str:
    """``"rest"`` or ``"moving"``: whether the PV was still moving at the change.

    The rule: a straight line is fitted to the pre-roll (the ``n`` samples before
    ``t_change``); the PV is ``moving`` when the line's change over the pre-roll exceeds
    3 standard errors of that change under the noise (``3 noise (n-1) sqrt(12 / (n (n^2
    - 1)))``, white noise about a line) plus :data:`REST_DRIFT` of ``|r - r0|`` (and
    round-off).  ``noise`` as in :func:`summary` (default measured on the pre-roll).
    With fewer than 3 pre-roll samples nothing tells: ``rest``, which the plan assumes.
    """
    t, c = _arrays(t, c)
    pre = c[t < t_change]
    n = pre.size
    if n < 3 or not np.isfinite(pre).all():
        return "rest"
    sigma = rest_noise(t, c, r0, r, t_change) if noise is None else _sigma(noise)
    drift = float(np.polyfit(np.arange(n, dtype=float), pre, 1)[0]) * (n - 1)
    stderr = sigma * (n - 1) * math.sqrt(12.0 / (n * (n * n - 1.0)))
    scale = max(float(np.abs(pre).max()), abs(r - r0))
    limit = NOISE_BANDS * stderr + REST_DRIFT * abs(r - r0) + ROUNDOFF * scale
    return "moving" if abs(drift) > limit else "rest"
