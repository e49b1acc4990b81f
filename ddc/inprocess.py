"""One set-point change on a simulated plant, in process (no services, no Zenoh).

Shared by ``ddc sim``, ``ddc demo``, the benchmarks and the tests.  Time runs from a
short pre-roll at rest; the set point changes at ``t = 0`` and every figure is measured
from there.  The loop is the same sampled loop the services run: the controller sees the
PV sampled at ``t_k`` and its MV is held by the plant until ``t_k + dt``.

Unmeasured loads come with the plant: a :class:`~plant_sim.noise.Disturbed` plant's load
schedule (:mod:`plant_sim.loads`) is told when each transient starts -- the change of
:func:`run_change` is transient 0 at t = 0, the changes of :func:`run_campaign` are
transients 1, 2, ... from the moment each set point is requested -- and every run
records the noise-free PV the controller's samples were taken from (``pv_true``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from controller import classes
from controller.identify import step_estimate
from controller.metrics import summary
from controller.models import SOPDT
from controller.modes import DEFAULT_SWITCH_TIMING, TimeOptimalController
from controller.refit import refit
from controller.tuning import DEFAULT_TAU_C, pid_from_model
from plant_sim.base import Plant

__all__ = ["Run", "rest_mv", "run_change", "step_test", "identify_by_step_test",
           "run_campaign", "CampaignRow"]

PREROLL = 20   # samples at rest before the change (the record must start at rest)


@dataclass
class Run:
    """A simulated transient: samples from the pre-roll to the end, and its figures.

    ``pv`` is what the controller saw (measurement noise included); ``pv_true`` the
    plant's noise-free PV at the same instants (equal to ``pv`` without noise), PV units.
    """

    t: np.ndarray
    mv: np.ndarray
    pv: np.ndarray
    sp: np.ndarray
    r0: float
    r: float
    t2: float | None = None
    t4: float | None = None
    t5: float | None = None
    model: SOPDT | None = None
    events: list = field(default_factory=list)
    transients: list = field(default_factory=list)
    pv_true: np.ndarray | None = None

    def metrics(self) -> dict:
        out = summary(self.t, self.pv, self.r0, self.r)
        out.update(t2=self.t2, t4=self.t4, t5=self.t5)
        return out


def rest_mv(plant: Plant, pv: float) -> float:
    """The MV holding ``plant`` at rest at ``pv``; ValueError when none is inside the
    limits."""
    m = plant.steady_mv(pv)
    if m is None:
        raise ValueError(f"no MV within [{plant.mv_min:g}, {plant.mv_max:g}] "
                         f"{plant.mv_units} holds {plant.name} at rest at {pv:g} {plant.pv_units}")
    return m


class _Samples(NamedTuple):
    """The arrays of a sampled run: time (s, 0 at the change), MV, the PV sampled (noise
    included), set point, and the noise-free PV at the same instants."""

    t: np.ndarray
    mv: np.ndarray
    pv: np.ndarray
    sp: np.ndarray
    pv_true: np.ndarray


def _loop(plant: Plant, decide, dt: float, duration: float, r0: float, r: float,
          preroll: int = PREROLL, switches=()) -> _Samples:
    """Run ``decide(t, pv) -> mv`` from ``preroll`` samples at rest to ``duration`` s
    after the change (t = 0).  ``switches`` (``[(t, mv), ...]``, same time base) change
    the MV inside a sample period at those exact times (the plant's step is split
    there); ``decide`` gives the MV from each sample on."""
    n = preroll + int(round(duration / dt)) + 1
    t = (np.arange(n) - preroll) * dt
    mv, pv, true = np.empty(n), np.empty(n), np.empty(n)
    y = plant.pv
    for i in range(n):
        pv[i] = y
        true[i] = plant.pv
        mv[i] = u = decide(t[i], y)
        start, end = t[i], t[i] + dt
        for ts, un in switches:
            if start < ts < end:
                plant.step(ts - start, u)
                start, u = ts, un
        y = plant.step(end - start, u)
    sp = np.where(t >= 0.0, r, r0)
    return _Samples(t, mv, pv, sp, true)


def _preroll(plant: Plant, dt: float, n: int = 0) -> int:
    """Samples at rest before transient ``n``: :data:`PREROLL`, or more when a load
    step of ``n`` comes earlier than that, so that the plant still rests a sample before
    it (the change waits for it)."""
    schedule = getattr(plant, "schedule", None)
    lead = schedule.lead(n) if schedule is not None else 0.0
    return max(PREROLL, math.ceil(lead / dt - 1e-9) + 1)


def run_change(plant: Plant, r0: float, r: float, dt: float, duration: float, *,
               policy: str, t2: float | None = None, t4: float | None = None,
               model: SOPDT | None = None, handoff: bool = True,
               dead_time: float | None = None,
               tau_c: float | str | None = DEFAULT_TAU_C,
               switch_timing: str = DEFAULT_SWITCH_TIMING,
               exact_switches: bool = False) -> Run:
    """Simulate the change ``r0 -> r`` under one policy.

    Parameters
    ----------
    plant : Plant
        Reset here to rest at ``r0``.
    dt, duration : float
        Sample period and run length after the change, s.
    policy : {"programmed", "step", "pid", "auto"}
        ``programmed``: MV at the first bound until ``t2``, the other until ``t4``, then
        the plant's exact steady-state MV for ``r``; ``step``: that MV at once;
        ``pid``: the SIMC-tuned PID alone (needs ``model``); ``auto``: the full
        controller logic with ``model``.
    handoff : bool
        ``programmed``/``auto``: hand over to the PID at t5 (needs ``model`` for the
        tuning with ``programmed``); False holds the final MV open loop.
    dead_time : float, optional
        ``programmed``: dead time for t5 (default the model's, else the plant's own when
        it has one, else 0).
    tau_c : float or {"robust", "tight"}
        The PID's closed-loop time constant or rule (:mod:`controller.tuning`).
    switch_timing : {"average", "sample"}
        ``auto``: the MV over a sample period containing a switch
        (:class:`~controller.modes.TimeOptimalController`).
    exact_switches : bool
        ``programmed``: switch at t2 and t4 exactly (the plant's step is split there),
        as ``ddc sim --t2/--t4`` does; False (default) at the first sample at or after
        each, as a DDC loop switching by hand.

    Notes
    -----
    With a load schedule (a :class:`~plant_sim.noise.Disturbed` plant) the change is
    transient 0 at t = 0.  The pre-roll (:data:`PREROLL` samples) is lengthened when a
    step comes before the change by more than that, so the plant rests at ``r0`` for at
    least one sample before the step.
    """
    m0 = rest_mv(plant, r0)
    plant.reset(m0)
    preroll = _preroll(plant, dt)
    if getattr(plant, "schedule", None) is not None:
        plant.change_at(0, plant.t + preroll * dt)
    change = _Change(plant, r0, r, dt, duration, m0, preroll)
    if policy in ("programmed", "step"):
        return _run_sequence(change, policy, t2, t4, model, handoff, dead_time, tau_c,
                             exact_switches)
    if model is None:
        raise ValueError(f"policy {policy!r} needs a model")
    if policy == "pid":
        return _run_pid(change, model, tau_c)
    if policy != "auto":
        raise ValueError(f"unknown policy {policy!r}")
    return _run_auto(change, model, handoff, tau_c, switch_timing)


@dataclass(frozen=True)
class _Change:
    """What every policy of :func:`run_change` shares: the plant (reset to rest at
    ``r0`` with the MV at ``m0``), the change ``r0 -> r`` and the sampling."""

    plant: Plant
    r0: float
    r: float
    dt: float
    duration: float
    m0: float
    preroll: int = PREROLL

    def loop(self, decide, switches=()) -> _Samples:
        """The sampled loop under ``decide(t, pv) -> mv`` (and exact ``switches``)."""
        return _loop(self.plant, decide, self.dt, self.duration, self.r0, self.r,
                     self.preroll, switches)

    def pid(self, model: SOPDT, tau_c):
        """The SIMC-tuned PID for ``model``, bumpless from rest at ``r0``."""
        p = self.plant
        return pid_from_model(model, p.mv_min, p.mv_max, tau_c, dt=self.dt, u0=self.m0,
                              setpoint=self.r0)


def _run_sequence(ch: _Change, policy: str, t2, t4, model, handoff, dead_time,
                  tau_c, exact: bool = False) -> Run:
    """``programmed`` and ``step``: one bound until t2, the other until t4, then the
    exact final MV (held, or handed to the PID at t5 = t4 + dead time)."""
    K, k = ch.plant.mv_max, ch.plant.mv_min
    mf = rest_mv(ch.plant, ch.r)
    programmed = policy == "programmed"
    if not programmed:
        t2 = t4 = 0.0
    u1, u2 = (K, k) if mf > ch.m0 else (k, K)
    d = (dead_time if dead_time is not None else model.dead_time if model
         else getattr(ch.plant, "dead_time", 0.0))
    t5 = t4 + d if programmed else None
    pid = None
    if handoff and programmed:
        if model is None:
            raise ValueError("--handoff pid needs a model for the PID tuning")
        pid = ch.pid(model, tau_c)
    decide = _sequence_decide(ch, (u1, u2, mf), (t2, t4, t5), pid)
    s = ch.loop(decide, [(t2, u2), (t4, mf)] if exact and programmed else ())
    return Run(s.t, s.mv, s.pv, s.sp, ch.r0, ch.r, t2 if programmed else None,
               t4 if programmed else None, t5, model, pv_true=s.pv_true)


def _sequence_decide(ch: _Change, mvs, times, pid):
    """``decide(t, pv)`` for :func:`_run_sequence`: rest, ``u1`` until t2, ``u2`` until
    t4, ``mf``; from t5 the PID (``pid`` None: ``mf`` held), which tracks the MV
    before."""
    u1, u2, mf = mvs
    t2, t4, t5 = times
    m0, r = ch.m0, ch.r

    def decide(t, y):
        if t < 0:
            u = m0
        elif t < t2:
            u = u1
        elif t < t4:
            u = u2
        elif pid is None or t < t5:
            u = mf
        elif pid.mode == "MANUAL":
            return pid.set_auto(t, y, r, mf)
        else:
            return pid.update(t, y)
        if pid is not None:
            pid.track(t, y, u)
        return u

    return decide


def _run_pid(ch: _Change, model: SOPDT, tau_c) -> Run:
    """``pid``: the SIMC-tuned PID alone, in AUTO from the first sample, its set point
    moved to ``r`` at t = 0."""
    pid = ch.pid(model, tau_c)
    r0, r, m0 = ch.r0, ch.r, ch.m0
    started = []

    def decide(t, y):
        if not started:
            started.append(True)
            return pid.set_auto(t, y, r0, m0)
        if t >= 0:
            pid.setpoint = r
        return pid.update(t, y)

    s = ch.loop(decide)
    return Run(s.t, s.mv, s.pv, s.sp, ch.r0, ch.r, model=model, pv_true=s.pv_true)


def _run_auto(ch: _Change, model: SOPDT, handoff: bool, tau_c, switch_timing) -> Run:
    """``auto``: the full controller logic, the set point requested at t = 0; a
    transient still open at the end is closed so that its record is in the run."""
    ctl = TimeOptimalController(model, ch.plant.mv_min, ch.plant.mv_max, dt=ch.dt,
                                mv0=ch.m0, setpoint=ch.r0, handoff=handoff,
                                preroll=PREROLL, tau_c=tau_c, switch_timing=switch_timing)
    r, dt = ch.r, ch.dt
    events = []

    def decide(t, y):
        if abs(t) < 0.5 * dt:
            ctl.request_setpoint(r)
        u = ctl.on_sample(t, y)
        events.extend(ctl.pop_events())
        return u

    s = ch.loop(decide)
    events.extend(ctl.pop_events())
    if ctl.transient is not None:                 # still open at the end: close it
        ctl._finish(ctl.transient)
        events.extend(ctl.pop_events())
    started = next((e for e in events if e["kind"] == "transient_started"), None)
    plan = started["plan"] if started else {}
    return Run(s.t, s.mv, s.pv, s.sp, ch.r0, ch.r, plan.get("t2"), plan.get("t4"),
               plan.get("t5"), model, events,
               [e["transient"] for e in events if e["kind"] == "transient_done"],
               pv_true=s.pv_true)


def step_test(plant: Plant, m0: float, dm: float, dt: float, duration: float):
    """Open-loop step test from rest at ``m0``: MV ``m0 + dm`` from t = 0.  Returns the
    record ``(t, m, c)`` including the pre-roll at rest."""
    plant.reset(m0)
    m1 = min(max(m0 + dm, plant.mv_min), plant.mv_max)
    s = _loop(plant, lambda t, y: m0 if t < 0 else m1, dt, duration, 0.0, 0.0)
    return s.t, s.mv, s.pv


#: Default step-test size as a fraction of the MV span: the paper's +-1 cc/s on the
#: reactor's 0-20 cc/s.  Small enough that a nonlinear plant is probed near its operating
#: point (a 2 cc/s step is 40 % of the reactor's operating coolant flow, and the cooling
#: one gives half the small-signal dead time and twice the minor lag), still a clear
#: response on the linear plants (a PV change of 0.05, a hundred times the noise of the
#: noisy campaign tests).
STEP_SIZE = 0.05


def identify_by_step_test(plant: Plant, r0: float, r: float, dt: float,
                          duration: float, size: float = STEP_SIZE,
                          direction: int | None = None, *,
                          rel_rms_limit: float | None = None) -> tuple[SOPDT, dict]:
    """Initial model from a step test: from rest at ``r0``, an MV step of ``size`` times
    the MV span; two-point estimate refined by the refit.

    Parameters
    ----------
    size : float
        Step as a fraction of the MV span (default :data:`STEP_SIZE`, 5 %).
    direction : {+1, -1}, optional
        Sign of the MV step.  Default: towards the MV that holds ``r``, so that the PV
        moves the way the coming change will (on a nonlinear plant the dynamics differ
        by direction, and the first transient is planned with this model).  A step that
        would leave the MV limits is reversed.
    rel_rms_limit : float, optional
        Passed to :func:`controller.refit.refit` for the refinement.

    Returns the model and a dict describing the test (``dm``, the fit result as a dict
    and as ``fit_result``, the ``record`` ``(t, m, c)`` and its rest MV ``m0``: what
    :func:`run_campaign` holds out, as the controller service does)."""
    if not 0.0 < size <= 1.0:
        raise ValueError(f"size must be in (0, 1] (got {size!r})")
    m0 = rest_mv(plant, r0)
    if direction is None:
        m_r = plant.steady_mv(r)
        sign = 1.0 if (m_r is None or m_r >= m0) else -1.0
    elif direction in (1, -1):
        sign = float(direction)
    else:
        raise ValueError(f"direction must be +1, -1 or None (got {direction!r})")
    dm = sign * size * (plant.mv_max - plant.mv_min)
    if not plant.mv_min <= m0 + dm <= plant.mv_max:
        dm = -dm
    t, m, c = step_test(plant, m0, dm, dt, duration)
    first = step_estimate(t, m, c)
    fit = refit(t, m, c, model0=first, rel_rms_limit=rel_rms_limit)
    model = fit.model if fit.accepted else first
    return model, {"dm": dm, "step_estimate": first.to_dict(), "fit": fit.to_dict(),
                   "record": (t, m, c), "m0": m0, "fit_result": fit}


@dataclass
class CampaignRow:
    """One transient of an adaptive campaign and what it taught the model."""

    r0: float
    r: float
    model_used: SOPDT
    plan: dict
    figures: dict
    fit: dict | None
    adopted: bool
    record: tuple
    #: The noise-free PV at the record's instants (``record[0]``), PV units; None when
    #: not known.
    pv_true: np.ndarray | None = None
    #: How the controller planned it: ``"rest"``, or ``"moving"`` (from the estimated
    #: state of a process not at rest; controller.modes).
    start: str = "rest"
    #: The planning model beyond the SOPDT it was planned on (controller.classes dict),
    #: None for the closed form; and what the plan learner decided after it
    #: (controller.planlearn.PlanDecision.to_dict), None without one.
    plan_model: dict | None = None
    plan_fit: dict | None = None


def run_campaign(plant: Plant, setpoints, model0, dt: float, *, rest: int = 30,
                 per_direction: bool = False, max_samples: int = 2_000_000,
                 on_row=None, rel_rms_limit: float | None = None,
                 tau_c: float | str | None = DEFAULT_TAU_C,
                 retune: bool = True,
                 switch_timing: str = DEFAULT_SWITCH_TIMING,
                 step_test: dict | None = None,
                 plan_classes: bool = False) -> list[CampaignRow]:
    """A series of set-point changes on one continuously running plant, refitting the
    model after every transient (the product's adaptive loop, in process).

    The plant starts at rest at its current PV with the MV at ``steady_mv``; each set
    point is requested ``rest`` samples after the previous transient's record closed.
    After each transient the record is refitted, starting from the model that was used;
    the fit is adopted when its verdict is ``accepted`` (for the change's direction only
    when ``per_direction``) and, with ``retune``, the PID is re-tuned from the models
    (:meth:`~controller.modes.TimeOptimalController.retune_pid`, as the controller service
    does).  ``on_row(row)`` is called as each transient finishes.

    ``model0`` is one SOPDT or ``{"up": ..., "down": ...}``; ``rel_rms_limit`` goes to
    every refit (:func:`controller.refit.refit`; a nonlinear plant needs more than the
    default, :data:`controller.refit.NONLINEAR_REL_RMS_LIMIT`); ``tau_c`` is the PID's
    tuning rule (:mod:`controller.tuning`); ``switch_timing`` the MV over a sample period
    that contains a switch (:class:`~controller.modes.TimeOptimalController`).

    ``step_test``: :func:`identify_by_step_test`'s description of the step test that
    gave ``model0``; its record is held out for the first refits, as the controller
    service holds out its step test's (:class:`controller.evidence.Learner`).

    ``plan_classes``: learn a planning model beyond the SOPDT
    (:class:`controller.planlearn.PlanLearner`: its class chosen on the step test's record,
    re-chosen after every transient by held-out prediction) and plan changes on it with
    the numerical planner (N segments); the SOPDT still tunes the PID and runs the
    estimator.  Each row's ``plan_model`` and ``plan_fit`` say what was used and learnt.

    With a load schedule (a :class:`~plant_sim.noise.Disturbed` plant) the change to
    ``setpoints[N - 1]`` is transient N, starting at the sample its set point is
    requested; the schedule is told that time as soon as it is known: at the start for
    transient 1 (whose rest is lengthened when a step comes before it by more than the
    rest), when the previous record closes for the others (``rest`` samples before the
    request, so a step may come up to that long before; one earlier still is applied at
    once).  Each row's ``pv_true`` is the noise-free PV of its record.
    """
    m0 = rest_mv(plant, plant.pv)
    plant.reset(m0)
    ctl = _controller(model0, plant, dt, m0, tau_c, switch_timing, per_direction,
                      rel_rms_limit, step_test)
    ctl.plan_learners = None
    if plan_classes:
        from controller.planlearn import PlanLearner
        # One learner per direction with per-direction models (a nonlinear plant's two
        # directions are two processes), else one for both.
        one = PlanLearner()
        ctl.plan_learners = ({"up": PlanLearner(), "down": PlanLearner()} if per_direction
                             else {"up": one, "down": one})
        if step_test is not None:
            t_, m_, c_ = step_test["record"]
            for d, lr in _distinct(ctl.plan_learners):
                pd = lr.identified((t_, m_, c_, step_test["m0"]))
                _use_plan_model(ctl, pd.model, retune, d if per_direction else None,
                                pd.evidence)
    rows: list[CampaignRow] = []
    todo = list(setpoints)
    return _campaign(ctl, plant, todo, dt, rest, per_direction, max_samples, on_row,
                     rel_rms_limit, retune, rows)


def _controller(model0, plant, dt, m0, tau_c, switch_timing, per_direction,
                rel_rms_limit, step_test) -> TimeOptimalController:
    """The campaign's controller at rest under ``m0``, with its learner
    (:class:`controller.evidence.Learner`, ``ctl.learner``) holding out the step test's
    record when ``step_test`` (:func:`identify_by_step_test`'s description) is given."""
    from controller.evidence import Learner, Record
    ctl = TimeOptimalController(model0, plant.mv_min, plant.mv_max, dt=dt, mv0=m0,
                                setpoint=plant.pv, preroll=PREROLL, tau_c=tau_c,
                                switch_timing=switch_timing)
    ctl.learner = Learner(per_direction, rel_rms_limit)
    if step_test is not None and step_test.get("fit_result") is not None:
        ctl.learner.hold_out(Record.of(step_test["record"], step_test["m0"],
                                       step_test["fit_result"]))
        ctl.hold_evidence(*step_test["record"], step_test["m0"])
    return ctl


def _distinct(learners: dict):
    """``(direction, learner)`` once per distinct learner."""
    seen = []
    for d, lr in learners.items():
        if all(lr is not x for x in seen):
            seen.append(lr)
            yield d, lr


def _use_plan_model(ctl: TimeOptimalController, model, retune: bool,
                    direction: str | None = None, evidence: float | None = None) -> None:
    """Plan on ``model`` (None: the closed form) for ``direction`` (None: both), its
    held-out ``evidence`` (:attr:`controller.planlearn.PlanDecision.evidence`) with it,
    and, with ``retune``, re-tune the PID (:meth:`~controller.modes.TimeOptimalController.
    pid_model`: from the planning model's half-rule SOPDT when it has one)."""
    ctl.set_plan_model(model, direction, evidence)
    if retune:
        ctl.retune_pid()


def _plan_learning(ctl: TimeOptimalController, tr, rec, per_direction: bool,
                   retune: bool) -> dict | None:
    """The plan learner's step on a finished transient (adopting its decision), as a
    plain dict; a failure of the fit is said in the dict, never raised (the service does
    the same)."""
    learners = getattr(ctl, "plan_learners", None)
    if learners is None:
        return None
    usable = tr.start == "rest"
    try:
        pd = learners[tr.direction].learn((*rec, tr.m_ref), ctl.model_for(tr.r0, tr.r),
                                          usable=usable)
        _use_plan_model(ctl, pd.model, retune, tr.direction if per_direction else None,
                        pd.evidence)
    except (ValueError, TypeError, ArithmeticError, np.linalg.LinAlgError) as e:
        return {"plan_model": None, "changed": False,
                "reason": f"plan learning failed: {type(e).__name__}: {e}"}
    return pd.to_dict()


def _campaign(ctl, plant, todo, dt, rest, per_direction, max_samples, on_row,
              rel_rms_limit, retune, rows) -> list[CampaignRow]:
    """:func:`run_campaign`'s loop: request, sample, learn, until ``todo`` is done."""
    # Wait at least a major time constant at rest between changes, as a supervisor
    # would: a record that starts mid-settling biases the refit.
    rest = max(rest, int(round(max(m.T for m in ctl.models.values()) / dt)))
    loads = _Loads(plant)
    # The first request comes at the sample where the count runs out: (wait - 1) dt.
    wait = max(rest, _preroll(plant, dt, 1) + 1) if todo else rest
    if todo:
        loads.tell(1, (wait - 1) * dt)
    t, y = 0.0, plant.pv
    for _ in range(max_samples):
        if not todo and ctl.transient is None and wait <= 0:
            break
        loads.sample(t, plant.pv)
        wait = _request_next(ctl, todo, wait)
        mv = ctl.on_sample(t, y)
        for tr in _finished_transients(ctl):
            row = _learn(ctl, tr, per_direction, rel_rms_limit, retune)
            row.pv_true = loads.true_pv(row.record[0])
            rows.append(row)
            if on_row:
                on_row(row)
            wait = rest
            if todo:                      # requested when the rest has run out
                loads.tell(len(rows) + 1, t + rest * dt)
        y = plant.step(dt, mv)
        t += dt
    else:
        raise RuntimeError("campaign did not finish within max_samples")
    return rows


class _Loads:
    """What :func:`run_campaign` does for the loads: tells the plant's schedule (when it
    has one) each transient's start, and keeps the noise-free PV of recent samples."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.scheduled = getattr(plant, "schedule", None) is not None
        self._t: list[float] = []
        self._pv: list[float] = []

    def tell(self, n: int, t: float) -> None:
        """Transient ``n`` will start at ``t`` s (plant time)."""
        if self.scheduled:
            self.plant.change_at(n, t)

    def sample(self, t: float, pv_true: float) -> None:
        """The sample at ``t`` s had the noise-free PV ``pv_true``."""
        self._t.append(t)
        self._pv.append(pv_true)

    def true_pv(self, times) -> np.ndarray:
        """The noise-free PV at ``times`` (samples kept, in order), after which only the
        last :data:`PREROLL` samples are kept: the next record starts no earlier."""
        ts = np.asarray(self._t)
        i = np.clip(np.searchsorted(ts, np.asarray(times, dtype=float)), 0, ts.size - 1)
        out = np.asarray(self._pv)[i]
        del self._t[:-PREROLL], self._pv[:-PREROLL]
        return out


def _request_next(ctl: TimeOptimalController, todo: list, wait: int) -> int:
    """Count down the rest between changes while no transient is open (in REGULATING),
    and request the next set point of ``todo`` when it has run out; the new count."""
    if ctl.transient is None and ctl.mode == "REGULATING":
        wait -= 1
        if wait <= 0 and todo:
            ctl.request_setpoint(todo.pop(0))
    return wait


def _finished_transients(ctl: TimeOptimalController):
    """The transients the controller closed on this sample, in order; ValueError for a
    refused set point."""
    for ev in ctl.pop_events():
        if ev["kind"] == "setpoint_refused":
            raise ValueError(f"set point {ev['r']:g} refused: {ev['reason']}")
        if ev["kind"] == "transient_done":
            yield ev["transient"]


def _learn(ctl: TimeOptimalController, tr, per_direction: bool,
           rel_rms_limit: float | None, retune: bool) -> CampaignRow:
    """Refit one finished transient's record from the model it used, decide on the fit
    as the controller service does (:class:`controller.evidence.Learner`: the adoption
    checks, the held-out record, the bounded step), adopt the model decided on (and
    re-tune the PID), and describe it as a :class:`CampaignRow`.

    The campaign's evidence lives on ``ctl`` (``ctl.learner``, made by
    :func:`_controller`).  The row's ``fit`` is the fit's :meth:`~controller.refit.FitResult.
    to_dict` plus ``adoption`` (the decision's reason) and ``adopted_model`` (the model
    adopted, which a bounded step makes differ from the fit's; None when refused)."""
    rec = tr.record()
    # The rest MV is the pre-roll mean the plan used, not the first (noisy) row.
    fit = refit(*rec, model0=tr.model, m0=tr.m_ref, rel_rms_limit=rel_rms_limit)
    learner = ctl.learner                  # made with the controller (_controller)
    d = learner.decide(fit, rec, tr.model, r0=tr.r0, r=tr.r, m0=tr.m_ref, K=ctl.mv_max,
                       k=ctl.mv_min, direction=tr.direction)
    learner.learn(d, d.adopt)
    if d.adopt:
        ctl.set_model(d.model, tr.direction if per_direction else None)
        if retune:
            ctl.retune_pid()
    row_fit = {**fit.to_dict(), "adoption": d.reason,
               "adopted_model": d.model.to_dict() if d.adopt else None}
    plan_fit = _plan_learning(ctl, tr, rec, per_direction, retune)
    return CampaignRow(tr.r0, tr.r, tr.model, tr.plan_dict(),
                       summary(rec[0], rec[2], tr.r0, tr.r, t_change=tr.t_start),
                       row_fit, d.adopt, rec, start=tr.start,
                       plan_model=(None if tr.plan_model is None
                                   else classes.to_dict(tr.plan_model)),
                       plan_fit=plan_fit)
