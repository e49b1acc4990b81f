"""``ddc log``: the transients' MCAP files -- list, show, plot, follow, recover.

A transient file is ``<runs>/<loop>/<loop>-<YYYYmmdd-HHMMSS>-<r0>-to-<r>.mcap``, written by
the controller from the set-point change until settled plus a margin (topics
``ddc/<loop>/pv``, ``mv``, ``setpoint``, ``status/controller``, ``event``, ``fit``,
``model``).  What a transient was is read from its content by
:func:`controller.transient_file.read_summary`, beside the code that writes it.  Every
command also reads a file cut short by a crash (up to its last flush) and says it is
incomplete.

The runs directory: ``--runs``, else ``$DDC_STATE/runs`` when ``DDC_STATE`` is set, else
``runs``.  Exit codes: 0 done, 1 a file missing / not MCAP / unusable, 2 bad arguments.
"""
from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

from controller.transient_file import STALE_S, file_time, read_summary

from .common import CliError, Parser, fmt, positive, print_json


# -- finding and reading files ------------------------------------------------------------

def _mcap():
    """:mod:`schemas.mcaplog`, loaded on first use: listing the commands or asking for
    help needs neither mcap nor zstandard."""
    from schemas import mcaplog
    return mcaplog


def runs_dir(args) -> Path:
    """``--runs``, else ``$DDC_STATE/runs``, else ``runs``."""
    if getattr(args, "runs", None):
        return Path(args.runs)
    state = os.environ.get("DDC_STATE")
    return Path(state) / "runs" if state else Path("runs")


def check_file(path) -> Path:
    """``path`` as a Path if it is a readable MCAP file, else a one-line CliError (exit 1)."""
    p = Path(path)
    if not p.exists():
        raise CliError(f"{p}: no such file", code=1)
    if not p.is_file():
        raise CliError(f"{p}: not a file", code=1)
    try:
        ok = _mcap().is_mcap(p)
    except OSError as e:
        raise CliError(f"cannot read {p}: {e.strerror}", code=1) from None
    if not ok:
        raise CliError(f"{p}: not an MCAP file", code=1)
    return p


def transient_files(runs: Path, loop: str | None = None) -> list[Path]:
    """Transient files under ``runs`` (``<loop>/*.mcap``; not ``continuous/``), oldest first."""
    if not runs.is_dir():
        raise CliError(f"no runs directory {runs} (give --runs DIR or set DDC_STATE)", code=1)
    dirs = [runs / loop] if loop else sorted(d for d in runs.iterdir() if d.is_dir())
    found = [f for d in dirs if d.is_dir() for f in d.glob("*.mcap") if f.is_file()]
    # Same-second files (the writer's -2, -3 suffixes) in the order they were finished.
    return sorted(found, key=lambda f: (file_time(f), f.stat().st_mtime, f.name))


# -- the sub-commands ---------------------------------------------------------------------

def add_parser(sub) -> None:
    p = sub.add_parser("log", help="transient MCAP files: list, show, plot, follow, recover",
                       description="The transients' MCAP files in the runs directory "
                       "(<runs>/<loop>/<loop>-<YYYYmmdd-HHMMSS>-<r0>-to-<r>.mcap; runs: --runs, "
                       "else $DDC_STATE/runs, else runs). Every command also reads a file cut "
                       "short by a crash, up to its last flush, and says it is incomplete.")
    p.set_defaults(run=_need_subcommand, _log_parser=p)
    s = p.add_subparsers(dest="log_command", metavar="SUBCOMMAND", parser_class=Parser)

    q = s.add_parser("list", help="the transients in the runs directory, newest last",
                     description="One row per transient file (newest last): file, loop, "
                     "time, r0 -> r, samples, duration after the change, fit verdict, and "
                     "complete / writing / crashed (no footer, unchanged for "
                     f"{STALE_S:g} s).")
    _runs_arg(q)
    q.add_argument("--loop", help="only this loop")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(run=run_list)

    q = s.add_parser("show", help="one transient's summary",
                     description="r0 -> r, the plan used (t2, t4, t5), the model used, 10 %% "
                     "and 2 %% settling, overshoot, IAE, the fit result and the adopted model. "
                     "With PV noise the figures follow the noise rule of "
                     "controller/metrics.py (band max(band x |r - r0|, 3 SD), overshoot "
                     "less 3 SD, the SD measured at rest before the change). "
                     "Reads a crashed file too, saying it is incomplete.")
    q.add_argument("file", metavar="FILE")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(run=run_show)

    q = s.add_parser("plot", help="PNG of a transient like the paper's Figure 1",
                     description="MV above, PV with the set point below, marks at the "
                     "planned t2, t4, t5; time from the set-point change.")
    q.add_argument("file", metavar="FILE")
    q.add_argument("-o", "--output", metavar="PNG", help="output (default FILE with .png)")
    q.set_defaults(run=run_plot)

    q = s.add_parser("follow", help="tail a transient file as it is written",
                     description="Print one line per new PV sample or event (set point, "
                     "transient event, fit, model) as the file grows, reading the MCAP file "
                     "itself; exit when the file is finished (it gets a footer) or on "
                     "Ctrl-C.")
    q.add_argument("file", metavar="FILE", nargs="?")
    q.add_argument("--latest", action="store_true", help="the newest transient file")
    q.add_argument("--loop", help="with --latest: of this loop")
    _runs_arg(q)
    q.add_argument("--interval", type=positive, default=0.1, metavar="S",
                   help="poll period, s (default 0.1, the writers' flush interval)")
    q.add_argument("--idle", type=positive, metavar="S",
                   help="exit 1 when the file has not grown for S s (default: wait)")
    q.set_defaults(run=run_follow)

    q = s.add_parser("recover", help="write a valid copy of a crashed file",
                     description="Copy everything readable (up to the last flush) into a "
                     "complete, indexed MCAP file and report the messages recovered.")
    q.add_argument("file", metavar="FILE")
    q.add_argument("-o", "--output", metavar="OUT",
                   help="output (default FILE's name with .recovered.mcap)")
    q.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    q.set_defaults(run=run_recover)


def _runs_arg(q) -> None:
    q.add_argument("--runs", metavar="DIR",
                   help="runs directory (default $DDC_STATE/runs, else runs)")


def _need_subcommand(args) -> int:
    args._log_parser.print_usage(sys.stderr)
    raise CliError("choose one of: list, show, plot, follow, recover")


def run_list(args) -> int:
    runs = runs_dir(args)
    rows = [_list_row(f, runs) for f in transient_files(runs, args.loop)]
    if args.json:
        print_json({"runs": str(runs), "transients": rows})
        return 0
    if not rows:
        print(f"no transients in {runs}")
        return 0
    head = ("FILE", "LOOP", "TIME", "CHANGE", "SAMPLES", "DURATION", "FIT", "STATE")
    table = [head] + [(
        r["file"], r.get("loop") or "-", r.get("time", "-"),
        _change(r),
        str(r.get("samples", "-")),
        f"{r['duration']:.4g} s" if "duration" in r else "-",
        r.get("fit") or "-", r["state"]) for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
    return 0


def _list_row(f: Path, runs: Path) -> dict:
    """One row of ``ddc log list`` (file relative to ``runs``)."""
    rel = str(f.relative_to(runs))
    try:
        if not _mcap().is_mcap(f):
            raise ValueError
        info, _ = read_summary(f)
    except (OSError, ValueError):
        return {"file": rel, "state": "not MCAP"}
    return {"file": rel, "kind": info["kind"], "loop": info["loop"], "time": info["time"],
            "r0": info["r0"], "r": info["r"], "samples": info["samples"],
            "duration": info["duration"],
            "fit": (info["fit"] or {}).get("verdict"),
            # A record a fault cut short is closed whole, but it is no transient.
            "state": "aborted" if info["aborted"] is not None else info["state"],
            "aborted": info["aborted"]}


def _change(info: dict) -> str:
    if "r0" not in info:
        return "-"
    if info.get("kind") == "step test":
        return f"step test at {fmt(info['r0'])}"
    return f"{fmt(info['r0'])} -> {fmt(info['r'])}"


def _model_text(m: dict | None) -> str:
    if not m:
        return "-"
    from controller.models import PARAMS
    return "  ".join(f"{k} {fmt(m.get(k))}{' s' if k == 'T' else ''}" for k in PARAMS if k in m)


def _secs(v) -> str:
    if v is None:
        return "-"
    return "not settled" if not math.isfinite(v) else f"{v:.4g} s"


def _show_transient(info: dict) -> None:
    plan = info["plan"] or {}
    print(f"  plan      t2 {_secs(plan.get('t2'))}  t4 {_secs(plan.get('t4'))}  "
          f"t5 {_secs(plan.get('t5'))}" + (f"  (MV {fmt(plan['first_bound'])} then "
          f"{fmt(plan.get('second_bound'))}, final {fmt(plan.get('mf'))})"
          if "first_bound" in plan else "") + f"  replans {info['replans']}")
    print(f"  model     {_model_text(info['model'])}")
    m = info["metrics"]
    if m:
        print(f"  settling  10 %: {_secs(m['settling_10'])}   2 %: {_secs(m['settling_2'])}")
        print(f"  overshoot {m['overshoot_pct']:.3g} % of the change   IAE {m['iae']:.4g} "
              f"PV s   final PV {fmt(m['final_pv'])}")
        if m.get("noise_sd"):
            # The figures above follow controller.metrics' noise rule: say what it used.
            print(f"  noise     SD {fmt(m['noise_sd'])} measured at rest before the change; "
                  f"bands +-{fmt(m['band_10'])} (10 %), +-{fmt(m['band_2'])} (2 %); "
                  f"overshoot less 3 SD")
    else:
        print("  figures   - (too few samples after the change)")


def run_show(args) -> int:
    info, _ = read_summary(check_file(args.file))
    if args.json:
        print_json(info)
        return 0
    print(info["file"])
    way = f" ({info['direction']})" if info["direction"] else ""
    what = (f"step test at PV {fmt(info['r0'])}, MV step {fmt(info['dm'])}"
            if info["kind"] == "step test" else f"change {_change(info)}{way}")
    print(f"  loop {info['loop'] or '-'}, {info['time']}: {what} at t = {info['t_start']:.6g} "
          f"s; {info['samples']} samples over {info['duration']:.4g} s")
    if not info["complete"]:
        print(f"  INCOMPLETE ({info['state']}): no footer; read up to its last flush "
              f"(`ddc log recover {info['file']}` writes a valid copy)")
    gap = _missing(info)
    if gap:
        print(f"  {gap}")
    if info["kind"] != "step test":
        _show_transient(info)
    _show_fit(info)
    return 0


def _missing(info: dict) -> str | None:
    """What the file lacks to tell the whole transient (or step test), if anything."""
    if not info["started"]:
        return "no transient_started event: r0, r and the time zero are guessed from the samples"
    if info["kind"] == "step test":
        return None if info["finished"] else \
            "the step test has no step_test_done event in this file"
    if info["aborted"] is not None:
        return f"the transient was aborted{': ' + info['aborted'] if info['aborted'] else ''}"
    return None if info["finished"] else "the transient has no transient_done event in this file"


def _show_fit(info: dict) -> None:
    fit = info["fit"]
    if not fit:
        print("  fit       none in this file")
        return
    adoption = f"; {fit['adoption']}" if fit.get("adoption") else ""
    print(f"  fit       {fit['verdict']}: {_model_text(fit)}  rms {fmt(fit.get('rms'))}"
          f"  ({fit['reason']}{adoption})")
    print(f"  adopted   {_model_text(info['adopted_model'])}"
          f"{' for ' + info['adopted_direction'] if info['adopted_direction'] else ''}"
          if info["adopted_model"] else "  adopted   no model adopted")


def run_plot(args) -> int:
    from .plots import transient_figure       # matplotlib only when plotting

    path = check_file(args.file)
    info, rec = read_summary(path)
    if rec["t"].size < 2:
        raise CliError(f"{path}: fewer than two PV samples with their MV to plot", code=1)
    out = args.output or str(path.with_suffix(".png"))
    t = rec["t"] - info["t_start"]
    import numpy as np

    sp = np.where(t >= 0, info["r"] if info["r"] is not None else np.nan,
                  info["r0"] if info["r0"] is not None else np.nan)
    plan = info["plan"] or {}
    m = info["metrics"] or {}
    title = (f"{info['loop'] or path.stem}: {fmt(info['r0'])} -> {fmt(info['r'])}; model "
             f"{_model_text(info['model'])}; 2 % settling {_secs(m.get('settling_2'))}"
             + ("" if info["complete"] else " (incomplete file)"))
    # The controller's metadata names the units (empty for the dimensionless plants).
    meta = _mcap().read_metadata(path).get("transient", {})
    units = {k: f", {meta[k]}" if meta.get(k) else "" for k in ("pv_units", "mv_units")}
    transient_figure(t, rec["mv"], rec["pv"], sp, out, title=title,
                     marks={k: plan.get(k) for k in ("t2", "t4", "t5")},
                     pv_label="c" + units["pv_units"], mv_label="m" + units["mv_units"])
    print(f"wrote {out}")
    return 0


def follow_line(m) -> str | None:
    """The line ``ddc log follow`` prints for message ``m`` (None: not shown)."""
    msg, t = m.msg, m.msg.get("t")
    ts = f"{t:10.3f}" if t is not None else " " * 10
    if m.kind == "pv_sample":
        extra = f"  mv {fmt(msg['mv_applied'])}" if "mv_applied" in msg else ""
        return f"{ts}  pv {fmt(msg['pv'])}{extra}"
    if m.kind == "transient_event":
        return _follow_event(ts, msg)
    if m.kind == "setpoint":
        return f"{ts}  setpoint {fmt(msg['r'])}"
    if m.kind == "fit_result":
        return f"{ts}  fit {msg['verdict']}: {_model_text(msg)}"
    if m.kind == "model_update":
        return _follow_model_update(ts, msg)
    return None


def _follow_event(ts: str, msg: dict) -> str:
    """:func:`follow_line` of a ``transient_event`` (``ts``: its time, printed)."""
    parts = [f"{ts}  event {msg['kind']}"]
    if "r0" in msg or "r" in msg:
        parts.append(f"{fmt(msg.get('r0'))} -> {fmt(msg.get('r'))}")
    if "to" in msg:
        parts.append(f"to {msg['to']}")
    plan = msg.get("plan") or {}
    if plan:
        parts.append(" ".join(f"{k} {fmt(plan.get(k))}" for k in ("t2", "t4", "t5")))
    if "reason" in msg:
        parts.append(msg["reason"])
    return "  ".join(parts)


def _follow_model_update(ts: str, msg: dict) -> str:
    """:func:`follow_line` of a ``model_update`` (``ts``: its time, printed)."""
    line = f"{ts}  model {msg['source']} ({msg['direction']}): {_model_text(msg['model'])}"
    if "plan_model" in msg:             # version 2: the planning model too
        from controller.wire import plan_model_text
        pm = msg["plan_model"]
        line += "  planning on " + ("the SOPDT (closed form)" if pm is None
                                    else plan_model_text(pm))
    return line


def run_follow(args) -> int:
    path = _follow_target(args)
    print(f"following {path} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    tail = _mcap().Tail(path)
    shown = {"samples": 0, "events": 0}
    last_growth = time.monotonic()
    try:
        while True:
            new = _poll(tail)
            _print_follow(new, shown)
            if tail.finished:
                print(f"-- {path} complete: {shown['samples']} samples, "
                      f"{shown['events']} events")
                return 0
            now = time.monotonic()
            if new:
                last_growth = now
            elif args.idle and now - last_growth >= args.idle:
                raise CliError(f"{path} has not grown for {args.idle:g} s and has no footer "
                               "(writer gone? `ddc log recover` makes it valid)", code=1)
            time.sleep(args.interval)
    except KeyboardInterrupt:
        return 0


def _follow_target(args) -> Path:
    """FILE, or the newest transient file with ``--latest``."""
    if args.latest and args.file:
        raise CliError("give FILE or --latest, not both")
    if not (args.latest or args.file):
        raise CliError("give FILE or --latest")
    if not args.latest:
        return check_file(args.file)
    files = transient_files(runs_dir(args), args.loop)
    if not files:
        raise CliError(f"no transient files in {runs_dir(args)}", code=1)
    return files[-1]


def _poll(tail) -> list:
    try:
        return tail.poll()
    except ValueError as e:
        raise CliError(str(e), code=1) from None
    except OSError as e:
        raise CliError(f"cannot read {tail.path}: {e.strerror}", code=1) from None


def _print_follow(new: list, shown: dict) -> None:
    """Print the lines of messages ``new``, counting them in ``shown``."""
    for m in new:
        line = follow_line(m)
        if line is not None:
            shown["samples" if m.kind == "pv_sample" else "events"] += 1
            print(line)
    sys.stdout.flush()


def run_recover(args) -> int:
    src = check_file(args.file)
    out = Path(args.output) if args.output else src.with_name(src.stem + ".recovered.mcap")
    if out.exists() and out.resolve() == src.resolve():
        raise CliError("the output must differ from FILE", code=1)
    if out.exists() and not args.force:
        raise CliError(f"{out} exists (use --force to overwrite it)", code=1)
    state = "complete" if _mcap().is_complete(src) else "incomplete: no footer"
    try:
        n = _mcap().recover(src, out)
    except OSError as e:
        raise CliError(f"cannot write {out}: {e.strerror}", code=1) from None
    print(f"recovered {n} messages from {src} ({state}) -> {out}")
    return 0
