"""What every service reports about itself: rejected input, status pacing, log lines.

Three small parts, shared by the plant, controller, supervisor and recorder so the rules
are written once:

* :class:`Rejections` counts bad input by message kind and category
  (:data:`schemas.codec.CATEGORIES`), keeps the last reason, and rate-limits the log
  line so a flood of bad messages stays readable;
* :class:`StatusPacer` says when a status message is due: every ``period`` and early,
  at most every ``min_gap``, when something worth saying happened;
* :func:`logger` is the service's one-line stderr log (``NAME: text``), flushed at once
  so a crash loses nothing already said.

No Zenoh import and no clock of its own: every time is passed in (monotonic wall s).
"""
from __future__ import annotations

import math
import sys
from typing import Callable, Iterable

__all__ = ["Rejections", "StatusPacer", "logger"]

#: Longest reason kept for the status (``last_reject``), in characters.
REASON_CHARS = 300


def logger(name: str, loop: str | None = None) -> Callable[[str], None]:
    """A ``say(text)`` writing ``"NAME: text"`` (``"NAME[LOOP]: text"`` for one loop's
    log) to stderr, flushed (one line per event)."""
    head = name if loop is None else f"{name}[{loop}]"

    def say(text: str) -> None:
        print(f"{head}: {text}", file=sys.stderr, flush=True)
    return say


class Rejections:
    """Bad input counted by message kind and error category.

    Parameters
    ----------
    kinds : iterable of str
        The message kinds (or topics) the service takes in; each gets a counter per
        category.  A kind not listed is added on its first rejection.
    categories : iterable of str
        The error categories (normally :data:`schemas.codec.CATEGORIES`).
    log_period : float
        Fewest seconds between two log lines for the same kind and category; the
        counts go on regardless and the next line says how many so far.  0 logs every
        rejection.

    Not thread-safe on its own: the host calls it under its own lock.
    """

    def __init__(self, kinds: Iterable[str], categories: Iterable[str],
                 log_period: float = 1.0) -> None:
        self._categories = tuple(categories)
        self.by_kind: dict[str, dict[str, int]] = {
            k: dict.fromkeys(self._categories, 0) for k in kinds}
        #: ``"kind: reason"`` of the last rejection, for a status (a service may also
        #: note a reason of its own here); at most :data:`REASON_CHARS`, or None.
        self.last: str | None = None
        #: The last rejection's reason alone (at most :data:`REASON_CHARS`), or None.
        self.last_reason: str | None = None
        self.log_period = float(log_period)
        self._logged: dict[tuple[str, str], float] = {}

    def count(self, kind: str, category: str, reason: str, now: float) -> str | None:
        """Count one rejected ``kind`` message; the log line to write, or None when one
        was written for the same kind and category less than ``log_period`` ago
        (``now``: monotonic wall s)."""
        by = self.by_kind.setdefault(kind, dict.fromkeys(self._categories, 0))
        n = by[category] = by.get(category, 0) + 1
        self.last_reason = reason[:REASON_CHARS]
        self.last = f"{kind}: {reason}"[:REASON_CHARS]
        last = self._logged.get((kind, category))
        if last is not None and now - last < self.log_period:
            return None
        self._logged[(kind, category)] = now
        return f"rejected {kind} message ({category}, {n} so far): {reason[:REASON_CHARS]}"

    def snapshot(self) -> dict[str, dict[str, int]]:
        """A copy of the counters by kind, for a status message."""
        return {k: dict(v) for k, v in self.by_kind.items()}

    def by_category(self) -> dict[str, int]:
        """The counters summed over kinds, by category."""
        out = dict.fromkeys(self._categories, 0)
        for v in self.by_kind.values():
            for c, n in v.items():
                out[c] = out.get(c, 0) + n
        return out


class StatusPacer:
    """When a status message is due.

    Parameters
    ----------
    period : float
        Wall seconds between two statuses when nothing happens (> 0).
    min_gap : float
        Fewest wall seconds between two statuses sent early (after :meth:`soon`), so a
        burst of events does not become a burst of statuses.

    The host calls :meth:`due` from its housekeeping tick and :meth:`sent` after it has
    published one.
    """

    def __init__(self, period: float, min_gap: float = 0.1) -> None:
        if not period > 0:
            raise ValueError(f"status period must be > 0, got {period!r}")
        self.period = float(period)
        self.min_gap = float(min_gap)
        self._early = False
        self._last = -math.inf

    def soon(self) -> None:
        """Something worth saying happened: send early, within ``min_gap``."""
        self._early = True

    @property
    def early(self) -> bool:
        """Whether :meth:`soon` was called since the last status."""
        return self._early

    def due(self, now: float) -> bool:
        """Whether a status is due at ``now`` (monotonic wall s)."""
        gap = now - self._last
        return gap >= self.period or (self._early and gap >= self.min_gap)

    def sent(self, now: float) -> None:
        """A status went out at ``now``."""
        self._last = now
        self._early = False
