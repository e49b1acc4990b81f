"""The transient being recorded: its file, the pre-roll before it, the set point that
started it.

Every transient (and identification step test) gets one MCAP file
(:class:`controller.transient_log.TransientLog`) that opens with the last
:data:`PREROLL` samples at rest, then the set point that started it (as it crossed the
wire), then every message until the record ends.  The service writes its messages into
:attr:`Recorder.file` while one is open and hands the file to the fit when the record
ends.  No Zenoh here: samples and messages come in as the bytes that crossed the wire.
"""
from __future__ import annotations

from collections import deque

from schemas import codec

from .transient_log import TransientLog

__all__ = ["Recorder", "PREROLL", "STARTS", "ENDS"]

#: Samples at rest opening each record (and before a step test).
PREROLL = 20
#: Events that open a record, and those that end one (its record in the event).
STARTS = ("transient_started", "step_test_started")
ENDS = ("transient_done", "step_test_done")


def _record_end(ev: dict) -> float | None:
    """Plant time of the last sample in the record an ``ENDS`` event carries (s), or
    None for an empty record."""
    t = ev["transient"].t if ev["kind"] == "transient_done" else ev["record"][0]
    return t[-1] if len(t) else None


class Recorder:
    """The open transient file and what goes into it first.

    Parameters
    ----------
    runs : str or Path
        Runs directory (files go to ``runs/<loop>/``).
    loop : str
    units : dict
        ``pv_units`` and ``mv_units``, for the file's metadata.
    say : callable
        ``say(text)`` on a file given up (the loop goes on; counted in ``log_errors``).
    preroll : int
        Samples kept to open each file.

    A sample is ``(t, pv bytes, mv bytes)``: plant time in s, the PV sample and the MV
    command that answered it.  Not thread-safe: the service calls it under its lock.
    """

    def __init__(self, runs, loop: str, units: dict, say, preroll: int = PREROLL) -> None:
        self.runs, self.loop = runs, loop
        self.units = {"pv_units": units["pv_units"], "mv_units": units["mv_units"]}
        self._say = say
        self._preroll: deque = deque(maxlen=preroll)
        self._setpoint: bytes | None = None    # accepted, not yet in a file
        self.file: TransientLog | None = None  #: the record being written, or None
        self.counters = {"transients_aborted": 0, "log_errors": 0}

    # -- between records ----------------------------------------------------------------

    def remember(self, sample: tuple) -> None:
        """Keep ``sample`` for the pre-roll of the next file."""
        self._preroll.append(sample)

    @property
    def preroll_full(self) -> bool:
        """Whether a whole pre-roll at rest has been seen (a step test may start)."""
        return len(self._preroll) == self._preroll.maxlen

    def forget(self) -> None:
        """Drop the pre-roll (the mode logic starts afresh)."""
        self._preroll.clear()

    def setpoint(self, data: bytes) -> None:
        """A set point was accepted (``data``: as it crossed the wire); it goes into the
        file of the transient it starts, or of the one it replans."""
        self._setpoint = data

    # -- one record ---------------------------------------------------------------------

    @property
    def path(self):
        """The file being written (a Path), or None."""
        return None if self.file is None else self.file.path

    def open(self, r0: float, r: float | None, t: float) -> TransientLog:
        """Open the file of change ``r0 -> r`` starting at plant time ``t`` (s; ``r``
        None: a step test from PV ``r0``): the pre-roll, then the set point."""
        meta = {"transient": {"loop": self.loop, "r0": r0, "r": "" if r is None else r,
                              "controller": "timeopt-ddc", **self.units}}
        self.file = TransientLog(self.runs, self.loop, r0, r, metadata=meta,
                                 warn=self._file_failed)
        for sample in self._preroll:
            self.file.sample(*sample)
        if r is not None:
            # A change the mode logic started itself (the return after a step test)
            # has no set point message: the file gets one in the controller's name.
            sp = self._setpoint or codec.encode("setpoint", {
                "loop": self.loop, "seq": 0, "r": r, "t": t, "source": "controller"})
            self.file.write("setpoint", sp, t)
            self._setpoint = None
        return self.file

    def add(self, sample: tuple) -> bool:
        """Write ``sample`` into the open file, if there is one; whether there was."""
        if self.file is None:
            return False
        self.file.sample(*sample)
        return True

    def add_last(self, sample: tuple, ev: dict) -> bool:
        """Write ``sample`` into the open file if it is the last of the record that
        ``ev`` (one of :data:`ENDS`) ends; whether it was."""
        end = _record_end(ev)
        return end is not None and sample[0] == end and self.add(sample)

    def replanned(self, t: float) -> None:
        """The open transient was replanned at ``t`` by the set point accepted last."""
        if self.file is not None and self._setpoint:
            self.file.write("setpoint", self._setpoint, t)
            self._setpoint = None

    def take(self) -> TransientLog | None:
        """The record has ended: the file, flushed (its fit reads it back) and no
        longer written to; None if there was none.  The fit closes it."""
        lg, self.file = self.file, None
        if lg is not None:
            lg.flush()
        return lg

    def abort(self) -> bool:
        """Close the open file without a fit; whether there was one."""
        if self.file is None:
            return False
        self.counters["transients_aborted"] += 1
        self.file.close()
        self.file = None
        return True

    def flush(self) -> None:
        """Everything written so far to disk (readable after a kill -9)."""
        if self.file is not None:
            self.file.flush()

    def flush_idle(self) -> None:
        """Flush when nothing was written lately (:meth:`TransientLog.flush_idle`)."""
        if self.file is not None:
            self.file.flush_idle()

    def _file_failed(self, text: str) -> None:
        self.counters["log_errors"] += 1
        self._say(text)
