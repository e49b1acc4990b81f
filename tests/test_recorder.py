"""The continuous recorder as a real process over real Zenoh on loopback.

The recorder is a client of the test's router; the test's own client session publishes
valid and invalid payloads on ``ddc/<loop>/...`` and reads the files back.
"""
import json
import os
import re
import signal
import time

from mcap.reader import make_reader

from schemas import codec, keys
from schemas.mcaplog import is_complete, read_messages, read_metadata
from ddc import main as ddc
from zenoh_fixtures import client, router, services, wait_for  # noqa: F401

LOOP = "L1"


def start_recorder(services, router, client, runs, *extra):
    p = services.start("-m", "recorder", "--loop", LOOP, "--runs", str(runs),
                       *extra, *router.client_args)
    key = keys.alive(LOOP, "recorder")

    def alive():
        assert p.poll() is None, services.log(p)
        return any(r.ok is not None for r in client.liveliness().get(key, timeout=0.5))
    wait_for(alive, timeout=20, what="the recorder's liveliness token")
    return p


def files(runs):
    return sorted((runs / LOOP / "continuous").glob("*.mcap"))


def messages(runs):
    return [m for f in files(runs) for m in read_messages(f)]


def pv(i, t=None):
    return "pv", {"loop": LOOP, "seq": i, "t": i * 0.1 if t is None else t, "pv": 0.5 + 1e-3 * i}


def mv(i):
    return "mv", {"loop": LOOP, "seq": i, "t": i * 0.1, "mv": 0.25 * (i % 4), "mode": "BANG1"}


def put(zs, suffix, payload):
    data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    zs.put(f"ddc/{LOOP}/{suffix}", data)


VALID_EXTRA = [
    ("setpoint", {"loop": LOOP, "seq": 1, "r": 0.65}),                       # no t
    ("status/controller", {"loop": LOOP, "seq": 0, "t": None, "mode": "REGULATING",
                           "condition": "WAITING", "pv": None, "sp": None, "mv": None,
                           "counters": {}, "rejected": {k: dict.fromkeys(codec.CATEGORIES, 0)
                                                        for k in ("pv_sample", "setpoint")}}),
    ("event", {"loop": LOOP, "seq": 0, "t": 2.5, "kind": "transient_started", "r0": 0.5,
               "r": 0.65, "plan": {"t2": 1.0, "t4": 2.0, "t5": 2.5},
               "model": {"Kp": 1.0, "T": 20.0, "b": 0.5, "d": 0.1, "a": 0.0}}),
    ("fit", {"loop": LOOP, "seq": 0, "t": 3.0, "verdict": "accepted", "reason": "ok", "n": 40,
             "source": "refit", "adopted": True, "adoption": "adopted"}),
    ("model", {"loop": LOOP, "seq": 0, "t": 3.0, "direction": "both", "source": "refit",
               "model": {"Kp": 1.0, "T": 20.0, "b": 0.5, "d": 0.1, "a": 0.0}}),
]
# The wire contract is the schema files: these must be valid under them as they are now.
for _suffix, _msg in VALID_EXTRA:
    codec.decode(keys.topic_of(f"ddc/{LOOP}/{_suffix}")[1], json.dumps(_msg), LOOP)

INVALID = [
    ("pv", b"not json at all", "not_json"),
    ("pv", b'{"loop": "L1", "seq": 1, "t": 1.0}', "schema"),                 # no pv
    ("pv", b'{"loop": "L1", "seq": 1, "t": 1.0, "pv": NaN}', "non_finite"),
    ("mv", b'{"loop": "L2", "seq": 1, "t": 1.0, "mv": 0.5}', "wrong_loop"),
    ("event", b'{"loop": "L1", "seq": 1, "t": 1.0, "kind": "exploded"}', "schema"),
    ("mv", b"\xff\xfe", "not_json"),
]


def test_valid_messages_in_order_with_schemas_invalid_counted(services, router, client, tmp_path):
    p = start_recorder(services, router, client, tmp_path)
    sent = []
    for i in range(60):
        for suffix, msg in (pv(i), mv(i)):
            put(client, suffix, msg)
            sent.append((suffix, msg))
        if i % 10 == 5:                          # the others, interleaved with junk
            suffix, msg = VALID_EXTRA[(i // 10) % len(VALID_EXTRA)]
            put(client, suffix, msg)
            sent.append((suffix, msg))
            bad = INVALID[(i // 10) % len(INVALID)]
            put(client, bad[0], bad[1])
    for suffix, data, _ in INVALID:
        put(client, suffix, data)
    put(client, "bogus/topic", {"loop": LOOP})   # not a published topic: ignored
    for suffix, msg in VALID_EXTRA:
        put(client, suffix, msg)
        sent.append((suffix, msg))
    # The file is readable while it is written: everything is there within a flush.
    wait_for(lambda: len(messages(tmp_path)) >= len(sent), timeout=10, what="all messages")
    assert services.stop(p) == 0
    (f,) = files(tmp_path)
    assert re.fullmatch(rf"{LOOP}-\d{{8}}-\d{{6}}\.mcap", f.name)
    assert is_complete(f)
    with open(f, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary.statistics.message_count == len(sent)
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    for ch in summary.channels.values():
        sch = summary.schemas[ch.schema_id]
        assert sch.name == keys.topic_of(ch.topic)[1]
        assert json.loads(sch.data) == codec.schema(sch.name)
    got = list(read_messages(f))
    assert [(m.topic, m.msg) for m in got] == [(f"ddc/{LOOP}/{s}", m) for s, m in sent]
    last_t = 0.0
    for m in got:                                # simulated t, else the latest one seen
        last_t = m.msg["t"] if m.msg.get("t") is not None else last_t
        assert m.log_time == round(last_t * 1e9)
    n_bad = len(INVALID) + 6
    want = {}
    for i in range(60):
        if i % 10 == 5:
            cat = INVALID[(i // 10) % len(INVALID)][2]
            want[cat] = want.get(cat, 0) + 1
    for _, _, cat in INVALID:
        want[cat] = want.get(cat, 0) + 1
    counts = read_metadata(f)["recorder_counts"]
    assert int(counts["rejected"]) == n_bad and int(counts["ignored"]) == 1
    assert {k[len("rejected_"):]: int(v) for k, v in counts.items()
            if k.startswith("rejected_")} == want
    log = services.log(p)
    assert f"{len(sent)} messages written in 1 file(s), {n_bad} rejected" in log
    assert "Traceback" not in log


def test_rotation_by_size_every_file_complete(services, router, client, tmp_path):
    p = start_recorder(services, router, client, tmp_path, "--rotate-mb", "0.01")
    n = 2500
    for i in range(n):
        put(client, *pv(i))
        if i % 100 == 99:
            time.sleep(0.03)                     # a few flushes, so the size is seen
    wait_for(lambda: len(messages(tmp_path)) >= n, timeout=10, what="all samples")
    assert services.stop(p) == 0
    fs = files(tmp_path)
    assert len(fs) >= 3, [f.stat().st_size for f in fs]
    seqs = []
    for k, f in enumerate(fs, start=1):
        assert is_complete(f), f
        with open(f, "rb") as fh:                # indexed read: summary and footer work
            reader = make_reader(fh)
            count = reader.get_summary().statistics.message_count
            seqs += [json.loads(m.data)["seq"] for _, _, m in reader.iter_messages()]
        assert count > 0
        meta = read_metadata(f)["recorder"]
        assert int(meta["file"]) == k and meta["previous"] == (fs[k - 2].name if k > 1 else "")
    assert seqs == list(range(n))                # nothing lost or doubled at a rotation
    assert services.log(p).count("rotated (size") == len(fs) - 1    # at a message: none empty


def test_rotation_by_wall_time(services, router, client, tmp_path):
    p = start_recorder(services, router, client, tmp_path, "--rotate-s", "0.25")
    for i in range(12):
        put(client, *pv(i))
        time.sleep(0.1)
    wait_for(lambda: len(messages(tmp_path)) >= 12, timeout=10, what="all samples")
    assert services.stop(p) == 0
    fs = files(tmp_path)
    assert len(fs) >= 3 and all(is_complete(f) for f in fs)
    assert [m.msg["seq"] for m in messages(tmp_path)] == list(range(12))
    assert services.log(p).count("rotated (open") == len(fs) - 1


def test_kill_9_loses_at_most_a_flush_and_recover_makes_it_valid(services, router, client,
                                                                 tmp_path, capsys):
    p = start_recorder(services, router, client, tmp_path)
    for i in range(5):
        put(client, *pv(i))
    # A quiet loop is flushed too: the few samples reach the disk without more traffic.
    wait_for(lambda: len(messages(tmp_path)) == 5, timeout=5, what="the idle flush")
    sent_at = []
    i = 5
    end = time.monotonic() + 1.5
    while time.monotonic() < end:
        put(client, *pv(i))
        sent_at.append((i, time.monotonic()))
        i += 1
        time.sleep(0.002)
    os.kill(p.pid, signal.SIGKILL)
    killed = time.monotonic()
    p.wait(5)
    (f,) = files(tmp_path)
    assert not is_complete(f)
    seqs = [m.msg["seq"] for m in read_messages(f)]
    assert seqs == list(range(len(seqs)))
    # Everything sent more than a flush (0.1 s) + delivery slack before the kill is in.
    # (0.4 s of slack: on an idle machine the newest sample on disk is 0.10-0.11 s old,
    # but a loaded CI machine can stall the recorder for a while.)
    must = [s for s, t in sent_at if t < killed - 0.1 - 0.4]
    assert must and seqs[-1] >= must[-1], (seqs[-1], must[-1], i)
    out = tmp_path / "fixed.mcap"
    assert ddc(["log", "recover", str(f), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"recovered {len(seqs)} messages" in text and "incomplete" in text
    with open(out, "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count == len(seqs)
    assert is_complete(out)


def test_bad_arguments_one_line_exit_2(services, tmp_path):
    for argv in (["--loop", "bad loop"], ["--rotate-mb", "0"],
                 ["--loop", "L1", "--rotate-s", "x"]):
        p = services.start("-m", "recorder", *argv)
        assert p.wait(20) == 2
        log = services.log(p).strip()
        assert len(log.splitlines()) == 1 and "error" in log, log
