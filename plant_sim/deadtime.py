"""A pure transport delay on piecewise-constant inputs, for exact simulation.

An input applied at time ``t`` arrives ``delay`` s later. :class:`DeadTime` keeps the
inputs in transit as ``(arrival time, value)`` in arrival order; the first entry is the
value the delayed side sees now. :meth:`DeadTime.advance` cuts an interval at every
arrival inside it, so a plant can propagate each piece exactly and the result does not
depend on how time is divided into steps. Used by every plant with a dead time.
"""
from __future__ import annotations

import math
from collections import deque

__all__ = ["DeadTime"]


def _tol(t: float) -> float:
    # Arrivals computed along different float paths (t_applied + delay vs accumulated t)
    # must coincide.
    return 1e-12 * max(1.0, abs(t))


class DeadTime:
    """Inputs in transit through a delay of ``delay`` s (>= 0), at rest at ``value``.

    ``value`` may be any object compared with ``!=`` (a float MV, a tuple of inputs).
    """

    def __init__(self, delay: float, value) -> None:
        self.delay = float(delay)
        self._q: deque = deque([(-math.inf, value)])

    def __len__(self) -> int:
        """Entries held: the one in effect and those in transit."""
        return len(self._q)

    @property
    def current(self):
        """The value the delayed side sees now."""
        return self._q[0][1]

    @property
    def latest(self):
        """The value applied last (still in transit, or arrived)."""
        return self._q[-1][1]

    def apply(self, t: float, value) -> None:
        """``value`` is the input from time ``t`` on; it arrives at ``t + delay``."""
        q, tol = self._q, _tol(t)
        while len(q) > 1 and q[1][0] <= t + tol:
            q.popleft()                  # already arrived: the input now in effect
        arrival = t + self.delay
        if len(q) > 1 and q[-1][0] >= arrival - tol:
            q.pop()                      # superseded before it arrived (dt = 0 steps)
        if value != q[-1][1]:
            q.append((arrival, value))
        while len(q) > 1 and q[1][0] <= t + tol:
            q.popleft()                  # no delay: it is in effect at once

    def advance(self, t0: float, t1: float, propagate) -> None:
        """Call ``propagate(value, h)`` for each piece of ``[t0, t1]`` over which the
        delayed value is constant, in order; afterwards :attr:`current` is the value at
        ``t1`` (the queue holds at most ``delay / dt + 2`` entries)."""
        q, tol = self._q, _tol(t1)
        tau = t0
        while len(q) > 1 and q[1][0] < t1 - tol:
            propagate(q[0][1], q[1][0] - tau)
            tau = q[1][0]
            q.popleft()
        propagate(q[0][1], t1 - tau)
        while len(q) > 1 and q[1][0] <= t1 + tol:
            q.popleft()
