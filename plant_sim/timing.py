"""Wall-clock bookkeeping of a realtime plant: its deadlines and how late things were.

No clock of its own: every time is passed in (monotonic wall s).
"""
from __future__ import annotations

import bisect
import math
from collections import deque

__all__ = ["LATENCY_BINS", "LATENCY_WINDOW", "Delays", "Deadlines"]

#: Realtime steps over which the lateness and MV-latency percentiles are reported.
LATENCY_WINDOW = 1024
#: Upper edges (wall s) of the lateness and MV-latency histograms in the plant status;
#: the last bin takes everything above the one before.  Counts are totals since start,
#: so the distribution over any interval is the difference of two statuses.
LATENCY_BINS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, math.inf)


class Delays:
    """Wall-time delays, s: a histogram of all of them over :data:`LATENCY_BINS`, the
    largest (0 before any) and the last :data:`LATENCY_WINDOW` for a percentile."""

    def __init__(self) -> None:
        self.hist = [0] * len(LATENCY_BINS)
        self.max = 0.0
        self._recent: deque = deque(maxlen=LATENCY_WINDOW)

    def add(self, delay: float) -> None:
        """Record one delay, s."""
        self._recent.append(delay)
        self.hist[bisect.bisect_left(LATENCY_BINS, delay)] += 1
        if delay > self.max:
            self.max = delay

    def p99(self) -> float | None:
        """99th percentile of the recent delays, s (numpy's linear interpolation);
        None before any."""
        if not self._recent:
            return None
        import numpy as np          # the service has it loaded already; a CLI need not

        recent = self._recent
        return float(np.percentile(np.fromiter(recent, float, len(recent)), 99))


class Deadlines:
    """Absolute realtime deadlines ``t0 + k period`` (no drift), and how late each step
    started after its own.

    Parameters
    ----------
    period : float
        Wall time between steps, s (the sample period over the speed).
    """

    def __init__(self, period: float) -> None:
        self.period = period
        self.lateness = Delays()
        self.missed = 0              #: steps started more than a period late
        self._t0 = 0.0
        self._k = 1

    def start(self, now: float, phase: float = 0.0) -> None:
        """Step ``k`` (from 1) falls due at ``now + (phase + k) period``; ``phase`` is a
        fraction of the period."""
        self._t0 = now + phase * self.period
        self._k = 1

    @property
    def deadline(self) -> float:
        """When the next step is due, monotonic wall s."""
        return self._t0 + self._k * self.period

    def step_started(self, now: float) -> None:
        """The step due at :attr:`deadline` starts at ``now``: record its lateness and
        move on to the next deadline."""
        late = now - self.deadline
        if late > self.period:
            self.missed += 1
        self.lateness.add(late)
        self._k += 1
