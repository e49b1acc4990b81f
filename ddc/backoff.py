"""When to start a dead process again: exponential back-off per process (pure logic).

A process that dies is started again after 1 s, then 2 s, 4 s ... at most 30 s if it
keeps dying; once it has stayed up 60 s the next death starts again at 1 s.  So a crash
now and then costs a second, and a process that cannot start is retried twice a minute
at most, never in a fast loop.  The systemd units (deploy/systemd) do the same with
``Restart=on-failure`` and their start limits.

Pure: the clock is injected (``clock()`` -> s, any monotonic origin); no I/O.
"""
from __future__ import annotations

from typing import Callable

__all__ = ["Backoff", "FIRST_DELAY", "MAX_DELAY", "RESET_AFTER"]

#: The first restart delay, s; each death in a row doubles it...
FIRST_DELAY = 1.0
#: ... up to this, s.
MAX_DELAY = 30.0
#: A process that has run this long, s, is healthy: its next death is a first one.
RESET_AFTER = 60.0


class Backoff:
    """The restart schedule of one process.

    Parameters
    ----------
    clock : callable
        ``clock()`` -> now, s (monotonic).
    first, cap, reset_after : float
        The first delay, the largest delay and the run time that resets the back-off, s.

    Attributes
    ----------
    attempt : int
        Restarts in a row so far (0: none since the last reset).
    due : float or None
        When the next restart is due (``clock`` time, s); None while the process runs.
    """

    def __init__(self, clock: Callable[[], float], first: float = FIRST_DELAY,
                 cap: float = MAX_DELAY, reset_after: float = RESET_AFTER) -> None:
        if not 0 < first <= cap:
            raise ValueError(f"need 0 < first <= cap (got {first}, {cap})")
        self.clock, self.first, self.cap, self.reset_after = clock, first, cap, reset_after
        self.attempt = 0
        self.due: float | None = None
        self._up_since: float | None = None

    def started(self) -> None:
        """The process runs from now on (started, or found running)."""
        self._up_since, self.due = self.clock(), None

    def died(self) -> float:
        """The process is found dead now: count the attempt, schedule the restart and
        return its delay, s (the same death reported twice is scheduled once)."""
        now = self.clock()
        if self.due is not None:
            return self.due - now
        if self._up_since is not None and now - self._up_since >= self.reset_after:
            self.attempt = 0
        self.attempt += 1
        # The exponent is bounded: a process failing for days must not overflow a float.
        delay = min(self.cap, self.first * 2.0 ** min(self.attempt - 1, 64))
        self._up_since, self.due = None, now + delay
        return delay

    def ready(self) -> bool:
        """Whether a scheduled restart is due now."""
        return self.due is not None and self.clock() >= self.due
