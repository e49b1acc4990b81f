"""Start-up benchmarks: how long ``ddc`` takes to answer, whole process, wall time.

Run: ``python -m bench.startup_bench [--runs N]``.  Each command is timed as a fresh
process (median of N runs) beside the baseline measured in the same run, a Python that
imports only argparse and json (issue 10's targets, on the 2-core reference machine):

* ``ddc --help``, ``ddc status`` (no site up), ``ddc setpoint --help``: <= 0.25 s;
* ``ddc times ... --json``: <= 0.3 s;
* a 10,000-request ``ddc times --batch FILE``: at most half the time of a plain scipy
  ``brentq`` loop over the same requests (Eq 2 for t2, Eq 4 for t4), also a whole process.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: The plain loop an engineer would write first: json in, brentq on Eq 2, Eq 4, json out.
_BRENTQ_LOOP = r'''
import json, math, sys
from scipy.optimize import brentq
for line in open(sys.argv[1]):
    q = json.loads(line)
    m0, mf = q["r0"] / q["Kp"], q["r"] / q["Kp"]
    u1, u2 = (q["K"], q["k"]) if mf > m0 else (q["k"], q["K"])
    w0, wf, b = (m0 - u1) / (u2 - u1), (mf - u1) / (u2 - u1), q["b"]
    F = lambda x: (math.log(1 - w0 * math.exp(-x)) - b * math.log(1 - w0 * math.exp(-x / b))
                   - (1 - b) * math.log(1 - wf))
    tau2 = brentq(F, math.log(w0 / wf), math.log(w0 / (1 - (1 - wf) ** (1 - b))))
    tau4 = tau2 + math.log((1 - w0 * math.exp(-tau2)) / (1 - wf))
    T = q["T"]
    print(json.dumps({"status": "ok", "t2": tau2 * T, "t4": tau4 * T,
                      "t5": tau4 * T + q["d"] * T}))
'''

TIMES = ["times", "--Kp", "1", "--T", "20", "--b", "0.5", "--d", "0.1", "--r0", "0.5",
         "--r", "0.65", "--K", "1", "--k", "0", "--json"]


def _requests(path: Path, n: int = 10_000, seed: int = 0) -> None:
    """``n`` feasible requests with 0 < b < 1 (both the brentq loop and ddc solve them)."""
    import random
    rng = random.Random(seed)
    with open(path, "w") as f:
        for _ in range(n):
            r0, r = rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8)
            f.write(json.dumps({"Kp": 1.0, "T": rng.uniform(1, 50), "b": rng.uniform(0.05, 0.95),
                                "d": rng.uniform(0, 0.5), "r0": r0, "r": r,
                                "K": 1.0, "k": 0.0}) + "\n")


def _wall(argv: list[str], runs: int, env: dict) -> float:
    """Median wall seconds of ``argv`` as a fresh process, output discarded."""
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                       check=False)
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def run(runs: int = 7) -> list[dict]:
    py = sys.executable
    ddc = [py, "-m", "ddc"]
    tmp = Path(tempfile.mkdtemp(prefix="ddc-startup-"))
    env = dict(os.environ, DDC_STATE=str(tmp / "state"))   # no site up there
    try:
        base = _wall([py, "-c", "import argparse, json"], runs, env)
        rows = []
        for name, argv, target in (("ddc --help", ["--help"], 0.25),
                                   ("ddc status (no site up)", ["status"], 0.25),
                                   ("ddc setpoint --help", ["setpoint", "--help"], 0.25),
                                   ("ddc times ... --json", TIMES, 0.3)):
            v = _wall(ddc + argv, runs, env)
            rows.append({"name": name, "value": v, "unit": "s", "target": target,
                         "baseline": base, "baseline_name": "python -c 'import argparse, json'"})
        req = tmp / "requests.jsonl"
        _requests(req)
        loop = tmp / "brentq_loop.py"
        loop.write_text(_BRENTQ_LOOP)
        n = max(3, runs // 2)
        plain = _wall([py, str(loop), str(req)], n, env)
        batch = _wall(ddc + ["times", "--batch", str(req)], n, env)
        rows.append({"name": "ddc times --batch, 10,000 requests (whole process)",
                     "value": batch, "unit": "s", "target": plain / 2, "baseline": plain,
                     "baseline_name": "plain scipy brentq loop, whole process"})
        return rows
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def print_table(rows: list[dict]) -> None:
    for r in rows:
        ok = "meets" if r["value"] <= r["target"] else "MISSES"
        print(f"{r['name']:<52} {r['value']:.3f} s  (target {r['target']:.3f} s, {ok}); "
              f"{r['baseline_name']}: {r['baseline']:.3f} s, ratio {r['value'] / r['baseline']:.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=7, help="runs per command (median)")
    print_table(run(ap.parse_args(argv).runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
