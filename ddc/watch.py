"""``ddc watch``: a live terminal view of one loop, readable at a glance."""
from __future__ import annotations

import sys
import threading
import time
from collections import deque

from schemas import codec, keys

from .common import fmt
from .sitecmd import add_state_arg, connect, pick_loop, site_info, site_of

BARS = "▁▂▃▄▅▆▇█"
NEXT = {"BANG1": ("t2", "switch to the second bound"), "BANG2": ("t4", "hold mf"),
        "HOLD": ("t5", "hand back to PID")}


def add_parser(sub) -> None:
    p = sub.add_parser("watch", help="live view: PV, SP, MV, mode, countdown, trend")
    add_state_arg(p)
    p.add_argument("--loop", help="loop name (default: the site's only loop)")
    p.add_argument("--interval", type=float, default=0.5, help="refresh period, s")
    p.add_argument("--once", action="store_true", help="print one frame and exit")
    p.set_defaults(run=run)


def sparkline(values, width: int = 60) -> str:
    v = list(values)[-width:]
    if not v:
        return ""
    lo, hi = min(v), max(v)
    span = hi - lo or 1.0
    return "".join(BARS[min(len(BARS) - 1, int((x - lo) / span * len(BARS)))] for x in v)


def render(loop: str, desc: dict, ctl: dict | None, plant: dict | None, trend,
           sup: dict | None = None) -> str:
    """One frame as text (pure: no terminal needed)."""
    pu, mu = desc.get("pv_units", ""), desc.get("mv_units", "")
    lines = [f"ddc watch  {loop} ({desc.get('name', '?')})" +
             (f"   t = {ctl['t']:.1f} s" if ctl and ctl.get("t") is not None else "")]
    if ctl is None:
        lines.append("  waiting for the controller's status...")
    else:
        lines += _controller_lines(ctl, pu, mu)
    if plant:
        lines.append(f"  plant {plant.get('mode', '')} {plant.get('condition', '')}  "
                     f"MV held {fmt(plant.get('mv'), mu)}")
    if ctl is not None and not sup:
        lines.append("  supervisor: no status")
    if sup:
        lines.append(_supervisor_line(sup, pu))
    if trend:
        lines.append(f"  PV trend {min(trend):.4g} .. {max(trend):.4g} {pu}")
        lines.append(f"  {sparkline(trend)}")
    return "\n".join(lines)


def _controller_lines(ctl: dict, pu: str, mu: str) -> list[str]:
    """PV, SP and MV; the mode with the countdown to its next switch and the plan; the
    model (of increases) if the controller has one."""
    lines = [f"  PV {fmt(ctl.get('pv'), pu):>16}   SP {fmt(ctl.get('sp'), pu):>16}   "
             f"MV {fmt(ctl.get('mv'), mu):>14}"]
    mode = ctl.get("mode", "?")
    line = f"  mode {mode:<10} {ctl.get('condition', '')}"
    plan = ctl.get("plan") or {}
    if mode in NEXT and ctl.get("time_left") is not None:
        key, what = NEXT[mode]
        line += f"   {key} in {ctl['time_left']:.1f} s ({what})"
    if plan:
        line += f"   plan t2 {fmt(plan.get('t2'))} t4 {fmt(plan.get('t4'))} t5 {fmt(plan.get('t5'))} s"
    lines.append(line)
    models = ctl.get("models") or {}
    m = models.get("up") or {}
    if m:
        lines.append(f"  model Kp {fmt(m.get('Kp'))}  T {fmt(m.get('T'), 's')}  "
                     f"b {fmt(m.get('b'))}  d {fmt(m.get('d'))}")
    return lines


def _supervisor_line(sup: dict, pu: str) -> str:
    """The supervisor's condition, the last set point it published and its last decision."""
    last, dec = sup.get("last_setpoint"), sup.get("last_decision")
    line = f"  supervisor {sup.get('condition', '?')}"
    if last:
        line += f"  last SP {fmt(last.get('r'), pu)} from {last.get('source')}"
    if dec:
        line += (f"  last decision {dec.get('status')}"
                 + (f" ({dec['category']})" if dec.get("category") else ""))
    return line


def run(args) -> int:
    site = site_of(args)
    info = site_info(site)
    loop = pick_loop(info, args.loop)
    session = connect(info)
    state = {"ctl": None, "plant": None, "sup": None}
    trend = deque(maxlen=600)
    lock = threading.Lock()
    desc = {}
    for reply in session.get(keys.plant_describe(loop), timeout=2.0):
        try:
            desc = codec.decode("plant_description", reply.ok.payload.to_bytes())
        except Exception:
            pass

    def cb(kind, slot):
        def f(sample):
            try:
                msg = codec.decode(kind, sample.payload.to_bytes(), loop=loop)
            except codec.WireError:
                return
            with lock:
                if slot == "pv":
                    trend.append(msg["pv"])
                else:
                    state[slot] = msg
        return f

    subs = [session.declare_subscriber(keys.controller_status(loop), cb("controller_status", "ctl")),
            session.declare_subscriber(keys.plant_status(loop), cb("plant_status", "plant")),
            session.declare_subscriber(keys.supervisor_status(loop),
                                       cb("supervisor_status", "sup")),
            session.declare_subscriber(keys.pv(loop), cb("pv_sample", "pv"))]
    def frame() -> str:                      # call with the lock held
        return render(loop, desc, state["ctl"], state["plant"], list(trend), state["sup"])

    try:
        if args.once:
            # At least a second of trend; then until every status has come (by default
            # each service sends one at least every second), at most 3 s.
            start = time.monotonic()
            time.sleep(max(args.interval, 1.0))
            while time.monotonic() - start < 3.0:
                with lock:
                    if all(state.values()):
                        break
                time.sleep(0.05)
            with lock:
                print(frame())
            return 0
        while True:
            with lock:
                text = frame()
            sys.stdout.write("\x1b[H\x1b[2J" + text + "\n  (Ctrl-C to quit)\n")
            sys.stdout.flush()
            time.sleep(args.interval)
    except KeyboardInterrupt:
        return 0
    finally:
        for s in subs:
            s.undeclare()
        session.close()
