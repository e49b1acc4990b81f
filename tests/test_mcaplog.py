"""MCAP logs: round trip, bounded loss after kill -9, recovery to a valid file."""
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from schemas.mcaplog import McapLog, Tail, read_messages, read_metadata, read_record, recover


def write_loop(log, n, t0=0.0, dt=0.1, loop="L1"):
    for i in range(n):
        t = t0 + i * dt
        log.write("ddc/L1/pv", "pv_sample", {"loop": loop, "seq": i, "t": t, "pv": 0.5 + 0.001 * i})
        log.write("ddc/L1/mv", "mv_command", {"loop": loop, "seq": i, "t": t, "mv": 0.25 * (i % 4)})


def test_round_trip_schemas_and_record(tmp_path):
    p = tmp_path / "a.mcap"
    with McapLog(p, metadata={"loop": {"name": "L1"}}) as log:
        write_loop(log, 200)
    with open(p, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert summary.statistics.message_count == 400
    rec = read_record(p)
    assert np.array_equal(rec["seq"], np.arange(200))
    assert rec["t"] == pytest.approx(np.arange(200) * 0.1)
    assert rec["mv"][:4] == pytest.approx([0, 0.25, 0.5, 0.75])
    assert read_metadata(p) == {"loop": {"name": "L1"}}
    times = [m.log_time for m in read_messages(p, topics=["ddc/L1/pv"])]
    assert times == [round(i * 0.1 * 1e9) for i in range(200)]


def test_kill_minus_9_loses_at_most_the_flush_interval_and_recovers(tmp_path):
    p = tmp_path / "crash.mcap"
    script = textwrap.dedent(f"""
        import os, sys, time
        sys.path.insert(0, {os.getcwd()!r})
        from schemas.mcaplog import McapLog
        log = McapLog({str(p)!r}, flush_interval=0.1)
        i = 0
        while True:
            log.write("ddc/L1/pv", "pv_sample", {{"loop": "L1", "seq": i, "t": i * 0.01, "pv": 1.0}})
            log.write("ddc/L1/mv", "mv_command", {{"loop": "L1", "seq": i, "t": i * 0.01, "mv": 0.5}})
            if i == 0:
                print("started", flush=True)
            with open({str(tmp_path / 'count.tmp')!r}, "w") as f:
                f.write(str(i))
            os.replace({str(tmp_path / 'count.tmp')!r}, {str(tmp_path / 'count')!r})
            i += 1
            time.sleep(0.001)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        time.sleep(1.0)
        written_before = int((tmp_path / "count").read_text())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
    last = int((tmp_path / "count").read_text())
    rec = read_record(p)
    assert rec["seq"].size > 0 and np.array_equal(rec["seq"], np.arange(rec["seq"].size))
    # At ~1 ms per sample, 0.1 s of flush interval is ~100 samples (+ slack for a slow CI).
    assert last - rec["seq"][-1] <= 300, (last, rec["seq"][-1])
    assert written_before <= last
    out = tmp_path / "fixed.mcap"
    n = recover(p, out)
    assert n == len(list(read_messages(p)))
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()                    # a finished, indexed file
    assert summary.statistics.message_count == n
    with pytest.raises(ValueError):
        recover(out, out)


def _grown(src, dst, cuts):
    """Yield after writing each prefix ``src[:cut]`` to ``dst`` (a file being written)."""
    data = src.read_bytes()
    for cut in cuts:
        dst.write_bytes(data[:cut])
        yield cut


def test_tail_of_a_growing_file_gives_what_read_messages_gives(tmp_path):
    # One decoder serves both: a file followed while it grows, cut at arbitrary points
    # (inside the magic, a record's length, a chunk), yields every message once, in order.
    p = tmp_path / "a.mcap"
    with McapLog(p, flush_interval=1e9, metadata={"loop": {"name": "L1"}}) as log:
        for k in range(6):
            write_loop(log, 30, t0=3.0 * k)
            log.flush()
    whole = list(read_messages(p))
    size = p.stat().st_size
    rng = np.random.default_rng(7)
    cuts = [0, 3, 8, 9, 20] + sorted(rng.integers(21, size, 40).tolist()) + [size]
    grown = tmp_path / "grown.mcap"
    tail, got = Tail(grown), []
    for cut in _grown(p, grown, cuts):
        got += tail.poll()
        assert tail.finished == (cut == size)
    assert got == whole and len(got) == 360
    assert tail.poll() == []


def test_tail_and_read_messages_agree_on_a_crashed_file(tmp_path):
    p = tmp_path / "a.mcap"
    log = McapLog(p, flush_interval=1e9)
    write_loop(log, 50)
    log.flush()
    first = log.size
    write_loop(log, 50, t0=5.0)
    log.flush()
    cut = tmp_path / "cut.mcap"
    data = p.read_bytes()
    cut.write_bytes(data[:first + 100])              # inside the second chunk
    log.close()
    read = list(read_messages(cut))
    assert len(read) == 100                           # the first chunk's messages only
    tail = Tail(cut)
    assert tail.poll() == read and not tail.finished
    assert [m.topic for m in read_messages(cut, topics=["ddc/L1/mv"])] == ["ddc/L1/mv"] * 50


def test_tail_refuses_a_file_that_is_not_mcap(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"\x89MC")
    assert Tail(p).poll() == []                      # the magic is still being written
    p.write_bytes(b"not an mcap file")
    with pytest.raises(ValueError, match="not an MCAP file"):
        Tail(p).poll()


def test_record_mv_is_what_the_plant_held_when_it_says_so(tmp_path):
    """On a real-time clock an answer can arrive after the next sample: the plant holds
    the old MV a period longer and says so (mv_applied).  The record a refit reads must
    carry the MV the process got; without mv_applied, the command."""
    p = tmp_path / "late.mcap"
    cmds = [0.0, 0.0, 1.0, 1.0, 1.0, 0.5]
    held = {1: 0.0, 2: 0.0, 3: 0.0, 4: 1.0}            # seq 2's answer applied one late
    with McapLog(p) as log:
        for k, m in enumerate(cmds):
            pv = {"loop": "L1", "seq": k, "t": float(k), "pv": 0.1 * k}
            if k in held:
                pv["mv_applied"] = held[k]
            log.write("ddc/L1/pv", "pv_sample", pv)
            log.write("ddc/L1/mv", "mv_command", {"loop": "L1", "seq": k, "t": float(k), "mv": m})
    rec = read_record(p)
    # period k's MV: the next sample's mv_applied, else (no such field) the command.
    assert rec["mv"].tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 0.5]
