"""Plant benchmarks: codec cost, in-process steps/s, and the lockstep loop over Zenoh
against a bare Zenoh ping-pong measured in the same run.

Run: ``python -m bench.plant_bench [--rounds N] [--seconds S]`` (also part of
``python -m bench``).

* **codec**: ``codec.decode`` of one PV sample, beside ``json.loads`` + ``jsonschema``
  (the generic validator the hot path cannot afford).  Target: well under 20 us.
* **in-process**: ``Plant.step`` calls per second for every catalogue plant (an MV
  square wave inside the limits), no I/O.
* **Zenoh** (two processes on loopback, peer mode, scouting off): the bench process is
  the responder in each case and counts the messages it answers during a fixed window
  after a warm-up:

  - *bare ping-pong*: a pinger process publishes a 100-byte payload, the bench echoes
    the bytes back, the pinger sends the next when the echo arrives;
  - *ping-pong + codec*: the same, but both ends decode and write messages as the plant
    and a controller do (isolates the plant's own step from the codec);
  - *plant lockstep*: ``python -m plant_sim --mode lockstep`` and the bench as a trivial
    controller (decode the PV sample, answer its seq with an MV).

  Rounds alternate between the cases so load from elsewhere hits them alike; the median
  and the best round are reported (on a busy machine the best is the least disturbed).
  Target (issue 3): plant lockstep >= 80 % of the bare ping-pong.
* **pinned placements** (Linux): the three cases again with both processes on one CPU,
  then on two different CPUs, so that where the scheduler puts them cannot vary
  between cases (it is most of a round trip's cost on a virtual machine).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time

LOOP = "bench"
TARGET_RATIO = 0.80
_PY = sys.executable
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_port() -> int:
    """A TCP port on 127.0.0.1 free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- in-process -----------------------------------------------------------------------

def inprocess_rates(seconds: float = 0.3) -> list[dict]:
    """Steps per second of every catalogue plant."""
    from plant_sim.catalog import make_plant, plant_names

    rows = []
    for name in plant_names():
        p = make_plant(name)
        lo, hi = p.mv_min, p.mv_max
        m0 = p.steady_mv(p.scenario.r0)
        m0 = 0.5 * (lo + hi) if m0 is None else m0
        a, b = m0 + 0.1 * (hi - m0), m0 - 0.1 * (m0 - lo)
        dt, n, i = p.scenario.dt, 0, 0
        t0 = time.perf_counter()
        while True:
            for i in range(i, i + 50):
                p.step(dt, a if i % 40 < 20 else b)
            n += 50
            el = time.perf_counter() - t0
            if el >= seconds:
                break
        rows.append({"name": f"in-process step: {name}", "value": n / el, "unit": "steps/s",
                     "us": el / n * 1e6})
    return rows


# -- codec ------------------------------------------------------------------------------

def codec_costs(n: int = 20000) -> list[dict]:
    """Decode cost of one PV sample: the codec, and json + jsonschema as the baseline."""
    import json

    from schemas import codec

    data = codec.pv_sample_encoder("t1")(123456, 617.25, 0.5123456789012345, 0.61234, False)

    def per_call(fn) -> float:
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best = min(best, (time.perf_counter() - t0) / n)
        return best

    ours = per_call(lambda: codec.decode("pv_sample", data, "t1"))
    rows = [{"name": "codec.decode(pv_sample), per sample", "value": ours * 1e6, "unit": "us",
             "target": 20.0}]
    try:
        import jsonschema
    except ImportError:                   # a dev dependency only
        return rows
    v = jsonschema.Draft202012Validator(codec.schema("pv_sample"))
    ref = per_call(lambda: v.validate(json.loads(data)))
    rows[0].update(baseline=ref * 1e6, baseline_name="json.loads + jsonschema validate")
    return rows


# -- the pinger (a subprocess) ----------------------------------------------------------

def _pinger(endpoint: str, with_codec: bool) -> None:
    """Publish pings, send the next when the echo comes back, until killed."""
    from runtime import session
    from schemas import codec, keys

    zs = session.open_session(session.Settings("peer", [endpoint], []))
    pub = zs.declare_publisher(keys.pv(LOOP))
    write = codec.pv_sample_encoder(LOOP)
    payload = write(1, 1.0, 0.5123456789012345, 0.6, False)
    state = {"seq": 0, "pongs": 0}

    def on_pong(sample):
        state["pongs"] += 1
        if with_codec:
            m = codec.decode("mv_command", sample.payload.to_bytes(), LOOP)
            state["seq"] = s = m["seq"] + 1
            pub.put(write(s, s * 0.005, 0.5123456789012345, m["mv"], False))
        else:
            pub.put(payload)

    zs.declare_subscriber(keys.mv(LOOP), on_pong)
    while not pub.matching_status.matching:
        time.sleep(0.005)
    # One ping in flight; re-send the first until an echo shows the exchange is up.
    while state["pongs"] == 0:
        pub.put(write(0, 0.0, 0.5) if with_codec else payload)
        time.sleep(0.2)
    threading.Event().wait()


# -- the responder (this process) -------------------------------------------------------

class _Responder:
    """Answer every message on ddc/<LOOP>/pv; count those inside the window."""

    def __init__(self, endpoint: str, kind: str, warmup: float, seconds: float) -> None:
        from runtime import session
        from schemas import codec, keys

        self.kind, self.warmup, self.seconds = kind, warmup, seconds
        self.count, self.done = 0, threading.Event()
        self.t_start = self.t_end = None
        self._decode = codec.decode
        self._write = codec.mv_command_encoder(LOOP)
        self.zs = session.open_session(session.Settings("peer", [], [endpoint]))
        self.pub = self.zs.declare_publisher(keys.mv(LOOP))
        self.sub = self.zs.declare_subscriber(keys.pv(LOOP), self._on)

    def _on(self, sample) -> None:
        now = time.perf_counter()
        if self.t_start is None:
            self.t_start = now + self.warmup
            self.t_end = self.t_start + self.seconds
        if now >= self.t_end:
            self.done.set()
            return                      # stop answering: the other side stalls
        if now >= self.t_start:
            self.count += 1
        if self.kind == "bare":
            self.pub.put(sample.payload)
        else:
            m = self._decode("pv_sample", sample.payload.to_bytes(), LOOP)
            self.pub.put(self._write(m["seq"], m["t"], 0.6 if m["seq"] % 40 < 20 else 0.4))

    def close(self) -> None:
        self.zs.close()


def _pinned(cpu: int | None, module: str, *args: str) -> list[str]:
    """The command running ``python -m module args`` (on CPU ``cpu`` only, if given)."""
    if cpu is None:
        return [_PY, "-m", module, *args]
    pin = ("import os, runpy, sys; os.sched_setaffinity(0, {%d}); sys.argv = sys.argv[1:]; "
           "runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)" % cpu)
    return [_PY, "-c", pin, module, *args]


def _measure(kind: str, warmup: float, seconds: float, cpu: int | None = None) -> float:
    """Messages answered per second in one case (``bare``, ``codec`` or ``plant``; the
    other process on CPU ``cpu`` if given)."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    if kind == "plant":
        cmd = _pinned(cpu, "plant_sim", "--plant", "normalized", "--loop", LOOP,
                      "--mode", "lockstep", "--listen", ep, "--mv-timeout", "60")
    else:
        cmd = _pinned(cpu, "bench.plant_bench", "--pinger", ep,
                      *(["--codec"] if kind == "codec" else []))
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=_ROOT)
    resp = None
    try:
        resp = _Responder(ep, "bare" if kind == "bare" else "codec", warmup, seconds)
        if not resp.done.wait(warmup + seconds + 20):
            raise RuntimeError(f"{kind}: no exchange ({proc.poll()=}, "
                               f"{proc.stderr.read1(2000) if proc.poll() is not None else ''})")
        return resp.count / seconds
    finally:
        if resp is not None:
            resp.close()
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


CASES = ("bare", "codec", "plant")


def _alternating(rounds: int, seconds: float, warmup: float = 0.3,
                 cpu: int | None = None) -> dict[str, list[float]]:
    """``{case: [rate per round]}``, the cases of :data:`CASES` alternating round by
    round (the other process on CPU ``cpu`` if given)."""
    got = {k: [] for k in CASES}
    for _ in range(rounds):
        for k in CASES:
            got[k].append(_measure(k, warmup, seconds, cpu))
    return got


def zenoh_rates(rounds: int = 5, seconds: float = 1.0, warmup: float = 0.3) -> list[dict]:
    """Rates of the three Zenoh cases over alternating rounds (median and best)."""
    got = _alternating(rounds, seconds, warmup)
    names = {"bare": "Zenoh bare ping-pong (2 processes)",
             "codec": "Zenoh ping-pong + codec at both ends",
             "plant": "plant lockstep over Zenoh (normalized)"}
    med = {k: statistics.median(v) for k, v in got.items()}
    best = {k: max(v) for k, v in got.items()}
    rows = []
    for k in CASES:
        row = {"name": names[k], "value": med[k], "unit": "steps/s", "us": 1e6 / med[k],
               "best": best[k], "rounds": got[k], "ratio": med[k] / med["bare"],
               "ratio_best": best[k] / best["bare"]}
        if k == "plant":
            row["target"] = TARGET_RATIO
            row["ratio_codec"] = med[k] / med["codec"]
        rows.append(row)
    return rows


def placement_rates(rounds: int = 3, seconds: float = 1.0) -> list[dict]:
    """Bare ping-pong and plant lockstep with both processes pinned to one CPU, and
    pinned to two different CPUs (Linux, >= 2 CPUs; else no rows).

    Each placement runs in a child bench process pinned before Zenoh starts, so every
    thread of the responder is where it says.  On a virtual machine a message that wakes
    an idle virtual CPU costs far more than one handed to a busy one, so these figures
    say how much of a lockstep round trip is the transport's wake-ups and how much the
    work at both ends.
    """
    if not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2:
        return []
    a, b = sorted(os.sched_getaffinity(0))[:2]
    rows = []
    for label, (here, there) in (("one CPU", (a, a)), ("two CPUs", (a, b))):
        out = subprocess.run(_pinned(here, "bench.plant_bench", "--placement-child", str(there),
                                     "--rounds", str(rounds), "--seconds", str(seconds)),
                             capture_output=True, text=True, cwd=_ROOT,
                             timeout=rounds * 3 * (seconds + 25) + 30)
        if out.returncode != 0:
            raise RuntimeError(f"placement {label}: {out.stderr.strip()[-300:]}")
        got = json.loads(out.stdout.splitlines()[-1])
        bare = statistics.median(got["bare"])
        for k, what in (("bare", "bare ping-pong"), ("codec", "ping-pong + codec"),
                        ("plant", "plant lockstep")):
            v = statistics.median(got[k])
            row = {"name": f"{what}, {label}", "value": v, "unit": "steps/s", "us": 1e6 / v,
                   "rounds": got[k], "placement": label}
            if k != "bare":
                row.update(baseline=bare, baseline_name=f"bare ping-pong, {label}")
            rows.append(row)
    return rows


def _placement_child(cpu: int, rounds: int, seconds: float) -> None:
    """Alternate the three cases' rounds with the other process on ``cpu``; print JSON."""
    print(json.dumps(_alternating(rounds, seconds, cpu=cpu)))


def run(rounds: int = 7, seconds: float = 1.5) -> list[dict]:
    return (codec_costs() + inprocess_rates() + zenoh_rates(rounds, seconds)
            + placement_rates())


def print_table(rows: list[dict]) -> None:
    print(f"{'benchmark':<42} {'rate':>10} {'per step':>10} {'best':>8} "
          f"{'vs bare (median/best)':>22}  rounds")
    for r in rows:
        if "placement" not in r:
            print(_row(r))
    _print_verdicts(rows)
    _print_placements([r for r in rows if "placement" in r])


def _row(r: dict) -> str:
    """One line of the main table."""
    if r["unit"] == "us":             # the codec row
        base = (f"  (baseline {r['baseline_name']}: {r['baseline']:.1f} us)"
                if "baseline" in r else "")
        return f"{r['name']:<42} {r['value']:>8.2f} us  target < {r['target']:g} us{base}"
    ratio = f"{r['ratio']:.0%} / {r['ratio_best']:.0%}" if "ratio" in r else ""
    best = f"{r['best']:>6.0f}/s" if "best" in r else ""
    rounds = " ".join(f"{x:.0f}" for x in r.get("rounds", ()))
    return (f"{r['name']:<42} {r['value']:>8.0f}/s {r['us']:>7.1f} us {best:>8} "
            f"{ratio:>22}  {rounds}")


def _print_verdicts(rows: list[dict]) -> None:
    for r in rows:
        if "target" in r and r["unit"] == "steps/s":
            ok = "met" if r["ratio"] >= r["target"] else "NOT met"
            print(f"target: plant lockstep >= {r['target']:.0%} of the bare ping-pong: {ok} "
                  f"(median {r['ratio']:.0%}, best {r['ratio_best']:.0%}); plant lockstep is "
                  f"{r['ratio_codec']:.0%} of the ping-pong with the same codec work, i.e. "
                  f"the plant step and service cost the rest.")


def _print_placements(placed: list[dict]) -> None:
    if placed:
        print("pinned placements (the same code; on different CPUs a round trip is mostly "
              "virtual-CPU wake-ups, which vary from run to run; on one CPU they vary "
              "less, but still between sessions):")
        for r in placed:
            vs = (f"{r['value'] / r['baseline']:.0%} of {r['baseline_name']}"
                  if "baseline" in r else "")
            rounds = " ".join(f"{x:.0f}" for x in r["rounds"])
            print(f"  {r['name']:<40} {r['value']:>8.0f}/s {r['us']:>7.1f} us  {vs:<36} {rounds}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.plant_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--seconds", type=float, default=1.5, help="window per round, s")
    p.add_argument("--pinger", metavar="ENDPOINT", help=argparse.SUPPRESS)
    p.add_argument("--codec", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--placement-child", type=int, metavar="CPU", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.pinger:
        _pinger(args.pinger, args.codec)
        return 0
    if args.placement_child is not None:
        _placement_child(args.placement_child, args.rounds, args.seconds)
        return 0
    print_table(run(args.rounds, args.seconds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
