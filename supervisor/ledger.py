"""The supervisor's book of decisions: set-point numbering, counters, the last set
point and the last decision, and the log line of each decision.

Pure: no I/O, no clock.  The service holds one per loop under its lock, asks it for the
next ``setpoint`` message, tells it what was published and decided, and copies its
fields into the ``supervisor_status`` message.
"""
from __future__ import annotations

from .validation import Decision

__all__ = ["Ledger", "MAX_SEQ"]

#: Largest set-point number (exact in a JSON number read as a double).
MAX_SEQ = 2**53 - 1

#: The status counters, in their wire order.
COUNTERS = ("requests", "accepted", "previewed", "refused", "invalid", "published",
            "auto_refused")


class Ledger:
    """What one loop's supervisor decided.

    Parameters
    ----------
    loop : str
        Loop name.
    first_seq : int
        Number of the first set point.  The controller ignores a number not above the
        last it applied, so a restarted supervisor must not count from 0: the service
        starts from the wall clock in ms.
    """

    def __init__(self, loop: str, first_seq: int) -> None:
        self.loop = loop
        self.seq = int(first_seq)               #: the number of the next set point
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.last_setpoint: dict | None = None
        self.last_decision: dict | None = None

    def setpoint(self, d: Decision, origin: str, t: float | None) -> dict:
        """The ``setpoint`` message of accepted decision ``d`` (``t``: plant s or None)."""
        msg = {"loop": self.loop, "seq": self.seq, "r": d.r,
               "source": (d.source or origin)[:128]}
        if t is not None:
            msg["t"] = t
        if d.request_id is not None:
            msg["request_id"] = d.request_id
        return msg

    def published(self, msg: dict, t: float | None) -> int:
        """Set point ``msg`` went out at plant time ``t``; returns its number."""
        seq = msg["seq"]
        self.seq = min(seq + 1, MAX_SEQ)
        self.counters["published"] += 1
        self.last_setpoint = {"seq": seq, "r": msg["r"], "source": msg["source"], "t": t}
        return seq

    def decided(self, d: Decision, origin: str, seq: int | None) -> str:
        """Count decision ``d`` from ``origin`` (``"operator"`` or a schedule/optimizer
        name; ``seq`` the set point published, if any); returns its log line."""
        if origin == "operator":
            self.counters["requests"] += 1
            self.counters[d.status] += 1
        elif not d.ok:
            self.counters["auto_refused"] += 1
        self.last_decision = {"origin": origin, "status": d.status, "category": d.category,
                              "r": d.r, "reason": str(d.reason)[:1000]}
        who = origin + (f" {d.source!r}" if d.source and d.source != origin else "")
        rid = f" id={d.request_id}" if d.request_id else ""
        r = "?" if d.r is None else f"{d.r:g}"
        what = d.status + (f" ({d.category})" if d.category else "")
        what += f" seq={seq}" if seq is not None else ""
        return f"request from {who}{rid}: r={r}: {what}: {d.reason}"

    def summary(self, bad: dict) -> str:
        """The closing line: requests, decisions, set points, bad wire input."""
        c = self.counters
        return (f"{c['requests']} requests ({c['accepted']} accepted, "
                f"{c['previewed']} previewed, {c['refused']} refused, {c['invalid']} "
                f"invalid), {c['published']} set points published, {c['auto_refused']} "
                f"schedule/optimizer set points refused, bad wire input {bad or 'none'}")
