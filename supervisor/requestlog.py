"""The request log: one JSON object per line for every set-point request, accepted or
not, from an operator or from the supervisor's own schedule / optimizer.

Fields: ``time`` (wall clock, UTC ISO 8601, when decided), ``t`` (plant time, s, or
null), ``loop``, ``origin`` (``operator``, ``schedule``, ``optimizer``), ``source``,
``request_id``, ``r`` (PV units, null when unreadable), ``status``, ``category``,
``reason``, ``preview``, ``seq`` (of the set point published, or null) and ``t2``,
``t4``, ``t5`` (s, or null).  Each line is flushed as written so the log is complete up
to the last request even if the process is killed.
"""
from __future__ import annotations

import datetime as _dt
import json
import os

from .validation import Decision

__all__ = ["record", "RequestLog"]


def record(d: Decision, loop: str, origin: str, *, t: float | None,
           seq: int | None) -> dict:
    """The log record of decision ``d`` (plain JSON data)."""
    p = d.plan
    times = {k: (None if p is None else getattr(p, k)) for k in ("t2", "t4", "t5")}
    return {"time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds"),
            "t": t, "loop": loop, "origin": origin, "source": d.source,
            "request_id": d.request_id, "r": d.r, "status": d.status,
            "category": d.category, "reason": d.reason, "preview": d.preview,
            "seq": seq, **times}


class RequestLog:
    """Append-only JSON Lines file (``path`` None: a log that writes nothing)."""

    def __init__(self, path: str | None) -> None:
        self.path = path
        # Opened at start so that an unwritable path is a start-up error, not a lost log.
        if path is not None:
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        self._f = None if path is None else open(path, "a", encoding="utf-8")

    def write(self, rec: dict) -> None:
        if self._f is not None:
            self._f.write(json.dumps(rec, allow_nan=False, separators=(",", ":")) + "\n")
            self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
