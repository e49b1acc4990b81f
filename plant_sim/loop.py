"""One plant's service logic, without Zenoh: samples out, commands in, clock, status.

:class:`PlantLoop` decides everything :class:`~plant_sim.service.PlantService` does and
returns what to publish as plain values (a PV sample as the arguments of
:func:`schemas.codec.pv_sample_encoder`'s writer, statuses and descriptions as dicts), so
it can be driven and tested with a made-up clock.  Its parts own their state:
:class:`Samples` (the samples published), :class:`~plant_sim.mv_watchdog.MvWatchdog` (the
MV in force and the timeout policy), :class:`~plant_sim.commands.Commands` (the commands
received) and :class:`~plant_sim.timing.Deadlines` (realtime deadlines); the service
gives it the shared reporting parts (:class:`runtime.reporting.Rejections` and
:class:`~runtime.reporting.StatusPacer`).  Every time is passed in (monotonic wall s).

A plant with a load schedule (:class:`~plant_sim.noise.Disturbed` with ``--load``
steps) is told of each new set point the service sees (:meth:`PlantLoop.setpoint`):
the N-th starts transient N, at the plant time of the latest sample.
"""
from __future__ import annotations

import math

import numpy as np

from schemas.plain import plain

from .base import Plant
from .commands import Commands
from .config import PlantServiceConfig
from .mv_watchdog import Condition, MvWatchdog
from .timing import Deadlines

__all__ = ["Samples", "PlantLoop"]

# Fields of the plant's describe() that the description carries at top level.
_BASE_FIELDS = {"name", "pv_name", "pv_units", "mv_name", "mv_units", "mv_min", "mv_max",
                "t", "noise_sd"}


class Samples:
    """The PV samples a plant publishes: the latest one, which a re-send repeats exactly,
    and the counts.

    Each method returns the sample to publish as ``(seq, t, pv[, mv_applied, saturated
    [, resent]])``, the arguments of the codec's PV sample writer.
    """

    def __init__(self, plant: Plant, now: float) -> None:
        self.seq = 0
        self.t = float(plant.t)
        self.pv = float(plant.pv)
        self.applied: float | None = None        # MV held over the step ending at t
        self.saturated: bool | None = None
        self.published = 0           #: samples published, not counting re-sends
        self.resent = 0
        self.saturated_steps = 0
        self.sent = now              #: when the latest sample went out, monotonic s
        self._first_sent = False     # lockstep: sample 0 has gone out
        self._matching = False       # lockstep: a subscriber matched at the last offer

    def first(self, now: float) -> tuple:
        """Sample 0 (the plant at rest), sent at ``now``."""
        self.published += 1
        self.sent = now
        self._first_sent = True
        return (0, self.t, self.pv)

    def stepped(self, t: float, pv: float, applied: float, saturated: bool,
                now: float) -> tuple:
        """The sample after a step (``applied``: the clipped MV held), sent at ``now``."""
        self.seq += 1
        self.t, self.pv, self.applied, self.saturated = t, pv, applied, saturated
        if saturated:
            self.saturated_steps += 1
        self.published += 1
        self.sent = now
        return (self.seq, t, pv, applied, saturated)

    def again(self, now: float) -> tuple:
        """The latest sample as first sent, marked re-sent, at ``now``."""
        self.resent += 1
        self.sent = now
        return (self.seq, self.t, self.pv, self.applied, self.saturated, True)

    def offer(self, now: float, matching: bool, period: float) -> tuple | None:
        """Lockstep, waiting for an answer: the sample to (re-)send at ``now``, if any.

        Sample 0 goes out once a subscriber matches; the pending sample goes out again
        when a subscriber appears and every ``period`` s, so a late or restarted
        controller gets it.
        """
        out = None
        if not self._first_sent:
            if matching:
                out = self.first(now)
        elif (matching and not self._matching) or now - self.sent >= period:
            out = self.again(now)
        self._matching = matching
        return out


class PlantLoop:
    """The logic of serving ``plant`` as configured by ``cfg`` (module docstring).

    Parameters
    ----------
    plant : Plant
        At rest with the MV at ``mv0`` and ``t = 0`` (owned by the loop from now on).
    cfg : PlantServiceConfig
    mv0 : float
        The MV the plant rests at, MV units: in force until the first valid command.
    now : float
        Wall time the service starts, monotonic s.
    rejections : runtime.reporting.Rejections
        Counts the invalid commands (the status's ``rejected`` is its
        :meth:`~runtime.reporting.Rejections.by_category`).
    pacer : runtime.reporting.StatusPacer
        Says when a status is due; the loop marks the events worth one at once.
    noise_sd, seed : optional
        Reported in the description only.
    run : str, optional
        This run's identifier, in the description (``run``): new at every start.

    Attributes
    ----------
    done : bool
        Finished or stopped: no more commands are taken.
    finished : bool
        Ran to its duration, or failed: nothing more is due.
    """

    def __init__(self, plant: Plant, cfg: PlantServiceConfig, mv0: float, now: float, *,
                 rejections, pacer, noise_sd: float = 0.0,
                 seed: int | None = None, run: str | None = None) -> None:
        self.plant, self.cfg = plant, cfg
        self.noise_sd, self.seed, self.run = float(noise_sd), seed, run
        self.samples = Samples(plant, now)
        self.watchdog = MvWatchdog(mv0, float(plant.mv_min), float(plant.mv_max),
                                   cfg.mv_timeout, cfg.failsafe, cfg.lockstep,
                                   cfg.on_timeout)
        self.commands = Commands(rejections)
        self.deadlines = Deadlines(float(cfg.dt) / cfg.speed)
        self.pacer = pacer
        self.done = self.finished = False
        self.start_wall = now
        self.status_seq = 0
        self.setpoints_seen = 0
        self._last_setpoint: int | None = None
        schedule = getattr(plant, "schedule", None)
        #: Whether the plant's loads wait for set points (the service then listens).
        self.wants_setpoints = bool(schedule is not None and schedule.steps)
        # Read on every step (the lockstep round trip's own cost): computed once.
        self._lockstep, self._dt, self._t_end = cfg.lockstep, float(cfg.dt), cfg.t_end

    # -- clock ----------------------------------------------------------------------------

    def begin(self, now: float, phase: float = 0.0) -> tuple | None:
        """Start the clock at ``now``; realtime steps fall due at ``now + (phase + k)
        period`` and sample 0 goes out at once (returned)."""
        self.pacer.soon()
        self.start_wall = now
        self.deadlines.start(now, phase)
        return None if self.cfg.lockstep else self.samples.first(now)

    def step(self, mv: float, now: float) -> tuple:
        """Hold ``mv`` for one sample period; the sample to publish at ``now``.

        Raises ValueError when the plant's PV is not finite (it is never published).
        """
        plant = self.plant
        pv = plant.step(self._dt, mv)
        if not math.isfinite(pv):
            raise ValueError(f"the plant produced a non-finite PV ({pv!r})")
        applied = self.watchdog.held(mv)
        sample = self.samples.stepped(plant.t, pv, applied, plant.saturated, now)
        if plant.t >= self._t_end:
            self.done = self.finished = True
        return sample

    def tick(self, now: float) -> tuple:
        """The realtime step due now (``now`` >= :attr:`Deadlines.deadline`): the sample to
        publish."""
        self.deadlines.step_started(now)
        late = self.commands.taken < self.samples.seq     # no answer to the last sample
        return self.step(self.watchdog.command_at(self.plant.t, late), now)

    # -- commands -------------------------------------------------------------------------

    def take(self, msg: dict, now: float) -> tuple | None:
        """A valid ``mv_command`` arrived at ``now``; lockstep: the sample its step
        produced, when it answered the pending one.  Its ``fallback``, when it has one,
        is the MV of policy fallback from now on (a command not taken brings none)."""
        seq, mv = msg["seq"], msg["mv"]
        c, latest = self.commands, self.samples.seq
        if self.done:
            c.ignore()
        elif self._lockstep:
            if c.take_lockstep(seq, latest):
                if self.watchdog.valid(mv, now, msg.get("fallback"), msg.get("mode"),
                                       msg.get("fallback_plan")):
                    self.pacer.soon()
                return self.step(mv, now)
        elif c.take_realtime(seq, latest, now, self.samples.sent):
            # In force from the next tick.
            if self.watchdog.valid(mv, now, msg.get("fallback"), msg.get("mode"),
                                   msg.get("fallback_plan")):
                self.pacer.soon()
        return None

    def setpoint(self, seq: int) -> int | None:
        """A set point numbered ``seq`` was published on the loop: when it is a new one
        (numbered above the last seen; the supervisor numbers upwards), it starts the
        next transient of the plant's load schedule at the plant time of the latest
        sample (the controller starts it at its next sample, so within a period of that).
        Returns the transient's number, or None for one already seen."""
        if self._last_setpoint is not None and seq <= self._last_setpoint:
            return None
        self._last_setpoint = seq
        self.setpoints_seen += 1
        if self.wants_setpoints and not self.done:
            self.plant.change_at(self.setpoints_seen, self.plant.t)
        return self.setpoints_seen

    def reject(self, category: str, reason: str, now: float) -> None:
        """A payload that is not a valid ``mv_command`` arrived at ``now``."""
        self.commands.reject(category, reason, now)

    def watch(self, now: float) -> str | None:
        """Apply the MV timeout at ``now``; when it fired, the log line saying which MV
        the plant went to and why (lockstep: that it waits)."""
        if not self.watchdog.check(now):
            return None
        self.pacer.soon()
        return f"loop {self.cfg.loop}: {self.watchdog.describe_timeout()}"

    @property
    def awaiting_answer(self) -> bool:
        """Lockstep, not running and not finished: the pending sample is to be offered
        (:meth:`offer`)."""
        return (self._lockstep and self.watchdog.condition != Condition.RUNNING
                and not self.finished)

    def offer(self, now: float, matching: bool) -> tuple | None:
        """The sample to (re-)send at ``now`` while :attr:`awaiting_answer`, if any
        (``matching``: whether a subscriber matches the PV publisher)."""
        return self.samples.offer(now, matching, self.cfg.resend_period)

    def overdue(self, now: float) -> tuple | None:
        """Lockstep and running: the pending sample again when no answer came for
        ``resend_period`` s (the sample or its answer was lost on the way, as when the
        router it went through died), else None; the answer to the first is stale."""
        s = self.samples
        if (self._lockstep and not self.finished and not self.awaiting_answer
                and now - s.sent >= self.cfg.resend_period):
            return s.again(now)
        return None

    def stop(self, finished: bool = False) -> None:
        """Take no more commands and report ``stopped``; ``finished``: nothing more is due
        either (a failure), and say so at once."""
        self.done = True
        self.watchdog.stop()
        if finished:
            self.finished = True
            self.pacer.soon()

    # -- status and description -----------------------------------------------------------

    def counters(self) -> dict[str, int]:
        """The status's counters, totals since start."""
        s, c, w = self.samples, self.commands, self.watchdog
        return {"samples": s.published, "resent": s.resent, "mv_received": c.received,
                "mv_accepted": c.accepted, "mv_stale": c.stale,
                "saturated": s.saturated_steps, "timeouts": w.timeouts, "stalls": w.stalls,
                "missed_deadlines": self.deadlines.missed, "mv_late": c.late}

    def status(self, now: float) -> dict:
        """The plant_status message at ``now``."""
        cfg, s, w, c = self.cfg, self.samples, self.watchdog, self.commands
        msg = {"loop": cfg.loop, "seq": self.status_seq, "t": s.t,
               "plant": self.plant.name, "mode": cfg.mode,
               "condition": w.condition.value, "mv": w.mv, "mv_source": w.source.value,
               "on_timeout": w.on_timeout.value, "fallback": w.fallback,
               "waiting_for_mv": w.waiting_for_mv, "pv": s.pv,
               "last_mv_age": None if w.last_valid is None
               else max(0.0, now - w.last_valid),
               "wall_time": max(0.0, now - self.start_wall),
               "counters": self.counters(), "rejected": c.rejections.by_category(),
               "last_reject": c.rejections.last_reason}
        if not cfg.lockstep:
            msg.update(self._realtime_status())
        return msg

    def _realtime_status(self) -> dict:
        lateness, latency = self.deadlines.lateness, self.commands.latency
        msg = {"speed": float(self.cfg.speed), "max_lateness": lateness.max,
               "lateness_hist": list(lateness.hist), "mv_latency_hist": list(latency.hist)}
        for name, delays in (("lateness_p99", lateness), ("mv_latency_p99", latency)):
            p99 = delays.p99()
            if p99 is not None:
                msg[name] = p99
        return msg

    def status_sent(self, now: float) -> None:
        """A status went out; the next periodic one is due ``status_period`` after
        ``now``."""
        self.status_seq += 1
        self.pacer.sent(now)

    def description(self) -> dict:
        """The plant_description message now."""
        p, cfg, s, w = self.plant, self.cfg, self.samples, self.watchdog
        extra = {k: plain(v) for k, v in p.describe().items() if k not in _BASE_FIELDS}
        if self.wants_setpoints:
            extra["setpoints_seen"] = self.setpoints_seen
        return {"loop": cfg.loop, "name": p.name, "pv_name": p.pv_name,
                "pv_units": p.pv_units, "mv_name": p.mv_name, "mv_units": p.mv_units,
                "mv_min": float(p.mv_min), "mv_max": float(p.mv_max),
                "dt": float(cfg.dt), "mode": cfg.mode,
                "speed": None if cfg.lockstep else float(cfg.speed),
                "mv_timeout": float(cfg.mv_timeout), "failsafe": cfg.failsafe,
                "on_timeout": cfg.on_timeout,
                "noise_sd": self.noise_sd, "seed": self.seed, "t": s.t, "seq": s.seq,
                "condition": w.condition.value,
                "state": plain(np.asarray(p.state, dtype=float).ravel()),
                "pv": s.pv, "mv": w.mv, "extra": extra,
                **({} if self.run is None else {"run": self.run})}
