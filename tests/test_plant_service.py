"""The plant simulator service over real Zenoh on loopback, in a real subprocess.

Each test starts ``python -m plant_sim`` listening on a free 127.0.0.1 port and a
test-side Zenoh peer (scouting off) that connects to it and plays the controller.  Every
process and session is ended in a ``finally``.
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import jsonschema
import numpy as np
from scipy.stats import theilslopes
import pytest

from runtime import session
from schemas import codec, keys

ROOT = Path(__file__).resolve().parents[1]
LOOP = "t1"
DT = 0.005                       # the normalized plant's sample period, s

PV_SCHEMA = jsonschema.Draft202012Validator(codec.schema("pv_sample"))
STATUS_SCHEMA = jsonschema.Draft202012Validator(codec.schema("plant_status"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PlantProc:
    def __init__(self, proc, endpoint, log):
        self.proc, self.endpoint, self._log = proc, endpoint, log

    def output(self) -> str:
        self._log.flush()
        self._log.seek(0)
        return self._log.read().decode(errors="replace")


@contextmanager
def plant_process(*args, plant="normalized", listen=True):
    ep = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "plant_sim", "--plant", plant, "--loop", LOOP,
           *(["--listen", ep] if listen else []), *map(str, args)]
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        yield PlantProc(proc, ep, log)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        log.close()


@contextmanager
def zsession(endpoint):
    zs = session.open_session(session.Settings("peer", [], [endpoint]))
    try:
        yield zs
    finally:
        zs.close()


class Controller:
    """A trivial controller: answers PV samples with ``policy(sample)`` (None: silence;
    a tuple: the writer's ``(mv, mode, fallback)``).

    Records every PV sample and plant status with its arrival time (monotonic, s).
    ``before_answer(sample, put)`` may send other payloads first (fuzzing).  A sample
    whose seq was answered already is not answered again.
    """

    def __init__(self, zs, policy, before_answer=None):
        self.policy, self.before_answer = policy, before_answer
        self.samples, self.statuses, self.answered = [], [], {}
        self.puts = 0
        self.cond = threading.Condition()
        self.errors = []
        self._write = codec.mv_command_encoder(LOOP)
        self.pub = zs.declare_publisher(keys.mv(LOOP))
        self._subs = [zs.declare_subscriber(keys.pv(LOOP), self._on_pv),
                      zs.declare_subscriber(keys.plant_status(LOOP), self._on_status)]

    def put(self, payload: bytes) -> None:
        self.puts += 1
        self.pub.put(payload)

    def _on_pv(self, sample):
        try:
            m = codec.decode("pv_sample", sample.payload.to_bytes(), LOOP)
            PV_SCHEMA.validate(m)
            with self.cond:
                self.samples.append((time.monotonic(), m))
                self.cond.notify_all()
            if m["seq"] in self.answered:
                return
            mv = self.policy(m)
            if mv is None:
                return
            if self.before_answer is not None:
                self.before_answer(m, self.put)
            args = mv if isinstance(mv, tuple) else (mv,)
            self.answered[m["seq"]] = args[0]
            self.put(self._write(m["seq"], m["t"], *args))
        except Exception as e:            # surfaced by the test, not lost in a thread
            if "session closed" not in str(e):    # a late sample during teardown
                self.errors.append(repr(e))

    def _on_status(self, sample):
        try:
            m = codec.decode("plant_status", sample.payload.to_bytes(), LOOP)
            STATUS_SCHEMA.validate(m)
            with self.cond:
                self.statuses.append((time.monotonic(), m))
                self.cond.notify_all()
        except Exception as e:
            self.errors.append(repr(e))

    def wait(self, pred, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout)

    def last_status(self):
        return self.statuses[-1][1] if self.statuses else None

    def status_where(self, pred, timeout: float, after: float = -math.inf):
        """First status (arrival, msg) arrived after ``after`` (monotonic s) satisfying
        ``pred`` within ``timeout`` s."""
        found = []

        def check():
            found[:] = [(w, s) for w, s in self.statuses if w > after and pred(s)][:1]
            return bool(found)
        return found[0] if self.wait(check, timeout) else None

    def fresh(self):
        """Samples that are not re-sends."""
        return [m for _, m in self.samples if not m.get("resent")]


def describe(zs, payload=None):
    replies = list(zs.get(keys.plant_describe(LOOP), timeout=5.0, payload=payload))
    assert replies and replies[0].ok is not None, replies
    return codec.decode("plant_description", replies[0].ok.payload.to_bytes(), LOOP)


def in_process_plant():
    from plant_sim.catalog import make_plant

    p = make_plant("normalized")
    p.reset(p.steady_mv(p.scenario.r0))
    return p


def _assert_replays_in_process(fresh: list[dict], mvs: dict[int, float]) -> int:
    """The samples ``fresh`` are bit for bit those of the plant simulated in this process
    with the same MVs (``mvs[k]`` answering sample k); how many steps saturated."""
    plant = in_process_plant()
    assert fresh[0]["pv"] == plant.pv and "mv_applied" not in fresh[0]
    saturated = 0
    for k in range(len(fresh) - 1):
        pv = plant.step(DT, mvs[k])
        s = fresh[k + 1]
        assert s["pv"] == pv, k
        assert s["t"] == plant.t
        assert s["mv_applied"] == min(max(mvs[k], 0.0), 1.0)
        assert s["saturated"] is plant.saturated
        saturated += plant.saturated
    return saturated


# -- (a) lockstep ------------------------------------------------------------------------

# Complexity above 15 by count only: its branches are assertions' `and`s, wait
# predicates and comprehensions over the samples of one run, read in order.
def test_lockstep_exchange_every_sample_once_in_order_and_exact():
    n = 500
    mvs = {k: 0.5 + 0.8 * math.sin(k / 7.0) for k in range(n)}   # saturates both ways
    with plant_process("--mode", "lockstep", "--duration", n * DT,
                       "--status-period", 0.2) as p, zsession(p.endpoint) as zs:
        # The sample at the end of the duration is the last: nothing answers it.
        ctl = Controller(zs, lambda m: mvs[m["seq"]] if m["seq"] < n else None)
        assert ctl.wait(lambda: any(s["condition"] == "stopped" for _, s in ctl.statuses),
                        30), p.output()
        assert p.proc.wait(10) == 0, p.output()
    assert not ctl.errors
    seqs = [m["seq"] for _, m in ctl.samples]
    fresh = ctl.fresh()
    assert [m["seq"] for m in fresh] == list(range(n + 1))      # once each, in order
    dup = [m for _, m in ctl.samples if m.get("resent")]
    assert all(m["seq"] in seqs for m in dup) and len(dup) <= 3  # only start-up re-sends
    t = np.array([m["t"] for m in fresh])
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(np.diff(t), DT, rtol=0, atol=1e-12)
    assert t[0] == 0.0

    saturated = _assert_replays_in_process(fresh, mvs)
    assert saturated > 50

    final = ctl.last_status()
    assert final["condition"] == "stopped"
    c = final["counters"]
    assert c["samples"] == n + 1 and c["mv_accepted"] == n and c["saturated"] == saturated
    assert c["mv_received"] == ctl.puts == n and c["mv_stale"] == 0
    assert sum(final["rejected"].values()) == 0


def test_client_mode_through_a_router_with_noise():
    # A session opened in router mode is a real Zenoh router; plant and controller are
    # both clients of it.  The noisy plant matches an in-process one with the same seed.
    n, noise, seed = 100, 0.01, 12345
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = session.open_session(session.Settings("router", [ep], []))
    try:
        with plant_process("--zmode", "client", "--connect", ep, "--noise", noise,
                           "--seed", seed, "--duration", n * DT, "--status-period", 0.2,
                           listen=None) as p:
            zs = session.open_session(session.Settings("client", [], [ep]))
            try:
                ctl = Controller(zs, lambda m: 0.9 if m["seq"] < n else None)
                assert ctl.wait(lambda: len(ctl.fresh()) > 10, 20), p.output()
                d = describe(zs)
                assert d["noise_sd"] == noise and d["seed"] == seed and "noise_sd" not in d["extra"]
                assert ctl.wait(lambda: ctl.statuses and
                                ctl.last_status()["condition"] == "stopped", 20), p.output()
                assert p.proc.wait(10) == 0
            finally:
                zs.close()
    finally:
        router.close()
    from plant_sim.noise import Disturbed

    plant = Disturbed(in_process_plant(), noise_sd=noise, seed=seed)
    fresh = ctl.fresh()
    assert [m["seq"] for m in fresh] == list(range(n + 1))
    assert fresh[0]["pv"] == plant.pv
    pvs = [plant.step(DT, 0.9) for _ in range(n)]
    assert [m["pv"] for m in fresh[1:]] == pvs
    assert np.std(np.diff(pvs)) > noise                   # the noise is really there


# -- (b) hostile MV payloads -------------------------------------------------------------

def _good(seq, t=0.0, mv=0.5, loop=LOOP, **extra):
    return {"loop": loop, "seq": seq, "t": t, "mv": mv, **extra}


def bad_payloads(rng, seq):
    """One hostile payload of each category for the pending ``seq`` (category, bytes)."""
    g = _good(seq)
    text = json.dumps(g)
    junk = bytes(rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8))
    nest = int(rng.integers(2000, 30000))
    not_json = [b"\xff" + junk, b"", b"{'mv': 0.5}", text[:-1].encode(),
                (text + "x").encode(), text.encode("utf-16"), b"[" * nest + b"]" * nest,
                b"{" * 70000, b"\x00", b"nul", json.dumps({**g, "pad": "x" * 70000}).encode()]
    non_finite = [text.replace('"mv": 0.5', f'"mv": {lit}').encode()
                  for lit in ("NaN", "Infinity", "-Infinity", "1e400", "-1e999", "9" * 400)]
    non_finite += [text.replace('"t": 0.0', '"t": Infinity').encode(),
                   json.dumps({**g, "x": 0}).replace('"x": 0', '"x": NaN').encode()]
    schema = [json.dumps(x).encode() for x in (
        _good(seq, mv="0.5"), _good(seq, mv=True), _good(seq, mv=None), _good(seq, mv=[0.5]),
        _good(seq, mv={}), {k: v for k, v in g.items() if k != "mv"},
        {k: v for k, v in g.items() if k != "seq"}, _good(seq, extra=1), _good(-1),
        _good(seq + 0.5), _good(2**60), _good(seq, loop=5), _good(seq, loop="bad loop"),
        _good(seq, loop="x" * 100), _good(seq, mode="TURBO"), _good(seq, mode=1), [g], 0.5,
        "mv", _good(seq, mv=[[[[[[[[]]]]]]]]), _good(seq, mv="9" * 10000), _good(seq, t=-1),
        _good(seq, nested={"a": {"b": [1, 2, {"c": None}]}}), _good(seq, loop="t1\n"))]
    schema.append(b"[" * 200 + b"]" * 200)
    wrong_loop = [json.dumps(_good(seq, loop=lp)).encode() for lp in ("t2", "T1", "t1_", "x")]
    cats = {"not_json": not_json, "non_finite": non_finite, "schema": schema,
            "wrong_loop": wrong_loop}
    cat = str(rng.choice(list(cats), p=[0.3, 0.2, 0.4, 0.1]))
    items = cats[cat]
    return cat, items[int(rng.integers(0, len(items)))]


# Complexity above 15 by count only: its branches are assertions' `and`s, wait
# predicates and comprehensions over the samples of one run, read in order.
def test_hostile_mv_payloads_are_counted_and_never_applied(rng):
    total_bad = 3000
    sent = dict.fromkeys(codec.CATEGORIES, 0)
    extra = {"stale": 0}
    state = {"left": total_bad}

    def before_answer(m, put):
        k = min(state["left"], int(rng.integers(0, 7)))
        for _ in range(k):
            cat, payload = bad_payloads(rng, m["seq"])
            sent[cat] += 1
            put(payload)
        state["left"] -= k
        if m["seq"] and rng.random() < 0.2:       # a valid command for an old sample
            put(codec.encode("mv_command", _good(m["seq"] - 1, m["t"], 1.0)))
            extra["stale"] += 1

    mv_of = lambda m: 0.3 if (m["seq"] // 25) % 2 else 0.7           # noqa: E731
    with plant_process("--mode", "lockstep", "--status-period", 0.2,
                       "--mv-timeout", 30) as p, zsession(p.endpoint) as zs:
        answer_until = [10**9]
        ctl = Controller(zs, lambda m: mv_of(m) if m["seq"] < answer_until[0] else None,
                         before_answer)
        assert ctl.wait(lambda: state["left"] == 0, 60), (state, p.output())
        answer_until[0] = ctl.fresh()[-1]["seq"] + 20
        assert ctl.wait(lambda: ctl.fresh()[-1]["seq"] >= answer_until[0], 20)
        final = ctl.status_where(lambda s: s["counters"]["mv_received"] == ctl.puts, 10)
        assert final is not None, (ctl.puts, ctl.last_status(), p.output())
        st = final[1]
        assert p.proc.poll() is None, p.output()          # still running
        d = describe(zs)
        assert d["name"] == "normalized" and d["seq"] == ctl.fresh()[-1]["seq"]
        assert describe(zs, payload=b"\xff garbage query")["seq"] == d["seq"]
    assert not ctl.errors, ctl.errors[:3]
    assert sum(sent.values()) == total_bad
    assert all(v > 100 for v in sent.values()), sent
    assert st["rejected"] == sent
    c = st["counters"]
    assert c["mv_stale"] == extra["stale"]
    assert c["mv_accepted"] == len(ctl.answered)
    assert c["mv_received"] == total_bad + extra["stale"] + len(ctl.answered)
    assert st["last_reject"]
    # Nothing hostile was applied: every step held exactly the MV answered for it.
    fresh = ctl.fresh()
    assert [m["seq"] for m in fresh] == list(range(len(fresh)))
    for m in fresh[1:]:
        assert m["mv_applied"] == ctl.answered[m["seq"] - 1]


# -- (c) MV timeout ----------------------------------------------------------------------

def _assert_stalled_not_hung(ctl: Controller, zs, stop_at: int) -> None:
    """Stalled at sample ``stop_at``, not hung: the queryable answers and the pending
    sample is re-sent, exactly as first sent, while simulated time stands still."""
    d = describe(zs)
    assert d["condition"] == "mv_timeout" and d["seq"] == stop_at
    assert ctl.wait(lambda: sum(m.get("resent", False) and m["seq"] == stop_at
                                for _, m in ctl.samples) >= 2, 5)
    time.sleep(0.3)
    assert max(m["seq"] for _, m in ctl.samples) == stop_at     # time did not move
    first = next(m for _, m in ctl.samples if m["seq"] == stop_at)
    for _, m in ctl.samples:                 # a re-send repeats the sample exactly
        if m["seq"] == stop_at:
            assert {**m, "resent": True} == {**first, "resent": True}
    assert first["mv_applied"] == 0.7


# Complexity above 15 by count only: its branches are assertions' `and`s, wait
# predicates and comprehensions over the samples of one run, read in order.
@pytest.mark.parametrize("failsafe", [None, 0.1])
def test_lockstep_stall_holds_reports_and_resumes(failsafe):
    timeout = 0.5
    stop_at = 50
    fs = [] if failsafe is None else ["--failsafe", failsafe]
    with plant_process("--mode", "lockstep", "--mv-timeout", timeout,
                       "--status-period", 0.2, *fs) as p, zsession(p.endpoint) as zs:
        resumed = threading.Event()
        ctl = Controller(zs, lambda m: 0.7 if m["seq"] < stop_at
                         else (0.4 if resumed.is_set() else None))
        assert ctl.wait(lambda: any(m["seq"] == stop_at for _, m in ctl.samples), 20)
        t_stop = next(w for w, m in ctl.samples if m["seq"] == stop_at)
        got = ctl.status_where(lambda s: s["condition"] == "mv_timeout", 5)
        assert got is not None, p.output()
        w, st = got
        assert timeout - 0.05 <= w - t_stop <= timeout + 1.0, w - t_stop
        if failsafe is None:
            assert st["mv_source"] == "hold" and st["mv"] == 0.7
        else:
            assert st["mv_source"] == "failsafe" and st["mv"] == failsafe
        assert st["counters"]["stalls"] == 1 and st["counters"]["timeouts"] == 1
        assert st["counters"]["samples"] == stop_at + 1 and st["t"] == pytest.approx(stop_at * DT)
        _assert_stalled_not_hung(ctl, zs, stop_at)
        resumed.set()                            # the next re-send is answered: resume
        assert ctl.wait(lambda: max(m["seq"] for _, m in ctl.samples) >= stop_at + 20, 5)
        assert ctl.status_where(lambda s: s["condition"] == "running"
                                and s["counters"]["samples"] > stop_at + 1, 5)
        fresh = ctl.fresh()
        assert [m["seq"] for m in fresh] == list(range(len(fresh)))
        assert fresh[stop_at + 1]["mv_applied"] == 0.4
    assert not ctl.errors


def test_realtime_timeout_goes_to_failsafe_and_back():
    # An MV timeout of 1.5 s, far from the realtime default (0.5 s), so the window below
    # tells the configured one from the default even with a loaded host's slack.
    with plant_process("--mode", "realtime", "--speed", 50, "--dt", 0.2, "--mv-timeout", 1.5,
                       "--failsafe", 0.2, "--status-period", 0.2) as p, \
            zsession(p.endpoint) as zs:
        answering = threading.Event()
        answering.set()
        ctl = Controller(zs, lambda m: 0.7 if answering.is_set() else None)
        assert ctl.wait(lambda: sum(m.get("mv_applied") == 0.7 for _, m in ctl.samples) > 50,
                        20), p.output()
        # A stall of a loaded host before this may already have timed out once: count
        # from here, and look only at what came after the answers stopped.
        ctl.wait(lambda: ctl.statuses and ctl.statuses[-1][1]["condition"] == "running", 3)
        before = ctl.last_status()["counters"]["timeouts"]
        answering.clear()
        t_stop = time.monotonic()
        assert ctl.wait(lambda: any(w > t_stop and m.get("mv_applied") == 0.2
                                    for w, m in ctl.samples), 5)
        w_fs = next(w for w, m in ctl.samples if w > t_stop and m.get("mv_applied") == 0.2)
        assert 1.5 - 0.05 <= w_fs - t_stop <= 1.5 + 1.0, w_fs - t_stop
        st = ctl.status_where(lambda s: s["condition"] == "mv_timeout", 3, after=t_stop)[1]
        assert st["mv_source"] == "failsafe" and st["mv"] == 0.2
        assert st["counters"]["timeouts"] == before + 1 and st["counters"]["stalls"] == 0
        n_before = len(ctl.samples)
        assert ctl.wait(lambda: len(ctl.samples) > n_before + 20, 2)   # time runs on
        answering.set()
        t_resume = time.monotonic()
        assert ctl.wait(lambda: any(w > t_resume and m.get("mv_applied") == 0.7
                                    for w, m in ctl.samples), 3)
        assert ctl.status_where(lambda s: s["condition"] == "running"
                                and s["counters"]["timeouts"] >= before + 1
                                and s["mv_source"] == "controller", 3, after=t_resume)
    assert not ctl.errors


# -- (d) shutdown ------------------------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_ends_cleanly_and_quickly(sig):
    with plant_process("--mode", "lockstep", "--status-period", 0.2) as p, \
            zsession(p.endpoint) as zs:
        ctl = Controller(zs, lambda m: None)
        assert ctl.wait(lambda: ctl.statuses and ctl.samples, 20), p.output()
        alive = list(zs.liveliness().get(keys.alive(LOOP, "plant"), timeout=5.0))
        assert alive and alive[0].ok is not None
        t0 = time.monotonic()
        p.proc.send_signal(sig)
        assert p.proc.wait(5) == 0, p.output()
        assert time.monotonic() - t0 < 3.0
        assert ctl.wait(lambda: ctl.last_status()["condition"] == "stopped", 2)
        assert "Traceback" not in p.output()


def test_bad_arguments_exit_2_with_one_line():
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = subprocess.run([sys.executable, "-m", "plant_sim", "--plant", "nope", "--loop", LOOP,
                        "--listen", ep], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "unknown plant" in r.stderr


@pytest.mark.parametrize("argv,words", [
    ([], "--plant and --loop are required"),
    (["--plant", "normalized", "--loop", "a/b"], "invalid loop name"),
    (["--plant", "normalized", "--loop", "t1", "--mode", "fast"], "invalid choice"),
    (["--plant", "normalized", "--loop", "t1", "--speed", "-1"], "--speed"),
    (["--plant", "normalized", "--loop", "t1", "--dt", "nan"], "--dt"),
    (["--plant", "normalized", "--loop", "t1", "--listen", "127.0.0.1:7447"], "endpoint"),
    (["--plant", "normalized", "--loop", "t1", "--zmode", "client", "--listen",
      "tcp/127.0.0.1:1"], "client does not listen"),
    (["--plant", "normalized", "--loop", "t1", "--failsafe", "2"], "outside the MV limits"),
    (["--plant", "normalized", "--loop", "t1", "--r0", "3"], "no MV"),
    (["--plant", "normalized", "--loop", "t1", "--seed", "x"], "--seed"),
    (["--plant", "normalized", "--loop", "t1", "--config", "/nonexistent.json"], "cannot read"),
])
def test_bad_arguments_in_process(argv, words, capsys):
    from plant_sim.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1 and "Traceback" not in err


def test_config_file(tmp_path, capsys):
    from plant_sim.cli import main

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"plant": "normalized", "loop": "t1", "speeed": 2}))
    assert main(["--config", str(bad)]) == 2
    assert "unknown key 'speeed'" in capsys.readouterr().err
    bad.write_text(json.dumps({"plant": "normalized", "loop": "t1", "overrides": {"T": -1}}))
    assert main(["--config", str(bad)]) == 2
    assert "plant normalized" in capsys.readouterr().err
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"plant": "sopdt", "loop": "cfg", "mode": "realtime",
                                "speed": 10, "dt": 0.01, "duration": 0.5,
                                "overrides": {"T": 2.0},
                                "listen": [f"tcp/127.0.0.1:{free_port()}"]}))
    # Options on the command line win over the file; 0.05 s of wall time, then exit 0.
    t0 = time.monotonic()
    assert main(["--config", str(good), "--loop", "t1"]) == 0
    assert time.monotonic() - t0 < 5
    assert "sopdt on loop t1 (realtime, dt 0.01 s, speed 10)" in capsys.readouterr().err


# -- (e) realtime ------------------------------------------------------------------------

def test_realtime_rate_and_deadline_report():
    speed, dt, duration = 50.0, 0.2, 200.0        # 250 samples/s for 4 s of wall time
    with plant_process("--mode", "realtime", "--speed", speed, "--dt", dt,
                       "--duration", duration, "--status-period", 0.5) as p, \
            zsession(p.endpoint) as zs:
        ctl = Controller(zs, lambda m: 0.6)
        assert ctl.wait(lambda: ctl.statuses and ctl.last_status()["condition"] == "stopped",
                        30), p.output()
        assert p.proc.wait(10) == 0
    samples = ctl.samples
    seqs = [m["seq"] for _, m in samples]
    # The plant's clock runs from its start, so the controller may join a little after
    # the first samples; from then on it gets every one, once, in order.
    # (Joined within 2.4 s, so that at least 1.6 s of wall time measures the rate.)
    assert seqs == list(range(seqs[0], int(duration / dt) + 1)) and seqs[0] < 600
    t = np.array([m["t"] for _, m in samples])
    np.testing.assert_allclose(np.diff(t), dt, atol=1e-9)
    wall = np.array([w for w, _ in samples])
    # The rate as the median slope of wall time against plant time (Theil-Sen): a stall
    # of the loaded host delays a few arrivals, which the plant's absolute deadlines then
    # catch up, and must not pass for a wrong speed; the ends alone would.
    slope = theilslopes(wall, t)[0]
    assert 1 / slope == pytest.approx(speed, rel=0.1), 1 / slope
    assert (len(wall) - 1) / (wall[-1] - wall[0]) == pytest.approx(speed / dt, rel=0.5)
    st = ctl.last_status()
    assert isinstance(st["counters"]["missed_deadlines"], int)
    assert st["counters"]["missed_deadlines"] >= 0 and st["max_lateness"] >= 0
    assert st["speed"] == speed and st["mode"] == "realtime"
    assert sum(m.get("mv_applied") == 0.6 for _, m in samples) > 0.8 * len(samples)
    assert not ctl.errors


# -- (e) many plants in one process ------------------------------------------------------

class _FailsAt:
    """A plant whose PV turns NaN after ``n`` steps (a model that blew up)."""

    def __init__(self, plant, n):
        self._p, self._n = plant, n

    def __getattr__(self, name):
        return getattr(self._p, name)

    def step(self, dt, mv):
        self._n -= 1
        pv = self._p.step(dt, mv)
        return math.nan if self._n < 0 else pv


class _HostedControllers:
    """Trivial controllers of ``loops`` on ``client``: answer every PV sample with 0.55
    (h1 every 5th one period late), keep the arrivals (wall s, seq) and last status."""

    def __init__(self, client, loops):
        self.arrivals = {lp: [] for lp in loops}
        self.last_status = {}
        self._writers = {lp: codec.mv_command_encoder(lp) for lp in loops}
        self._pubs = {lp: client.declare_publisher(keys.mv(lp)) for lp in loops}
        self._subs = [client.declare_subscriber(keys.pv(lp), self._on_pv(lp)) for lp in loops]
        self._subs += [client.declare_subscriber(keys.plant_status(lp), self._on_status(lp))
                       for lp in loops]

    def _on_pv(self, lp):
        def cb(sample):
            m = codec.decode("pv_sample", sample.payload.to_bytes(), lp)
            self.arrivals[lp].append((time.monotonic(), m["seq"]))
            # h1 answers every 5th sample one period late: the next sample is out.
            if lp == "h1" and m["seq"] % 5 == 0:
                time.sleep(0.025)
            self._pubs[lp].put(self._writers[lp](m["seq"], m["t"], 0.55))
        return cb

    def _on_status(self, lp):
        def cb(sample):
            self.last_status[lp] = codec.decode("plant_status", sample.payload.to_bytes(), lp)
        return cb


# Complexity above 15 by count only: its branches are assertions' `and`s, wait
# predicates and comprehensions over the samples of one run, read in order.
def test_hosted_plants_are_phased_isolated_and_keep_latency_histograms():
    """run_plants: realtime plants of one process tick phased over the period; one plant
    failing stops that loop only; late MVs are counted; the histograms add up."""
    from plant_sim.catalog import make_plant
    from plant_sim.config import PlantServiceConfig
    from plant_sim.service import PlantService, run_plants
    from plant_sim.timing import LATENCY_BINS

    ep = f"tcp/127.0.0.1:{free_port()}"
    zs = session.open_session(session.Settings("peer", [ep], []))
    client = session.open_session(session.Settings("peer", [], [ep]))
    loops = ["h0", "h1", "h2"]
    try:
        services = []
        for i, lp in enumerate(loops):
            p = make_plant("normalized")
            p.reset(0.5)
            if lp == "h2":
                p = _FailsAt(p, 30)
            services.append(PlantService(p, zs, PlantServiceConfig(
                loop=lp, mode="realtime", dt=0.02, status_period=0.2), 0.5))
        ctl = _HostedControllers(client, loops)
        arrivals, last_status = ctl.arrivals, ctl.last_status
        time.sleep(0.5)                                   # subscriptions in place
        stop = threading.Event()
        th = threading.Thread(target=run_plants, args=(services, stop))
        th.start()
        time.sleep(2.5)
        stop.set()
        th.join(5)
        assert not th.is_alive()
        time.sleep(0.3)
        h0, h1, h2 = services
        assert h2.fatal and "non-finite" in h2.fatal
        assert h0.fatal is None and h1.fatal is None
        assert h0.counters["samples"] >= 100 and h2.counters["samples"] <= 32
        assert last_status["h2"]["condition"] == "stopped"
        # Phasing: h1's samples come about a third of a period after h0's.
        t0 = dict((s, w) for w, s in arrivals["h0"])
        lags = [w - t0[s] for w, s in arrivals["h1"][10:60] if s in t0]
        assert 0.004 < float(np.median(lags)) < 0.010, np.median(lags)
        # Late answers are counted; histograms total the steps and the in-time MVs.
        st0, st1 = last_status["h0"], last_status["h1"]
        # (h0 answers at once, but a stall of the machine makes its MVs late: 5 % of
        # them, and one for each step the plant itself started more than a period late,
        # a stall's catch-up, which no answer can meet.)
        assert st1["counters"]["mv_late"] >= 10
        assert st0["counters"]["mv_late"] <= (0.05 * st0["counters"]["samples"]
                                              + st0["counters"]["missed_deadlines"]), st0
        assert st1["counters"]["mv_late"] > st0["counters"]["mv_late"]
        for st in (st0, st1):
            assert len(st["lateness_hist"]) == len(LATENCY_BINS)
            assert sum(st["lateness_hist"]) == st["counters"]["samples"] - 1
            in_time = st["counters"]["mv_accepted"] - st["counters"]["mv_late"]
            assert sum(st["mv_latency_hist"]) == in_time
    finally:
        for s in services:
            s.close()
        client.close()
        zs.close()
