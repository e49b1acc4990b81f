"""How the plant service runs one plant: clock mode, sample period, timeouts, pacing."""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from schemas import keys

__all__ = ["Mode", "PlantServiceConfig"]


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
    mv_timeout : float
        Wall time without a valid MV before the hold / fail-safe, s.
    failsafe : float or None
        MV to go to on a timeout (MV units); None holds the last MV.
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
    mv_timeout: float = 2.0
    failsafe: float | None = None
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
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0 (got {v!r})")
        if self.duration is not None and not (math.isfinite(self.duration)
                                              and self.duration > 0):
            raise ValueError(f"duration must be finite and > 0 (got {self.duration!r})")
        if self.failsafe is not None and not math.isfinite(self.failsafe):
            raise ValueError(f"failsafe must be finite (got {self.failsafe!r})")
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
