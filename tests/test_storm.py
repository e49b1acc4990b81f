"""A storm of set-point requests (issue 12, item 6a): 1,000 requests/s for 10 s from four
client processes against a real-time ``ddc up`` site.

Independent truth is what the clients counted themselves: every request they sent is
answered (refusals and invalid ones are answers), the supervisor's own counters agree,
the controller kept answering every PV sample (its pv_received against mv_sent, and the
plant's samples against the MVs it took), and the controller ends at the set point of
the last accepted reply by the supervisor's seq.

Run as a program (``python tests/test_storm.py ENDPOINT LOOP ...``) this module is one
storm client; it prints one JSON object of what it sent and got.
"""
import json
import os
import re
import subprocess
import sys
import threading
import time

import pytest

from plant_sim.timing import LATENCY_BINS
from runtime.session import Settings, open_session
from schemas import codec, keys
from cli_fixtures import ddc
from zenoh_fixtures import ROOT, free_port, wait_for

LOOP = "S"
CLIENTS, RATE, SECONDS = 4, 250.0, 10.0     # 4 x 250/s x 10 s = 10,000 requests
INVALID_EVERY = 10                          # one request in ten is not a valid one
# The second-order plant (dt 0.1 s) at 4x: a sample every 25 ms of wall time.
SPEED = 4.0
UP = ["--plant", "second-order", "--loop", LOOP, "--speed", f"{SPEED:g}",
      "--model", "1.3,28,0.3,0.2"]
SAMPLES_PER_S = SPEED / 0.1                 # speed / dt


def _invalid(i: int) -> tuple[bytes | None, str]:
    """The ``i``-th kind of bad request: payload and the reply's expected category."""
    kinds = [(b"not json", "not_json"),
             (json.dumps({"loop": LOOP, "r": "high"}).encode(), "schema"),
             (json.dumps({"loop": "elsewhere", "r": 0.6}).encode(), "wrong_loop"),
             (None, "no_payload"),
             (codec.encode("setpoint_request", {"loop": LOOP, "r": 50.0}), "infeasible")]
    return kinds[i % len(kinds)]


def client_main(endpoint: str, loop: str, ident: int, rate: float, seconds: float,
                start: float) -> dict:
    """Send ``rate * seconds`` requests at ``rate`` per s from wall time ``start`` (epoch
    s), each answered by a callback; what was sent and answered, with latencies in s."""
    zs = open_session(Settings("client", connect=[endpoint]))
    key = keys.supervisor_request(loop)
    lock = threading.Lock()
    sent: dict[str, tuple[float, str | None]] = {}
    got: dict[str, dict] = {}
    late: list[float] = []

    def on_reply(rid):
        def cb(reply):
            now = time.monotonic()
            with lock:
                msg = codec.decode("setpoint_reply", reply.ok.payload.to_bytes(), loop)
                got[rid] = {"status": msg["status"], "category": msg.get("category"),
                            "reason": msg.get("reason"), "seq": msg.get("seq"), "r": msg.get("r"),
                            "latency": now - sent[rid][0], "want": sent[rid][1]}
        return cb
    n = int(round(rate * seconds))
    time.sleep(max(0.0, start - time.time()))
    t0 = time.monotonic()
    for i in range(n):
        due = t0 + i / rate
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        else:
            late.append(-wait)
        rid = f"c{ident}-{i}"
        if i % INVALID_EVERY == INVALID_EVERY - 1:
            payload, want = _invalid(i // INVALID_EVERY)
        else:
            # Distinct valid set points, so the one in force names its request.
            r = round(0.52 + 0.16 * ((i * 7919 + ident * 104729) % 10007) / 10007, 6)
            payload, want = codec.encode("setpoint_request", {
                "loop": loop, "r": r, "request_id": rid, "source": f"storm {ident}"}), None
        with lock:
            sent[rid] = (time.monotonic(), want)
        zs.get(key, on_reply(rid), payload=payload, timeout=10.0)
    took = time.monotonic() - t0
    end = time.monotonic() + 12.0
    while time.monotonic() < end:
        with lock:
            if len(got) == len(sent):
                break
        time.sleep(0.05)
    with lock:
        out = {"client": ident, "sent": len(sent), "seconds": took,
               "behind_max": max(late, default=0.0), "replies": list(got.values())}
    zs.close()
    return out


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))


#: The supervisor's Zenoh transmit queue at its smallest, waiting 1 us before dropping: a
#: publication that may be dropped under load is then dropped at once, not 1 run in 10.
SMALL_QUEUE = ("{transport: {link: {tx: {queue: {size: {data: 1}, "
               "congestion_control: {drop: {wait_before_drop: 1}}}}}}}")


@pytest.fixture(params=[0.0, 5.0], ids=["no-lockout-small-queue", "lockout-5s"])
def site(tmp_path, request):
    """A ``ddc up`` site whose supervisor has a ramp lock-out of ``request.param`` plant s
    (5 s: 1.25 s of wall time, so most valid requests are refused as too soon and the
    last accepted one is followed by many refused ones); without one, the supervisor's
    transmit queue is the smallest (:data:`SMALL_QUEUE`)."""
    state = tmp_path / "state"
    port = free_port()
    extra = f"--lockout={request.param:g}"
    if not request.param:
        (tmp_path / "small-queue.json5").write_text(SMALL_QUEUE)
        extra += f" --zenoh-config={tmp_path / 'small-queue.json5'}"
    code, out, err = ddc("up", "--state", str(state), "--port", str(port), *UP,
                          f"--supervisor-args={extra}", env=_env(), cwd=ROOT)
    assert code == 0, out + err
    try:
        yield state, f"tcp/127.0.0.1:{port}", request.param
    finally:
        ddc("down", "--state", str(state), env=_env(), cwd=ROOT)


class _Latest:
    """The latest status of each kind on the loop, from a subscription."""

    def __init__(self, zs) -> None:
        self.msgs: dict[str, dict] = {}
        self.count = {"controller_status": 0, "plant_status": 0, "supervisor_status": 0}
        self._subs = [zs.declare_subscriber(k(LOOP), self._cb(kind)) for k, kind in (
            (keys.controller_status, "controller_status"), (keys.plant_status, "plant_status"),
            (keys.supervisor_status, "supervisor_status"))]

    def _cb(self, kind):
        def cb(sample):
            self.msgs[kind] = codec.decode(kind, sample.payload.to_bytes(), LOOP)
            self.count[kind] += 1
        return cb

    def __getitem__(self, kind: str) -> dict | None:
        return self.msgs.get(kind)


def _unseen(state, replies: list[dict]) -> str:
    """The accepted set points the controller's log does not name (seq order)."""
    logged = set(re.findall(r"\(seq (\d+)\)", (state / "logs" / "controller.log").read_text()))
    missing = sorted(r["seq"] for r in replies
                     if r["status"] == "accepted" and str(r["seq"]) not in logged)
    return f"{len(missing)} set points not in the controller's log: {missing[:10]}"


def _percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def test_a_storm_of_setpoint_requests_is_answered_and_the_last_accepted_wins(site, tmp_path):
    state, endpoint, lockout = site
    zs = open_session(Settings("client", connect=[endpoint]))
    try:
        latest = _Latest(zs)
        wait_for(lambda: (c := latest["controller_status"]) and c["mode"] == "REGULATING"
                 and (s := latest["supervisor_status"]) and s["condition"] == "ready"
                 and latest["plant_status"], 30, 0.05, "the loop ready")
        before = {k: latest[k] for k in ("controller_status", "plant_status", "supervisor_status")}
        counted = dict(latest.count)
        start = time.time() + 1.5            # every client's session open by then
        procs = [subprocess.Popen([sys.executable, __file__, endpoint, LOOP, str(i), str(RATE),
                                   str(SECONDS), repr(start)], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, env=_env())
                 for i in range(CLIENTS)]
        results = []
        for p in procs:
            out, err = p.communicate(timeout=60)
            assert p.returncode == 0, err
            results.append(json.loads(out))
        during = dict(latest.count)          # statuses up to the storm's end (and before)
        # Statuses made after the storm, once the set points still in flight (behind the
        # last replies) have reached the controller; if some never do, the checks below
        # say which.
        seqs = {k: latest[k]["seq"] for k in before}
        accepted = sum(r["status"] == "accepted" for res in results for r in res["replies"])
        got = before["controller_status"]["counters"]["setpoints_received"] + accepted
        try:
            wait_for(lambda: all(latest[k]["seq"] >= seqs[k] + 2 for k in seqs) and
                     latest["controller_status"]["counters"]["setpoints_received"] >= got,
                     15, 0.05, "statuses after the storm")
        except AssertionError:
            pass
        after = {k: latest[k] for k in before}
    finally:
        zs.close()
    replies = [r for res in results for r in res["replies"]]
    sent = sum(res["sent"] for res in results)
    by_status = {}
    for r in replies:
        by_status[r["status"]] = by_status.get(r["status"], 0) + 1
    lat = [r["latency"] for r in replies]
    print(f"\nstorm: {sent} sent, {len(replies)} answered {by_status}; latency p50 "
          f"{1e3 * _percentile(lat, 0.5):.2f} ms, p99 {1e3 * _percentile(lat, 0.99):.2f} ms, "
          f"max {1e3 * max(lat):.1f} ms; client pacing behind at most "
          f"{max(res['behind_max'] for res in results) * 1e3:.1f} ms")
    assert sent == CLIENTS * RATE * SECONDS
    # Every service kept saying how it is (status periods 1 s) through the storm.
    said = {k: during[k] - counted[k] for k in during}
    print(f"statuses during the storm: {said}")
    assert all(n >= 0.5 * SECONDS for n in said.values()), said
    for res in results:                                     # none lost, per client
        assert len(res["replies"]) == res["sent"], (res["client"], res["sent"], len(res["replies"]))
    # The bad ones were answered as what they are; the valid ones accepted, or refused
    # as too soon under a lock-out, or while the controller said BAD: on a loaded 2-core
    # host the plant's samples can stop for the PV timeout (0.1 s here), and refusing
    # then is right, but only if the controller's watchdog did trip.
    trips = (after["controller_status"]["counters"]["watchdog_trips"]
             - before["controller_status"]["counters"]["watchdog_trips"])
    busy = 0
    for r in replies:
        if r["want"] is not None:
            assert r["category"] == r["want"], r
        elif r["status"] != "accepted" and r["category"] == "controller_busy":
            assert trips > 0 and "BAD" in r["reason"], (trips, r)
            busy += 1
        elif r["status"] != "accepted":
            assert lockout and r["category"] == "lockout", r
    print(f"watchdog trips during the storm: {trips}; valid requests refused as BAD: {busy}")
    if lockout:                       # one change per lock-out (the storm may run long)
        lasted = max(SECONDS, max(res["seconds"] for res in results))
        assert 2 <= by_status["accepted"] <= 1 + 1.5 * lasted * SPEED / lockout, by_status
    # The supervisor counted what the clients counted.
    b, a = before["supervisor_status"]["counters"], after["supervisor_status"]["counters"]
    assert a["requests"] - b["requests"] == sent
    assert a["accepted"] - b["accepted"] == by_status["accepted"]
    assert a["published"] - b["published"] == by_status["accepted"]
    # The last accepted request wins.
    last = max((r for r in replies if r["status"] == "accepted"), key=lambda r: r["seq"])
    ctl = after["controller_status"]
    assert ctl["sp"] == last["r"], (ctl["sp"], last)
    assert after["supervisor_status"]["last_setpoint"]["seq"] == last["seq"]
    # The controller answered every PV sample, in time.
    cb, ca = before["controller_status"]["counters"], ctl["counters"]
    pv, mv = ca["pv_received"] - cb["pv_received"], ca["mv_sent"] - cb["mv_sent"]
    pb, pa = before["plant_status"]["counters"], after["plant_status"]["counters"]
    samples = pa["samples"] - pb["samples"]
    taken, late = pa["mv_accepted"] - pb["mv_accepted"], pa["mv_late"] - pb["mv_late"]
    received = ca["setpoints_received"] - cb["setpoints_received"]
    hist = [x - y for x, y in zip(after["plant_status"]["lateness_hist"],
                                  before["plant_status"]["lateness_hist"])]
    print(f"controller: {pv} PV samples, {mv} MVs sent, {received} set points received; "
          f"plant: {samples} samples, {taken} MVs taken, {late} late; step lateness "
          f"histogram {hist} (up to {LATENCY_BINS} s)")
    assert received == by_status["accepted"], _unseen(state, replies)   # every one reached it
    assert samples >= 0.8 * SECONDS * SAMPLES_PER_S      # the plant's clock ran
    assert abs(mv - pv) <= 2 and abs(taken - samples) <= 2, (pv, mv, taken, samples)
    # Answered in time mostly, even on a loaded machine; no step of the plant a second late.
    assert late <= 0.5 * samples, (late, samples)
    assert hist[-1] == 0 and LATENCY_BINS[-2] == 1.0, hist
    # Every request is in the supervisor's request log.
    lines = (state / "requests" / f"{LOOP}.jsonl").read_text().splitlines()
    assert len(lines) == b["requests"] + sent

if __name__ == "__main__":
    ep, lp, ident, rate, seconds, start = sys.argv[1:7]
    print(json.dumps(client_main(ep, lp, int(ident), float(rate), float(seconds), float(start))))
