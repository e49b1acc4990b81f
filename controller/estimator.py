"""A Kalman filter on the SOPDT model with an input-disturbance state (offset-free estimation).

The controller plans from the model's *undelayed* cascade states
(:func:`controller.plan.plan_from_state`).  Running the model open loop beside the plant
gives those states only while the model and the rest point are exact; an unmeasured load
or a small gain error leaves the plan aimed at the wrong rest point.  This module
estimates the states from the PV, with an unmeasured input disturbance ``d`` (MV units, a
random walk: the offset-free practice of model-predictive control) added to the MV.

Model and sign conventions
--------------------------
The process input is the *effective* MV ``u + d``: ``u`` the MV held (MV units), ``d``
the disturbance referred to the input (MV units; positive ``d`` acts like more MV, so it
raises the PV when ``Kp > 0``).  With the cascade of :mod:`controller.models`::

    bT x1' = (u + d) - x1,   T x2' = x1 - x2,   y = (1 - a) x2 + a x1
    c(t)   = c_ref + Kp (y(t - dT) - m_ref) + v,        v ~ N(0, noise_sd^2) per sample
    d      : random walk, E[(d(t + h) - d(t))^2] = q h

``(c_ref, m_ref)`` is the rest point the model is linear about (PV units, MV units): at
rest with ``u = m_ref`` and ``d = 0`` the PV is ``c_ref``.

How the filter is built
-----------------------
By linearity the delayed cascade state splits into ``U(t - dT) + e(t)``: ``U`` is the
model driven by the known MV alone (propagated exactly, one step per sample, and kept
for the last dead time so that ``U(t - dT)`` is exact for a dead time that is not a
multiple of the period), and ``e`` is the part driven by ``d``.  The Kalman filter's
state is ``z = (e1, e2, d)``; its transition over a period ``h`` (any length: samples
may be irregular) is the model's exact propagation for a piecewise-constant input (as
:func:`controller.models.propagate`), and the known MV drops out of it.
The undelayed state now, the one the plan needs, is the delayed state carried through
the inputs still inside the dead time, with ``d`` held at its estimate::

    x(t) = U(t) + Phi(dT) e(t) + Gamma(dT) d_hat

Tuning
------
``R = noise_sd^2``.  The random walk's intensity is set from ``disturbance_tc`` (s), the
time over which the estimate should follow a step load: ``q = R h_bar / (Kp
disturbance_tc)^2`` (MV^2/s), with ``h_bar`` a running mean of the sample spacing.  For a
disturbance seen directly in the PV this makes the steady Kalman filter a first-order
lag of time constant ``disturbance_tc``; through the process's own lags and dead time
the estimate follows more slowly (measured below).  Scaling ``q`` with ``h_bar`` keeps
the tracking speed independent of the sample period (faster sampling brings more
samples, each as noisy).  The default is :func:`default_disturbance_tc`, the major time
constant ``T``, chosen by the measurement below.

Measured (``python -m bench.estimator_bench``): the water tank simulator (Eq 25:
``Kp = 12.09`` degF/kW, ``T = 151.8`` s, ``bT = 81.0`` s, ``dT = 24.7`` s) sampled every
1 s, the exact model, a -0.1 kW step load on the heater.  The gain does not depend on
the data, so tracking is measured noise-free; noise figures are medians over 40 seeds
at 2 % noise (SD 0.0632 degF).  Times in s after the load enters the heater; the PV
itself makes 63 % of its response to the load in 272 s.

===========================  =====  =====  =====  ===========  ===========  ==========
``disturbance_tc`` (s)        t63    t10    t5    d SD (kW)    d SD (degF)  PV est SD
===========================  =====  =====  =====  ===========  ===========  ==========
24.7 (``dT``)                 201    268    426    0.00112      0.0136       0.0065
100                           336    480    529    0.00042      0.0051       0.0038
151.8 (``T``, the default)    402    598    673    0.00031      0.0038       0.0031
257.5 (``T + bT + dT``)       520    833    974    0.00022      0.0026       0.0024
===========================  =====  =====  =====  ===========  ===========  ==========

(t63: ``d_hat`` reaches 63 % of the load; t10, t5: stays within 10 %, 5 % of it.  "d SD
(degF)" is ``|Kp|`` times the SD of ``d_hat`` at rest, the PV offset it would put into
a plan; "PV est SD" the SD of the filtered PV's error, 5 % of the measurement noise at
the default.)  At the default ``d_hat`` is quieter than the mean PV over ``T`` s (SD
``noise_sd sqrt(h/T)`` = 0.0051 degF here: the rest point the controller plans from
otherwise), yet it follows a load to 5 % in about 4.5 ``T``.  One update costs 3-6 us
(best of five runs on the shared 2-core machine) at a dead time of 49 samples: three
evaluations of the lag exponentials and a few dozen multiplications in plain floats,
independent of the dead time's length.

Use in the controller
---------------------
At every sample: ``est.update(t, pv, mv_held)`` (the MV the plant held since the last
sample), then plan a set point ``r`` with ``plan_with_disturbance(est, r, mv_max,
mv_min)``: one call, times from ``t``, MVs in real units.  To start, or on another
model (a refit adopted, the other direction's model): the constructor at the rest point
(mean PV and MV), or :meth:`DisturbanceEstimator.from_record` on the samples at rest,
which is what :class:`controller.modes.TimeOptimalController` does; :meth:`rebase`
instead keeps the old estimate's rest PV (for a model known to be close).
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

# _lag_terms is the models module's one exact evaluation of the lag exponentials
# (continuous through b -> 1 and b -> 0): the filter must propagate exactly as the model.
from .models import SOPDT, ModelState, _lag_terms
from .plan import plan_from_state
from .switching import INFEASIBLE, INVALID, SwitchingResult

__all__ = ["DisturbanceEstimator", "default_disturbance_tc", "plan_with_disturbance"]

#: Weight of the newest spacing in the running mean of the sample period.
_PERIOD_WEIGHT = 1.0 / 16.0
#: Lag-term cache bound (entries): regular sampling uses a handful of interval lengths.
_CACHE_MAX = 64


def default_disturbance_tc(model: SOPDT) -> float:
    """Default ``disturbance_tc``: the major time constant ``T``, s.

    Chosen by measurement (module docstring): the estimate of ``d`` is then quieter
    than the mean of the PV over ``T`` s (the rest point the controller otherwise plans
    from, whose SD is ``noise_sd sqrt(h/T)``), and it follows a step load to within 5 %
    in about 4.5 ``T``.  Much faster settings mostly add noise: the estimate cannot
    tell a load from noise before the PV has responded to it.
    """
    return model.normalized().T


def _finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _check_sample(t, pv, mv, last: float | None) -> None:
    """ValueError unless ``t``, ``pv`` and ``mv`` are finite and ``t`` is later than the
    last update's time ``last`` (None before the first): a filter's update arguments."""
    if not _finite(t, pv, mv):
        raise ValueError(f"t, pv and mv must be finite (got {t!r}, {pv!r}, {mv!r})")
    if last is not None and not t - last > 0:
        raise ValueError(f"t={t!r} is not later than the last update ({last!r})")


def _check_model(model, c_ref, m_ref) -> None:
    """ValueError unless ``model`` is a valid SOPDT and the rest point is finite."""
    if not isinstance(model, SOPDT):
        raise ValueError(f"model must be an SOPDT (got {type(model).__name__})")
    bad = model.problem()
    if bad:
        raise ValueError(f"invalid model: {bad}")
    if not _finite(c_ref, m_ref):
        raise ValueError(f"c_ref and m_ref must be finite (got {c_ref!r}, {m_ref!r})")


class DisturbanceEstimator:
    """Kalman filter for the SOPDT model's states and an input disturbance (module
    docstring).

    Parameters
    ----------
    model : SOPDT
        The model (b > 1 is swapped, see :meth:`SOPDT.normalized`; :attr:`model` is the
        normalized one, whose cascade :attr:`state` is given in).
    c_ref, m_ref : float
        The rest point the model is linear about, PV units and MV units; the filter
        starts at rest there with ``d = 0``.
    noise_sd : float
        Measurement noise SD of one PV sample, PV units (> 0; for a noise-free PV any
        small value: only the ratio of the noise to the disturbance intensity matters).
    disturbance_tc : float, optional
        How fast (s) the estimate should follow a step load; default
        :func:`default_disturbance_tc`.
    t0 : float, optional
        Time (s) of the rest point: the MV was ``m_ref`` before it.  Default: the time
        of the first :meth:`update`, which then only corrects (no propagation).
    d_sd0 : float, optional
        Prior SD of ``d``, MV units (default ``noise_sd/|Kp|``: the rest point known to
        one sample's noise).  The prior is "at rest": the cascade states' errors are
        fully correlated with ``d``'s.

    Raises
    ------
    ValueError
        An invalid model, a non-finite rest point, ``noise_sd <= 0`` or
        ``disturbance_tc <= 0``.
    """

    def __init__(self, model: SOPDT, c_ref: float, m_ref: float, *, noise_sd: float,
                 disturbance_tc: float | None = None, t0: float | None = None,
                 d_sd0: float | None = None) -> None:
        if not (_finite(noise_sd) and noise_sd > 0):
            raise ValueError(f"noise_sd must be finite and > 0 (got {noise_sd!r})")
        if disturbance_tc is not None and not (_finite(disturbance_tc) and disturbance_tc > 0):
            raise ValueError(f"disturbance_tc must be finite and > 0 (got {disturbance_tc!r})")
        if t0 is not None and not _finite(t0):
            raise ValueError(f"t0 must be finite (got {t0!r})")
        if d_sd0 is not None and not (_finite(d_sd0) and d_sd0 >= 0):
            raise ValueError(f"d_sd0 must be finite and >= 0 (got {d_sd0!r})")
        self.noise_sd = float(noise_sd)
        self._R = self.noise_sd ** 2
        self._tc_given = disturbance_tc
        self.t = None if t0 is None else float(t0)
        self._h_bar = None
        self._mv = None
        self._set_model(model, c_ref, m_ref)
        sd0 = self.noise_sd / abs(self.model.Kp) if d_sd0 is None else float(d_sd0)
        self._restart(float(m_ref), 0.0, sd0 * sd0)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_record(cls, model: SOPDT, t, pv, mv, *, noise_sd: float,
                    disturbance_tc: float | None = None) -> DisturbanceEstimator:
        """An estimator brought up to date on a record of samples near rest.

        Parameters
        ----------
        model : SOPDT
        t, pv, mv : array_like, shape (n,), n >= 1
            Sample times (s, increasing), PV (PV units) and MV (MV units, each held from
            its own sample time until the next: the record convention).
        noise_sd, disturbance_tc : float
            As for the constructor.

        Returns
        -------
        DisturbanceEstimator
            Rest point the record's mean PV and MV, started at ``t[0]`` and updated with
            every sample, so its time is ``t[-1]`` and the next :meth:`update` takes
            ``mv[-1]`` as the MV held since then.
        """
        t, pv, mv = (np.asarray(v, dtype=float) for v in (t, pv, mv))
        if not (t.ndim == 1 and t.size >= 1 and t.shape == pv.shape == mv.shape):
            raise ValueError("t, pv, mv must be 1-D and of one length >= 1")
        est = cls(model, float(pv.mean()), float(mv.mean()), noise_sd=noise_sd,
                  disturbance_tc=disturbance_tc)
        est.update(float(t[0]), float(pv[0]), float(mv.mean()))
        for i in range(1, t.size):
            est.update(float(t[i]), float(pv[i]), float(mv[i - 1]))
        est._mv = float(mv[-1])
        return est

    def _set_model(self, model: SOPDT, c_ref: float, m_ref: float) -> None:
        """Adopt ``model`` and the rest point; precompute what every update reuses."""
        _check_model(model, c_ref, m_ref)
        m = model.normalized()
        self.model, self.c_ref, self.m_ref = m, float(c_ref), float(m_ref)
        self._dead = m.dead_time
        # H = Kp (a, 1 - a, 0): the PV's sensitivity to the delayed cascade states.
        self._h1, self._h2 = m.Kp * m.a, m.Kp * (1.0 - m.a)
        self._pv_offset = self.c_ref - m.Kp * self.m_ref
        self._cache: dict[float, tuple[float, float, float]] = {}
        self._window = self._terms(self._dead)
        self.disturbance_tc = (default_disturbance_tc(m) if self._tc_given is None
                               else float(self._tc_given))

    def _restart(self, u_rest: float, d: float, d_var: float) -> None:
        """At rest under MV ``u_rest`` (held for all time before now) with disturbance
        ``d`` of variance ``d_var`` (MV^2) and the cascade's errors equal to its (at
        rest); the input history emptied."""
        self._u_rest = u_rest
        self._U1 = self._U2 = u_rest
        self._Ud = (u_rest, u_rest)
        self._hist: deque[tuple[float, float, float, float]] = deque()
        self._e1 = self._e2 = self._d = d
        # [p11, p12, p13, p22, p23, p33] of the symmetric 3x3 covariance of (e1, e2, d).
        self._P = [d_var] * 6
        self._innov = 0.0
        self._innov_sd = math.sqrt(self._pv_var() + self._R)

    def _terms(self, h: float) -> tuple[float, float, float]:
        """``(e1, eb, phi)`` for an interval of ``h`` s (cached: samples repeat)."""
        got = self._cache.get(h)
        if got is None:
            if len(self._cache) >= _CACHE_MAX:
                self._cache.clear()
            got = self._cache[h] = _lag_terms(self.model, h)
        return got

    # ------------------------------------------------------------------ the update
    def update(self, t: float, pv: float, mv: float) -> None:
        """Take the PV sample at ``t`` (s), after ``mv`` (MV units) was held since the
        previous update (the MV the plant actually held: clipped, not the command).
        The first update of an estimator made without ``t0`` only corrects: no time
        has passed for it, and ``mv`` is not used.

        Raises
        ------
        ValueError
            A non-finite argument, or ``t`` not later than the previous update.
        """
        _check_sample(t, pv, mv, self.t)
        if self.t is not None:
            self._predict(t - self.t, float(mv))
        self.t, self._mv = float(t), float(mv)
        self._Ud = self._u_at(self.t - self._dead, drop=True)
        self._correct(float(pv))

    def coast(self, t: float, mv: float) -> None:
        """No sample: carry the estimate to ``t`` (s) under ``mv`` (MV units) held since
        the last update, on the model alone (a link lost, and what the plant held meanwhile
        known); its uncertainty grows as over any prediction.  The next :meth:`update`
        goes on from ``t``."""
        if not _finite(t, mv) or self.t is None or not t > self.t:
            raise ValueError(f"coast needs a finite t after the last update and a finite "
                             f"mv (got t={t!r}, mv={mv!r}, last {self.t!r})")
        self._predict(t - self.t, float(mv))
        self.t, self._mv = float(t), float(mv)
        self._Ud = self._u_at(self.t - self._dead, drop=True)

    def _predict(self, h: float, u: float) -> None:
        """Carry ``U``, ``z = (e1, e2, d)`` and its covariance over ``h`` s under MV ``u``."""
        self._hist.append((self.t, self._U1, self._U2, u))
        e1, eb, phi = self._terms(h)
        d1 = self._U1 - u
        self._U1, self._U2 = u + d1 * eb, u + (self._U2 - u) * e1 + d1 * phi
        # z' = F z with F = [[eb, 0, g1], [phi, e1, g2], [0, 0, 1]]: the cascade under d.
        g1, g2 = 1.0 - eb, 1.0 - e1 - phi
        d, x1 = self._d, self._e1
        self._e1 = eb * x1 + g1 * d
        self._e2 = phi * x1 + e1 * self._e2 + g2 * d
        hb = self._h_bar
        self._h_bar = hb = h if hb is None else hb + _PERIOD_WEIGHT * (h - hb)
        q = self._R * hb / (self.model.Kp * self.disturbance_tc) ** 2
        self._P = _covariance_step(self._P, e1, eb, phi, q * h)

    def _correct(self, pv: float) -> None:
        """The measurement update with the PV sample ``pv``."""
        h1, h2 = self._h1, self._h2
        p11, p12, p13, p22, p23, p33 = self._P
        v1, v2, v3 = p11 * h1 + p12 * h2, p12 * h1 + p22 * h2, p13 * h1 + p23 * h2
        s = h1 * v1 + h2 * v2 + self._R
        innov = pv - self._pv_of(self._Ud, self._e1, self._e2)
        k1, k2, k3 = v1 / s, v2 / s, v3 / s
        self._e1 += k1 * innov
        self._e2 += k2 * innov
        self._d += k3 * innov
        # P - v v'/S, written on the six distinct entries so that P stays symmetric; the
        # clamp keeps round-off from making d's variance negative when it is tiny.
        self._P = [p11 - k1 * v1, p12 - k1 * v2, p13 - k1 * v3,
                   p22 - k2 * v2, p23 - k2 * v3, max(p33 - k3 * v3, 0.0)]
        self._innov, self._innov_sd = innov, math.sqrt(s)

    def _pv_of(self, ud: tuple[float, float], e1: float, e2: float) -> float:
        """PV (PV units) of the delayed state ``ud + e``."""
        return self._pv_offset + self._h1 * (ud[0] + e1) + self._h2 * (ud[1] + e2)

    def _pv_var(self) -> float:
        p11, p12, _, p22, _, _ = self._P
        h1, h2 = self._h1, self._h2
        return max(h1 * h1 * p11 + 2.0 * h1 * h2 * p12 + h2 * h2 * p22, 0.0)

    def _u_at(self, tau: float, drop: bool = False) -> tuple[float, float]:
        """``U(tau)`` (MV units) for ``t - dT <= tau <= t`` (s), exact: the kept state
        before ``tau`` carried through the MV held after it; at rest before the first
        kept entry.  ``drop`` forgets the entries no later update needs (their lookups
        only move forward)."""
        hist = self._hist
        if drop and tau >= self.t:            # no dead time: nothing kept is needed again
            hist.clear()
        elif drop:
            while len(hist) > 1 and hist[1][0] <= tau:
                hist.popleft()
        if tau >= self.t:
            return self._U1, self._U2
        i = 0
        while i + 1 < len(hist) and hist[i + 1][0] <= tau:
            i += 1
        if not hist or hist[i][0] > tau:
            return self._u_rest, self._u_rest
        tk, x1, x2, u = hist[i]
        e1, eb, phi = self._terms(tau - tk)
        return u + (x1 - u) * eb, u + (x2 - u) * e1 + (x1 - u) * phi

    # ------------------------------------------------------------------ what it knows
    @property
    def state(self) -> ModelState:
        """Undelayed cascade states now (MV units), in effective-input coordinates (the
        model driven by ``u + d``, ``d`` held at its estimate through the dead time):
        what :func:`controller.plan.plan_from_state` plans from."""
        e1, eb, phi = self._window
        d = self._d
        x1 = self._U1 + d + (self._e1 - d) * eb
        x2 = self._U2 + d + (self._e2 - d) * e1 + (self._e1 - d) * phi
        return ModelState(x1, x2)

    @property
    def disturbance(self) -> float:
        """``d_hat``: the input-referred disturbance estimate, MV units (added to the MV)."""
        return self._d

    @property
    def disturbance_sd(self) -> float:
        """The filter's SD of ``d_hat``, MV units."""
        return math.sqrt(self._P[5])

    @property
    def innovation(self) -> float:
        """Last PV sample minus its prediction, PV units (0 before the first update)."""
        return self._innov

    @property
    def innovation_sd(self) -> float:
        """Predicted SD of :attr:`innovation`, ``sqrt(H P H' + R)``, PV units."""
        return self._innov_sd

    @property
    def mv(self) -> float:
        """The MV held last (MV units; the rest MV before any update)."""
        return self._u_rest if self._mv is None else self._mv

    @property
    def pv_hat(self) -> float:
        """Filtered (noise-free) PV now, PV units."""
        return self._pv_of(self._Ud, self._e1, self._e2)

    @property
    def pv_sd(self) -> float:
        """The filter's SD of :attr:`pv_hat`, PV units."""
        return math.sqrt(self._pv_var())

    def predicted_pv(self, t_ahead: float, mv: float | None = None) -> float:
        """PV (PV units) ``t_ahead`` s (>= 0) from now if ``mv`` (MV units; default the
        last held) is held from now on and the disturbance stays at its estimate."""
        if not (_finite(t_ahead) and t_ahead >= 0):
            raise ValueError(f"t_ahead must be finite and >= 0 (got {t_ahead!r})")
        mv = self.mv if mv is None else float(mv)
        now = 0.0 if self.t is None else self.t
        tau = now + t_ahead - self._dead
        if self.t is None or tau > now:
            u1, u2 = self._U1, self._U2
            e1, eb, phi = self._terms(max(tau - now, 0.0))
            ud = (mv + (u1 - mv) * eb, mv + (u2 - mv) * e1 + (u1 - mv) * phi)
        else:
            ud = self._u_at(tau)
        e1, eb, phi = self._terms(t_ahead)
        d = self._d
        z1 = d + (self._e1 - d) * eb
        z2 = d + (self._e2 - d) * e1 + (self._e1 - d) * phi
        return self._pv_of(ud, z1, z2)

    def effective_mf(self, r: float) -> float:
        """Effective input (``u + d``, MV units) that holds the PV at rest at ``r``."""
        return self.m_ref + (r - self.c_ref) / self.model.Kp

    def steady_mv(self, r: float) -> float:
        """MV (MV units) that holds the PV at rest at ``r`` (PV units) against ``d_hat``."""
        return self.effective_mf(r) - self._d

    def rest_pv(self, mv: float | None = None) -> float:
        """Where the PV comes to rest (PV units) if ``mv`` (default the last held) is held."""
        mv = self.mv if mv is None else float(mv)
        return self.c_ref + self.model.Kp * (mv + self._d - self.m_ref)

    def rebase(self, model: SOPDT, c_ref: float | None = None,
               m_ref: float | None = None) -> None:
        """Adopt a new model (a refit), keeping the estimate consistent.

        The filter restarts at rest under the MV held last, with ``d`` chosen so that the
        new model puts the PV's rest point where the old estimate did (:meth:`rest_pv`),
        and as uncertain (``d``'s variance scaled by the square of the gains' ratio, the
        cascade's errors equal to ``d``'s, as at rest).  Default rest point: that rest
        PV and the MV held last (so ``d = 0``).  Meant for a loop at or near rest
        (refits are adopted after a transient has settled): the old model's transient
        in flight, if any, is not carried over, and the innovations absorb it through
        ``d``.

        Raises
        ------
        ValueError
            An invalid model or non-finite rest point; the estimator is then unchanged.
        """
        u, c_rest = self.mv, self.rest_pv()
        pv_var = self._P[5] * self.model.Kp ** 2       # the rest PV's variance, kept
        c_ref = c_rest if c_ref is None else c_ref
        m_ref = u if m_ref is None else m_ref
        _check_model(model, c_ref, m_ref)               # before anything changes
        self._set_model(model, c_ref, m_ref)
        d = (c_rest - self.c_ref) / self.model.Kp + self.m_ref - u
        self._restart(u, d, pv_var / self.model.Kp ** 2)

    def snapshot(self) -> dict:
        """Plain floats for status messages and logs: ``t`` (s, None before the first
        update), undelayed ``x1``, ``x2`` and ``d`` (MV units), ``innovation``,
        ``innovation_sd``, ``pv_hat`` and ``pv_sd`` (PV units), ``d_sd`` (MV units)."""
        s = self.state
        return {"t": self.t, "x1": float(s.x1), "x2": float(s.x2), "d": float(self._d),
                "d_sd": float(self.disturbance_sd), "innovation": float(self._innov),
                "innovation_sd": float(self._innov_sd), "pv_hat": float(self.pv_hat),
                "pv_sd": float(self.pv_sd)}


def _covariance_step(P: list[float], e1: float, eb: float, phi: float,
                     qh: float) -> list[float]:
    """``F P F' + diag(0, 0, qh)`` for ``F = [[eb, 0, g1], [phi, e1, g2], [0, 0, 1]]``,
    ``P`` and the result as ``[p11, p12, p13, p22, p23, p33]`` (symmetric 3x3)."""
    p11, p12, p13, p22, p23, p33 = P
    g1, g2 = 1.0 - eb, 1.0 - e1 - phi
    a1, a2, a3 = eb * p11 + g1 * p13, eb * p12 + g1 * p23, eb * p13 + g1 * p33     # row 1 of FP
    b1 = phi * p11 + e1 * p12 + g2 * p13                                          # row 2 of FP
    b2 = phi * p12 + e1 * p22 + g2 * p23
    b3 = phi * p13 + e1 * p23 + g2 * p33
    return [eb * a1 + g1 * a3, phi * a1 + e1 * a2 + g2 * a3, a3,
            phi * b1 + e1 * b2 + g2 * b3, b3, p33 + qh]


def plan_with_disturbance(est: DisturbanceEstimator, r: float, K: float,
                          k: float) -> SwitchingResult:
    """Time-optimal plan to PV ``r`` from the estimator's state, in real MV units.

    Planned on ``est.model`` from ``est.state`` in effective-input coordinates: target
    ``mf_eff = m_ref + (r - c_ref)/Kp`` and bounds ``K + d_hat``, ``k + d_hat``; the
    MVs of the result are shifted back by ``-d_hat``, so the controller applies them as
    they are.

    Parameters
    ----------
    est : DisturbanceEstimator
        Up to date at the time the plan starts (``t2``, ``t4``, ``t5`` are s from
        ``est.t``).
    r : float
        New set point, PV units.
    K, k : float
        Upper and lower MV limits, MV units.

    Returns
    -------
    SwitchingResult
        As :func:`controller.plan.plan_from_state`, with ``first_bound`` and
        ``second_bound`` in ``{K, k}`` (or ``mf`` when already at rest there) and ``mf``
        the real MV holding ``r`` against ``d_hat``; ``infeasible`` when that MV is not
        strictly inside ``(k, K)``.
    """
    d = est.disturbance
    if not (_finite(r, K, k) and K > k):
        return SwitchingResult(INVALID, reason=f"need finite r and K > k (got r={r!r}, "
                               f"K={K!r}, k={k!r})")
    mf = est.steady_mv(r)
    if not k < mf < K:
        return SwitchingResult(INFEASIBLE, mf=mf, reason=(
            f"steady-state MV mf={mf:.6g} (against the estimated disturbance "
            f"{d:+.4g}) is not strictly inside the MV limits ({k:g}, {K:g})"))
    res = plan_from_state(est.model, est.state, est.effective_mf(r), K + d, k + d)
    if res.ok:
        real = {K + d: K, k + d: k}
        res.first_bound = real.get(res.first_bound, mf)
        res.second_bound = real.get(res.second_bound, mf)
        res.mf = mf
    return res
