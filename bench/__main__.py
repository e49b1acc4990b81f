"""``python -m bench`` (``make bench``): every benchmark of the project, each suite's own
table as it runs, then ONE table of every headline figure beside its anchor measured in
the same run, and bench/results.json.  Takes about 16 minutes on the 2-core machine,
9-10 of them the Foxglove bridge's A B A B windows of 60 s (bench.foxglove_bench)."""
from __future__ import annotations

import importlib
import json
import os
import platform
import time
from pathlib import Path

SUITES = ("bench.method_bench", "bench.plant_bench", "bench.sim_bench", "bench.loop_bench",
          "bench.loops_bench", "bench.codec_bench", "bench.startup_bench",
          "bench.robust_bench", "bench.mintime_bench", "bench.classfit_bench",
          "bench.classes_bench", "bench.band_tradeoff", "bench.foxglove_bench")


def _generic(rows: list[dict]) -> list[tuple]:
    """(figure, value, unit, anchor, anchor value) of rows that carry a baseline, or a
    ratio against the bare Zenoh ping-pong."""
    out, bare = [], next((r for r in rows if "bare" in r.get("name", "")), None)
    for r in rows:
        if r.get("baseline") is not None:
            out.append((r["name"], r["value"], r["unit"], r["baseline_name"], r["baseline"]))
            if r.get("pid") and r.get("target") is not None:
                out.append((r["name"], r["value"], r["unit"], "PID alone (SIMC tuning)",
                            r["pid"]))
        elif bare is not None and "ratio" in r and r is not bare:
            out.append((r["name"], r["value"], r["unit"], bare["name"], bare["value"]))
    return out


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"


def print_summary(summary: list[tuple]) -> None:
    w = max(len(s[0]) for s in summary)
    print(f"{'figure':<{w}}  {'value':>12}  {'anchor (same run)':<44} {'anchor':>10}  ratio")
    for name, value, unit, anchor, ref in summary:
        ratio = f"{value / ref:.3g}" if ref else "-"
        print(f"{name:<{w}}  {_fmt(value):>8} {unit:<4}  {anchor[:44]:<44} {_fmt(ref):>10}  {ratio}")


def main() -> int:
    t0 = time.monotonic()
    results = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.platform(),
               "python": platform.python_version(), "cpus": os.cpu_count(), "suites": {}}
    summary, failed = [], []
    for name in SUITES:
        print(f"== {name}")
        t = time.monotonic()
        try:                        # one failing suite must not lose the others' figures
            mod = importlib.import_module(name)
            rows = mod.run()
            mod.print_table(rows)
        except Exception as e:
            failed.append(name)
            results["suites"][name] = {"error": f"{type(e).__name__}: {e}"}
            print(f"FAILED: {type(e).__name__}: {e}\n")
            continue
        results["suites"][name] = rows
        summary += getattr(mod, "summary", _generic)(rows)
        print(f"({time.monotonic() - t:.0f} s)\n")
    results["seconds"] = time.monotonic() - t0
    results["summary"] = [dict(zip(("figure", "value", "unit", "anchor", "anchor_value"), s))
                          for s in summary]
    print(f"== every figure beside its anchor ({results['date']}, {results['machine']}, "
          f"{results['cpus']} CPUs)")
    print_summary(summary)
    Path(__file__).with_name("results.json").write_text(json.dumps(results, indent=1, default=str))
    print(f"\nall benchmarks in {results['seconds']:.0f} s; figures in bench/results.json")
    if failed:
        print(f"FAILED suites: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
