"""How the plant service runs one plant: clock mode, sample period, timeouts, pacing.

The MV timeout is on in every clock mode.  Its default: realtime ``max(0.5, 3 dt /
speed)`` wall s (three sample periods, at least half a second: at speed 20 and dt 1 s a
bang-bang extreme runs on for 0.5 s of wall time, 10 s of plant time, before the
plant's policy takes over); lockstep 2 s (simulated time stands still meanwhile, the
plant only waits and says so).

``ddc up``'s default clock (:func:`default_speed`) is realtime at a speed from the plant's
own time scale: its scenario's run (``Scenario.duration``, a change and its settling:
about 6-8 times the lags and dead time of the linear plants, 1,500 s for the water tank)
in :data:`SCENARIO_WALL` wall s, at most :data:`MAX_SAMPLE_RATE` samples per wall s.  The
water tank runs at 30x: its default change (t5 about 124 s of plant time) takes about 4 s
of wall time, a sample every 33 ms.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from schemas import keys

from .mv_watchdog import timeout_policy

__all__ = ["Mode", "PlantServiceConfig", "default_mv_timeout", "default_speed",
           "SCENARIO_WALL", "MAX_SAMPLE_RATE"]

#: Lockstep's MV timeout, wall s.
LOCKSTEP_MV_TIMEOUT = 2.0
#: Realtime: the MV timeout is this many sample periods of wall time ...
REALTIME_TIMEOUT_PERIODS = 3.0
#: ... and at least this long, wall s (below it, scheduling jitter would trip it).
REALTIME_MIN_MV_TIMEOUT = 0.5
#: The default speed shows the plant's scenario run in this many wall s (a change of it
#: in a few seconds: :func:`default_speed`) ...
SCENARIO_WALL = 50.0
#: ... at most this many samples per wall s: a period of 20 ms, against 5-10 ms for the
#: p99 PV->MV latency of 50 loops at 10 Hz (README "Many loops"), and three periods
#: within the controller's shortest PV timeout (0.1 s).
MAX_SAMPLE_RATE = 50.0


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


def default_speed(duration: float, dt: float) -> float:
    """``ddc up``'s realtime speed when no clock is given, simulated s per wall s: the
    plant's scenario run ``duration`` (simulated s) in :data:`SCENARIO_WALL` wall s, at
    most :data:`MAX_SAMPLE_RATE` samples of period ``dt`` (simulated s) per wall s;
    rounded down to two significant digits (water tank 1,500 s at dt 1 s: 30)."""
    if not (duration > 0 and dt > 0 and math.isfinite(duration) and math.isfinite(dt)):
        raise ValueError(f"duration and dt must be finite and > 0 (got {duration!r}, {dt!r})")
    speed = min(duration / SCENARIO_WALL, MAX_SAMPLE_RATE * dt)
    unit = 10.0 ** (math.floor(math.log10(speed)) - 1)
    # Down, so that the rounding never takes the rate above its bound.
    return float(f"{math.floor(speed / unit * (1 + 1e-12)) * unit:.2g}")
