"""Many loops in real time: a whole site at 10 Hz, N = 1, 10 and 50 loops.

Run: ``python -m bench.loops_bench [--loops 1,10,50] [--seconds S] [--per-loop N]``
(also part of ``python -m bench``).

Each case writes a site file (half water tanks, half second-order plants, dt = 0.1 s,
``clock = "realtime"``, ``speed = 1``: 10 samples per wall second per loop, every
controller answering every sample), brings it up with ``ddc up --config`` (router,
plant, controller, supervisor and recorder processes, ``processes = "shared"``), lets it
settle, then over a window of ``--seconds`` wall s asks every supervisor for one
set-point change (so bang-bang transients, hand-offs, MCAP files and refits fall in the
window) and measures:

* **CPU per loop**: CPU seconds of every process of the site (router included) over the
  window, divided by the window and N, as % of one core; and the site's total as % of
  the machine's cores;
* **p99 lateness**: the worst loop's 99th percentile of its plant's realtime steps
  behind their deadlines within the window (from the difference of the plant status's
  ``lateness_hist`` at both ends: a bin edge, "at most"), beside the period;
* **MV latency p99**: the same for the time from a PV sample published to the MV
  answering it received by the plant (``mv_latency_hist``);
* **missed deadlines**: plant steps more than one period late, plus MVs that arrived
  after the next sample had gone out (``mv_late``), summed over the loops in the window;
* **memory**: proportional set size (PSS) of all the site's processes.

The anchor measured in the same run is the same site with ``processes = "per-loop"``
(one process per service and loop) at ``--per-loop`` loops: the mapping the README
decision compares against.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

PERIOD = 0.1                 # s: 10 Hz
ROOT = Path(__file__).resolve().parent.parent
_TICK = os.sysconf("SC_CLK_TCK")
WT_MODEL = "12.09,151.8,0.5336,0.1627"
SO_MODEL = "1.3,28,0.3,0.2"


def site_text(n: int, processes: str) -> str:
    lines = ['[site]', f'name = "bench-{n}"', 'clock = "realtime"', 'speed = 1.0',
             f'processes = "{processes}"', '', '[defaults]', f'dt = {PERIOD}', 'pv_timeout = 5.0']
    for i in range(n):
        tank = i % 2 == 0
        lines += ['', '[[loop]]', f'name = "L{i:03d}"',
                  f'plant = "{"water-tank" if tank else "second-order"}"',
                  f'model = "{WT_MODEL if tank else SO_MODEL}"']
    return "\n".join(lines) + "\n"


def run_ddc(*args, timeout=300):
    """``ddc ARGS...`` as a child process of this Python, output captured."""
    return subprocess.run([sys.executable, "-m", "ddc", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def cpu_seconds(pid: int) -> float:
    """CPU seconds (user + system, all threads) of ``pid`` so far."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


def _pss(pid: int) -> float:
    """Proportional set size of ``pid``, MB: its resident memory with each shared page
    divided among the processes sharing it, so a sum over processes is not inflated by
    the libraries they all map."""
    with open(f"/proc/{pid}/smaps_rollup") as f:
        for line in f:
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024
    return 0.0


class StatusWatch:
    """The latest plant status of every loop."""

    def __init__(self, session, loops) -> None:
        from schemas import codec, keys
        self.latest: dict[str, dict] = {}
        self._lock = threading.Lock()

        def on(loop):
            def cb(sample):
                try:
                    msg = codec.decode("plant_status", sample.payload.to_bytes(), loop)
                except codec.WireError:
                    return
                with self._lock:
                    self.latest[loop] = msg
            return cb
        self.subs = [session.declare_subscriber(keys.plant_status(lp), on(lp)) for lp in loops]

    def snapshot(self) -> dict[str, dict]:
        with self._lock:
            return dict(self.latest)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def window_p99(first: dict, last: dict, name: str) -> float:
    """Upper edge (s) of the histogram bin holding the 99th percentile of what happened
    between two plant statuses (the difference of their cumulative histograms)."""
    from plant_sim.timing import LATENCY_BINS
    counts = [b - a for a, b in zip(first[name], last[name])]
    total, acc = sum(counts), 0
    for edge, c in zip(LATENCY_BINS, counts):
        acc += c
        if total and acc >= 0.99 * total:
            return edge
    return math.nan                 # nothing in the window: no figure, not a perfect one


def _worst(values) -> float:
    """The largest value; NaN when any loop had no figure (so it cannot look perfect)."""
    values = list(values)
    return math.nan if any(math.isnan(v) for v in values) else max(values)


def measure(n: int, seconds: float, processes: str = "shared", settle: float = 3.0) -> dict:
    """One site of ``n`` loops: the figures of the module docstring."""
    tmp = Path(tempfile.mkdtemp(prefix=f"ddc-bench-{n}-"))
    cfg, state = tmp / "site.toml", tmp / "state"
    cfg.write_text(site_text(n, processes))
    t0 = time.monotonic()
    p = run_ddc("up", "--config", str(cfg), "--state", str(state), "--timeout", "240")
    if p.returncode != 0:
        raise RuntimeError(f"ddc up failed for {n} loops: {p.stderr.strip()}")
    up_s = time.monotonic() - t0
    try:
        info = json.loads((state / "site.json").read_text())
        pids = {f.stem: int(f.read_text()) for f in (state / "pids").glob("*.pid")}
        w = _window(info, pids, seconds, settle)
    finally:
        run_ddc("down", "--state", str(state))
        shutil.rmtree(tmp, ignore_errors=True)
    return {"loops": n, "processes": processes, "n_processes": len(pids), "up_s": up_s,
            **_figures(n, info["loops"], pids, w)}


def _window(info: dict, pids: dict, seconds: float, settle: float) -> dict:
    """Watch the running site for ``seconds`` after ``settle``, one set-point change per
    loop spread over the first fifth: the plant statuses at both ends, CPU and memory."""
    from ddc.setpoint import request
    from runtime.session import Settings, open_session

    loops = info["loops"]
    session = open_session(Settings("client", connect=[info["endpoint"]]))
    watch = StatusWatch(session, loops)
    try:
        time.sleep(settle)
        first = watch.snapshot()
        cpu0 = {k: cpu_seconds(p) for k, p in pids.items()}
        w0 = time.monotonic()
        refused = 0
        for i, lp in enumerate(loops):
            r = 71.5 if i % 2 == 0 else 0.62
            if request(session, lp, r, timeout=5.0)["status"] != "accepted":
                refused += 1
            time.sleep(max(0.0, w0 + (i + 1) * seconds / 5 / len(loops) - time.monotonic()))
        time.sleep(max(0.0, w0 + seconds - time.monotonic()))
        window = time.monotonic() - w0
        cpu1 = {k: cpu_seconds(p) for k, p in pids.items()}
        rss = sum(_pss(p) for p in pids.values())
        time.sleep(1.1)                       # a status sent after the window
        last = watch.snapshot()
    finally:
        watch.close()
        session.close()
    return {"first": first, "last": last, "window": window, "refused": refused,
            "cpu": {k: cpu1[k] - cpu0[k] for k in pids}, "rss": rss}


def _figures(n: int, loops: list, pids: dict, w: dict) -> dict:
    """The site's figures from the window ``w`` (:func:`_window`)."""
    first, last, window = w["first"], w["last"], w["window"]
    missing = [lp for lp in loops if lp not in last or lp not in first]
    if missing:
        raise RuntimeError(f"{n} loops: no plant status from {missing[:5]}")

    def delta(name):
        return sum(last[lp]["counters"].get(name, 0) - first[lp]["counters"].get(name, 0)
                   for lp in loops)
    lat = [window_p99(first[lp], last[lp], "lateness_hist") for lp in loops]
    mvl = [window_p99(first[lp], last[lp], "mv_latency_hist") for lp in loops]
    cpu = sum(w["cpu"].values())
    # Steps due between the two status snapshots of each loop (their own wall clocks).
    due = sum((last[lp]["wall_time"] - first[lp]["wall_time"]) / PERIOD for lp in loops)
    return {"max_lateness_since_start_ms":
            1e3 * max(last[lp].get("max_lateness", 0.0) for lp in loops),
            "window_s": window, "cpu_s": cpu,
            "cpu_per_loop_pct": 100 * cpu / window / n,
            "site_cpu_pct_of_machine": 100 * cpu / window / (os.cpu_count() or 1),
            "by_process": {k: round(100 * c / window, 1) for k, c in w["cpu"].items()},
            "lateness_p99_ms": 1e3 * _worst(lat), "mv_latency_p99_ms": 1e3 * _worst(mvl),
            "missed_deadlines": delta("missed_deadlines"), "mv_late": delta("mv_late"),
            "steps": delta("samples"), "steps_expected": round(due),
            "rss_mb": w["rss"], "refused": w["refused"]}


def run(sizes=(1, 10, 50), seconds: float = 15.0, per_loop: int = 10) -> list[dict]:
    rows = [measure(n, seconds) for n in sizes]
    if per_loop:
        rows.append(measure(per_loop, seconds, "per-loop"))
    return rows


def print_table(rows: list[dict]) -> None:
    print(f"{'loops at 10 Hz, real time':<30} {'procs':>5} {'CPU/loop':>9} {'site CPU':>9} "
          f"{'p99 late':>9} {'p99 MV':>8} {'missed':>7} {'steps':>12} {'PSS':>8}")
    for r in rows:
        name = f"N = {r['loops']} ({r['processes']})"
        print(f"{name:<30} {r['n_processes']:>5} {r['cpu_per_loop_pct']:>7.2f} % "
              f"{r['site_cpu_pct_of_machine']:>7.1f} % <={r['lateness_p99_ms']:>4.3g} ms "
              f"<={r['mv_latency_p99_ms']:>3.3g} ms {r['missed_deadlines'] + r['mv_late']:>7} "
              f"{r['steps']:>6}/{r['steps_expected']:<5} {r['rss_mb']:>5.0f} MB")
    print(f"(CPU/loop: % of one core; site CPU: % of all {os.cpu_count()} cores; p99 late: "
          f"worst loop's plant step lateness in the window, at most (histogram bin edge), "
          f"period {PERIOD * 1e3:.0f} ms; p99 MV: the same for PV-to-MV latency; missed: "
          "steps > 1 period late + MVs after the next sample)")
    shared = {r["loops"]: r for r in rows if r["processes"] == "shared"}
    for r in rows:
        if r["processes"] == "per-loop" and r["loops"] in shared:
            s = shared[r["loops"]]
            print(f"mapping at N = {r['loops']}: per-loop uses {r['cpu_per_loop_pct'] / s['cpu_per_loop_pct']:.1f}x "
                  f"the CPU and {r['rss_mb'] / s['rss_mb']:.1f}x the memory of shared "
                  f"({r['n_processes']} vs {s['n_processes']} processes)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.loops_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--loops", default="1,10,50", help="comma-separated N (default 1,10,50)")
    p.add_argument("--seconds", type=float, default=15.0, help="window per case, wall s")
    p.add_argument("--per-loop", type=int, default=10,
                   help="N for the per-loop mapping anchor (0: skip)")
    a = p.parse_args(argv)
    rows = run(tuple(int(x) for x in a.loops.split(",")), a.seconds, a.per_loop)
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())


def summary(rows: list[dict]) -> list[tuple]:
    """Headline figures for ``python -m bench``: per N, CPU per loop against the same
    loops one process each (where measured), p99 lateness and MV latency against the
    period, missed deadlines against the steps taken."""
    per = {r["loops"]: r for r in rows if r["processes"] == "per-loop"}
    out = []
    for r in rows:
        if r["processes"] != "shared":
            continue
        n = r["loops"]
        if n in per:
            out.append((f"N={n} loops: CPU per loop", r["cpu_per_loop_pct"], "%",
                        f"same {n} loops, one process per service and loop",
                        per[n]["cpu_per_loop_pct"]))
            out.append((f"N={n} loops: memory", r["rss_mb"], "MB",
                        f"same {n} loops, one process per service and loop", per[n]["rss_mb"]))
        else:
            out.append((f"N={n} loops: CPU per loop", r["cpu_per_loop_pct"], "%",
                        "one core", 100.0))
        out.append((f"N={n} loops: p99 step lateness", r["lateness_p99_ms"], "ms",
                    "sample period", PERIOD * 1e3))
        out.append((f"N={n} loops: p99 PV->MV latency", r["mv_latency_p99_ms"], "ms",
                    "sample period", PERIOD * 1e3))
        out.append((f"N={n} loops: missed deadlines", r["missed_deadlines"] + r["mv_late"],
                    "", "steps in the window", r["steps"]))
    return out
