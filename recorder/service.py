"""The continuous recorder: every message of a loop into rotating MCAP files.

    python -m recorder --loop NAME [--runs DIR] [--rotate-mb N] [--rotate-s S]
        [--listen ENDPOINTS] [--connect ENDPOINTS] [--zmode peer|client]
    python -m recorder --site FILE [--group NAME | --loops A,B] [--runs DIR]
        [--rotate-mb N] [--rotate-s S] [zenoh options]

``--site`` records several loops of a site file (:mod:`runtime.sitefile`) in this one
process: one subscriber and one set of files per loop, written by one thread.

Subscribes to ``ddc/<loop>/**``, checks each payload with the codec against the schema of
its key's message kind (:func:`schemas.keys.topic_of`) and writes every valid message to
``DIR/<loop>/continuous/<loop>-<YYYYmmdd-HHMMSS>.mcap`` (local time the file was opened;
``_002``, ``_003``... when several open in the same second) with
:class:`schemas.mcaplog.McapLog`: JSON Schema channels, ZSTD chunks, flushed at least
every 0.1 s of wall time -- also while the loop is quiet -- so a kill -9 loses at most
about that much.

* ``log_time`` is the message's simulated ``t``; a message without one (a set point, a
  status before the first sample) gets the latest ``t`` seen on the loop, so it sits in
  its place on the plant's time axis.
* A file is rotated -- closed with its summary and footer, the next one opened -- when a
  message arrives and the file has reached ``--rotate-mb`` MB (10^6 bytes; checked
  against what is on disk, so it overshoots by at most one flush interval of data) or
  has been open ``--rotate-s`` wall s.  So no file is empty, and a quiet loop's file
  stays open (flushed, readable) until the next message.  Each file's metadata ``recorder`` names its loop,
  its number in this run and the file before it; ``recorder_counts`` at close has the
  counters.
* A payload that does not decode is counted by reason (:data:`schemas.codec.CATEGORIES`)
  and skipped; a key that is not a published topic (``ddc/<loop>/alive/...``) is counted
  as ignored.  Neither is written.

One line on stderr per event (start, file opened, rotation, rejected payloads at most
once a second, stop).  Exit codes: 0 stopped by SIGTERM/SIGINT (the file closed
properly), 1 a runtime failure (Zenoh refused, the disk failed), 2 unusable arguments.
"""
from __future__ import annotations

import threading
import time
from collections import Counter
from pathlib import Path

from runtime.reporting import Rejections, logger
from runtime.session import drain
from schemas import codec, keys
from schemas.codec import WireError
from schemas.mcaplog import McapLog

#: Sleep when no message is waiting, wall s (the idle flush and rotation checks run then).
POLL = 0.02
#: Samples the subscriber's channel holds; when full, Zenoh stops reading this session's
#: link (backpressure on the recorder alone) instead of dropping samples.
CHANNEL = 65536
#: Fewest wall s between two log lines about rejected payloads (a flood stays readable).
REJECT_LOG_PERIOD = 1.0


say = logger("recorder")

#: The category of a payload whose handling raised (a bug on one odd message).
ERROR = "error"


class Recorder:
    """Writes decoded messages of one loop into rotated continuous MCAP files.

    Samples wait in the subscriber's Zenoh channel and one thread (:func:`run_recorders`) takes,
    decodes and writes them, so the files see the messages in arrival order.  No Python
    callback runs on Zenoh's threads: undeclaring at shutdown (which waits for running
    callbacks, and those for the GIL) cannot deadlock.

    Parameters
    ----------
    loop : str
        Loop name.
    runs : str or Path
        Runs directory; files go to ``runs/<loop>/continuous/``.
    rotate_bytes : float
        Size at which a file is rotated, bytes.
    rotate_s : float
        Wall time after which a non-empty file is rotated, s.
    flush_interval : float
        Longest wall time between flushes, s.
    """

    def __init__(self, loop: str, runs, rotate_bytes: float, rotate_s: float,
                 flush_interval: float = 0.1) -> None:
        self.loop = keys.check_loop(loop)
        self.dir = Path(runs) / loop / "continuous"
        self.rotate_bytes = float(rotate_bytes)
        self.rotate_s = float(rotate_s)
        self.flush_interval = flush_interval
        self.counters = Counter(received=0, written=0, rejected=0, ignored=0, files=0)
        # By key: a flood on one key does not hide the first bad message on another.
        self.rejections = Rejections((), (*codec.CATEGORIES, ERROR), REJECT_LOG_PERIOD)
        self.log: McapLog | None = None
        self._opened = 0.0
        self._t = 0.0                         # latest simulated t seen, s
        self._previous = ""

    # -- files ---------------------------------------------------------------------------

    def _next_path(self) -> Path:
        stem = f"{self.loop}-{time.strftime('%Y%m%d-%H%M%S')}"
        path, n = self.dir / f"{stem}.mcap", 1
        # '_' sorts after '.' and the number is padded, so files list in the order written.
        while path.exists():
            n += 1
            path = self.dir / f"{stem}_{n:03d}.mcap"
        return path

    def open(self) -> None:
        """Open the next file (the first one at start)."""
        path = self._next_path()
        self.counters["files"] += 1
        self.log = McapLog(path, flush_interval=self.flush_interval, metadata={"recorder": {
            "loop": self.loop, "file": self.counters["files"], "previous": self._previous,
            "opened": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "rotate_mb": self.rotate_bytes / 1e6, "rotate_s": self.rotate_s}})
        self._opened = time.monotonic()
        self._previous = path.name

    def close(self) -> str:
        """Close the current file with its summary and footer; returns a description."""
        log, self.log = self.log, None
        if log is None:
            return ""
        log.add_metadata("recorder_counts", {**self.counters, **{
            f"rejected_{k}": v for k, v in sorted(self._rejected().items())}})
        log.close()
        return f"{log.path} ({log.count} messages, {log.path.stat().st_size / 1e3:.1f} kB)"

    def _rotation_due(self) -> str | None:
        log = self.log
        if log is None or log.count == 0:
            return None
        if log.size >= self.rotate_bytes:
            return f"size {log.size / 1e3:.1f} kB >= {self.rotate_bytes / 1e3:g} kB"
        if time.monotonic() - self._opened >= self.rotate_s:
            return f"open {time.monotonic() - self._opened:.3g} s >= {self.rotate_s:g} s"
        return None

    def rotate_if_due(self) -> None:
        why = self._rotation_due()
        if why:
            closed = self.close()
            self.open()
            say(f"{self.loop}: rotated ({why}): closed {closed}; opened {self.log.path}")

    # -- the writer ----------------------------------------------------------------------

    def handle(self, key: str, data: bytes) -> None:
        """Decode one payload received on ``key`` and log it, or count why not."""
        self.counters["received"] += 1
        topic = keys.topic_of(key)
        if topic is None or topic[0] != self.loop:
            self.counters["ignored"] += 1
            return
        kind = topic[1]
        try:
            msg = codec.decode(kind, data, self.loop)
        except WireError as e:
            self._reject(key, e.category, e.reason)
            return
        t = msg.get("t")
        if t is None:
            t = self._t
        else:
            self._t = t
        self.rotate_if_due()
        # The payload as received: it decoded, so it is valid JSON of the schema.
        self.log.write(key, kind, msg, t=t, data=bytes(data))
        self.counters["written"] += 1

    def _reject(self, key: str, category: str, reason: str) -> None:
        self.counters["rejected"] += 1
        line = self.rejections.count(key, category, reason, time.monotonic())
        if line:
            say(f"{self.loop}: {line}")

    def _rejected(self) -> dict[str, int]:
        """Rejections by category, only those that happened."""
        return {k: n for k, n in self.rejections.by_category().items() if n}

    def drain(self, sub, limit: int = 4096) -> int:
        """Handle the samples waiting in ``sub`` (a channel subscriber), at most ``limit``
        (so a flood still lets the stop flag be seen); returns how many."""
        # An OSError is the disk's: fatal, said by the caller.
        return drain(sub, self.handle, lambda key, why: self._reject(key, ERROR, why),
                     limit, fatal=OSError)

    def summary(self) -> str:
        c = self.counters
        why = ", ".join(f"{k} {v}" for k, v in sorted(self._rejected().items()))
        return (f"{c['written']} messages written in {c['files']} file(s), "
                f"{c['rejected']} rejected{f' ({why})' if why else ''}, {c['ignored']} ignored")


def run_recorders(pairs, stop: threading.Event) -> None:
    """Drain every ``(recorder, subscriber)`` of ``pairs`` from this one thread until
    ``stop`` is set, flushing each also when its loop is quiet."""
    while not stop.is_set():
        busy = 0
        for rec, sub in pairs:
            busy += rec.drain(sub)
            rec.log.flush_due()
        if not busy:
            # sleep, not stop.wait(): the signal handler sets ``stop``, and Event.set
            # inside a signal handler can deadlock on a lock wait() holds.
            time.sleep(POLL)
