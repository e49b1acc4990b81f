"""What the arriving PV samples say: where each stands against the last one answered, and
whether samples are arriving at all.

Pure bookkeeping for :mod:`controller.service`: no Zenoh, no clock of its own (every wall
time is passed in, monotonic s).

Order.  A re-sent sample (same seq and t) is answered again with the same bytes; an older
one is late or repeated by the network and ignored, unless it is a plant restart: seq 0
with an earlier t, or any earlier sample after a PV timeout.  After a timeout a plant
may also hold an MV that is none of our last answers (its own fail-safe): the service
then starts the mode logic afresh from what it holds.

Watchdog.  No sample for ``timeout`` wall s: condition BAD; the next sample makes it OK.
"""
from __future__ import annotations

from collections import deque
from enum import StrEnum

__all__ = ["Arrival", "Condition", "SampleOrder", "Watchdog", "default_pv_timeout",
           "ABORT_MIN"]

#: The default PV timeout (condition BAD), wall s: three sample periods of a realtime
#: plant, within these bounds, and the upper bound in lockstep.
PV_TIMEOUT_MIN, PV_TIMEOUT_MAX = 0.1, 2.0
#: The least wall time without a sample that aborts a transient by default (condition
#: BAD alone comes sooner; an explicit --pv-timeout aborts at once): a loaded 2-core
#: host stalls a loop by itself (a fit has held the GIL for 0.3 s, and ten loops
#: changing at once stalled a process hosting five past 0.5 s: an abort, a second change,
#: no refit), and a plant that follows the plan meanwhile needs no abort to be safe.
ABORT_MIN = 2.0


def default_pv_timeout(dt: float, speed: float | None) -> float:
    """The PV timeout when none is given, wall s: ``3 dt / speed`` (three sample
    periods of a realtime plant sampled every ``dt`` plant s at ``speed`` times real
    time) within [:data:`PV_TIMEOUT_MIN`, :data:`PV_TIMEOUT_MAX`];
    :data:`PV_TIMEOUT_MAX` in lockstep (``speed`` None), where the plant waits."""
    if not speed:
        return PV_TIMEOUT_MAX
    return min(max(3.0 * dt / speed, PV_TIMEOUT_MIN), PV_TIMEOUT_MAX)


class Arrival(StrEnum):
    """How a PV sample stands against the last one answered."""

    FIRST = "first"          #: the first sample since start (or a re-initialisation)
    NEXT = "next"            #: newer than the last: answer it
    RESENT = "resent"        #: the last one again: the same answer again
    STALE = "stale"          #: older: late, or repeated by the network; ignored
    RESTART = "restart"      #: older, but seq 0 or after a timeout: the plant restarted
    FOREIGN = "foreign"      #: newer, after a timeout, the plant holding an MV not ours


class Condition(StrEnum):
    """The controller's ``condition`` on the wire (``controller_status``)."""

    WAITING = "WAITING"      #: no sample yet
    OK = "OK"                #: samples arriving
    BAD = "BAD"              #: none for longer than the PV timeout: no MV is sent


class SampleOrder:
    """The last answers, to place each new sample.

    Parameters
    ----------
    tolerance : float
        Largest difference between a held MV and one of ours that still makes it ours,
        MV units.
    check_held : bool
        Whether a plant holding a foreign MV after a timeout is told apart
        (:attr:`Arrival.FOREIGN`); False when the controller has its own fail-safe,
        which then decides the MV itself.
    """

    #: How many of our last MVs (and fallback MVs) a held MV is compared with: after a
    #: gap the plant may still hold one of many answers back, which is ours, not a
    #: fail-safe of its own.  On a loaded host the answers reach a realtime plant late
    #: and in bursts: a site of ten loops at 50x (100 samples/s each) held MVs 18
    #: answers old, and with RECENT 3 a 0.14 s stall then took our own MV for a foreign
    #: one, re-initialised the loop and lost a finished transient's refit.  256 answers
    #: cover more than an MV timeout of the fastest plants (2.5 s at 100 samples/s); the
    #: comparison runs only on the first sample after a gap.
    RECENT = 256

    def __init__(self, tolerance: float, check_held: bool = True) -> None:
        self.tolerance = float(tolerance)
        self.check_held = bool(check_held)
        #: ``(seq, t, mv bytes)`` of the last answer, or None before the first.
        self.last: tuple[int, float, bytes] | None = None
        self._recent: deque = deque(maxlen=self.RECENT)
        self._fallbacks: deque = deque(maxlen=self.RECENT)   # the fallback MVs we sent
        self._plan: tuple = ()                 # ... and the MVs of the last plan sent

    def classify(self, seq: int, t: float, held: float | None, after_gap: bool,
                 mv_now: float | None) -> Arrival:
        """Place sample ``seq`` at plant time ``t`` (s).

        ``held`` is the MV the plant says it holds (None: not said), ``after_gap``
        whether samples had stopped (condition BAD), ``mv_now`` the mode logic's MV.
        """
        last = self.last
        if last is None:
            return Arrival.FIRST
        if (seq, t) == last[:2]:
            return Arrival.RESENT
        if t <= last[1] or seq <= last[0]:
            return Arrival.RESTART if seq == 0 or after_gap else Arrival.STALE
        if (after_gap and self.check_held and held is not None
                and not self.ours(held, mv_now)):
            return Arrival.FOREIGN
        return Arrival.NEXT

    def ours(self, held: float, mv_now: float | None) -> bool:
        """Whether ``held`` is ``mv_now``, one of the last MVs sent or one of the last
        fallback MVs sent (the plant applies its latest on its MV timeout: still our
        loop), or an MV of the last plan sent."""
        mvs = (*(() if mv_now is None else (mv_now,)), *self._recent, *self._fallbacks,
               *self._plan)
        return any(abs(held - mv) <= self.tolerance for mv in mvs)

    def answered(self, seq: int, t: float, mv: float, data: bytes,
                 fallback: float | None = None, plan: list | None = None) -> None:
        """Sample ``seq`` at ``t`` was answered with ``mv`` (encoded: ``data``),
        ``fallback`` as the MV to fall back to and ``plan`` (``[[t, mv], ...]``) the
        plan a plant finishes on its own (its MVs are ours too)."""
        self.last = (seq, t, data)
        self._recent.append(mv)
        if fallback is not None:
            self._fallbacks.append(fallback)
        self._plan = tuple(u for _, u in plan) if plan else ()

    def forget(self) -> None:
        """Start afresh: the next sample is the first."""
        self.last = None


class Watchdog:
    """The condition: are PV samples arriving?

    Parameters
    ----------
    timeout : float
        Wall s without a sample before the condition is BAD.
    now : float
        Monotonic wall s at start (the first timeout counts from here).
    """

    def __init__(self, timeout: float, now: float) -> None:
        self.timeout = float(timeout)
        self.condition = Condition.WAITING
        self.last_seen = float(now)        #: monotonic wall s of the last sample

    def seen(self, now: float) -> bool:
        """A sample arrived at ``now``; True when this makes the condition OK."""
        self.last_seen = now
        if self.condition is Condition.OK:
            return False
        self.condition = Condition.OK
        return True

    def check(self, now: float) -> float | None:
        """The wall s without a sample when the watchdog trips at ``now`` (the
        condition turns BAD), else None."""
        quiet = now - self.last_seen
        if self.condition is Condition.BAD or not quiet > self.timeout:
            return None
        self.condition = Condition.BAD
        return quiet

    def age(self, now: float) -> float:
        """Wall s since the last sample, >= 0."""
        return max(0.0, now - self.last_seen)
