"""The controller's mode logic: a pure state machine fed by PV samples and set points.

Modes::

    REGULATING --set point--> BANG1 --t2--> BANG2 --t4--> HOLD --t5--> REGULATING
    (PID AUTO)                (first bound)  (second bound) (mf)       (PID AUTO at r)

* A new set point (:meth:`TimeOptimalController.request_setpoint`) is planned at the
  next sample, which is the transient's time zero, from the estimated state (below; with
  ``estimate=False`` from the rest point ``(c_ref, m_ref)``, the mean PV and MV over the
  last major time constant, by :func:`controller.switching.switching_times`, and
  mid-transient from the model run open loop, :func:`controller.plan.plan_from_state`).
* The PID is in MANUAL tracking the MV throughout the transient (nothing integrates), and
  at t5 switches to AUTO bumplessly with its set point at r.
* An infeasible or invalid set point is refused with the reason; the loop carries on
  regulating (or with its current transient) at the old set point.

Estimation
----------
A Kalman filter (:class:`controller.estimator.DisturbanceEstimator`) runs on the model
with an unmeasured input-disturbance state, updated at every sample with the MV held
since the last.  Its estimate is in :meth:`TimeOptimalController.status` (``estimate``).

* **Plans start from where the process is.**  A change from rest (the PV's and the MV's
  linear trends over the rest window within half the settling band, model-free:
  ``_at_rest``) is planned from an estimator brought up on that window, anchored at the
  rest point, so a linear model is used about where the process is now (and at rest the
  plan equals the closed form's).  A change asked for while the process moves (a load,
  the PID still settling a previous change, an operator's MANUAL move) is planned from
  the running estimate and marked ``start="moving"``.  Re-plans mid-transient use the
  running estimate too (:func:`controller.estimator.plan_with_disturbance`).  On a
  planning model beyond the SOPDT a moving start starts from that model's own Kalman
  filter (:mod:`controller.estimator_lti`, one per planning model, started with the
  track at each change from rest and when the track is renewed at rest): its state and load estimate, so a load since the
  rest point is in the plan; only for a planning model proven on held-out records (the
  evidence given to :meth:`TimeOptimalController.set_plan_model`), else from its
  open-loop track.  A re-plan starts from the track (:meth:`TimeOptimalController.
  _replan_of` says why).
* **Fast finish.**  At t5, before the hand-off, the estimator predicts the PV with ``mf``
  held for :data:`FINISH_HORIZON` major time constants; if it leaves the settling band
  (and :data:`CORRECTION_SIGMAS` of the prediction's SD), a corrective minimum-time
  move is planned from the estimated state and followed (event ``corrected``; at most
  :data:`MAX_CORRECTIONS`), then the hand-off as usual.  The check is made once more
  :data:`FINISH_RECHECK` T after the hand-off, against :data:`RECHECK_BAND` of the
  band (the PID goes to MANUAL for the move and back to AUTO bumplessly at its end).  The PID measures the
  estimator's filtered PV when the raw PV's noise would move the MV by more than
  :data:`FILTER_MV_FRACTION` of its span (:meth:`TimeOptimalController.filtering`).
* **Adapting within the first transient.**  With the record of the step test the model
  came from (:meth:`TimeOptimalController.hold_evidence`; dropped when another model is
  set), the first transient is refitted at t2 jointly with that record
  (:func:`controller.refit.refit_joint`: the step test fixes the gain and the sum of the
  lags, the bang separates the dead time from the minor lag); an accepted model runs the
  estimator, brought up on the transient so far, and the rest of the transient is
  re-planned from its state (events ``adapted`` / ``adapt_refused``).  The transient
  keeps its model for its record and refit.
* **Mismatch guard.**  On the first plan of a change from rest, a PV that runs ahead of
  the plan's own prediction by more than :data:`GUARD_FRACTION` of the change means the
  model is far off: the plan is abandoned and the PID finishes, bumplessly (event
  ``abandoned``); the record is refitted as usual.

Switching convention and its error
----------------------------------
The MV can change only at samples (it is held between them).  The mode changes at the
first sample ``t >= ts`` after a switch planned at ``ts``.  What the MV does over the
sample period that contains a switch is ``switch_timing``:

* ``"sample"`` (the paper's DDC convention and the only choice for an on/off final
  control element): the MV stays on the old bound until that sample, so each of t2 and
  t4 is applied late by less than one sample period ``h``.  To first order the PV at t5
  then misses ``r`` by up to about ``|Kp| (K - k) h / T`` (and the slope by up to
  ``|Kp| (K - k) h / (b T^2)``), which the PID removes after the hand-off.
* ``"average"`` (default): that one period holds the time-average of the planned MV over
  it, a value between the two levels, so the MV's integral over every period is the
  planned one, and the first-order error cancels.  The period is the median of the last
  few sample spacings (``dt`` at the very first samples), so a plant sampled at other
  than its declared ``dt``, or with jitter, is served too.  What it gains on coarse
  sampling, with jitter and on the reactor is measured in the README (Benchmarks;
  ``python -m bench.loop_bench``, ``ddc sim --switch-timing sample|average``).

Either way choose ``h`` well below ``b T``; t5 (the hand-off) is taken at a sample.

Records
-------
Every transient is recorded (``t``, MV, PV) from a pre-roll of samples at rest before
the change until the PV has stayed within the 2 % band for ``settle_time`` s after t5
(or ``max_after_t5`` s have passed).  The finished record is announced as a
``transient_done`` event; refitting it is the caller's job (:mod:`controller.refit`),
and an accepted model is handed back with :meth:`TimeOptimalController.set_model`.

Time is injected with every sample (the plant's simulated time, s); nothing here reads
a clock or does I/O.
"""
from __future__ import annotations

import enum
import math
import statistics
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .estimator import DisturbanceEstimator, plan_with_disturbance
from .estimator_lti import FilterBank, plan_with_load
from .fallback import safe_fallback
from .models import SOPDT, ModelState, propagate, response_from_state
from .pid import PID
from .plan import plan_from_state
from . import classes
from .mintime import output_at
from .segments import mean_mv, mv_at, plan_segments, rest_start, state_after
from .refit import refit_joint
from .switching import DEGENERATE, INVALID, SwitchingResult, switching_times
from .tuning import DEFAULT_TAU_C, closed_loop_tc, pid_from_model, simc

__all__ = ["TimeOptimalController", "Transient", "Mode", "ON_PLAN", "REGULATING", "BANG1",
           "BANG2", "HOLD", "MANUAL", "STEP_TEST", "SwitchTiming", "SWITCH_TIMINGS",
           "DEFAULT_SWITCH_TIMING"]


class Mode(enum.StrEnum):
    """The controller's mode (module docstring).  Each member equals its value
    (``Mode.BANG1 == "BANG1"``), the wire's ``mode``."""

    REGULATING = "REGULATING"    # PID in AUTO at the set point
    BANG1 = "BANG1"              # MV at the first bound, until t2
    BANG2 = "BANG2"              # MV at the second bound, until t4
    HOLD = "HOLD"                # MV at mf, until t5 (the hand-off)
    MANUAL = "MANUAL"            # operator MV (or after a step test)
    STEP_TEST = "STEP_TEST"      # open-loop step for identification


REGULATING, BANG1, BANG2, HOLD = Mode.REGULATING, Mode.BANG1, Mode.BANG2, Mode.HOLD
MANUAL, STEP_TEST = Mode.MANUAL, Mode.STEP_TEST

#: The modes of a time-optimal plan: the MV follows the plan, not the PID.
ON_PLAN = frozenset({BANG1, BANG2, HOLD})


class SwitchTiming(enum.StrEnum):
    """What the MV does over the sample period that contains a switch (module
    docstring)."""

    AVERAGE = "average"          # the planned MV's time-average over the period
    SAMPLE = "sample"            # the old bound until the next sample


#: The ``switch_timing`` values as plain strings (command-line choices).
SWITCH_TIMINGS = tuple(timing.value for timing in SwitchTiming)
DEFAULT_SWITCH_TIMING = SwitchTiming.AVERAGE.value
REST_MAX_SAMPLES = 5000     # cap on the rest-point history (samples)
SPACINGS = 5                # sample spacings the held period is estimated from
#: Corrective moves at most per transient (the fast finish, module docstring): a second
#: when the first was planned on a disturbance estimate that has moved since.
MAX_CORRECTIONS = 2
#: A process is at rest for a change (``_at_rest``) when the PV's trend over the rest
#: window stays within this fraction of the change's settling band.
REST_BAND = 0.5
#: Estimated figures count only beyond this many of their own SDs (noise).
CORRECTION_SIGMAS = 3.0
#: The fast finish corrects when the PV predicted with mf held leaves this fraction of
#: the settling band within FINISH_HORIZON major time constants of t5.  Measured on ten
#: seeds of the water tank at 2 % noise: a trigger on the predicted rest PV at half the
#: band corrected on disturbance estimates still converging and slowed the first
#: transient (from the step-test model) on four of them.
FINISH_BAND = 1.0
FINISH_HORIZON = 3.0
#: ... and once more FINISH_RECHECK major time constants after the hand-off, against
#: RECHECK_BAND of the band: by then the disturbance estimate has seen the PV settle
#: under the PID, and a model a few percent off (a noisy step test's) leaves a miss of
#: about the band that the robust PID removes only in several T.  Measured on the first
#: water-tank transient from the step-test model at 2 % noise: 2.8x -> 1.35x and
#: 2.25x -> 1.12x the optimum on two of six seeds, the others unchanged.
FINISH_RECHECK = 0.5
RECHECK_BAND = 0.5
#: The plan is abandoned for the PID when the PV runs ahead of the plan's own
#: prediction, in the direction of the change, by more than this fraction of the change
#: (and CORRECTION_SIGMAS of the noise): the model is far off (a gain half the plant's,
#: a dead time three times too long), and finishing its bang-bang would overshoot by
#: about the model's error.  Measured (bench/robust_bench.py): at 0.25 the reactor's
#: first increase from its step-test model was abandoned and the PID overshot 74 %
#: against the plan's 53 %; at 0.5 the Eq 8 plant from half its gain is still caught
#: (first IAE 1.04x the PID alone's, 1.73x without the guard).
GUARD_FRACTION = 0.5
#: Samples a planning model's open-loop track (modes._Track) is kept for.
TRACK_SAMPLES = 5000
#: Without a planning model's filter to trust (controller.estimator_lti.FilterBank), a
#: moving start is planned on the SOPDT and the estimate instead when the planning
#: model's open-loop PV differs from the estimate by more than this fraction of the
#: change (a load since the track's rest point).
TRACK_MISMATCH = 0.05
#: Instants the guard's prediction of an N-segment plan is made at (to t5), interpolated
#: between: its error is far below GUARD_FRACTION of the change.
GUARD_POINTS = 400
#: The PID measures the filtered PV when the raw PV's noise would move the MV by more
#: than this fraction of its span (one SD; :meth:`TimeOptimalController.filtering`).
FILTER_MV_FRACTION = 0.01
#: Weight of the newest sample in the running noise estimate (noise_sd is None).
NOISE_WEIGHT = 1.0 / 64.0
UP, DOWN = "up", "down"
#: What an N-segment plan minimises (TimeOptimalController's ``objective``).
OBJECTIVES = ("band", "rest")
DEFAULT_OBJECTIVE = "rest"
REST, MOVING = "rest", "moving"       # how a transient started (Transient.start)
#: A sample more than this many sample periods after the last is a gap: the plant ran on
#: without our answers (its MV timeout applied the fallback, or nothing reached it), so a
#: plan under way no longer describes the process.  A single missed sample (2 periods)
#: is not one.
GAP_PERIODS = 3.0
#: Samples whose fallback MV is remembered, to recognise it in what the plant held.
FALLBACKS_KEPT = 1024
#: Our last answers an MV the plant held may be (a realtime plant takes answers late:
#: at 200 samples a second a fit delayed them by 3 samples).
LATE_ANSWERS = 10
#: After a change was aborted on its plan the fallback MV is held for a dead time and
#: this many major time constants (at least ``preroll`` samples) before the loop looks
#: whether the process rests (a new change from there) or moves (the PID).
REFINISH_HOLD = 0.1


def _drift(t: np.ndarray, x: np.ndarray) -> tuple[float, float]:
    """How far the least-squares line through ``(t, x)`` moves over the span of ``t``,
    and three SDs of that figure from white scatter alone (``sigma sqrt(12/n)``, the
    scatter measured about the line)."""
    if t[-1] <= t[0]:
        return 0.0, 0.0
    tt = t - t[0]
    slope, icpt = np.polyfit(tt, x, 1)
    sigma = float(np.std(x - (icpt + slope * tt)))
    return float(abs(slope) * tt[-1]), CORRECTION_SIGMAS * sigma * math.sqrt(12.0 / t.size)


def _finite_number(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


class _Plan(NamedTuple):
    """A set point's plan (:meth:`TimeOptimalController._plan`): the switching result,
    whether it re-plans the running transient, and the rest point (PV, MV units) and
    model it is planned with."""

    result: SwitchingResult
    replan: bool
    c_ref: float
    m_ref: float
    model: SOPDT
    est: DisturbanceEstimator | None = None   # planned from (on the plan's model)
    start: str = "rest"                       # "rest" or "moving" (Transient.start)
    plan_model: object | None = None          # an N-segment plan's planning model
    lin: object | None = None                 # ... linear about (c_ref, m_ref)


@dataclass
class Transient:
    """One set-point transient: its plan, the model used and the record so far.

    Times ``t2``, ``t4``, ``t5`` are absolute plant times (s) of the *current* plan;
    ``t_start`` is the transient's time zero.  ``replans`` counts mid-transient re-plans.
    """

    t_start: float
    r0: float
    r: float
    c_ref: float
    m_ref: float
    model: SOPDT
    direction: str
    t2: float
    t4: float
    t5: float
    first_bound: float
    second_bound: float
    mf: float
    state: ModelState
    replans: int = 0
    start: str = REST          # "rest", or "moving": planned from a process not at rest
    corrections: int = 0       # fast-finish corrective moves so far
    plan: dict | None = None   # the change's plan (Transient.plan_dict)
    recheck: float = math.inf  # plant time (s) the finish is checked again after t5
    adapted: bool = False      # the in-transient refit was tried (_adapt)
    # An N-segment plan (controller.segments): its sequence [(t, mv), ...] in absolute
    # plant time (s), the planning model and its linear form about the rest point.
    segments: list | None = None
    plan_model: object | None = None
    lin: object | None = None
    switched: int = 1          # the last segment (index) an N-segment plan switched to
    predicted: tuple | None = None   # its guard's predicted PV (_prediction)
    abandoned: bool = False    # the guard handed it to the PID (_abandon)
    t: list = field(default_factory=list)
    mv: list = field(default_factory=list)
    pv: list = field(default_factory=list)
    t_settled: float | None = None

    def plan_dict(self) -> dict:
        """The change's plan (the last set-point plan or re-plan; a fast-finish
        correction's is :meth:`current_plan`) with times relative to ``t_start``."""
        return dict(self.plan) if self.plan is not None else self.current_plan()

    def current_plan(self) -> dict:
        """The plan the MV follows now (a correction's after one), times relative to
        ``t_start``; an N-segment plan's sequence as ``segments`` (``[[t, mv], ...]``)."""
        z = self.t_start
        out = {"t2": self.t2 - z, "t4": self.t4 - z, "t5": self.t5 - z,
               "first_bound": self.first_bound, "second_bound": self.second_bound,
               "mf": self.mf, "r0": self.r0, "r": self.r, "replans": self.replans}
        if self.segments is not None:
            out["segments"] = [[t - z, u] for t, u in self.segments]
        return out

    def follow(self, t: float, p: SwitchingResult) -> None:
        """Follow plan ``p`` (times s from ``t``, plant time s) from now on."""
        self.t2, self.t4, self.t5 = t + p.t2, t + p.t4, t + p.t5
        self.first_bound, self.second_bound, self.mf = p.first_bound, p.second_bound, p.mf
        self.segments = (None if p.segments is None
                         else [(t + ts, u) for ts, u in p.segments])
        self.switched, self.predicted = 1, None      # the new plan's, from its start

    def schedule(self) -> list:
        """The planned MV as ``[(t, mv), ...]`` (plant time s): the segments, or the
        first bound, the second from t2, ``mf`` from t4."""
        if self.segments is not None:
            return self.segments
        return [(self.t_start, self.first_bound), (self.t2, self.second_bound),
                (self.t4, self.mf)]

    def next_switch(self, t: float, eps: float = 0.0) -> float:
        """Plant time (s) of the first planned switch after ``t`` (t5 when none)."""
        return next((ts for ts, _ in self.schedule() if ts > t + eps), self.t5)

    def keep_plan(self) -> None:
        """Remember the plan now as the change's (:meth:`plan_dict`)."""
        self.plan = self.current_plan()

    def record(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.t), np.array(self.mv), np.array(self.pv)

    def mean_mv(self, t: float, h: float) -> float:
        """Time-average (MV units) over ``[t, t + h]`` of the planned MV
        (:meth:`schedule`)."""
        return mean_mv(self.schedule(), t, h)


class _Track:
    """The MV applied since the last change from rest (plant time s, MV units), from
    which a planning model's state is rebuilt for a change asked for while the process
    moves, or a re-plan: the model driven open loop from that rest point.  Kept for at
    most :data:`TRACK_SAMPLES` samples (beyond, the process has long been at rest)."""

    def __init__(self, t0: float, c_ref: float, m_ref: float) -> None:
        self.t0, self.c_ref, self.m_ref = t0, c_ref, m_ref
        self.mv: list = []
        self._memo: tuple | None = None

    def add(self, t: float, mv: float) -> bool:
        """The MV sent at ``t``; False when the track is full (drop it)."""
        self.mv.append((t - self.t0, mv))
        return len(self.mv) <= TRACK_SAMPLES

    def state(self, lin, t: float):
        """``(x0, u_hist)`` of ``lin`` (linear about this rest point) at plant time
        ``t``."""
        return state_after(lin, self.m_ref, self.mv, t - self.t0)

    def on(self, pm, t: float):
        """``(lin, x0, u_hist)``: planning model ``pm`` linear about this rest point and
        its state at ``t`` (made once per model and sample: the rest test and a moving
        start's plan both ask, and the rebuild walks the whole track)."""
        key = (id(pm), t, len(self.mv))
        if self._memo is None or self._memo[0] != key:
            lin = classes.linear(pm, self.c_ref, self.m_ref)
            self._memo = (key, (lin, *self.state(lin, t)))
        return self._memo[1]


class TimeOptimalController:
    """Time-optimum set-point changes with PID regulation in between.

    Parameters
    ----------
    model : SOPDT or dict
        The process model, or ``{"up": SOPDT, "down": SOPDT}`` for direction-specific
        models (the direction of a change is the sign of ``r - r0`` in PV units).
    mv_min, mv_max : float
        MV limits ``k`` and ``K`` (MV units).
    pid : PID, optional
        The regulating controller; default SIMC-tuned from the model
        (:func:`controller.tuning.pid_from_model`; with two direction models, from the one
        giving the smaller controller gain, see :meth:`tuning_model`; with a planning
        model, from its half-rule SOPDT, :meth:`pid_model`).
    dt : float
        Nominal sample period (s): the default PID tuning's sample-time allowance, and
        the period ``switch_timing="average"`` (the default, which needs it) averages
        the planned MV over until the spacing of the samples themselves is known (then
        the median of the last five spacings is used).
    preroll : int
        Samples kept before each change: they open the transient's record (so a refit
        sees the process at rest first), and the rest point a change is planned from
        averages at least this many when the loop has been at rest that long.
    settle_band : float
        Fraction of ``|r - r0|`` the PV must stay within after t5 for the transient to be
        complete.
    settle_time : float, optional
        How long (s) it must stay there; default the model's ``T``.
    max_after_t5 : float, optional
        Record at most this long after t5 (s); default ``5 T + dead time``.
    mv0 : float, optional
        The MV the final control element holds now, so that taking over is bumpless
        (default: the PID's output).
    setpoint : float, optional
        Initial set point (default: the first PV sample, i.e. regulate where it is).
    handoff : bool
        Hand back to the PID at t5 (default).  False holds ``mf`` open loop after t4,
        for studying the bare time-optimum sequence.
    tau_c : float or {"robust", "tight"}
        Closed-loop time constant (s) or rule for the default PID and :meth:`retune_pid`
        (:mod:`controller.tuning`; default the robust rule).
    switch_timing : {"average", "sample"}
        The MV over a sample period that contains t2 or t4 (module docstring):
        ``"average"`` (default) the planned MV's time-average over the period, which
        needs ``dt``; ``"sample"`` the old bound until the next sample, as an on/off
        final control element must.
    estimate : bool
        Run the Kalman state and disturbance estimator (module docstring, Estimation):
        plans and re-plans from its state, the PID regulates its filtered PV, and the
        fast finish corrects a predicted miss at t5.  False: the paper's loop (plans from
        the rest point, the open-loop model state mid-transient, the PID on the raw PV).
    noise_sd : float, optional
        PV measurement noise SD, PV units, for the estimator's uncertainty figures (the
        filter's gains do not depend on it) and the rules that compare with the noise.
        Default: measured from the PV's second differences while regulating
        (:meth:`noise_sd`).
    plan_model : model or dict, optional
        A planning model beyond the SOPDT (:mod:`controller.classes`: lags, underdamped,
        state space), or ``{"up": ..., "down": ...}``; None (default) or an SOPDT plans
        with the closed form.  With one, changes from rest and re-plans of its
        transients are planned numerically with as many bang segments as it needs
        (module docstring, N-segment plans); ``model`` still tunes the PID, runs the
        estimator and sizes the records.
    objective : {"rest", "band"}
        What an N-segment plan minimises (:func:`controller.segments.plan_segments`):
        the time to rest at ``r`` (default, as the closed form on the SOPDT: the PID
        takes over a process at rest), or the time into the settling band
        (``settle_band`` of the change) for good with ``mf`` held.  The band plan enters
        sooner (tenth-order: 2 % at 90.8 s against 97.9 s, 10 % at 85.0 against 88.0 s)
        but rides the band's edge and is not at rest at t5: in a noise-free campaign the
        PID then took 140-390 s to settle the changes after the first, and the next
        change started from a moving process.
    fallback_delay : float
        Plant s between the last command a plant receives and its applying the fallback
        MV (its MV timeout in plant time: ``mv_timeout * speed`` in real time; 0 in
        lockstep), for :attr:`fallback_mv` on a bang.
    """

    def __init__(self, model, mv_min: float, mv_max: float, pid: PID | None = None, *,
                 dt: float = 0.0, preroll: int = 10, settle_band: float = 0.02,
                 settle_time: float | None = None, max_after_t5: float | None = None,
                 mv0: float | None = None, setpoint: float | None = None,
                 handoff: bool = True, tau_c: float | str | None = DEFAULT_TAU_C,
                 switch_timing: str = DEFAULT_SWITCH_TIMING, estimate: bool = True,
                 noise_sd: float | None = None, plan_model=None,
                 objective: str = DEFAULT_OBJECTIVE, fallback_delay: float = 0.0) -> None:
        models = model if isinstance(model, dict) else {UP: model, DOWN: model}
        self._check_args(models, mv_min, mv_max, dt, switch_timing, noise_sd, objective)
        self.models: dict[str, SOPDT] = {UP: models[UP].normalized(),
                                         DOWN: models[DOWN].normalized()}
        self.mv_min, self.mv_max = float(mv_min), float(mv_max)
        closed_loop_tc(self.models[UP], tau_c, dt=dt)     # ValueError on a bad tau_c
        self.tau_c = tau_c
        self.dt = float(dt)
        self.switch_timing = SwitchTiming(switch_timing)
        self.plan_models: dict = {UP: None, DOWN: None}
        #: Held-out prediction error of each direction's planning model (set_plan_model).
        self.plan_evidence: dict = {UP: None, DOWN: None}
        if plan_model is not None:
            pms = plan_model if isinstance(plan_model, dict) else {UP: plan_model,
                                                                   DOWN: plan_model}
            for d in (UP, DOWN):
                self.set_plan_model(pms[d], d)
        self.pid = pid or pid_from_model(self.pid_model(), mv_min, mv_max, tau_c, dt=dt)
        self.preroll, self.settle_band = int(preroll), float(settle_band)
        self.handoff = bool(handoff)
        self._settle_time, self._max_after = settle_time, max_after_t5
        self.mode: Mode = REGULATING
        self.setpoint: float | None = setpoint
        self.mv: float | None = None if mv0 is None else min(max(float(mv0), mv_min), mv_max)
        self.t: float | None = None
        self.pv: float | None = None
        self.transient: Transient | None = None
        self._pending: float | None = None
        self._recent: deque = deque(maxlen=max(1, self.preroll))
        # Longer history for the rest point: a PID output jittering on measurement noise
        # needs a time constant's worth of samples to average out (see _rest_point).
        # Only samples of the current REGULATING or MANUAL stretch: a change asked for
        # soon after a transient must not average that transient's PV and MV.
        self._rest: deque = deque(maxlen=REST_MAX_SAMPLES)
        self._rest_mode: Mode | None = None
        self._events: list[dict] = []
        # The fallback_mv values of the last FALLBACKS_KEPT samples: after a lost link the
        # queued samples arrive in a burst, and the one the plant fell back to was sent
        # an outage's worth of samples before.
        self._fallbacks: deque = deque(maxlen=FALLBACKS_KEPT)
        self.counters = {"samples": 0, "rejected_samples": 0, "setpoints_accepted": 0,
                         "setpoints_refused": 0, "replans": 0, "transients": 0}
        self.estimate = bool(estimate)
        self.est: DisturbanceEstimator | None = None     # made at the first sample
        self._noise_given = noise_sd
        self._d2_var: float | None = None     # running mean square of the PV's 2nd difference
        self._filtering = False               # the PID measures the filtered PV (filtering)
        self._evidence: list | None = None    # the model's own record (hold_evidence)
        if self.estimate:
            self.counters["corrections"] = 0
        self.objective = objective
        self.fallback_delay = float(fallback_delay)

    @staticmethod
    def _check_args(models: dict, mv_min: float, mv_max: float, dt: float,
                    switch_timing: str, noise_sd: float | None, objective: str) -> None:
        """The constructor's arguments that can be checked on their own (``tau_c`` and
        ``plan_model`` are checked where they are used); ValueError on the first bad."""
        for m in models.values():
            why = m.problem()
            if why:
                raise ValueError(f"invalid model: {why}")
        if not mv_max > mv_min:
            raise ValueError(f"need mv_max > mv_min (got {mv_max}, {mv_min})")
        if switch_timing not in SWITCH_TIMINGS:
            raise ValueError(f"switch_timing must be one of {SWITCH_TIMINGS}, "
                             f"not {switch_timing!r}")
        if switch_timing == SwitchTiming.AVERAGE and not dt > 0:
            raise ValueError("switch_timing 'average' needs the sample period dt > 0 "
                             "(or switch_timing='sample')")
        if noise_sd is not None and not (_finite_number(noise_sd) and noise_sd >= 0):
            raise ValueError(f"noise_sd must be a finite number >= 0 (got {noise_sd!r})")
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, not {objective!r}")

    # ------------------------------------------------------------------ inputs
    #: The MV since the last change from rest (:class:`_Track`), None before one.
    _track: _Track | None = None
    #: The planning models' Kalman filters, started with the track (:meth:`_new_track`).
    _kf: FilterBank | None = None
    #: The MV we last returned (MV units): what the plant held until the next sample
    #: unless it says otherwise; not a set_manual's new MV, nor lost with a new track.
    _mv_sent: float | None = None
    #: Samples stopped, or the plant ran on an MV not ours (:meth:`interrupt`): the next
    #: sample resumes the loop (:meth:`_resume`).
    _interrupted: bool = False
    _keep_mv: bool = False
    _fallback_now: float | None = None
    _plan_now: list | None = None
    _hold_plan: list | None = None        # the plan a plant finishes on its own
    _refinish: tuple | None = None        # (r, |r - r0|) of a change cut short

    def model_for(self, r0: float, r: float) -> SOPDT:
        return self.models[UP if r >= r0 else DOWN]

    def set_model(self, model: SOPDT, direction: str | None = None) -> None:
        """Adopt a (refitted) model for one direction, or both when ``direction`` is None.
        Takes effect at the next set-point change; an active transient keeps its model."""
        why = model.problem()
        if why:
            raise ValueError(f"invalid model: {why}")
        for d in (UP, DOWN) if direction is None else (direction,):
            self.models[d] = model.normalized()
        self._evidence = None
        if self.est is not None and not self._on_plan():
            self._est_model(self.tuning_model())

    def set_plan_model(self, model, direction: str | None = None,
                       evidence: float | None = None) -> None:
        """Plan changes of one direction (both when None) on ``model``, a planning model
        of :mod:`controller.classes` (``Lags``, ``Underdamped``, ``StateSpace``); None, an
        SOPDT or a chain of one or two lags (an SOPDT too: :func:`controller.classes.
        as_sopdt`) goes back to the closed form, the fast path with the fast finish.
        Takes effect at the next change.

        ``evidence`` is the model's held-out prediction error beyond the PV's noise (RMS,
        fraction of the change: :attr:`controller.planlearn.PlanDecision.evidence`), None
        when no record independent of its fit has checked it (a model file's, a test's;
        a value that is not a finite number counts as none).
        Moving starts (not re-plans) start from the model's Kalman filter only on evidence
        within :data:`controller.estimator_lti.EVIDENCE_LIMIT`; else from its open-loop
        track, as before the filter existed."""
        if isinstance(model, SOPDT):
            model = None
        if model is not None:
            if not isinstance(model, classes.PLAN_CLASSES):
                raise ValueError(f"invalid plan model: a {type(model).__name__}, not one of "
                                 + ", ".join(c.__name__ for c in classes.PLAN_CLASSES))
            why = model.problem()
            if why:
                raise ValueError(f"invalid plan model: {why}")
            if classes.as_sopdt(model) is not None:
                model = None
        if evidence is not None and not _finite_number(evidence):
            # No figure (a record without a PV change gives inf): no evidence, so the
            # model is still planned on and only its filter stays unused.
            evidence = None
        for d in (UP, DOWN) if direction is None else (direction,):
            self.plan_models[d] = model
            self.plan_evidence[d] = None if model is None else evidence

    def hold_evidence(self, t, m, c, m0: float) -> None:
        """Keep the record ``(t, m, c)`` (rest MV ``m0``) the model was identified from
        (a step test) for :meth:`_adapt`; dropped by :meth:`set_model`."""
        self._evidence = [np.asarray(t, float), np.asarray(m, float),
                          np.asarray(c, float), float(m0)]

    def tuning_model(self) -> SOPDT:
        """The model the PID is tuned from by default: the ``up`` model, or, when the two
        direction models differ, the one whose tuning has the smaller controller gain.

        One PID regulates on both sides of every set point and against disturbances of
        either sign, so it is tuned for the less forgiving of the two.  On the reactor the
        converged models differ severalfold in ``T``, and the PID from the one with the
        smaller gain keeps the larger gain margin on the plant's linearisation (figures:
        README).  With a single model this is it."""
        up, down = self.models[UP], self.models[DOWN]
        if up == down:
            return up
        k_up, k_down = (abs(simc(m, self.tau_c, dt=self.dt).to_parallel().Kc)
                        for m in (up, down))
        return down if k_down < k_up else up

    def pid_model(self) -> SOPDT:
        """The SOPDT the default PID is tuned from: with a planning model that is a lag
        chain, its half-rule SOPDT (:func:`controller.classes.half_rule`, SIMC's own
        reduction: a process the SOPDT fits poorly is tuned from the model that fits it;
        with two direction models, the one whose tuning has the smaller controller gain,
        as :meth:`tuning_model`), else :meth:`tuning_model`."""
        if not any(self.plan_models.values()):
            return self.tuning_model()
        each = [(classes.half_rule(self.plan_models[d]) if self.plan_models[d] is not None
                 else None) or self.models[d] for d in (UP, DOWN)]
        return min(each, key=lambda m: abs(simc(m, self.tau_c, dt=self.dt)
                                           .to_parallel().Kc))

    def retune_pid(self, model: SOPDT | None = None) -> None:
        """Re-tune the PID by SIMC (with :attr:`tau_c`) from ``model`` (default
        :meth:`pid_model`, as at construction), without bumping the MV
        (:meth:`controller.pid.PID.set_tuning`).

        :meth:`set_model` and :meth:`set_plan_model` leave the PID alone; a service
        adopting a refitted model calls this too, so the regulation after the hand-off
        matches the model."""
        model = self.pid_model() if model is None else model
        p = simc(model, self.tau_c, dt=self.dt).to_parallel()
        self.pid.set_tuning(p.Kc, p.Ti, p.Td)

    def preview(self, r: float):
        """The plan a set point ``r`` would get now, without applying it.

        Returns a :class:`controller.switching.SwitchingResult` (from rest, or from the
        current state mid-transient); check ``.status`` and ``.reason``.  Before the
        first sample there is nothing to plan from: ``invalid``.
        """
        if self.pv is None:
            return SwitchingResult(INVALID, reason="no PV sample received yet")
        return self._plan(r).result

    def request_setpoint(self, r: float):
        """Ask for a new set point ``r`` (PV units).

        Returns the preview (see :meth:`preview`).  An ``ok`` or ``degenerate`` request
        is applied at the next sample (whose time is the transient's zero); anything else
        is refused at once, counted, and changes nothing.
        """
        res = self.preview(r) if _finite_number(r) else None
        if res is None or not res.usable:
            self._refuse(r, "set point must be a finite number" if res is None else res.reason)
            return res
        self._pending = float(r)
        return res

    def set_manual(self, mv: float) -> None:
        """Operator MANUAL: hold ``mv`` (clipped); abandons any transient (and the hold
        after an outage)."""
        self.mode = MANUAL
        self.transient = None
        self._refinish = self._hold_plan = None
        self.mv = min(max(float(mv), self.mv_min), self.mv_max)
        self.pid.set_manual(self.mv)

    def start_step_test(self, dm: float, max_duration: float, min_duration: float = 0.0) -> None:
        """Open-loop step test for identification: from the next sample the MV is the
        rest MV plus ``dm`` (clipped), held until the PV has settled or ``max_duration``
        s have passed.

        Settled means: at least ``min_duration`` s elapsed and, over the last third of
        the elapsed time, the PV moved by less than 1 % of its total change.  The record
        (pre-roll at rest included) comes in a ``step_test_done`` event; the controller
        then holds the MV in MANUAL until told what to do (typically :meth:`set_model`
        with the identified model, then :meth:`request_setpoint` back to the old PV,
        which is itself a time-optimum change).
        """
        if self.pv is None:
            raise RuntimeError("a step test needs a PV sample first")
        c_ref, m_ref = self._rest_point()
        self.transient = None
        self._step = {"dm": float(dm), "max": float(max_duration), "min": float(min_duration),
                      "m0": m_ref, "c0": c_ref, "t0": None,
                      "rec": [list(x) for x in zip(*self._recent)] or [[], [], []]}
        self.mode = STEP_TEST

    def set_auto(self, r: float | None = None) -> None:
        """Back to REGULATING (bumpless) at set point ``r`` (default: the last PV)."""
        if self.t is None:
            raise RuntimeError("set_auto needs a PV sample first")
        self.setpoint = self.pv if r is None else float(r)
        self.pid.set_auto(self.t, self._pid_pv(self.pv), self.setpoint, self.mv)
        self.mode = REGULATING

    # ------------------------------------------------------------------ faults
    @property
    def fallback_mv(self) -> float | None:
        """The MV the plant is to go to if our commands stop (MV units; the wire's
        ``mv_command.fallback``), as of the last sample (None before the first).

        On a bang: the MV nearest the plan's final MV ``mf`` whose response from the
        estimated state, with the bang running on for ``fallback_delay`` s, goes
        beyond ``r`` by at most :data:`controller.fallback.MARGIN` of the change
        (:func:`controller.fallback.safe_fallback`: ``mf`` itself overshoots after most
        of a first bang), so a lost link ends the bang-bang instead of holding an
        extreme; ``mf`` in HOLD, on an N-segment plan or without the estimator.
        Regulating: the MV that holds the PV at the set point against the estimated
        disturbance (the PID's steady output; the PID's output without the estimator),
        within the limits.  Step test: the rest MV before the step.  MANUAL: the
        operator's MV.
        """
        return self._fallback_now

    @property
    def fallback_plan(self) -> list | None:
        """The plan under way from now on, ``[[t, mv], ...]`` (plant s, MV units; the
        wire's ``mv_command.fallback_plan``), as of the last sample; None off a plan.

        A plant that follows it on an MV timeout finishes the plan on its own clock:
        whenever the link is lost, the process gets the very sequence it was planned
        for, where no constant MV can both brake and end at ``r`` (:attr:`fallback`
        after most of a bang is the start's MV, and still overshoots).
        """
        return self._plan_now

    def _plan_ahead(self) -> list | None:
        """:attr:`fallback_plan` for the state after this sample."""
        tr = self.transient
        if self._holding_plan():
            sched = self._hold_plan               # after an outage, still the plan's
        elif self.mode not in ON_PLAN or tr is None:
            return None
        else:
            sched = tr.schedule()
        t = self.t
        eps = 1e-9 * max(1.0, abs(t))
        ahead = [[float(ts), float(u)] for ts, u in sched if ts > t + eps]
        pairs = [[float(t), float(mv_at(sched, t, eps))], *ahead]
        # At most 64 pairs on the wire, the final MV always among them.
        return pairs if len(pairs) <= 64 else pairs[:63] + pairs[-1:]

    def _holding_plan(self) -> bool:
        """Whether the hold after an outage follows the plan the plant finished."""
        return (self._hold_plan is not None and self._refinish is not None
                and self.mode == MANUAL)

    def _fallback(self) -> float | None:
        """:attr:`fallback_mv` for the state after this sample."""
        if self.mv is None:
            return None
        tr = self.transient
        if self._holding_plan():
            return float(self._hold_plan[-1][1])  # the plan's final MV
        if (self.mode in (BANG1, BANG2) and tr is not None and tr.lin is None
                and self.est is not None and tr.r != tr.r0):
            est = self.est
            u = safe_fallback(est.model, est.state, est.c_ref, est.m_ref, est.disturbance,
                              self.mv, self.fallback_delay, tr.r0, tr.r,
                              self.mv_min, self.mv_max)
        elif self.mode in ON_PLAN and tr is not None:
            u = tr.mf
        elif self.mode == STEP_TEST:
            u = self._step["m0"]
        elif self.mode == REGULATING and self.est is not None and self.setpoint is not None:
            u = self.est.steady_mv(self.setpoint)
        else:
            u = self.mv
        u = float(u)
        return min(max(u, self.mv_min), self.mv_max) if math.isfinite(u) else self.mv

    def interrupt(self, reason: str) -> None:
        """Samples stopped, or the plant ran on without our answers (``reason`` says
        which): a transient or step test under way is aborted (event
        ``transient_aborted`` with the reason; its record is never refitted), since its
        plan no longer describes the process.  The next sample resumes the loop
        (:meth:`_resume`): REGULATING at the set point (a transient's ``r``), bumplessly
        from the MV the plant holds, the estimator started again there; MANUAL stays
        MANUAL; an aborted step test leaves MANUAL."""
        tr = self.transient
        if self.mode in ON_PLAN or self.mode == STEP_TEST or tr is not None:
            what = "step_test" if self.mode == STEP_TEST else "transient"
            extra = {} if tr is None else {"r0": tr.r0, "r": tr.r}
            self._emit("transient_aborted", reason=reason, record=what, **extra)
        # A change cut short on its plan is finished by a new one when the process is
        # found at rest (:meth:`_refinish_check`).
        # (A second interruption while the fallback is held keeps it.)
        on_plan = self.mode in ON_PLAN and tr is not None
        self._refinish = ((tr.r, abs(tr.r - tr.r0), tr.mf, tr.model) if on_plan else
                          self._refinish if self.mode == MANUAL else None)
        self._hold_plan = (list(tr.schedule()) if on_plan else
                           self._hold_plan if self.mode == MANUAL else None)
        # An operator's MANUAL MV stands; every other MV was ours to choose.
        self._keep_mv = self.mode == MANUAL
        if self.mode in ON_PLAN:
            self.mode = REGULATING
        elif self.mode == STEP_TEST:
            self.mode = MANUAL
        self.transient = None
        self._track = self._kf = None
        self._interrupted = True

    def _refinish_check(self) -> None:
        """After a change was aborted on its plan (:meth:`interrupt`), the MV the plant
        fell back to is held (a dead time and :data:`REFINISH_HOLD` T); then, at rest
        short of ``r``
        (the fallback may rest short: :mod:`controller.fallback`), a new time-optimal
        change to ``r`` from that rest point, else the PID at ``r``, bumplessly."""
        if self._refinish is None or self._interrupted:
            return
        plan = self._hold_plan
        if plan is not None and self.mode == MANUAL:
            self.mv = min(max(mv_at(plan, self.t, 1e-9 * max(1.0, abs(self.t))),
                              self.mv_min), self.mv_max)
        r, change, mf, model = self._refinish
        if self.mode != MANUAL or self._pending is not None:
            self._refinish = self._hold_plan = None   # an operator's move or set point
            return
        # Long enough that what was in flight when the link went (a dead time of the
        # bang) has reached the PV: a PV still flat within one dead time is no rest.
        m = self.tuning_model()
        hold = m.dead_time + max(self.preroll * self._period(self.t), REFINISH_HOLD * m.T)
        held_for = self.t - self._rest[0][0] if self._rest else 0.0
        if (len(self._rest) < max(3, self.preroll) or held_for < hold
                or (plan is not None and self.t < plan[-1][0])):
            return
        self._refinish = self._hold_plan = None
        # The fallback was mf (early in a bang), so the process is on its way to r: the
        # PID finishes (across the namespaces: no overshoot; a change planned from the
        # estimate of the process moving after a burst of queued samples overshot 75 %).
        # It was short of mf (later: controller.fallback), so the process rests short of
        # r by more than the band: a new change from where it is (water tank, link lost
        # 40 s into the bang for 400 s: back at r in 562 s against 1,110 s by the PID).
        short = abs(model.Kp * (self.mv - mf)) > self.settle_band * change
        res = self.preview(r)
        if short and res is not None and res.ok:
            self._pending = r
        else:
            self.set_auto(r)

    def _noise_floor(self) -> float:
        """Three SDs of the measured PV noise (0 before it is measured), PV units."""
        sd = self.noise_sd()
        return 3.0 * sd if sd else 0.0

    def _gap(self, t: float, held: float | None) -> str | None:
        """Why the sample at ``t`` (s) interrupts the loop (:meth:`on_sample`), or
        None."""
        ts = [x[0] for x in self._recent][-SPACINGS - 1:]
        h = statistics.median(b - a for a, b in zip(ts, ts[1:])) if len(ts) >= 2 else self.dt
        if h > 0 and t - self.t > GAP_PERIODS * h:
            return (f"PV gap: no sample for {t - self.t:.4g} s of plant time "
                    f"(> {GAP_PERIODS:g} sample periods)")
        if held is not None and self.mv is not None and self._fell_back(held):
            return (f"the plant applied our fallback MV {held:.6g}, not our answers "
                    f"(its MV timeout ran out)")
        return None

    def _fell_back(self, held: float) -> bool:
        """Whether the plant's ``held`` MV (MV units) is one of the fallback MVs we sent
        (:data:`FALLBACKS_KEPT`) and none of the last few answers.  A realtime plant takes an answer
        from its next step, and one that came late leaves an older one in force, so an
        MV merely older than our latest is no sign (at 200 samples/s a worker's fit
        delayed answers by 3 samples): the fallback's own value is."""
        tol = 1e-9 * (self.mv_max - self.mv_min)
        mvs = [self.mv, *(s[1] for s in list(self._recent)[-LATE_ANSWERS:])]
        if any(abs(held - mv) <= tol for mv in mvs):
            return False
        return self._sent_fallback(held)

    def _sent_fallback(self, mv: float) -> bool:
        """Whether ``mv`` (MV units) is one of the fallback MVs we sent
        (:data:`FALLBACKS_KEPT`)."""
        tol = 1e-9 * (self.mv_max - self.mv_min)
        return any(u is not None and abs(mv - u) <= tol for u in self._fallbacks)

    def _resume(self, t: float, pv: float, held: float | None) -> None:
        """The first sample after :meth:`interrupt`: what came before the interruption
        is no rest point and no pre-roll; the estimate is carried across the gap under
        what the plant held (our last MV for ``fallback_delay`` s, then ``held``, the
        fallback) and corrected by this sample; the PID takes over bumplessly from the
        MV the plant holds (``held``, else ours), or after a change cut short on its
        plan that MV is held while the loop looks where the process goes
        (:meth:`_refinish_check`)."""
        self._interrupted = False
        u = (min(max(float(held), self.mv_min), self.mv_max)
             if held is not None and _finite_number(held) else self.mv)
        u = self._resume_estimate(t, pv, u, held is not None)
        if not self._keep_mv:
            self.mv = u
        self._recent.clear()
        self._rest.clear()
        self._rest_mode = None
        if self._refinish is not None:
            self.mode = MANUAL
        self.t, self.pv = t, pv
        if self.mode == REGULATING:
            self.pid.set_auto(t, self._pid_pv(pv), self.setpoint, self.mv)
        else:
            self.pid.set_manual(self.mv)

    def _resume_estimate(self, t: float, pv: float, u: float, said: bool) -> float:
        """The estimate brought across the interruption to the sample at ``t`` (s) under
        what the plant held (``u``; ``said``: the plant said so); returns the MV to hold
        from now."""
        plan = self._hold_plan
        h = self.dt if self.dt > 0 else t - self.t
        eps = 1e-9 * max(1.0, abs(t))
        following = (plan is not None and said and abs(u - mv_at(plan, t - h, eps))
                     <= 1e-9 * (self.mv_max - self.mv_min))
        if self.est is not None:
            if following:
                self._coast_plan(plan, t, h)
            else:
                t_fell = self.t + self.fallback_delay
                if u != self.mv and self.t < t_fell < t:
                    self.est.coast(t_fell, self.mv)
            self.est.update(t, pv, u)
        if following:
            # The plant finishes the plan on its own clock (mv_command.fallback_plan):
            # the hold follows it too (_refinish_check).
            return mv_at(plan, t, eps)
        self._hold_plan = None
        if self._refinish is not None and self._fallbacks and not self._sent_fallback(u):
            # Not the MV this sample says was held: after a lost link the samples queued
            # meanwhile arrive in a burst, the first still under the bang, and a realtime
            # plant takes our answers to them as they come (a held bang overshot 44 %
            # across the namespaces).  The last fallback we sent is what it falls back
            # to; one it already applied stands.
            return self._fallbacks[-1]
        return u

    def _coast_plan(self, plan: list, t: float, h: float) -> None:
        """Carry the estimate from the last sample to just before ``t`` (s) under
        ``plan`` as a plant following it applies it: each switch at its first step start
        (every ``h`` s from the last sample) at or after the planned time."""
        t0 = self.t
        for ts, _ in plan:
            if not t0 < ts < t:
                continue
            k = math.ceil((ts - t0) / h - 1e-9)
            at = t0 + k * h
            if self.est.t < at < t:
                # Up to `at` the plant held the MV of the step before it.
                self.est.coast(at, mv_at(plan, at - h, 1e-9 * max(1.0, abs(at))))

    # ------------------------------------------------------------------ the sample
    def on_sample(self, t: float, pv: float, held: float | None = None,
                  catching_up: bool = False) -> float:
        """Process the PV sample taken at plant time ``t`` (s); return the MV to hold
        until the next sample.

        ``held`` is the MV the plant says it applied up to this sample (MV units; None:
        not said).  A sample after a gap (more than :data:`GAP_PERIODS` sample periods
        since the last), or one the plant took under the fallback MV we sent instead of
        our answers (its MV timeout ran out), interrupts the loop
        (:meth:`interrupt`): a transient or step test under way is aborted, and the loop
        regulates from here, bumplessly from the MV the plant holds.  An MV merely older
        than our latest answer is no sign (a realtime plant takes answers late).
        ``catching_up`` says the sample is one of a burst queued while the link was
        down (it arrived long before its plant time was due): no new change is started
        on it (:meth:`_refinish_check`), since our answers to it reach a plant that has
        moved on.

        A non-finite sample, or one not later than the previous, is rejected and
        counted, and the MV is held.
        """
        if not (_finite_number(t) and _finite_number(pv)) or (
                self.t is not None and t <= self.t):
            self.counters["rejected_samples"] += 1
            return self.mv if self.mv is not None else self.pid.output
        self.counters["samples"] += 1
        self._take(t, pv, held)
        self.t, self.pv = t, pv
        if not catching_up:
            self._refinish_check()
        if self._pending is not None and not catching_up:
            r, self._pending = self._pending, None
            self._start(t, r)
        self.mv = self._mv_sent = self._advance(t, pv)
        self._recent.append((t, self.mv, pv))
        if self._track is not None and not self._track.add(t, self.mv):
            self._renew_track()
        self._note_rest(t, pv)
        self._record(t, pv)
        self._fallback_now = self._fallback()
        self._plan_now = self._plan_ahead()
        self._fallbacks.append(self._fallback_now)
        return self.mv

    # ------------------------------------------------------------------ internals
    def _take(self, t: float, pv: float, held: float | None) -> None:
        """Bring the state up to the sample at ``t`` (s): the first sample, the one
        after an interruption, or the estimate (or the paper's open-loop model) under
        the MV held since the last."""
        if self.t is not None and not self._interrupted:
            why = self._gap(t, held)
            if why is not None:
                self.interrupt(why)
        if self.t is None:
            self._first_sample(t, pv)
        elif self._interrupted:
            self._resume(t, pv, held)
        elif self.est is not None:
            self._estimate(t, pv, self.mv if held is None else held)
            self._filter(t, pv, held)
        elif self._on_plan():
            # The model runs beside the plant under the MV held since the last sample
            # (the paper's loop; the estimator replaces it).
            tr = self.transient
            tr.state = propagate(tr.model, tr.state, self.mv, t - self.t)

    def _first_sample(self, t: float, pv: float) -> None:
        """Take over bumplessly: the MV the element holds, the set point where the PV is
        unless one was given, the PID in AUTO from here when REGULATING."""
        self.mv = self.pid.output if self.mv is None else self.mv
        self.setpoint = pv if self.setpoint is None else self.setpoint
        self._take_over(t, pv)

    def _take_over(self, t: float, pv: float) -> None:
        """From the sample at ``t`` (s): the estimator started at ``(pv, mv)``, the PID
        in AUTO at the set point bumplessly from ``mv`` when REGULATING, else tracking
        ``mv``."""
        self.t, self.pv = t, pv
        if self.estimate:
            self.est = DisturbanceEstimator(self.tuning_model(), pv, self.mv,
                                            noise_sd=self._noise_scale(pv))
            self.est.update(t, pv, self.mv)
        if self.mode == REGULATING:
            self.pid.set_auto(t, self._pid_pv(pv), self.setpoint, self.mv)
        else:
            self.pid.set_manual(self.mv)

    # ------------------------------------------------------------------ estimation
    def _noise_scale(self, pv: float) -> float:
        """The noise SD (PV units, > 0) the estimator's uncertainties are scaled by:
        given, else measured (:meth:`noise_sd`), else a tiny placeholder (only the
        filter's uncertainty figures depend on it, not its gains)."""
        sd = self.noise_sd()
        return sd if sd and sd > 0 else 1e-6 * max(1.0, abs(pv))

    def noise_sd(self) -> float | None:
        """PV measurement noise SD, PV units: as given, else measured while regulating
        after the last transient closed (None before any): from the PV's second
        differences, which for white noise have variance ``6 sigma^2`` and hardly see a
        smooth motion of the process (the innovations would: a model's error, on a
        nonlinear plant, is not noise)."""
        if self._noise_given is not None:
            return float(self._noise_given)
        return None if self._d2_var is None else math.sqrt(self._d2_var / 6.0)

    def _estimate(self, t: float, pv: float, mv: float) -> None:
        """Update the estimator with the sample, under the MV ``mv`` held since the
        last one (the plant's word for it when it says, else our answer), and the noise
        estimate (:meth:`noise_sd`)."""
        self.est.update(t, pv, mv)
        if self.mode == REGULATING and self.transient is None and len(self._recent) >= 2:
            d2 = pv - 2.0 * self._recent[-1][2] + self._recent[-2][2]
            v = d2 * d2
            dv = self._d2_var
            self._d2_var = v if dv is None else dv + NOISE_WEIGHT * (v - dv)

    def _filter(self, t: float, pv: float, held: float | None) -> None:
        """The planning models' filters take the sample under the MV the plant held:
        its word, else the last MV we sent (an operator's :meth:`set_manual` between
        samples changed ``self.mv``, not what the plant held)."""
        if self._kf is not None:            # (made and dropped with the track)
            sent = self.mv if self._mv_sent is None else self._mv_sent
            self._kf.update(t, pv, sent if held is None else held, self.est.innovation)

    def _est_model(self, model: SOPDT) -> None:
        """Run the estimator on ``model`` from now (a model adopted at rest)."""
        if self.est.model != model.normalized():
            self._use_estimator(self._fresh_estimator(model))

    def _estimate_snapshot(self) -> dict | None:
        """The estimator's :meth:`~controller.estimator.DisturbanceEstimator.snapshot`
        with its SDs in the units of the measured noise (:meth:`noise_sd`; the
        estimator may have been made before the noise was known), None without one."""
        if self.est is None:
            return None
        snap = self.est.snapshot()
        if self.noise_sd() is None:
            return snap                        # the noise not measured yet
        scale = self._sd_scale(self.est)
        for key in ("d_sd", "pv_sd"):
            snap[key] *= scale
        # The innovation's SD includes the measurement noise itself.
        snap["innovation_sd"] = math.hypot(snap["pv_sd"], self.noise_sd())
        return snap

    def _use_estimator(self, est: DisturbanceEstimator) -> None:
        """Run ``est`` from now."""
        self.est = est

    def _fresh_estimator(self, model: SOPDT) -> DisturbanceEstimator:
        """An estimator on ``model`` brought up on the samples of the current rest
        stretch (the rest point's window, :meth:`_rest_window`): the old model's
        estimate is not carried over, since a model worth replacing gave a poor one."""
        rows = self._rest_window() or list(self._recent)
        t, mv, pv = (np.array(x) for x in zip(*rows))
        est = DisturbanceEstimator.from_record(model, t, pv, mv,
                                               noise_sd=self._noise_scale(float(pv[-1])))
        if self.t is not None and self.t > est.t:
            # The current sample is not in the window yet (a change starts on it).
            est.update(self.t, self.pv, float(mv[-1]))
        return est

    def _pid_pv(self, pv: float) -> float:
        """What the PID measures: the estimator's filtered PV when the measurement noise
        matters (:meth:`filtering`), else the raw PV (PV units)."""
        est = self.est
        if est is None or not self.filtering():
            return pv
        return est.pv_hat

    def filtering(self) -> bool:
        """Whether the PID measures the filtered PV: when the noise it would pass to the
        MV from the raw PV, its high-frequency gain ``|Kc| (1 + N)`` (``|Kc|`` for a PI)
        times the measured noise SD, exceeds :data:`FILTER_MV_FRACTION` of the MV span.
        Below that the raw PV: the filter is model-based, and in the loop it adds the
        model's error (on the reactor, a nonlinear plant, 5-14 % overshoot after the
        hand-off) to remove noise that hardly moves the MV."""
        sd = self.noise_sd()
        if not sd:
            return False
        p = self.pid
        gain = abs(p.Kc) * ((1.0 + p.N) if p.Td > 0 else 1.0)
        # Hysteresis (on above the fraction, off below half of it): a noise estimate
        # near the threshold must not flip the PID's input, each flip a kick of about
        # the threshold's MV.
        limit = FILTER_MV_FRACTION * (self.mv_max - self.mv_min)
        self._filtering = gain * sd > (0.5 * limit if self._filtering else limit)
        return self._filtering

    def _on_plan(self) -> bool:
        """A transient's plan drives the MV now (BANG1, BANG2 or HOLD)."""
        return self.transient is not None and self.mode in ON_PLAN

    def _note_rest(self, t: float, pv: float) -> None:
        """Keep the samples of the current REGULATING or MANUAL stretch for
        :meth:`_rest_point`."""
        if self.mode != self._rest_mode:      # a new stretch: what came before is no rest
            self._rest.clear()
            self._rest_mode = self.mode
        if self.mode in (REGULATING, MANUAL):
            self._rest.append((t, self.mv, pv))

    def _period(self, t: float) -> float:
        """How long (s) the MV sent at ``t`` will be held: the median of the last few
        sample spacings, so a plant sampled at other than its declared ``dt`` (or one
        missed sample) does not skew the averaged switch; ``dt`` before the second
        sample."""
        ts = [x[0] for x in self._recent][-SPACINGS:] + [t]
        if len(ts) < 2:
            return self.dt
        return statistics.median(b - a for a, b in zip(ts, ts[1:]))

    def _rest_point(self) -> tuple[float, float]:
        """Mean PV and MV over the last ``T`` s (at least ``preroll`` samples), the rest
        point a change from REGULATING is planned from.  Its MV error becomes an error
        in ``mf`` and so a PV offset after the transient: averaging over a major time
        constant keeps that well below the noise of a single sample.  The window never
        reaches back past the start of the current REGULATING (or MANUAL) stretch, so
        a change asked for soon after the last one's hand-off is planned from the few
        samples since, not from an average that includes that transient."""
        rows = self._rest_window()
        if not rows:
            return self.pv, self.mv
        _, mv, pv = zip(*rows)
        return float(np.mean(pv)), float(np.mean(mv))

    def _rest_window(self) -> list:
        """The samples ``(t, mv, pv)`` of the current REGULATING or MANUAL stretch in the
        last ``T`` s (at least ``preroll`` of them when there are): the rest point's."""
        if not self._rest:
            return []
        window = max(m.T for m in self.models.values())
        stretch = list(self._rest)
        rows = [x for x in stretch if x[0] >= stretch[-1][0] - window]
        return rows if len(rows) >= self.preroll else stretch[-self.preroll:]

    def _plan(self, r: float) -> _Plan:
        """The plan set point ``r`` gets now (:meth:`preview` and :meth:`_start` both use
        this): from the model's state while a plan drives the MV (a re-plan, keeping that
        transient's rest point and model), otherwise from the rest point with the model
        of the change's direction."""
        if self._on_plan():
            return self._replan_of(r)
        c_ref, m_ref = self._rest_point()
        model = self.model_for(c_ref, r)
        res = switching_times(model, c_ref, r, self.mv_max, self.mv_min, m0=m_ref)
        pm = self.plan_models[UP if r >= c_ref else DOWN]
        if res.status in (DEGENERATE, INVALID):
            return _Plan(res, False, c_ref, m_ref, model)
        if self.est is None:
            if pm is not None:
                return self._plan_segments(r, c_ref, m_ref, model, None, pm)
            return _Plan(res, False, c_ref, m_ref, model)
        est, start = None, REST
        if self._at_rest(r, c_ref) and not self._model_moving(
                pm, REST_BAND * self.settle_band * abs(r - c_ref)):
            # Anchored at the rest point: a linear model is planned with about where
            # the process is now (a nonlinear plant's next rest point is nearer this
            # one than the last anchor), and the running estimate's disturbance,
            # still converging after the last transient, does not enter the plan.
            est = self._fresh_estimator(model)
        else:
            # Moving: from where the process is, under whatever load.
            est, start = self.est, MOVING
            if est.model != model.normalized():
                est = self._fresh_estimator(model)
        if start == REST and pm is not None:
            return self._plan_segments(r, c_ref, m_ref, model, est, pm)
        if pm is not None and self._track is not None:
            return self._plan_moving(r, c_ref, m_ref, model, est, pm)
        res = plan_with_disturbance(est, r, self.mv_max, self.mv_min)
        return _Plan(res, False, c_ref, m_ref, model, est, start)

    def _replan_of(self, r: float) -> _Plan:
        """A re-plan of the running transient to ``r``: from the planning model's state
        (its track's), the estimate, or the model run open loop (``estimate=False``).

        Not from the planning model's filter (as a moving start is): mid-bang a PV off
        the model's path is a load or the model's own error, and the filter's fast load
        estimate takes both for a load.  Measured (tests/test_estimator_lti.py's
        harness, third-order plant, a near-exact fit, re-plan at 36 s): without a load
        -0.2 % of the change at t5 and 15.2 s to 2 % on the track, -2.2 % and 46.2 s
        from the filter; with a load 30 s before, -53.8 % / 114.9 s against -23.7 % /
        96.6 s.  A re-plan without a load is the common one."""
        tr = self.transient
        if tr.lin is not None and self._track is not None:
            x0, hist = self._track.state(tr.lin, self.t)
            res = plan_segments(tr.lin, x0, hist, r, self.mv_max, self.mv_min,
                                objective=self.objective, band=self.settle_band)
            return _Plan(res, True, tr.c_ref, tr.m_ref, tr.model, self.est,
                         plan_model=tr.plan_model, lin=tr.lin)
        if self.est is not None:
            res = plan_with_disturbance(self.est, r, self.mv_max, self.mv_min)
        else:
            mf = tr.m_ref + (r - tr.c_ref) / tr.model.Kp
            res = plan_from_state(tr.model, tr.state, mf, self.mv_max, self.mv_min)
        return _Plan(res, True, tr.c_ref, tr.m_ref, tr.model, self.est)

    def _plan_segments(self, r, c_ref, m_ref, model, est, pm) -> _Plan:
        """A change from rest at ``(c_ref, m_ref)`` planned on the planning model ``pm``
        (N segments, :func:`controller.segments.plan_segments`)."""
        lin = classes.linear(pm, c_ref, m_ref)
        x0, hist = rest_start(lin, m_ref)
        res = plan_segments(lin, x0, hist, r, self.mv_max, self.mv_min, m0=m_ref,
                            objective=self.objective, band=self.settle_band)
        return _Plan(res, False, c_ref, m_ref, model, est, REST, plan_model=pm, lin=lin)

    def _renew_track(self) -> None:
        """The track is full (:data:`TRACK_SAMPLES`): kept whole while an N-segment
        transient runs on it; else started again at the rest point when the PV and the
        planning model say the process is at rest (so a later MANUAL move is still
        seen), or dropped."""
        tr = self.transient
        if tr is not None and tr.lin is not None:
            return
        pm = self.plan_models[UP] or self.plan_models[DOWN]
        c_ref, m_ref = self._rest_point()
        # Still enough to anchor at: 0.1 % of the PV's range over the MV's.
        tol = (1e-3 * abs(classes.gain(pm)) * (self.mv_max - self.mv_min)
               if pm is not None else 0.0)
        if (pm is not None and self.mode in (REGULATING, MANUAL)
                and not self._model_moving(pm, tol)):
            self._new_track(self.t, c_ref, m_ref)
        else:
            self._track = self._kf = None

    def _new_track(self, t: float, c_ref: float, m_ref: float) -> None:
        """The track from the rest point ``(c_ref, m_ref)`` at ``t`` (s), and with it the
        Kalman filters of the planning models in use (:class:`~controller.estimator_lti.
        FilterBank`), which a moving start starts from."""
        self._track = _Track(t, c_ref, m_ref)
        pms = [pm for pm in self.plan_models.values() if pm is not None]
        self._kf = (FilterBank(pms, t, c_ref, m_ref, noise_sd=self._noise_scale(c_ref))
                    if pms and self.est is not None else None)

    def _plan_loaded(self, pm, r: float, change: float) -> tuple | None:
        """``(plan, lin)``: the plan to ``r`` from the Kalman filter on ``pm`` (its state
        and load estimate, :func:`~controller.estimator_lti.plan_with_load`) and its linear
        model (about the track's rest point); None when there is none to trust
        (:meth:`~controller.estimator_lti.FilterBank.usable`: among other things, no
        held-out evidence for ``pm`` within its limit)."""
        if self._kf is None:
            return None
        ev = [self.plan_evidence[d] for d in (UP, DOWN) if self.plan_models[d] == pm]
        f = self._kf.usable(pm, change, None if not ev or None in ev else max(ev))
        if f is None:
            return None
        return plan_with_load(f, r, self.mv_max, self.mv_min, objective=self.objective,
                              band=self.settle_band), f.lin

    def _model_moving(self, pm, tol: float) -> bool:
        """With a planning model and its track (:class:`_Track`): whether the model's PV,
        with the MV now held, will still move by more than ``tol`` (PV units; the rest
        test's band, :meth:`_at_rest`) over the model's time scale.  The PV alone cannot see
        a move still inside the dead time and the lags (an operator's MANUAL step)."""
        tk = self._track
        if pm is None or tk is None:
            return False
        lin, x0, hist = tk.on(pm, self.t)
        grid = np.linspace(0.0, classes.time_scale(lin), 48)
        y = output_at(lin, x0, hist, [(0.0, self.mv)], grid)
        # The PID's MV walks on the noise, and the model follows it: not a motion.
        floor = CORRECTION_SIGMAS * (self.noise_sd() or 0.0)
        return float(np.ptp(y)) > max(tol, floor)

    def _plan_moving(self, r, c_ref, m_ref, model, est, pm) -> _Plan:
        """A change asked for while the process moves, planned on the planning model
        ``pm`` from its state: its Kalman filter's (:meth:`_plan_loaded`), else the model
        driven open loop by the MV applied since the last change from rest
        (:class:`_Track`), linear about that rest point (or the SOPDT's, when that is
        far from the estimate: :data:`TRACK_MISMATCH`)."""
        loaded = self._plan_loaded(pm, r, r - c_ref)
        if loaded is not None and loaded[0].ok:   # the filter's: the load in
            # (Not ok: a passing spike of the load estimate can put mf past a limit for
            # a moment; the track's plan below is then still asked.)
            return _Plan(loaded[0], False, c_ref, m_ref, model, est, MOVING,
                         plan_model=pm, lin=loaded[1])
        lin, x0, hist = self._track.on(pm, self.t)
        y_now = float(output_at(lin, x0, hist, [(0.0, self.mv)], [0.0])[0])
        if abs(y_now - est.pv_hat) > TRACK_MISMATCH * abs(r - c_ref):
            # A load since the anchor (the open-loop model knows none): the estimate's
            # plan on the SOPDT, which carries the disturbance, is the better one.
            return _Plan(plan_with_disturbance(est, r, self.mv_max, self.mv_min), False,
                         c_ref, m_ref, model, est, MOVING)
        res = plan_segments(lin, x0, hist, r, self.mv_max, self.mv_min,
                            objective=self.objective, band=self.settle_band)
        return _Plan(res, False, c_ref, m_ref, model, est, MOVING, plan_model=pm, lin=lin)

    def _at_rest(self, r: float, c_ref: float) -> bool:
        """Whether the process is at rest for a change to ``r``: over the rest point's
        window (:meth:`_rest_window`) the PV's linear trend moved by less than half the
        settling band of the change (or three SDs of that trend's own noise, if more).
        Model-free, so a model that is off (a nonlinear plant's) does not make a
        resting process look as if it moved; the PV only, since a PID regulating on a
        noisy PV walks the MV about (its integral), which is no motion of the process."""
        rows = self._rest_window()
        if len(rows) < max(3, self.preroll):
            return False
        t, _, pv = (np.array(x) for x in zip(*rows))
        drift, noise = _drift(t, pv)
        return drift <= max(REST_BAND * self.settle_band * abs(r - c_ref), noise)

    def _start(self, t: float, r: float) -> None:
        """Act on the pending set point ``r`` at sample time ``t`` (s), the new time
        zero: re-plan the running transient, or start a new one from rest."""
        plan = self._plan(r)
        if plan.replan:
            self._replan(t, r, plan.result)
            return
        if self.transient is not None:        # still settling after a hand-off: close it
            self._finish(self.transient)
        res = plan.result
        if res.status == DEGENERATE:
            self.setpoint = r
            self.pid.setpoint = r
        elif not res.ok:
            self._refuse(r, res.reason)
        else:
            self._begin(t, r, plan)

    def _refuse(self, r: float, reason: str) -> None:
        self.counters["setpoints_refused"] += 1
        self._emit("setpoint_refused", r=r, reason=reason)

    def _replan(self, t: float, r: float, p: SwitchingResult) -> None:
        """Mid-transient: the running transient follows plan ``p`` (times from ``t``)."""
        if not p.ok:
            self._refuse(r, p.reason)
            return
        tr = self.transient
        tr.r, tr.replans = r, tr.replans + 1
        tr.follow(t, p)
        tr.keep_plan()
        self.mode = BANG1
        self.setpoint = r
        self.counters["setpoints_accepted"] += 1
        self.counters["replans"] += 1
        self._emit("replanned", r=r, plan=tr.plan_dict())

    def _begin(self, t: float, r: float, plan: _Plan) -> None:
        """A new transient from rest at ``t`` (s) to ``r`` on ``plan``, its record opened
        with the pre-roll."""
        res, c_ref, m_ref, model = plan.result, plan.c_ref, plan.m_ref, plan.model
        start = plan.start
        if plan.est is not None and plan.est is not self.est:
            self._use_estimator(plan.est)
        tr = Transient(t, c_ref, r, c_ref, m_ref, model, UP if r >= c_ref else DOWN,
                       t + res.t2, t + res.t4, t + res.t5, res.first_bound,
                       res.second_bound, res.mf, ModelState.at_rest(m_ref), start=start,
                       plan_model=plan.plan_model, lin=plan.lin)
        tr.follow(t, res)
        tr.keep_plan()
        if start == REST:                     # the rest point a planning model starts at
            self._new_track(t, c_ref, m_ref)
        for s in self._recent:                # the pre-roll opens the record
            tr.t.append(s[0]), tr.mv.append(s[1]), tr.pv.append(s[2])
        self.transient = tr
        self.mode = BANG1
        self.setpoint = r
        self.counters["setpoints_accepted"] += 1
        self.counters["transients"] += 1
        extra = ({} if plan.plan_model is None
                 else {"plan_model": classes.to_dict(plan.plan_model)})
        self._emit("transient_started", r0=c_ref, r=r, m0=m_ref, model=model.to_dict(),
                   plan=tr.plan_dict(), warnings=res.warnings, start=start, **extra)

    def _sd_scale(self, est: DisturbanceEstimator) -> float:
        """Factor from ``est``'s uncertainty units (the noise it was made with) to the
        measured noise's (:meth:`noise_sd`; 0 before any is measured)."""
        return (self.noise_sd() or 0.0) / est.noise_sd

    def _rest_pv_sd(self, est: DisturbanceEstimator) -> float:
        """SD (PV units) of the estimator's rest PV: ``|Kp|`` times ``d``'s SD, in the
        units of the measured noise."""
        scale = self._sd_scale(est)
        return abs(est.model.Kp) * est.disturbance_sd * scale

    def _advance(self, t: float, pv: float) -> float:
        """Take the switches due at ``t`` (s) and return the MV for this sample."""
        tr = self.transient
        y = self._pid_pv(pv)     # what the PID measures
        # A tiny tolerance so a switch planned exactly on a sample is taken at it.
        eps = 1e-9 * max(1.0, abs(t))
        if tr is None and self.mode == HOLD:  # without hand-off the record may be closed
            return self.pid.track(t, y, self.mv)
        self._take_switches(t, tr, eps, adapt=True)
        if (self.mode == HOLD and self.handoff and t >= tr.t5 - eps
                and not self._correct(t, tr)):
            self.mode = REGULATING
            if tr.lin is not None and self.est is not None:
                y = self._restart_at_plan_end(t, tr, pv)
            self.pid.set_auto(t, y, tr.r, tr.mf)
            self._emit("handoff", planned=tr.t5, pv=pv)
            tr.recheck = t + FINISH_RECHECK * tr.model.T
            return self.pid.output
        if self.mode in (BANG1, BANG2) and self._off_plan(t, tr):
            return self._abandon(t, tr, pv, y)
        if self.mode == REGULATING and tr is not None and t >= tr.recheck - eps:
            self._recheck(t, tr, pv)
        return self._mode_mv(t, pv, y, tr, eps)

    def _restart_at_plan_end(self, t: float, tr: Transient, pv: float) -> float:
        """At an N-segment plan's hand-off: the estimator (on the SOPDT, which cannot
        follow the richer model's transient: its filtered PV would be off by the two
        models' difference and kick the PID) starts again at rest where the plan ends,
        at ``r`` under ``mf``.  Returns what the PID measures now."""
        est = DisturbanceEstimator(tr.model, tr.r, tr.mf, noise_sd=self._noise_scale(pv))
        est.update(t, pv, self.mv)
        self._use_estimator(est)
        return self._pid_pv(pv)

    def _recheck(self, t: float, tr: Transient, pv: float) -> None:
        """The fast finish's second look, :data:`FINISH_RECHECK` T after the hand-off,
        once: a corrective move when the measured PV shows a miss beyond
        :data:`RECHECK_BAND` of the band and the estimate predicts it on that side."""
        tr.recheck = math.inf
        e = self._measured_miss(tr, pv)
        if abs(e) > RECHECK_BAND * self.settle_band * abs(tr.r - tr.r0):
            self._correct(t, tr, RECHECK_BAND, side=e)

    def _adapt(self, t: float, tr: Transient, pv: float) -> None:
        """At t2, with evidence held (:meth:`hold_evidence`): refit it jointly with this
        transient's record so far (:func:`controller.refit.refit_joint`); an accepted
        model runs the estimator, brought up on the record, and the rest of the
        transient is re-planned from its state.  The transient keeps its model; the
        mismatch guard is off after.  Water tank, 2 % noise, first change after the step
        test, seeds 1-6: 2.87 1.12 1.14 1.48 1.01 2.47x the optimum -> 1.20 1.03 1.11
        1.19 1.00 1.03x."""
        ev = self._evidence
        if (ev is None or self.est is None or tr.replans or tr.corrections
                or tr.adapted or tr.lin is not None):
            return
        tr.adapted = True
        rt, rm, rc = tr.record()
        model, why = refit_joint([(rt, rm, rc, tr.m_ref), tuple(ev)], tr.model)
        if model is None:
            self._emit("adapt_refused", reason=why)
            return
        est = DisturbanceEstimator(model, tr.c_ref, tr.m_ref,
                                   noise_sd=self._noise_scale(pv))
        prev = tr.m_ref
        for ti, mi, ci in zip(rt, rm, rc):
            est.update(float(ti), float(ci), prev)
            prev = float(mi)
        est.update(t, pv, self.mv)
        self._use_estimator(est)
        self._emit("adapted", model=model.to_dict())
        p = plan_with_disturbance(est, tr.r, self.mv_max, self.mv_min)
        if p.ok:
            tr.follow(t, p)

    def _take_switches(self, t: float, tr: Transient, eps: float,
                       adapt: bool = False) -> None:
        """BANG1 -> BANG2 at t2 and BANG2 -> HOLD at t4, when due at ``t`` (s); with
        ``adapt``, the refit within the transient first, at t2 (:meth:`_adapt`, which
        may move the switches)."""
        if adapt and self.mode == BANG1 and t >= tr.t2 - eps:
            self._adapt(t, tr, self.pv)
        if self.mode == BANG1 and t >= tr.t2 - eps:
            self.mode = BANG2
            self._emit("switched", to=BANG2.value, planned=tr.t2)
        if self.mode == BANG2 and tr.segments is not None:
            # An N-segment plan's bangs between t2 and t4 stay BANG2, each switch an event.
            for i, (ts, u) in enumerate(tr.segments[2:-1], start=2):
                if tr.switched < i and t >= ts - eps:
                    tr.switched = i
                    self._emit("switched", to=BANG2.value, planned=ts, segment=i, mv=u)
        if self.mode == BANG2 and t >= tr.t4 - eps:
            self.mode = HOLD
            self._emit("switched", to=HOLD.value, planned=tr.t4)

    def _mode_mv(self, t: float, pv: float, y: float, tr: Transient, eps: float) -> float:
        """The MV of the mode now (no switch due): the plan's, the operator's, the step
        test's or the PID's (``y``: what the PID measures; ``pv``: the raw sample)."""
        if self.mode in (BANG1, BANG2):
            return self.pid.track(t, y, self._bang_mv(tr, t, eps))
        if self.mode == HOLD:
            return self.pid.track(t, y, tr.mf)
        if self.mode == MANUAL:
            return self.pid.track(t, y, self.mv)
        if self.mode == STEP_TEST:
            return self.pid.track(t, y, self._step_test(t, pv))
        return self.pid.update(t, y)

    def _abandon(self, t: float, tr: Transient, pv: float, y: float) -> float:
        """Hand the transient to the PID now (bumpless, set point ``r``): the guard
        found the model far off.  Returns the PID's MV."""
        self.mode = REGULATING
        # The plan ends here (the record settles from the hand-off); the change's own
        # plan stays in Transient.plan.
        tr.t2, tr.t4, tr.t5 = min(tr.t2, t), min(tr.t4, t), t
        tr.abandoned = True
        self.pid.set_auto(t, y, tr.r, self.mv)
        self._emit("abandoned", pv=pv, reason="the PV ran ahead of the plan's "
                   f"prediction by more than {GUARD_FRACTION:.0%} of the change: "
                   "model far off; the PID finishes")
        return self.pid.update(t, y)

    def _off_plan(self, t: float, tr: Transient) -> bool:
        """The model-mismatch guard (:data:`GUARD_FRACTION`): on the first plan of a
        change from rest, whether the PV is ahead of the plan's predicted PV
        (the model's response to the planned MV from the rest point)."""
        if (self.est is None or tr.replans or tr.corrections or tr.start != REST
                or tr.adapted):
            return False
        m = tr.model
        tau = t - tr.t_start - m.dead_time
        if tr.lin is not None:
            if tr.predicted is None:
                tr.predicted = self._prediction(tr)
            grid, y = tr.predicted
            predicted = float(np.interp(t - tr.t_start, grid, y))
        elif tau <= 0:
            predicted = tr.c_ref
        else:
            y = response_from_state(m, ModelState.at_rest(tr.m_ref), [tau],
                                    [0.0, tr.t2 - tr.t_start, tr.t4 - tr.t_start],
                                    [tr.first_bound, tr.second_bound, tr.mf])[0]
            predicted = tr.c_ref + m.Kp * (y - tr.m_ref)
        # The raw PV, not the filtered one: with a model this far off the filter's PV
        # lags the plant's (the noise is allowed for below).
        ahead = (self.pv - predicted) * math.copysign(1.0, tr.r - tr.r0)
        return ahead > max(GUARD_FRACTION * abs(tr.r - tr.r0),
                           CORRECTION_SIGMAS * (self.noise_sd() or 0.0))

    @staticmethod
    def _prediction(tr: Transient) -> tuple[np.ndarray, np.ndarray]:
        """An N-segment plan's predicted PV (the planning model's exact response from
        the rest point) on :data:`GUARD_POINTS` instants to t5: made once, interpolated
        at every sample by the guard (one exact response per sample costs far more)."""
        x0, hist = rest_start(tr.lin, tr.m_ref)
        rel = [(ts - tr.t_start, u) for ts, u in tr.segments]
        grid = np.linspace(0.0, max(tr.t5 - tr.t_start, 1e-9), GUARD_POINTS)
        return grid, output_at(tr.lin, x0, hist, rel, grid)

    def _measured_miss(self, tr: Transient, pv: float) -> float:
        """``PV - r`` (PV units) over the last ``preroll`` samples and this one: the
        recheck corrects only a miss the measurement shows, on the side it shows it,
        not one the estimate alone predicts (with a model 15 % off in T it predicts
        misses of a fifth of the change where the PID is within 0.2 % of r)."""
        recent = [x[2] for x in list(self._recent)[-self.preroll:]] + [pv]
        return float(np.mean(recent)) - tr.r

    def _predicted_miss(self, est: DisturbanceEstimator, tr: Transient, mv: float) -> float:
        """The estimator's largest predicted ``PV - r`` (PV units, signed) with ``mv``
        (MV units) held from now, over the next :data:`FINISH_HORIZON` major time
        constants: the motion still in the estimated state and the rest point's offset
        both count."""
        T = tr.model.T
        n = 24
        worst = est.rest_pv(mv) - tr.r
        for i in range(n + 1):
            e = est.predicted_pv(FINISH_HORIZON * T * i / n, mv) - tr.r
            if abs(e) > abs(worst):
                worst = e
        return worst

    def _correct(self, t: float, tr: Transient, band: float | None = None,
                 side: float | None = None) -> bool:
        """The fast finish (module docstring): at t5, when the estimator predicts that
        holding ``mf`` takes the PV out of ``band`` (default :data:`FINISH_BAND`) of the
        settling band
        (:meth:`_predicted_miss`, and by more than :data:`CORRECTION_SIGMAS` of the
        rest PV's SD; and, when ``side`` is given, a measured ``PV - r``, on that side),
        plan a corrective minimum-time move from the estimated state and follow it
        (BANG1 again); True when one was planned."""
        est = self.est
        if est is None or tr.corrections >= MAX_CORRECTIONS or tr.lin is not None:
            return False
        # At t5 the MV to be held is mf; after the hand-off, the one the PID holds now.
        miss = self._predicted_miss(est, tr, tr.mf if self.mode == HOLD else self.mv)
        band = FINISH_BAND if band is None else band
        tol = max(band * self.settle_band * abs(tr.r - tr.r0),
                  CORRECTION_SIGMAS * self._rest_pv_sd(est))
        if not abs(miss) > tol or (side is not None and miss * side <= 0):
            return False
        p = plan_with_disturbance(est, tr.r, self.mv_max, self.mv_min)
        if not p.ok:
            return False
        tr.corrections += 1
        tr.follow(t, p)
        self.mode = BANG1
        self.counters["corrections"] += 1
        self._emit("corrected", miss=miss, plan=tr.current_plan())
        self._take_switches(t, tr, 1e-9 * max(1.0, abs(t)))   # a zero-length segment
        return True

    def _bang_mv(self, tr: Transient, t: float, eps: float) -> float:
        """The MV (MV units) over the period from ``t`` in BANG1 or BANG2: the segment's
        bound, or with ``"average"`` timing the planned MV's mean over a period that
        contains the switch."""
        if tr.segments is not None:
            ts = tr.next_switch(t, eps)
            u = mv_at(tr.segments, t, eps)
        else:
            u, ts = ((tr.first_bound, tr.t2) if self.mode == BANG1
                     else (tr.second_bound, tr.t4))
        if self.switch_timing == SwitchTiming.AVERAGE:
            h = self._period(t)
            if t + h > ts + eps:              # this period contains the switch
                u = tr.mean_mv(t, h)
        return u

    def _step_test(self, t: float, pv: float) -> float:
        st = self._step
        if st["t0"] is None:
            st["t0"] = t
        mv = min(max(st["m0"] + st["dm"], self.mv_min), self.mv_max)
        rec_t, rec_m, rec_c = st["rec"]
        rec_t.append(t), rec_m.append(mv), rec_c.append(pv)
        elapsed = t - st["t0"]
        total = abs(pv - st["c0"])
        i = int(np.searchsorted(rec_t, t - elapsed / 3.0))
        settled = (elapsed >= st["min"] and len(rec_t) - i >= 3 and total > 0
                   and abs(pv - rec_c[i]) < 0.01 * total)
        if settled or elapsed >= st["max"]:
            self.mode = MANUAL
            self._emit("step_test_done", dm=mv - st["m0"], m0=st["m0"], c0=st["c0"],
                       settled=bool(settled),
                       record=(np.array(rec_t), np.array(rec_m), np.array(rec_c)))
        return mv

    def _record(self, t: float, pv: float) -> None:
        tr = self.transient
        if tr is None:
            return
        tr.t.append(t), tr.mv.append(self.mv), tr.pv.append(pv)
        if self.mode != REGULATING and not (self.mode == HOLD and not self.handoff):
            return
        T = tr.model.T
        settle = T if self._settle_time is None else self._settle_time
        limit = 5 * T + tr.model.dead_time if self._max_after is None else self._max_after
        inside = abs(pv - tr.r) <= self.settle_band * abs(tr.r - tr.r0)
        if not inside:
            tr.t_settled = None
        elif tr.t_settled is None:
            tr.t_settled = t
        if (tr.t_settled is not None and t - tr.t_settled >= settle) or t - tr.t5 >= limit:
            self._finish(tr)

    def _finish(self, tr: Transient) -> None:
        self.transient = None
        self._emit("transient_done", transient=tr)

    def _emit(self, kind: str, **data) -> None:
        self._events.append({"kind": kind, "t": self.t, **data})

    def pop_events(self) -> list[dict]:
        """Events since the last call (``transient_started``, ``switched``, ``handoff``,
        ``replanned``, ``setpoint_refused``, ``transient_done``), oldest first."""
        ev, self._events = self._events, []
        return ev

    def status(self) -> dict:
        """Plain-data status for displays: mode, set point, MV, plan and time left, model,
        PID terms, counters."""
        tr = self.transient
        # Plain data for displays and the wire: the modes as their str values.
        out = {"mode": str(self.mode), "t": self.t, "pv": self.pv, "sp": self.setpoint,
               "mv": self.mv, "pid_mode": str(self.pid.mode), "pid": self.pid.terms._asdict(),
               "models": {d: m.to_dict() for d, m in self.models.items()},
               "counters": dict(self.counters), "plan": None,
               "estimate": self._estimate_snapshot(), "fallback": self._fallback_now}
        if any(self.plan_models.values()):
            out["plan_models"] = {d: None if m is None else classes.to_dict(m)
                                  for d, m in self.plan_models.items()}
        if tr is not None:
            out["plan"] = tr.plan_dict()
            out["switches"] = {"t_start": tr.t_start, "t2": tr.t2, "t4": tr.t4, "t5": tr.t5}
            if self.mode in ON_PLAN and self.t is not None:
                nxt = {BANG1: tr.t2, BANG2: tr.next_switch(self.t), HOLD: tr.t5}[self.mode]
                out["time_left"] = max(0.0, nxt - self.t)
        return out
