"""A Kalman filter on a planning model (any linear model with dead time) with an input
disturbance state, and minimum-time plans from it (issue 14).

:mod:`controller.estimator` estimates the SOPDT model's states and an input disturbance
from the PV.  A change planned on a richer planning model (:mod:`controller.segments`)
needs that model's state; rebuilt open loop from the MV since the last rest point
(``controller.modes._Track``) it misses every unmeasured load since then, and the plan
aims at the wrong rest point.  This module is the same filter on the planning model's
linear form :class:`controller.mintime.LinearModel` (``n`` states, any ``n``; dead time
``theta`` any real number, not tied to the sample period; samples at any spacing).

Model and sign conventions
--------------------------
``u`` the MV held (MV units), ``d`` the disturbance referred to the input (MV units; it
adds to the MV: positive ``d`` acts like more MV), ``x`` the model's *delayed* state (the
state the PV shows now, in the units of the model's ``B``)::

    x'(t) = A x(t) + B (u(t - theta) + d(t)),   c(t) = C x + D (u(t - theta) + d) + offset + v

``offset`` and the rest point ``(c_ref, m_ref)`` are those of
``classes.linear(pm, c_ref, m_ref)``: at rest under ``u = m_ref`` with ``d = 0`` the PV is
``c_ref``.  ``v ~ N(0, noise_sd^2)`` per sample; ``d`` is a random walk,
``E[(d(t + h) - d(t))^2] = q h``.  ``d`` enters undelayed: a load's own delay cannot be
told from the rest of its path, and a random walk delayed is a random walk.

How the filter is built (the split of :mod:`controller.estimator`)
------------------------------------------------------------------
By linearity ``x = X + e``.  ``X`` is the model driven by the known MV alone, delayed:
propagated exactly from input time ``t_prev - theta`` to ``t - theta`` through the MV
pieces kept for the last dead time (the zero-order holds of :meth:`LinearModel.hold`;
with a fractional dead time each period sees two MV values, for ``eps`` and ``h -
eps`` s).  ``e`` is the part driven by ``d``.  The Kalman filter's state is
``z = (e, d)`` (``n + 1`` entries), over an interval of ``h`` s::

    z+ = F z,  F = [[Phi, Gamma], [0, 1]],   P+ = F P F' + diag(0, ..., 0, q h)
    c_hat = offset + C X + D u(t - theta) + H z,   H = (C, D)

(``(Phi, Gamma) = hold(h)``, cached by interval length: regular sampling uses one or
three lengths, so an update is a few small products; an irregular interval costs one
``(n+1) x (n+1)`` exponential more).  The known MV drops out of ``F``.

What a plan starts from
-----------------------
In *effective-input* coordinates ``w = u + d`` with ``d`` held at ``d_hat`` through the
dead time: the delayed state ``x0 = X + e`` and the MV history of the last dead time
``[(t_i - t, u_i + d_hat), ...]`` (the first at ``-theta``), exactly the ``(x0,
u_hist)`` that :func:`controller.segments.plan_segments` takes (:meth:`LoadFilter.start`);
the undelayed state :attr:`LoadFilter.state` is that carried through the history
(:func:`controller.mintime.undelayed_state`).  :func:`plan_with_load` plans in ``w``
(limits ``[k + d_hat, K + d_hat]``, rest at ``r``) and gives back real MVs
(``u = w - d_hat``): the effective input ``u + d`` then comes to rest at the MV that
holds ``r`` against the load.

Tuning
------
As :mod:`controller.estimator`: ``R = noise_sd^2``, ``q = R h_bar / (gain
disturbance_tc)^2`` (MV^2/s; ``h_bar`` a running mean of the sample spacing), which for
a disturbance seen directly in the PV makes the steady filter a first-order lag of
``disturbance_tc``; only the ratio ``q/R`` sets the gains, so the noise SD given scales
the reported uncertainties, not the tracking.  The prior is "at rest": ``e``'s errors
fully correlated with ``d``'s (``e = -A^-1 B d``), ``d``'s SD ``noise_sd/|gain|``.

The default :func:`default_disturbance_tc` is the model's time scale
(:func:`controller.classes.time_scale`: the sum of ``1/|Re lambda|`` and the dead time)
over :data:`TC_DIVISOR` = 16, chosen by measurement: the loop in process
(:class:`controller.modes.TimeOptimalController`) on the third-order plant
``e^-2s/((20s+1)(10s+1)(6s+1))`` (time scale 38 s) with its exact planning model,
0.5 -> 0.65 at 10 s, a 5 s MANUAL move to 0.8 and at 105 s a change to 0.6 while the
process moves, after an input load of -0.0366 MV 15 s or 40 s before it (noise-free
PV); a re-plan to 0.6 at 30 s with the load at 15 s; and the moving start without a load
at PV noise SD 0.003 (2 % of the 0.15 change; RMS over six seeds).  The PV at t5 minus
r, per cent of the change, and 2 % settling (s from the request):

=====================  ================  ================  ===============  ==========
``disturbance_tc``     load 15 s before  load 40 s before  re-plan          noise, RMS
=====================  ================  ================  ===============  ==========
open-loop track (old)  -39.0 %, 112 s    -21.4 %, 119 s    -39.5 %, 112 s   14.8 %
38 s (time scale)      -38.1 %, 111 s    -48.1 %, 115 s    -37.6 %, 111 s   4.5 %
9.5 s                  -36.4 %, 111 s    -25.8 %, 101 s    -37.5 %, 111 s   0.8 %
4 s                    -34.0 %, 109 s    -9.6 %, 78 s      -36.8 %, 111 s   0.8 %
2.4 s (the default)    -31.8 %, 108 s    -2.1 %, 21 s      -35.5 %, 110 s   0.9 %
1 s                    -26.6 %, 104 s    +2.9 %, 52 s      -28.7 %, 106 s   1.7 %
=====================  ================  ================  ===============  ==========

(The harness is ``tests/test_estimator_lti.py``'s ``_in_process``.  The re-plan column
was the filter's tuning measured on re-plans; re-plans are now planned from the track,
not the filter: :meth:`controller.modes.TimeOptimalController._replan_of`.)  15 s after a load
the PV has shown only a few per cent of it through three lags, and no tuning that keeps
the noise down finds it; 40 s after, the default does.  At the default the estimate
averages little (``|gain|`` times ``d``'s SD is about 0.8 of one sample's noise SD at
0.05-0.2 s spacing), yet the plans' offsets under noise stay near 1 % of the change:
the state's and ``d``'s errors are correlated and partly cancel at rest.  The time scale
itself (the analogue of the SOPDT filter's ``T``, but it adds every lag) is too slow:
its plans miss by up to half the change.  For comparison, the SOPDT and its estimate
(the old path's fallback beyond TRACK_MISMATCH) on the 15 s case: -17.6 %, 128 s, a
smaller miss at its (later) t5 but slower into the band.  With PV noise SD 0.003 and the
load (six seeds, offsets at t5, median 2 % settling): 15 s before, the old path (mostly
on that fallback, the noise tripping TRACK_MISMATCH) -14 to -38 %, 118 s, the filter
-31 +- 1 %, 126 s; 40 s before, old -20 to -25 %, 94 s, the filter -1 to -4 %, 46 s.

Cost: measured (``python -m bench.estimator_bench``, the ``lti`` row), ten equal lags
(n = 10) with a dead time of 7.3 periods at a regular period: 30 us per update (best of
five on the shared 2-core machine; numpy's fixed cost per small product dominates:
28 us at n = 3), against 3 us for the SOPDT filter's plain floats.  An irregular
interval adds one ``(n+1) x (n+1)`` exponential and one or two ``n x n`` ones (about
0.3 ms in all at n = 3).

Whether to plan from it (:meth:`FilterBank.usable`)
---------------------------------------------------
Only a planning model proven on held-out records is planned from through its filter: its
held-out prediction error beyond the PV's noise (``evidence``:
:attr:`controller.planlearn.PlanDecision.evidence`, :func:`controller.planlearn.
model_error`; RMS, fraction of the change) must be known and within
:data:`EVIDENCE_LIMIT`.  On a structurally wrong model the fast load estimate takes the
model's dynamic error during a bang for a load, and the plan shifts ``mf`` by it (no
load, noise-free PV, t5 offset and 2 % settling, open-loop track -> filter: the
tenth-order plant planned on 8 lags of 12.5 s, a second change asked after the first's
hand-off, the process still moving, -5.1 %, 106 s -> -17.7 %, 348 s; the triple-lag plant planned on lags (1.2, 0.9, 0.8) s, a
re-plan +3.3 %, 1.9 s -> +13.2 %, 6.4 s); the one-step innovation test below does not
see it, the SOPDT estimator's innovations being worse still during a transient.  The
limit, 0.0075 (3/8 of the 2 % band), was chosen by measurement on the records of the
learner's own pipeline (step test and the campaign 0.5 -> 0.65 -> 0.5 -> 0.65 in process,
``ddc.inprocess``, PV noise SD 2 % of the change, and noise-free).  The evidence the
learner reported for the models it adopted at the end: third-order 0.0, triple-lag
0.0040, underdamped 0.0054 (trusted: e.g. a moving start +29.4 %, 80 s -> +0.4 %, 12 s),
tenth-order (9 lags fitted to 10) 0.0085 (refused: its filter re-planned worse, -0.1 %,
81 s -> -2.1 %, 109 s); noise-free, every fit 0.0033 or less.  The wrong models on the same
records (every record held out): third-order lags (24, 8, 5) s 0.0097 (0.0156
noise-free), gain 0.9 lags (18, 12, 4) s 0.068, gain 1.1 0.089; triple-lag (1.2, 0.9,
0.8) s 0.0107 (0.0116), gain 0.92 0.056; tenth-order 8 lags 0.037, gain 1.08 0.070;
underdamped 0.091.  An evidence from the step test alone is weak (its change is smaller
against the noise: fitted models 0.011-0.015 there), so a model is often trusted only
from its second held-out record.  Without evidence (a model file's, a test's) the old
path plans, as before this filter existed.  A re-plan mid-transient is never planned
from the filter (:meth:`controller.modes.TimeOptimalController._replan_of`): mid-bang
even a near-exact fit's filter takes the fit's small error for a load (third-order, no
load: 15.2 s to 2 % from the track, 46.2 s from the filter).

A filter is used once it has taken :data:`WARM_UPDATES` samples, unless its one-step
predictions are badly worse than the SOPDT estimator's over the same samples: the root
mean square of its innovations (a running mean over :data:`INNOVATION_WEIGHT`) above
:data:`INNOVATION_RATIO` times the SOPDT estimator's *and* above
:data:`INNOVATION_FLOOR` of the change.  A planning model is chosen because it predicts
the records better than the SOPDT; a filter on it that predicts the PV worse than the
SOPDT's (a model gone wrong, a plant that moved away from it) is the one not to trust,
while misses far below the change do not matter to the plan whatever the SOPDT does.

Pure: numpy and the controller's own linear algebra; no I/O.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from . import classes
from .estimator import _check_sample, _finite
from .mintime import LinearModel, undelayed_state
from .segments import plan_segments
from .switching import INVALID, SwitchingResult

__all__ = ["LoadFilter", "FilterBank", "default_disturbance_tc", "plan_with_load",
           "WARM_UPDATES", "INNOVATION_RATIO", "INNOVATION_FLOOR", "EVIDENCE_LIMIT"]

#: Weight of the newest spacing in the running mean of the sample period.
_PERIOD_WEIGHT = 1.0 / 16.0
#: Hold cache bound (entries): regular sampling uses a handful of interval lengths.
_CACHE_MAX = 64
#: The default disturbance_tc is the model's time scale over this (module docstring).
TC_DIVISOR = 16.0
#: Samples a filter takes before a plan starts from it.
WARM_UPDATES = 3
#: Weight of the newest innovation in the running mean squares (:class:`FilterBank`).
INNOVATION_WEIGHT = 1.0 / 32.0
#: A filter whose innovations' RMS exceeds this many times the SOPDT estimator's ...
INNOVATION_RATIO = 2.0
#: ... and this fraction of the change is not planned from.
INNOVATION_FLOOR = 0.005
#: A planning model whose held-out prediction error beyond the noise (RMS, fraction of
#: the change: controller.planlearn.PlanDecision.evidence) is unknown or exceeds this is
#: not planned from by its filter (module docstring: chosen by measurement, between the
#: fitted models' 0.0054 and the wrong models' 0.0097).
EVIDENCE_LIMIT = 0.0075


def default_disturbance_tc(lin: LinearModel) -> float:
    """Default ``disturbance_tc`` (s): the model's time scale (the sum of ``1/|Re
    lambda|`` over its poles plus the dead time) over :data:`TC_DIVISOR` (module
    docstring: chosen by measurement)."""
    return classes.time_scale(lin) / TC_DIVISOR


class LoadFilter:
    """Kalman filter for a linear model's states and an input disturbance (module
    docstring).

    Parameters
    ----------
    lin : LinearModel
        The model, linear about its rest point (its ``offset``, PV units).
    m_ref : float
        The MV (MV units) the filter starts at rest under, with ``d = 0``.
    noise_sd : float
        Measurement noise SD of one PV sample, PV units (> 0; for a noise-free PV any
        small value: only its ratio to the disturbance intensity matters).
    disturbance_tc : float, optional
        How fast (s) the estimate should follow a step load; default
        :func:`default_disturbance_tc`.
    t0 : float, optional
        Time (s) of the rest point: the MV was ``m_ref`` before it.  Default: the time of
        the first :meth:`update`, which then only corrects.
    d_sd0 : float, optional
        Prior SD of ``d``, MV units (default ``noise_sd/|gain|``).

    Raises
    ------
    ValueError
        An invalid model, a non-finite ``m_ref``, ``noise_sd <= 0`` or
        ``disturbance_tc <= 0``.
    """

    def __init__(self, lin: LinearModel, m_ref: float, *, noise_sd: float,
                 disturbance_tc: float | None = None, t0: float | None = None,
                 d_sd0: float | None = None) -> None:
        why = lin.problem() if isinstance(lin, LinearModel) else "not a LinearModel"
        if why:
            raise ValueError(f"invalid model: {why}")
        if not (_finite(noise_sd, m_ref) and noise_sd > 0):
            raise ValueError(f"need a finite m_ref and noise_sd > 0 (got {m_ref!r}, "
                             f"{noise_sd!r})")
        tc = default_disturbance_tc(lin) if disturbance_tc is None else disturbance_tc
        if not (_finite(tc) and tc > 0):
            raise ValueError(f"disturbance_tc must be finite and > 0 (got {tc!r})")
        if t0 is not None and not _finite(t0):
            raise ValueError(f"t0 must be finite (got {t0!r})")
        self.lin, self.m_ref = lin, float(m_ref)
        self.noise_sd, self.disturbance_tc = float(noise_sd), float(tc)
        self._R = self.noise_sd ** 2
        n = self.n = lin.order
        self._H = np.append(lin.C, lin.D)
        self._cache: dict = {}
        self.t = None if t0 is None else float(t0)
        self.updates = 0
        self._h_bar: float | None = None
        rest = lin.rest_per_mv
        self._X = rest * self.m_ref
        self._pieces = deque([(-math.inf, self.m_ref)])  # (start, MV held from it), plant t
        self._z = np.zeros(n + 1)
        sd0 = self.noise_sd / abs(lin.gain) if d_sd0 is None else float(d_sd0)
        v = np.append(rest, 1.0)
        self._P = np.outer(v, v) * sd0 * sd0
        self.innovation = 0.0

    # ------------------------------------------------------------------ the update
    def update(self, t: float, pv: float, mv: float) -> None:
        """Take the PV sample at ``t`` (s), after ``mv`` (MV units) was held since the
        previous update (the MV the plant held).  The first update of a filter made
        without ``t0`` only corrects (``mv`` unused).

        Raises
        ------
        ValueError
            A non-finite argument, or ``t`` not later than the previous update.
        """
        _check_sample(t, pv, mv, self.t)
        if self.t is not None:
            self._predict(float(t), float(mv))
        self.t = float(t)
        self._correct(float(pv))
        self.updates += 1

    def _hold(self, h: float):
        key = round(h, 12)
        got = self._cache.get(key)
        if got is None:
            if len(self._cache) >= _CACHE_MAX:
                self._cache.clear()
            Phi, Gam = self.lin.hold(h)
            F = np.eye(self.n + 1)
            F[:-1, :-1], F[:-1, -1] = Phi, Gam
            got = self._cache[key] = (Phi, Gam, F)
        return got

    def _predict(self, t: float, u: float) -> None:
        """Carry ``X``, ``z`` and ``P`` from the last update to ``t`` under MV ``u``."""
        h = t - self.t
        if u != self._pieces[-1][1]:
            self._pieces.append((self.t, u))
        dead = self.lin.dead
        self._X = self._advance(self._X, self.t - dead, t - dead)
        # Forget the pieces no later update needs (their lookups only move forward).
        while len(self._pieces) > 1 and self._pieces[1][0] <= t - dead:
            self._pieces.popleft()
        _, _, F = self._hold(h)
        self._z = F @ self._z
        self._P = F @ self._P @ F.T
        hb = self._h_bar
        self._h_bar = hb = h if hb is None else hb + _PERIOD_WEIGHT * (h - hb)
        self._P[-1, -1] += self._R * hb / (self.lin.gain * self.disturbance_tc) ** 2 * h

    def _advance(self, x: np.ndarray, s0: float, s1: float) -> np.ndarray:
        """The known-input state from input time ``s0`` to ``s1`` (plant time minus the
        dead time, s) through the MV pieces."""
        pieces = self._pieces
        for i, (start, u) in enumerate(pieces):
            if start >= s1:                   # the rest is still inside the dead time
                break
            end = pieces[i + 1][0] if i + 1 < len(pieces) else math.inf
            a, b = max(start, s0), min(end, s1)
            if b > a:
                Phi, Gam, _ = self._hold(b - a)
                x = Phi @ x + Gam * u
        return x

    def _u_delayed(self) -> float:
        """The MV at input time ``t - dead`` (right-continuous): after :meth:`_predict`'s
        pruning the first piece kept is the one holding then."""
        return self._pieces[0][1]

    def _correct(self, pv: float) -> None:
        """The measurement update with the PV sample ``pv``."""
        H, P = self._H, self._P
        PH = P @ H
        s = float(H @ PH) + self._R
        innov = pv - self.pv_hat
        K = PH / s
        self._z = self._z + K * innov
        P = P - np.outer(K, PH)
        self._P = 0.5 * (P + P.T)
        self._P[-1, -1] = max(self._P[-1, -1], 0.0)
        self.innovation = innov

    # ------------------------------------------------------------------ what it knows
    @property
    def d_hat(self) -> float:
        """The input-referred disturbance estimate, MV units (added to the MV)."""
        return float(self._z[-1])

    @property
    def d_sd(self) -> float:
        """The filter's SD of :attr:`d_hat`, MV units."""
        return math.sqrt(self._P[-1, -1])

    @property
    def pv_hat(self) -> float:
        """Filtered (noise-free) PV now, PV units."""
        lin = self.lin
        u = self._u_delayed() if self.t is not None else self.m_ref
        return float(lin.offset + lin.C @ self._X + lin.D * u + self._H @ self._z)

    def start(self) -> tuple[np.ndarray, list]:
        """``(x0, u_hist)`` in effective-input coordinates ``w = u + d_hat`` (module
        docstring): the delayed state now and the last dead time's MV plus ``d_hat``,
        as :func:`controller.segments.plan_segments` takes them (times s from now)."""
        d, dead = self.d_hat, self.lin.dead
        x0 = self._X + self._z[:-1]
        if self.t is None or dead == 0:
            return x0, [(-dead, self._pieces[-1][1] + d)]
        # Every piece kept covers part of [t - dead, t) (_predict drops the others).
        return x0, [(max(start - self.t, -dead), u + d) for start, u in self._pieces]

    @property
    def state(self) -> np.ndarray:
        """Undelayed state now in effective-input coordinates (:meth:`start` carried
        through the dead time): what a plan from now brings to rest."""
        return undelayed_state(self.lin, *self.start())


def plan_with_load(filt: LoadFilter, r: float, K: float, k: float, *,
                   m0: float | None = None, objective: str = "rest",
                   band: float = 0.02) -> SwitchingResult:
    """The minimum-time plan to rest at PV ``r`` from the filter's state, in real MVs.

    Planned by :func:`controller.segments.plan_segments` on ``filt.lin`` from
    :meth:`LoadFilter.start` in effective-input coordinates ``w = u + d_hat``, with the
    limits ``[k + d_hat, K + d_hat]``; the planned MVs are shifted back by ``-d_hat``, so
    the controller applies them as they are, and the effective input comes to rest at
    the MV that holds ``r`` against the load.

    Parameters
    ----------
    filt : LoadFilter
        Up to date at the time the plan starts (times of the result are s from
        ``filt.t``).
    r : float
        New set point, PV units.
    K, k : float
        Upper and lower MV limits, MV units.
    m0, objective, band
        As :func:`controller.segments.plan_segments` (``m0`` reported as it is).

    Returns
    -------
    SwitchingResult
        As :func:`~controller.segments.plan_segments`, every MV (``segments``, the bounds,
        ``mf``) in real units; ``infeasible`` when the MV holding ``r`` against
        ``d_hat`` is not strictly inside ``(k, K)``.
    """
    if not (_finite(r, K, k) and K > k):
        return SwitchingResult(INVALID, reason=f"need finite r and K > k (got r={r!r}, "
                               f"K={K!r}, k={k!r})")
    d = filt.d_hat
    x0, hist = filt.start()
    res = plan_segments(filt.lin, x0, hist, r, K + d, k + d, m0=m0, objective=objective,
                        band=band)
    if res.mf is not None:
        res.mf, w_mf = res.mf - d, res.mf
    if res.ok:
        # The bounds back exactly (K + d - d may round off K), mf as it is, any other
        # level (a rate-limited grid's) shifted and kept inside the limits.
        real = {K + d: K, k + d: k, w_mf: res.mf}

        def back(w: float) -> float:
            return real.get(w, min(max(w - d, k), K))

        res.segments = [(t, back(w)) for t, w in res.segments]
        res.first_bound, res.second_bound = back(res.first_bound), back(res.second_bound)
    return res


class FilterBank:
    """One :class:`LoadFilter` per planning model in use, all started at one rest point
    and updated on every sample, with the running mean squares of their innovations and
    of the SOPDT estimator's (:meth:`usable`, module docstring).

    Parameters
    ----------
    models : iterable
        Planning models (:mod:`controller.classes`, frozen dataclasses; None entries
        skipped, equal ones made once).
    t0 : float
        Plant time (s) of the rest point.
    c_ref, m_ref : float
        The rest point (PV units, MV units) the models are made linear about.
    noise_sd : float
        As :class:`LoadFilter` (PV units, > 0).
    """

    def __init__(self, models, t0: float, c_ref: float, m_ref: float, *,
                 noise_sd: float) -> None:
        self.filters: list = []
        for pm in models:
            if pm is not None and all(pm != q for q, _ in self.filters):
                lin = classes.linear(pm, c_ref, m_ref)
                self.filters.append((pm, LoadFilter(lin, m_ref, noise_sd=noise_sd, t0=t0)))
        self._ms = [0.0] * len(self.filters)
        self._rival_ms = 0.0

    def update(self, t: float, pv: float, mv: float, rival_innovation: float) -> None:
        """Every filter takes the sample (as :meth:`LoadFilter.update`);
        ``rival_innovation`` (PV units) is the SOPDT estimator's for the same sample."""
        w = INNOVATION_WEIGHT
        self._rival_ms += w * (rival_innovation ** 2 - self._rival_ms)
        for i, (_, f) in enumerate(self.filters):
            f.update(t, pv, mv)
            self._ms[i] += w * (f.innovation ** 2 - self._ms[i])

    def usable(self, pm, change: float, evidence: float | None) -> LoadFilter | None:
        """The filter on planning model ``pm`` (an equal one: a learner may adopt the
        same model again as a new object) when a plan of a change of ``change`` PV units
        may start from it: ``pm`` proven on held-out records (``evidence``, its held-out
        prediction error as a fraction of the change, not None and within
        :data:`EVIDENCE_LIMIT`), warmed up and not predicting the PV badly worse than the
        SOPDT estimator (module docstring); else None."""
        if evidence is None or not evidence <= EVIDENCE_LIMIT:
            return None
        for i, (q, f) in enumerate(self.filters):
            if q == pm:
                rms, rival = math.sqrt(self._ms[i]), math.sqrt(self._rival_ms)
                bad = rms > max(INNOVATION_RATIO * rival, INNOVATION_FLOOR * abs(change))
                return f if f.updates >= WARM_UPDATES and not bad else None
        return None
