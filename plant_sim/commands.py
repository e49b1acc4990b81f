"""Bookkeeping of the MV commands a plant receives: which it takes, and the counts.

A command answers a PV sample by its ``seq``.  Lockstep takes only the answer to the
sample pending; realtime takes any answer newer than the last one taken, up to the latest
sample published (an answer to an older sample is ``late``: the next sample had gone out
already, but it is still the latest MV).  A payload that is not a valid ``mv_command`` is
counted by error category and never taken.
"""
from __future__ import annotations

from .timing import Delays

__all__ = ["Commands"]

_KIND = "mv_command"


class Commands:
    """What became of the MV payloads received.

    Parameters
    ----------
    rejections : runtime.reporting.Rejections
        Where the invalid ones are counted (by the service, which owns the reporting).

    Attributes
    ----------
    received, accepted, stale, late : int
        Payloads received (valid or not); valid commands taken; valid commands ignored
        (duplicate, stale or unknown seq, or after the plant stopped); realtime commands
        taken after the next sample had been published.
    rejections : runtime.reporting.Rejections
        The invalid ones by category.
    latency : Delays
        Realtime: wall time from publishing a sample to taking its answer, for the
        answers in time, s.
    """

    def __init__(self, rejections) -> None:
        self.received = self.accepted = self.stale = self.late = 0
        self.rejections = rejections
        self.latency = Delays()
        self._taken = -1             # realtime: seq of the latest command taken

    @property
    def taken(self) -> int:
        """Realtime: seq of the sample the latest command taken answered (-1: none)."""
        return self._taken

    def reject(self, category: str, reason: str, now: float) -> None:
        """An invalid payload arrived at ``now`` (monotonic wall s)."""
        self.received += 1
        self.rejections.count(_KIND, category, reason, now)

    def ignore(self) -> None:
        """A valid command arrived after the plant stopped taking any."""
        self.received += 1
        self.stale += 1

    def take_lockstep(self, seq: int, pending: int) -> bool:
        """Whether a valid command answering ``seq`` is taken while sample ``pending``
        waits for its answer."""
        self.received += 1
        if seq != pending:
            self.stale += 1
            return False
        self.accepted += 1
        return True

    def take_realtime(self, seq: int, latest: int, now: float, sent: float) -> bool:
        """Whether a valid command answering ``seq`` is taken at ``now`` when sample
        ``latest`` is the last published, at ``sent`` (both monotonic wall s)."""
        self.received += 1
        if not self._taken < seq <= latest:
            self.stale += 1
            return False
        self.accepted += 1
        self._taken = seq
        if seq == latest:
            self.latency.add(now - sent)
        else:                        # the next sample had gone out already
            self.late += 1
        return True
