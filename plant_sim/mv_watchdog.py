"""The MV in force and what happens when MVs stop: the plant's MV-timeout policy.

When no valid MV arrives for ``mv_timeout`` s of wall time the plant holds the last MV,
or takes ``failsafe`` when one is configured, and says so in its condition
(``mv_timeout``) until the next valid MV.  No clock of its own: every time is passed in
(monotonic wall s).
"""
from __future__ import annotations

from enum import StrEnum

__all__ = ["Condition", "MvSource", "MvWatchdog"]


class Condition(StrEnum):
    """The plant's condition (the wire value of ``condition``)."""

    WAITING = "waiting"          #: no valid MV received yet
    RUNNING = "running"
    MV_TIMEOUT = "mv_timeout"    #: no valid MV for mv_timeout s
    STOPPED = "stopped"          #: finished, failed or shutting down


class MvSource(StrEnum):
    """Where the MV in force came from (the wire value of ``mv_source``)."""

    INITIAL = "initial"          #: the rest MV at start
    CONTROLLER = "controller"
    HOLD = "hold"                #: the last MV, held after a timeout
    FAILSAFE = "failsafe"        #: the configured fail-safe MV, after a timeout


class MvWatchdog:
    """The MV in force, where it came from, and the timeout / fail-safe policy.

    Parameters
    ----------
    mv0 : float
        The MV the plant rests at (MV units), in force until the first valid command.
    mv_min, mv_max : float
        The plant's MV limits; the MV in force is always within them.
    timeout : float
        Wall time without a valid MV that is a timeout, s.
    failsafe : float or None
        MV to go to on a timeout (MV units, clipped); None holds the last MV.
    lockstep : bool
        Whether a timeout stalls simulated time (counted in :attr:`stalls` too).

    Attributes
    ----------
    condition : Condition
    mv : float
        The MV in force (after clipping), MV units.
    source : MvSource
    command : float
        The MV a realtime step applies next: the latest valid command, or the fail-safe
        MV after a timeout, MV units (clipped by the plant).
    last_valid : float or None
        Wall time of the last valid MV, monotonic s; None before the first.
    timeouts, stalls : int
        Timeout episodes since start; those of them that stalled simulated time.
    """

    def __init__(self, mv0: float, mv_min: float, mv_max: float, timeout: float,
                 failsafe: float | None, lockstep: bool) -> None:
        self._lo, self._hi = mv_min, mv_max
        self._timeout, self._failsafe, self._lockstep = timeout, failsafe, lockstep
        self.mv = self.clip(float(mv0))
        self.command = self.mv
        self.source = MvSource.INITIAL
        self.condition = Condition.WAITING
        self.last_valid: float | None = None
        self.timeouts = self.stalls = 0

    def clip(self, mv: float) -> float:
        """``mv`` saturated at the MV limits."""
        return min(max(mv, self._lo), self._hi)

    def valid(self, mv: float, now: float) -> bool:
        """A valid MV command ``mv`` arrived at ``now``; whether the condition changed
        (back to running: worth a status at once)."""
        self.last_valid = now
        self.command = mv
        self.source = MvSource.CONTROLLER
        if self.condition == Condition.RUNNING:
            return False
        self.condition = Condition.RUNNING
        return True

    def held(self, mv: float) -> float:
        """The plant held ``mv`` over a step: the clipped MV, now in force."""
        self.mv = mv = min(max(mv, self._lo), self._hi)     # clip(), inline: every step
        return mv

    def check(self, now: float) -> bool:
        """Apply the timeout policy at ``now``; whether it fired (a status is due)."""
        last = self.last_valid
        if (self.condition != Condition.RUNNING or last is None
                or not now - last > self._timeout):
            return False
        self.condition = Condition.MV_TIMEOUT
        self.timeouts += 1
        if self._lockstep:
            self.stalls += 1
        if self._failsafe is not None:
            self.source = MvSource.FAILSAFE
            self.mv = self.command = self.clip(self._failsafe)
        else:
            self.source = MvSource.HOLD
        return True

    def stop(self) -> None:
        """The plant stopped (finished, failed or closing): no MV is taken any more."""
        self.condition = Condition.STOPPED
