"""The Foxglove bridge's load on the loop (issue 13's acceptance): the same running site
without and with ``ddc foxglove`` and a client subscribed to every channel.

Run: ``python -m bench.foxglove_bench [--seconds 60] [--plant water-tank|second-order]
[--speed N] [--dt DT] [--rounds 2] [--every 7.5]`` (also part of ``python -m bench``).

Each case brings one loop up with ``ddc up --state TMP --plant P --model M``, in real
time (no clock flag: the plant's own speed, water tank 30x at dt 1 s = 30 samples per
wall s; or ``--speed``/``--dt``), and the default run has two cases: the water tank at
its default speed and the second-order plant at dt 0.05 s and 4x (80 samples per wall
s).  Over the site's life the windows alternate A B A B (``--rounds``):

* **A, baseline**: no bridge;
* **B, bridged**: ``ddc foxglove --state TMP --port 0`` running, and a Foxglove protocol
  client (``foxglove_bridge.client``, a process of its own) subscribed to every
  advertised channel, reading every frame as fast as it comes.

Both kinds of window get the same set-point changes through the supervisor (the path of
``ddc setpoint``): two values alternating every ``--every`` wall s, an even number of
them, so each window holds the same bang-bang transients and ends at the set point it
started from.  Figures per window, from the plant status at both ends (the difference of
its cumulative histograms, :func:`bench.loops_bench.window_p99`: a bin edge, "at most"):

* **p99 late**: the plant's realtime steps behind their deadlines;
* **p99 MV**: PV sample published to the MV answering it received by the plant;
* **missed**: steps more than one period late, and MVs after the next sample (mv_late);
* **site CPU**: every process of the site (router, plant, controller, supervisor,
  recorder), % of one core; **bridge CPU** and **client CPU** (B only), the same;
* **load**: the machine's 1-minute load average at the window's end (other work on the
  machine is the noise the A B alternation shows);
* **PV via the bridge** (B only): PV samples the plant published in the window (its
  ``samples`` counter) against the distinct ones the client received with plant time in
  the window; **gaps**: sequence numbers missing between the client's first and last PV
  sample (the bridge's loss; must be 0).

Then per case the ratios of lateness p99 bridged / baseline, round by round, beside the
ratio of the two baselines (the noise).  The exit status is non-zero only for a broken
run (a site that does not come up, a bridge that does not serve, a client that receives
no PV sample, a window without plant statuses), never for a figure.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.loops_bench import (ROOT, SO_MODEL, WT_MODEL, StatusWatch, cpu_seconds,
                               run_ddc, window_p99)

#: Plant -> (model for --model, (the set point away, the rest set point)).
PLANTS = {"water-tank": (WT_MODEL, (71.0, 73.3)), "second-order": (SO_MODEL, (0.65, 0.5))}
#: The default cases: (plant, extra ``ddc up`` arguments).
CASES = (("water-tank", ()), ("second-order", ("--dt", "0.05", "--speed", "4")))
SETTLE = 2.0            # wall s between a window's set-up and its start
AFTER = 1.1             # wall s after a window for a plant status sent after it


class BrokenRun(RuntimeError):
    """The run cannot give figures (not a figure that is bad)."""


# -- the client, a process of its own ------------------------------------------------

def client_main(url: str) -> int:
    """``--client URL``: subscribe to every channel the bridge advertises, print
    ``ready N`` once subscribed, read every frame until SIGTERM, then print one JSON
    line: frames per topic and the (seq, t) of every PV sample received."""
    from foxglove_bridge.client import Client
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    counts: dict[str, int] = {}
    pv: list[tuple[int, float]] = []

    def on(topic, _ns, payload):
        counts[topic] = counts.get(topic, 0) + 1
        if topic and topic.endswith("/pv"):
            msg = json.loads(payload)
            pv.append((msg["seq"], msg["t"]))
    with Client(url) as c:
        if not c.wait_for(lambda: c.info is not None and c.channels, timeout=20):
            return 1
        c.wait_for(lambda: False, timeout=0.5)        # the rest of the advertisements
        c.subscribe(sorted(c.by_topic))
        print(f"ready {len(c.by_topic)}", flush=True)
        while not stop:
            got = c.recv(0.2)
            if got and got[0] == "message":
                on(*got[1])
    print(json.dumps({"counts": counts, "pv": pv}), flush=True)
    return 0


def _wait_line(read, pattern: str, timeout: float, what: str, alive) -> re.Match:
    """The first match of ``pattern`` in what ``read()`` returns within ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = re.search(pattern, read())
        if m:
            return m
        if not alive():
            break
        time.sleep(0.1)
    raise BrokenRun(f"{what}: no {pattern!r} within {timeout:.0f} s: {read()[-400:]}")


def _stop(proc: subprocess.Popen, timeout: float = 15.0) -> None:
    """End one process this bench started: SIGINT, then a kill after ``timeout`` s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Bridged:
    """``ddc foxglove`` on a free port and the client subscribed to all its channels."""

    def __init__(self, state: Path) -> None:
        self.log = state / "foxglove-bench.log"
        self._out = self.log.open("w")
        self.bridge = subprocess.Popen(
            [sys.executable, "-m", "ddc", "foxglove", "--state", str(state), "--port", "0"],
            stdout=self._out, stderr=subprocess.STDOUT, cwd=ROOT)
        self.client = None
        try:
            m = _wait_line(self.log.read_text, r"serving ws://([\d.]+):(\d+)", 30,
                           "ddc foxglove", lambda: self.bridge.poll() is None)
            self.client = subprocess.Popen(
                [sys.executable, "-m", "bench.foxglove_bench", "--client",
                 f"ws://{m[1]}:{m[2]}"], stdout=subprocess.PIPE, text=True, cwd=ROOT)
            ready = self.client.stdout.readline()
            if not ready.startswith("ready"):
                raise BrokenRun(f"the client did not subscribe: {ready!r}")
            self.channels = int(ready.split()[1])
        except BaseException:
            self.close()
            raise

    def pids(self) -> dict[str, int]:
        return {"bridge": self.bridge.pid, "client": self.client.pid}

    def close(self) -> dict:
        """Stop the client and the bridge; what the client received."""
        out = ""
        if self.client is not None and self.client.poll() is None:
            self.client.send_signal(signal.SIGTERM)
            try:                    # reading as it writes: its report outgrows a pipe
                out = self.client.communicate(timeout=15)[0]
            except subprocess.TimeoutExpired:
                self.client.kill()
                out = self.client.communicate()[0]
        _stop(self.bridge)
        self._out.close()
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (IndexError, ValueError):
            return {}


# -- one window ----------------------------------------------------------------------

def _changes(session, loop: str, values, seconds: float, every: float, w0: float) -> int:
    """The window's set-point changes, alternating ``values``, an even number spread over
    ``seconds`` from ``w0``: how many the supervisor refused."""
    from ddc.setpoint import request
    n = max(2, 2 * round(seconds / every / 2))
    refused = 0
    for k in range(n):
        time.sleep(max(0.0, w0 + k * seconds / n - time.monotonic()))
        if request(session, loop, values[k % 2], timeout=5.0)["status"] != "accepted":
            refused += 1
    return refused


def window(site: dict, bridged: bool, seconds: float, every: float) -> dict:
    """One A (``bridged`` False) or B window on the running ``site``: its figures."""
    extra = Bridged(site["state"]) if bridged else None
    got = {}
    try:
        pids = {**site["pids"], **(extra.pids() if extra else {})}
        time.sleep(SETTLE)
        first = site["watch"].snapshot().get(site["loop"])
        cpu0 = {k: cpu_seconds(p) for k, p in pids.items()}
        w0 = time.monotonic()
        refused = _changes(site["session"], site["loop"], site["values"], seconds, every, w0)
        time.sleep(max(0.0, w0 + seconds - time.monotonic()))
        span = time.monotonic() - w0
        cpu = {k: cpu_seconds(p) - cpu0[k] for k, p in pids.items()}
        time.sleep(AFTER)
        last = site["watch"].snapshot().get(site["loop"])
        time.sleep(0.3)                 # the last PV samples on their way to the client
    finally:
        if extra:
            got = extra.close()
    if first is None or last is None:
        raise BrokenRun(f"{site['name']}: no plant status at the window's ends")
    row = _figures(first, last, span, cpu, site["pids"])
    row.update(case=site["name"], bridged=bridged, refused=refused, load=os.getloadavg()[0])
    if bridged:
        row.update(_received(got, first, last), channels=extra.channels)
    return row


def _figures(first: dict, last: dict, span: float, cpu: dict, site_pids) -> dict:
    """The loop's figures between two plant statuses; CPU % of one core."""
    def delta(name):
        return last["counters"].get(name, 0) - first["counters"].get(name, 0)
    return {"window_s": span,
            "lateness_p99_ms": 1e3 * window_p99(first, last, "lateness_hist"),
            "mv_latency_p99_ms": 1e3 * window_p99(first, last, "mv_latency_hist"),
            "missed_deadlines": delta("missed_deadlines"), "mv_late": delta("mv_late"),
            "published": delta("samples"),
            "site_cpu_pct": 100 * sum(cpu[k] for k in site_pids) / span,
            "bridge_cpu_pct": 100 * cpu["bridge"] / span if "bridge" in cpu else None,
            "client_cpu_pct": 100 * cpu["client"] / span if "client" in cpu else None}


def _received(got: dict, first: dict, last: dict) -> dict:
    """PV samples the client received with plant time in the window (after ``first``'s
    latest sample, up to ``last``'s), and the sequence numbers missing from its stream."""
    pv = got.get("pv") or []
    if not pv:
        raise BrokenRun("the client received no PV sample through the bridge")
    seqs = sorted({s for s, _ in pv})
    inside = {s for s, t in pv if first["t"] + 1e-9 < t <= last["t"] + 1e-9}
    return {"received": len(inside), "gaps": seqs[-1] - seqs[0] + 1 - len(seqs),
            "frames": sum(got.get("counts", {}).values())}


# -- one case: a site through A B A B ------------------------------------------------

def measure(plant: str, up_args=(), seconds: float = 60.0, rounds: int = 2,
            every: float = 7.5) -> list[dict]:
    """One site of ``plant`` (``ddc up`` with ``up_args``) through ``rounds`` of a
    baseline window then a bridged one: a row per window."""
    from runtime.session import Settings, open_session
    model, values = PLANTS[plant]
    tmp = Path(tempfile.mkdtemp(prefix="ddc-foxbench-"))
    state = tmp / "state"
    p = run_ddc("up", "--state", str(state), "--plant", plant, "--model", model, *up_args)
    if p.returncode != 0:
        shutil.rmtree(tmp, ignore_errors=True)
        raise BrokenRun(f"ddc up failed for {plant}: {p.stderr.strip()}")
    rate = re.search(r"realtime at ([\d.]+)x", p.stdout)
    name = f"{plant} {' '.join(up_args) or 'default'}".strip()
    try:
        info = json.loads((state / "site.json").read_text())
        session = open_session(Settings("client", connect=[info["endpoint"]]))
        watch = StatusWatch(session, [info["loop"]])
        site = {"name": name, "state": state, "loop": info["loop"], "values": values,
                "session": session, "watch": watch,
                "pids": {f.stem: int(f.read_text()) for f in (state / "pids").glob("*.pid")}}
        try:
            return [{**window(site, b, seconds, every), "speed": rate and float(rate[1])}
                    for _ in range(rounds) for b in (False, True)]
        finally:
            watch.close()
            session.close()
    finally:
        run_ddc("down", "--state", str(state))
        shutil.rmtree(tmp, ignore_errors=True)


def run(cases=CASES, seconds: float = 60.0, rounds: int = 2, every: float = 7.5) -> list[dict]:
    return [r for plant, args in cases for r in measure(plant, args, seconds, rounds, every)]


# -- the table -----------------------------------------------------------------------

def _opt(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def print_table(rows: list[dict]) -> None:
    print(f"{'case / window':<46} {'p99 late':>9} {'p99 MV':>8} {'missed':>6} "
          f"{'site CPU':>8} {'bridge':>7} {'client':>7} {'PV via bridge':>15} {'gaps':>5} "
          f"{'load':>5}")
    for r in rows:
        name = f"{r['case']}: {'B bridged' if r['bridged'] else 'A baseline'}"
        via = f"{r['received']}/{r['published']}" if r["bridged"] else f"-/{r['published']}"
        print(f"{name:<46} <={r['lateness_p99_ms']:>5.3g} ms <={r['mv_latency_p99_ms']:>3.3g} ms "
              f"{r['missed_deadlines'] + r['mv_late']:>6} {r['site_cpu_pct']:>6.1f} % "
              f"{_opt(r['bridge_cpu_pct'], '5.1f'):>5} % {_opt(r['client_cpu_pct'], '5.1f'):>5} % "
              f"{via:>15} {r.get('gaps', '-'):>5} {r['load']:>5.1f}")
    print(f"(window {rows[0]['window_s']:.0f} s wall each, in the order run; p99 late: "
          "the plant's step lateness, p99 MV: PV-to-MV latency, both at most (histogram bin "
          "edge); missed: steps > 1 period late + MVs after the next sample; CPU: % of one "
          "core, site = router, plant, controller, supervisor, recorder; PV via bridge: "
          "received by the client / published by the plant in the window; gaps: seq "
          "numbers missing from the client's stream; load: the machine's 1-min load average at "
          f"the window's end, {os.cpu_count()} CPUs)")
    for case, rs in _by_case(rows).items():
        a = [r["lateness_p99_ms"] for r in rs if not r["bridged"]]
        b = [r["lateness_p99_ms"] for r in rs if r["bridged"]]
        ratios = ", ".join(f"{y / x:.2g}" for x, y in zip(a, b))
        noise = f"{a[-1] / a[0]:.2g}" if len(a) > 1 else "-"
        missed = sum(r["published"] - r["received"] + r["gaps"] for r in rs if r["bridged"])
        print(f"{case}: lateness p99 bridged/baseline by round {ratios}; baseline/baseline "
              f"(noise) {noise}; PV samples missed via the bridge {missed}; refused set "
              f"points {sum(r['refused'] for r in rs)}")


def _by_case(rows: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in rows:
        out.setdefault(r["case"], []).append(r)
    return out


def _mean(rows, key: str) -> float:
    vals = [r[key] for r in rows]
    return sum(vals) / len(vals) if vals else math.nan


def summary(rows: list[dict]) -> list[tuple]:
    """Headline figures for ``python -m bench``, per case: lateness p99 with the bridge
    against without (means over rounds), PV samples missed against published, the
    bridge's CPU against one core."""
    out = []
    for case, rs in _by_case(rows).items():
        a = [r for r in rs if not r["bridged"]]
        b = [r for r in rs if r["bridged"]]
        out.append((f"Foxglove bridge, {case}: p99 step lateness", _mean(b, "lateness_p99_ms"),
                    "ms", "same site without the bridge", _mean(a, "lateness_p99_ms")))
        out.append((f"Foxglove bridge, {case}: PV samples missed",
                    sum(r["published"] - r["received"] + r["gaps"] for r in b), "",
                    "PV samples published", sum(r["published"] for r in b)))
        out.append((f"Foxglove bridge, {case}: bridge CPU", _mean(b, "bridge_cpu_pct"), "%",
                    "one core", 100.0))
    return out


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def _cases(a) -> tuple:
    if a.plant is None and a.speed is None and a.dt is None:
        return CASES
    extra = [x for flag, v in (("--speed", a.speed), ("--dt", a.dt)) if v is not None
             for x in (flag, f"{v:g}")]
    plants = [a.plant] if a.plant else list(PLANTS)
    return tuple((p, tuple(extra)) for p in plants)


def main(argv=None) -> int:
    if argv is None and sys.argv[1:2] == ["--client"] and len(sys.argv) == 3:
        return client_main(sys.argv[2])
    p = argparse.ArgumentParser(prog="python -m bench.foxglove_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=_positive, default=60.0, help="wall s per window (default 60)")
    p.add_argument("--plant", choices=sorted(PLANTS),
                   help="one plant only (default: both cases of the docstring)")
    p.add_argument("--speed", type=_positive, help="realtime speed (default: the plant's own)")
    p.add_argument("--dt", type=_positive, help="sample period, s (default: the plant's own)")
    p.add_argument("--rounds", type=int, default=2, choices=range(1, 10), metavar="N",
                   help="A B rounds per case (default 2: A B A B)")
    p.add_argument("--every", type=_positive, default=7.5,
                   help="wall s between set-point changes (default 7.5)")
    a = p.parse_args(argv)
    try:
        rows = run(_cases(a), a.seconds, a.rounds, a.every)
    except BrokenRun as e:
        print(f"python -m bench.foxglove_bench: broken run: {e}", file=sys.stderr)
        return 1
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
