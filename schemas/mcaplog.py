"""MCAP logs of the wire messages: write with bounded loss, read back, recover.

Every message is logged as JSON on an MCAP channel whose topic is the Zenoh key it
crossed (``ddc/<loop>/pv`` ...) and whose schema is the message's JSON Schema from
``schemas/`` (encoding ``jsonschema``), so Foxglove opens a file and plots any field.

* **Times.**  ``log_time`` is the plant's simulated time ``t`` (ns), the axis a control
  engineer reads a transient against; ``publish_time`` is the wall clock (ns since the
  epoch) when the message was logged.
* **Chunks** are ZSTD-compressed.  The writer closes the open chunk and flushes the file
  at least every ``flush_interval`` s of wall time (default 0.1 s), so a kill -9 loses at
  most that much: everything up to the last flush stream-reads back.
* A file left unfinished by a crash has no summary or footer; :func:`read_messages`
  reads it up to the last complete chunk, and :func:`recover` writes a valid copy.
  :func:`is_complete` tells the two apart; :class:`Tail` follows a file while it is being
  written (``ddc log follow``).
"""
from __future__ import annotations

import io
import json
import os
import struct
import time
from pathlib import Path
from typing import Iterator, NamedTuple

import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .codec import schema

__all__ = ["McapLog", "LogMessage", "read_messages", "recover", "read_record", "PROFILE",
           "MAGIC", "is_mcap", "is_complete", "Tail"]

PROFILE = "timeopt-ddc"
#: The 8 bytes an MCAP file starts and (when finished) ends with.
MAGIC = b"\x89MCAP0\r\n"
#: Largest chunk before it is closed anyway (bytes, uncompressed).
CHUNK_SIZE = 256 * 1024


class LogMessage(NamedTuple):
    topic: str
    kind: str
    msg: dict
    log_time: int        # simulated time, ns
    publish_time: int    # wall time, ns since the epoch


class McapLog:
    """An MCAP file being written.

    Parameters
    ----------
    path : str or Path
        The file (its folder is created).  Written in place: a crash leaves a partial
        but readable file.
    flush_interval : float
        Longest wall-clock time (s) between flushes to the file.
    metadata : dict, optional
        ``{name: {key: str}}`` records written at the start (loop, plant, model...).
    clock : callable
        Wall clock for the flush policy (``time.monotonic``; injectable for tests).
    """

    def __init__(self, path, flush_interval: float = 0.1, metadata: dict | None = None,
                 clock=time.monotonic) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self._w = Writer(self._f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="timeopt-ddc")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._clock = clock
        self._interval = float(flush_interval)
        self._last_flush = clock()
        self._dirty = False
        self.count = 0
        self.closed = False
        for name, data in (metadata or {}).items():
            self._w.add_metadata(name, {k: str(v) for k, v in data.items()})
        # The header on disk at once: a reader of a new file sees an MCAP file, not nothing.
        self.flush()

    def _channel(self, topic: str, kind: str) -> int:
        key = (topic, kind)
        if key not in self._channels:
            if kind not in self._schemas:
                self._schemas[kind] = self._w.register_schema(
                    kind, "jsonschema", json.dumps(schema(kind)).encode())
            self._channels[key] = self._w.register_channel(topic, "json", self._schemas[kind])
        return self._channels[key]

    def write(self, topic: str, kind: str, msg: dict, t: float | None = None,
              data: bytes | None = None) -> None:
        """Log ``msg`` (a valid message of ``kind``) on ``topic`` at simulated time ``t``
        (s; default ``msg["t"]``).  ``data``: the already-encoded payload, if at hand."""
        if self.closed:
            raise ValueError(f"{self.path} is closed")
        if t is None:
            t = msg.get("t")
            t = 0.0 if t is None else t             # controller_status may carry t: null
        payload = data if data is not None else json.dumps(msg, separators=(",", ":")).encode()
        self._w.add_message(self._channel(topic, kind), log_time=int(round(t * 1e9)),
                            data=payload, publish_time=time.time_ns(), sequence=self.count)
        self.count += 1
        self._dirty = True
        now = self._clock()
        if now - self._last_flush >= self._interval:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to the OS (readable after a kill -9)."""
        self._w.flush()
        self._last_flush = self._clock()
        self._dirty = False

    def flush_due(self) -> bool:
        """Flush if messages have waited ``flush_interval`` s or more; True if it did.

        :meth:`write` flushes only when a message arrives, so a writer whose input
        pauses calls this periodically to keep the kill -9 loss bounded."""
        if self._dirty and not self.closed and self._clock() - self._last_flush >= self._interval:
            self.flush()
            return True
        return False

    @property
    def size(self) -> int:
        """Bytes written to the file so far, bytes (the open chunk not included)."""
        return self._f.tell()

    def add_metadata(self, name: str, data: dict) -> None:
        """Write a metadata record ``name`` (values as strings) now, e.g. at close."""
        if self.closed:
            raise ValueError(f"{self.path} is closed")
        self._w.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        """Write the summary and footer (a complete, indexed file)."""
        if not self.closed:
            self._w.finish()
            self._f.close()
            self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# What a stream of records can end in: a cut in a record's length (the stream reader's
# short read then fails in ``struct``), inside a chunk (its short data fails in
# ``zstandard``), or bytes that are not a record at all.
_CUT = (McapError, EOFError, ValueError, OSError, AssertionError, struct.error,
        zstandard.ZstdError)


def _stream(f, skip_magic: bool):
    """Records of the open file ``f`` in file order (chunks decompressed), stopping
    quietly where they stop being whole: the stream reader needs no footer or summary."""
    try:
        yield from StreamReader(f, skip_magic=skip_magic).records
    except _CUT:
        return


def _records(path):
    """Records of ``path`` in file order, up to the truncated tail of a crashed file."""
    with open(path, "rb") as f:
        yield from _stream(f, skip_magic=False)


class _Decoder:
    """Records, in file order, to :class:`LogMessage`: the one decoder of reading and
    tailing.

    A message names its channel, a channel its schema, each by an id defined by an
    earlier record, so the decoder keeps those it has seen.  A message on an unknown
    channel, or whose data is not JSON, is skipped.

    Parameters
    ----------
    topics : iterable of str, optional
        Only messages on these topics (default all).

    Attributes
    ----------
    finished : bool
        The footer has been seen: the writer closed the file.
    """

    def __init__(self, topics=None) -> None:
        self._schemas: dict[int, str] = {}
        self._channels: dict[int, tuple[str, str]] = {}
        self._wanted = set(topics) if topics else None
        self.finished = False

    def take(self, rec) -> LogMessage | None:
        """The message ``rec`` holds, or None (another record, or one skipped)."""
        if isinstance(rec, Message):       # first: nearly every record is one
            where = self._channels.get(rec.channel_id)
            if where is None or (self._wanted is not None and where[0] not in self._wanted):
                return None
            try:
                msg = json.loads(rec.data)
            except ValueError:
                return None
            return LogMessage(where[0], where[1], msg, rec.log_time, rec.publish_time)
        if isinstance(rec, Schema):
            self._schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            self._channels[rec.id] = (rec.topic, self._schemas.get(rec.schema_id, ""))
        elif isinstance(rec, Footer):
            self.finished = True
        return None


def read_messages(path, topics=None) -> Iterator[LogMessage]:
    """Every readable message of ``path`` in file order, also from a file cut short by
    a crash (everything up to its last flush).  ``topics``: only these."""
    decoder = _Decoder(topics)
    for rec in _records(path):
        m = decoder.take(rec)
        if m is not None:
            yield m


def is_mcap(path) -> bool:
    """True if ``path`` starts with the MCAP magic (OSError if it cannot be read)."""
    with open(path, "rb") as f:
        return f.read(len(MAGIC)) == MAGIC


def is_complete(path) -> bool:
    """True if ``path`` ends with a footer and the closing magic: finished by its writer
    (a crashed file, or one still being written, has neither)."""
    tail = 1 + 8 + 20 + len(MAGIC)             # opcode, length, footer body, magic
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < len(MAGIC) + tail:
            return False
        f.seek(-tail, os.SEEK_END)
        b = f.read(tail)
    return (b[0] == Opcode.FOOTER and int.from_bytes(b[1:9], "little") == 20
            and b[-len(MAGIC):] == MAGIC)


def _whole_records(data: bytes, start: int) -> int:
    """Where the whole records of ``data`` from ``start`` end (each record: opcode,
    8-byte length, body); a footer ends them too."""
    end = start
    while end + 9 <= len(data):
        op, n = data[end], int.from_bytes(data[end + 1:end + 9], "little")
        if end + 9 + n > len(data):
            break
        end += 9 + n
        if op == Opcode.FOOTER:
            break
    return end


class Tail:
    """Follow an MCAP file while it grows, like ``tail -f``.

    Each :meth:`poll` reads what was appended since the last one, hands the complete
    records to the stream reader and keeps the position after the last of them, so a
    record being written (a chunk half on disk) is read at a later poll, never twice.

    Parameters
    ----------
    path : str or Path
        The file; it need not be complete (nor, at the first polls, even exist whole).

    Attributes
    ----------
    finished : bool
        The footer has been read: the writer closed the file.
    """

    def __init__(self, path) -> None:
        self.path = Path(path)
        self._pos = 0
        self._decoder = _Decoder()

    @property
    def finished(self) -> bool:
        return self._decoder.finished

    def poll(self) -> list[LogMessage]:
        """Messages appended since the last poll, in file order.

        Raises
        ------
        ValueError
            The file does not start with the MCAP magic.
        OSError
            It cannot be read.
        """
        if self.finished:
            return []
        with open(self.path, "rb") as f:
            f.seek(self._pos)
            data = f.read()
        start = 0
        if self._pos == 0:
            if len(data) < len(MAGIC) and MAGIC.startswith(data):
                return []                  # the magic is still being written
            if data[:len(MAGIC)] != MAGIC:
                raise ValueError(f"{self.path} is not an MCAP file")
            start = len(MAGIC)
        end = _whole_records(data, start)
        if end == start:
            return []
        out = []
        # A corrupt record ends this batch; the position still moves past it.
        for rec in _stream(io.BytesIO(data[start:end]), skip_magic=True):
            m = self._decoder.take(rec)
            if m is not None:
                out.append(m)
        self._pos += end
        return out


def read_metadata(path) -> dict:
    """``{name: {key: value}}`` metadata records of ``path``."""
    return {r.name: dict(r.metadata) for r in _records(path) if isinstance(r, Metadata)}


def recover(src, dst, last=None) -> int:
    """Write to ``dst`` a complete MCAP copy of everything readable in ``src``, then
    whatever ``last(out, t_last)`` writes to it (``t_last``: the plant time of the last
    message copied, s; a closing event, say).

    Returns the number of messages copied.  ``dst`` must differ from ``src``."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("recover needs a different output file")
    meta = read_metadata(src)
    tmp = dst.with_suffix(dst.suffix + ".part")
    n, t_last = 0, 0.0
    with McapLog(tmp, flush_interval=1e9, metadata=meta) as out:
        for m in read_messages(src):
            out.write(m.topic, m.kind, m.msg, t=m.log_time / 1e9)
            n, t_last = n + 1, max(t_last, m.log_time / 1e9)
        if last is not None:
            last(out, t_last)
    os.replace(tmp, dst)
    return n


def read_record(path, loop: str | None = None) -> dict:
    """The sampled loop record of a log: ``t``, ``mv``, ``pv`` arrays (the MV held from
    each PV sample until the next) plus the other messages by kind.

    PV samples and MV commands are joined on ``seq``; a sample whose MV is missing (the
    last one of a crashed file, say) is dropped.  Samples are returned in ``seq`` order
    with duplicates (re-sent samples) removed.  The MV of a period is what the plant
    says it held (the next sample's ``mv_applied``) where it says so, else the command:
    on a real-time clock a late answer is applied late, or a clipped one clipped, and a
    refit must see the input the process got, not the one that was asked for.
    """
    pv, mv, held, other = {}, {}, {}, {}
    for m in read_messages(path):
        if loop is not None and m.msg.get("loop") not in (None, loop):
            continue
        if m.kind == "pv_sample":
            pv.setdefault(m.msg["seq"], (m.msg["t"], m.msg["pv"]))
            if "mv_applied" in m.msg:
                held.setdefault(m.msg["seq"] - 1, m.msg["mv_applied"])
        elif m.kind == "mv_command":
            mv[m.msg["seq"]] = m.msg["mv"]
        else:
            other.setdefault(m.kind, []).append(m.msg)
    seqs = sorted(s for s in pv if s in mv)
    import numpy as np                     # only here: a writer or a follower needs none
    return {"seq": np.array(seqs, dtype=int),
            "t": np.array([pv[s][0] for s in seqs], dtype=float),
            "pv": np.array([pv[s][1] for s in seqs], dtype=float),
            "mv": np.array([held.get(s, mv[s]) for s in seqs], dtype=float),
            "messages": other}
