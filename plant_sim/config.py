"""How the plant service runs one plant: clock mode, sample period, timeouts, pacing.

The MV timeout is on in every clock mode.  Its default: realtime ``max(0.5, 3 dt /
speed)`` wall s (three sample periods, at least half a second: at speed 20 and dt 1 s a
bang-bang extreme runs on for 0.5 s of wall time, 10 s of plant time, before the
plant's policy takes over); lockstep 2 s (simulated time stands still meanwhile, the
plant only waits and says so).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from schemas import keys

from .mv_watchdog import timeout_policy

__all__ = ["Mode", "PlantServiceConfig", "default_mv_timeout"]

#: Lockstep's MV timeout, wall s.
LOCKSTEP_MV_TIMEOUT = 2.0
#: Realtime: the MV timeout is this many sample periods of wall time ...
REALTIME_TIMEOUT_PERIODS = 3.0
#: ... and at least this long, wall s (below it, scheduling jitter would trip it).
REALTIME_MIN_MV_TIMEOUT = 0.5


class Mode(StrEnum):
    """The plant's clock (the wire value of ``mode``)."""

    #: Advance one sample when the MV answering it arrives.
    LOCKSTEP = "lockstep"
    #: Advance on a wall-clock timer at ``speed`` times real time.
    REALTIME = "realtime"


@dataclass
class PlantServiceConfig:
    """How the service runs a plant (wall times in s, simulated times in s).

    Attributes
    ----------
    loop : str
        Loop name (the ``<loop>`` of every key).
    mode : str
        ``lockstep`` or ``realtime`` (a :class:`Mode` value).
    dt : float
        Sample period, simulated s.
    speed : float
        Realtime only: simulated s per wall s.
    mv_timeout : float or None
        Wall time without a valid MV before the timeout policy applies, s; None: the
        clock mode's default (:func:`default_mv_timeout`), stored resolved.
    failsafe : float or None
        The fail-safe MV of policy ``failsafe`` (MV units).
    on_timeout : str or None
        The MV-timeout policy, ``fallback`` (the controller's latest fallback MV),
        ``hold`` (the last MV) or ``failsafe``; None: ``failsafe`` when a fail-safe MV
        is given, else ``fallback``; stored resolved
        (:func:`plant_sim.mv_watchdog.timeout_policy`).
    duration : float or None
        Stop after the sample at this simulated time; None runs until stopped.
    status_period : float
        Wall time between plant status messages, s.
    resend_period : float
        Lockstep: wall time between re-sends of an unanswered sample, s.
    """

    loop: str
    mode: str = Mode.LOCKSTEP.value
    dt: float = 0.01
    speed: float = 1.0
    mv_timeout: float | None = None
    failsafe: float | None = None
    on_timeout: str | None = None
    duration: float | None = None
    status_period: float = 1.0
    resend_period: float = 0.2

    def __post_init__(self) -> None:
        keys.check_loop(self.loop)
        if self.mode not in tuple(Mode):
            raise ValueError(f"mode must be {Mode.LOCKSTEP} or {Mode.REALTIME} "
                             f"(got {self.mode!r})")
        for name in ("dt", "speed", "mv_timeout", "status_period", "resend_period"):
            v = getattr(self, name)
            if name == "mv_timeout" and v is None:      # dt and speed checked by now
                self.mv_timeout = v = default_mv_timeout(self.mode, self.dt, self.speed)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0 (got {v!r})")
        if self.duration is not None and not (math.isfinite(self.duration)
                                              and self.duration > 0):
            raise ValueError(f"duration must be finite and > 0 (got {self.duration!r})")
        if self.failsafe is not None and not math.isfinite(self.failsafe):
            raise ValueError(f"failsafe must be finite (got {self.failsafe!r})")
        self.on_timeout = timeout_policy(self.on_timeout, self.failsafe).value
        # Stored as the plain value: the config is plain data (site files, statuses).
        self.mode = Mode(self.mode).value

    @property
    def lockstep(self) -> bool:
        """Whether the clock is lockstep (else realtime)."""
        return self.mode == Mode.LOCKSTEP

    @property
    def t_end(self) -> float:
        """Simulated time (s) from which a sample is the last: the duration less a
        relative 1e-9 so that the sample at (about) the duration ends the run; inf
        without a duration."""
        d = self.duration
        return math.inf if d is None else d - 1e-9 * max(1.0, d)


def default_mv_timeout(mode: str, dt: float, speed: float) -> float:
    """The MV timeout when none is given, wall s: lockstep 2; realtime ``max(0.5, 3 dt /
    speed)`` (``dt`` simulated s, ``speed`` simulated s per wall s), so a lost
    controller costs three sample periods, never less than half a second of wall
    time."""
    if mode == Mode.LOCKSTEP:
        return LOCKSTEP_MV_TIMEOUT
    return max(REALTIME_MIN_MV_TIMEOUT, REALTIME_TIMEOUT_PERIODS * dt / speed)
