"""One MCAP file per transient (or identification step test), written by the controller.

Files go to ``<runs>/<loop>/`` and are named by the wall-clock time of the change and
the change itself (``%.6g``), so a listing reads like a log book::

    <loop>-<YYYYmmdd-HHMMSS>-<r0>-to-<r>.mcap      a set-point transient
    <loop>-<YYYYmmdd-HHMMSS>-steptest-<c0>.mcap    the --identify step test from PV c0

(``-2``, ``-3``, ... is appended when two changes fall in the same second.)  Every
message is logged as the bytes that crossed the wire, on the topic of its Zenoh key, with
the plant time as log time (:class:`schemas.mcaplog.McapLog`: ZSTD chunks, flushed at
least every 0.1 s of wall time so a kill -9 loses at most about that much).

A disk error never stops the control loop: the file is given up, the error reported once
through ``warn`` and counted by the service.
"""
from __future__ import annotations

import re
import time
from pathlib import Path

from schemas import keys
from schemas.mcaplog import McapLog

__all__ = ["TransientLog", "transient_name", "parse_name", "FLUSH_INTERVAL"]

#: Longest wall time between flushes, s (the loss bound of a kill -9).
FLUSH_INTERVAL = 0.1

_TOPIC = {"pv_sample": keys.pv, "mv_command": keys.mv, "setpoint": keys.setpoint,
          "controller_status": keys.controller_status, "transient_event": keys.event,
          "fit_result": keys.fit, "model_update": keys.model}


def transient_name(loop: str, r0: float, r: float | None, wall: float | None = None) -> str:
    """File name (without folder) of a transient ``r0 -> r``; ``r`` None names a step
    test from PV ``r0``.  ``wall``: seconds since the epoch (default now, local time)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(wall))
    if r is None:
        return f"{loop}-{stamp}-steptest-{r0:.6g}.mcap"
    return f"{loop}-{stamp}-{r0:.6g}-to-{r:.6g}.mcap"


# <loop>-<stamp>[-<r0>-to-<r> | -steptest-<c0>][-<n>].mcap; only loop and stamp are read.
_NAME = re.compile(r"(?P<loop>[A-Za-z0-9_-]+?)-(?P<ts>\d{8}-\d{6})(?:-.*)?\.mcap")


def parse_name(name: str) -> tuple[str, str] | None:
    """``(loop, "YYYYmmdd-HHMMSS")`` of a file named by :func:`transient_name` (None for
    another name)."""
    m = _NAME.fullmatch(name)
    return None if m is None else (m["loop"], m["ts"])


def _unique(path: Path) -> Path:
    if not path.exists():
        return path
    stem = path.name[:-len(".mcap")]
    n = 2
    while (path.parent / f"{stem}-{n}.mcap").exists():
        n += 1
    return path.parent / f"{stem}-{n}.mcap"


class TransientLog:
    """An open transient file.

    Parameters
    ----------
    runs : str or Path
        Runs directory; the file goes to ``runs/<loop>/``.
    loop : str
    r0, r : float
        The change (``r`` None: a step test from PV ``r0``).
    metadata : dict, optional
        ``{name: {key: value}}`` MCAP metadata records.
    warn : callable, optional
        ``warn(text)`` on the first write error (the file is then given up).
    """

    def __init__(self, runs, loop: str, r0: float, r: float | None = None, *,
                 metadata: dict | None = None, warn=None) -> None:
        self.loop = loop
        self.path = _unique(Path(runs) / loop / transient_name(loop, r0, r))
        self._warn = warn or (lambda text: None)
        self.error: str | None = None
        self.closed = False
        self._dirty = False
        self._last_write = time.monotonic()
        self._log = None
        try:
            self._log = McapLog(self.path, flush_interval=FLUSH_INTERVAL, metadata=metadata)
        except OSError as e:
            self._fail(e)

    def _fail(self, e: Exception) -> None:
        if self.error is None:
            self.error = f"{self.path}: {type(e).__name__}: {e}"
            self._warn(f"transient file given up: {self.error}")
        self.closed = True

    def write(self, kind: str, data: bytes, t: float | None) -> None:
        """Log the payload ``data`` of a ``kind`` message at plant time ``t`` (s)."""
        if self.closed:
            return
        try:
            self._log.write(_TOPIC[kind](self.loop), kind, {}, t=t or 0.0, data=data)
            self._dirty = True
            self._last_write = time.monotonic()
        except (OSError, ValueError) as e:
            self._fail(e)

    def sample(self, t: float, pv_data: bytes, mv_data: bytes) -> None:
        """One sample and its answer, as they crossed the wire."""
        self.write("pv_sample", pv_data, t)
        self.write("mv_command", mv_data, t)

    def flush(self) -> None:
        """Push everything written so far to the file (readable after a kill -9)."""
        if self.closed or not self._dirty:
            return
        try:
            self._log.flush()
            self._dirty = False
        except (OSError, ValueError) as e:
            self._fail(e)

    def flush_idle(self, idle: float = FLUSH_INTERVAL / 2) -> None:
        """Flush when nothing was written for ``idle`` s.  While messages keep coming
        the writer flushes by itself every :data:`FLUSH_INTERVAL`; this bounds the loss
        when they stop (a plant gone quiet, then a crash)."""
        if self._dirty and time.monotonic() - self._last_write >= idle:
            self.flush()

    def close(self) -> None:
        """Finish the file (summary and footer)."""
        if self.closed:
            return
        self.closed = True
        try:
            self._log.close()
        except (OSError, ValueError) as e:
            self.closed = False
            self._fail(e)
