"""``ddc watch``: a live terminal view of one loop, readable at a glance.

The trend is PV, SP and MV side by side over one time axis (three aligned sparklines,
PV and SP on one scale) long enough to show a whole transient of the loop's plant: 1.5
times the plan's t5 of the current or last transient, else twice the model's lags and
dead time, else 200 sample periods; a step test's, 1.5 times its expected length.
Through a transient the axis runs to just past its t5, so the trend fills in towards
the marks ``0`` (the change), ``2``, ``4`` and ``5`` (t2, t4, t5) under it (a step
test: ``0`` at the step and ``|`` at its expected end).

:func:`render` is pure (plain data in, text out); :func:`run` only gathers the data.
"""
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
#: Trend columns.
WIDTH = 72
#: The window is this many times the plan's t5 (a transient and its settling)...
T5_SPAN = 1.5
#: ... and ends this many times t5 after its change while it is the latest.
T5_END = 1.1
#: The time axis's marks after the change's ``0``, by the key of their time.
MARKS = (("2", "t2"), ("4", "t4"), ("5", "t5"), ("|", "t_end"))
#: Samples kept (the longest window: a step test of 20,000 sample periods).
KEEP = 20000


def add_parser(sub) -> None:
    p = sub.add_parser("watch", help="live view: PV, SP, MV, mode, countdown, trend",
                       description="A live view of one loop: PV, SP and MV, the mode and "
                       "the countdown to its next switch, identification progress, and a "
                       "trend of PV, SP and MV long enough for a whole transient with its "
                       "change (0), t2, t4 and t5 marked on the time axis.")
    add_state_arg(p)
    p.add_argument("--loop", help="loop name (default: the site's only loop)")
    p.add_argument("--interval", type=float, default=0.5, help="refresh period, s")
    p.add_argument("--once", action="store_true", help="print one frame and exit")
    p.set_defaults(run=run)


def sparkline(values, width: int = 60, lo: float | None = None,
              hi: float | None = None) -> str:
    """One character per value (None: a blank) on the scale ``lo .. hi`` (default the
    values' own range); the last ``width`` values."""
    v = list(values)[-width:]
    have = [x for x in v if x is not None]
    if not have:
        return " " * len(v)
    lo = min(have) if lo is None else lo
    hi = max(have) if hi is None else hi
    span = hi - lo or 1.0
    return "".join(" " if x is None else
                   BARS[min(len(BARS) - 1, max(0, int((x - lo) / span * len(BARS))))]
                   for x in v)


def _length(transient: dict) -> float | None:
    """A transient's length after its change, s: its t5, or a step test's expected
    length (``t_end``)."""
    return transient.get("t5") or transient.get("t_end")


def window(now: float, scale: float, transient: dict | None) -> tuple[float, float]:
    """The trend's plant-time span ``(lo, hi)``, s: ``scale`` s long, ending now, or
    while the transient (``{"t_start", "t5"}``, s; a step test's ``t_end`` for t5) is
    still to end, just past its end."""
    hi = now
    if transient and _length(transient):
        hi = max(now, transient["t_start"] + T5_END * _length(transient))
    return hi - scale, hi


def trend_scale(ctl: dict | None, transient: dict | None, dt: float) -> float:
    """How much plant time (s) the trend shows (see the module docstring)."""
    if transient and _length(transient):
        return T5_SPAN * _length(transient)
    m = ((ctl or {}).get("models") or {}).get("up") or {}
    if m.get("T"):
        return 2.0 * m["T"] * (1.0 + m.get("b", 0.0) + m.get("d", 0.0))
    return 200.0 * dt


def step_view(ctl: dict | None) -> dict | None:
    """The step test under way as a transient for the trend (``{"t_start", "t_end"}``:
    the step and its expected end, s), None when none runs or its length is unknown."""
    ident = (ctl or {}).get("identification") or {}
    if ident.get("phase") not in ("step", "step_back") or not ident.get("expected") \
            or ctl.get("t") is None:
        return None
    return {"t_start": ctl["t"] - ident["elapsed"], "t_end": ident["expected"]}


def columns(trend, lo: float, hi: float, width: int = WIDTH) -> list[tuple | None]:
    """The sample shown in each of ``width`` columns over ``[lo, hi]`` plant s (column
    ``c`` spans ``[lo + c w, lo + (c + 1) w)``, ``w = (hi - lo) / width``): the last of
    ``trend`` (``(t, ...)`` in time order) before the column's end; None before the
    first sample and in columns that start after the last (the future)."""
    out: list[tuple | None] = [None] * width
    if not trend or hi <= lo:
        return out
    step = (hi - lo) / width
    t_last = trend[-1][0]
    i, last = 0, None
    for c in range(width):
        end = lo + (c + 1) * step
        while i < len(trend) and (trend[i][0] < end or c == width - 1):
            last = trend[i]
            i += 1
        if last is not None and lo + c * step <= t_last:
            out[c] = last
    return out


def column_of(t: float, lo: float, hi: float, width: int = WIDTH) -> int | None:
    """The column of plant time ``t`` on ``[lo, hi]``, None outside it."""
    if hi <= lo or not lo <= t <= hi:
        return None
    return min(width - 1, int((t - lo) / (hi - lo) * width))


def time_axis(lo: float, hi: float, transient: dict | None, width: int = WIDTH) -> str:
    """The axis under the trend: ``0`` at the change and ``2``, ``4``, ``5`` at its t2,
    t4 and t5 (``transient``: ``{"t_start", "t2", "t4", "t5"}``, times after the
    change, s; a step test's expected end ``t_end`` is ``|``), dots elsewhere."""
    axis = ["·"] * width
    if transient:
        t0 = transient["t_start"]
        marks = [("0", 0.0)] + [(m, transient[k]) for m, k in MARKS if k in transient]
        for mark, after in marks:
            c = column_of(t0 + after, lo, hi, width)
            if c is not None:
                axis[c] = mark
    return "".join(axis)


def trend_lines(trend, transient: dict | None, scale: float, desc: dict,
                width: int = WIDTH) -> list[str]:
    """PV, SP and MV as three aligned sparklines (PV and SP on one scale, MV on the
    plant's MV range) over the window, and the marked time axis."""
    if not trend:
        return []
    lo, hi = window(trend[-1][0], scale, transient)
    cols = columns(trend, lo, hi, width)
    pv = [None if c is None else c[1] for c in cols]
    sp = [None if c is None else c[2] for c in cols]
    mv = [None if c is None else c[3] for c in cols]
    both = [x for x in pv + sp if x is not None]
    plo, phi = _pv_scale(both)
    mvs = [x for x in mv if x is not None]
    mlo = desc.get("mv_min", min(mvs) if mvs else 0.0)
    mhi = desc.get("mv_max", max(mvs) if mvs else 1.0)
    pu, mu = desc.get("pv_units", ""), desc.get("mv_units", "")
    return [f"  PV {sparkline(pv, width, plo, phi)}  {plo:.4g} .. {phi:.4g} {pu}",
            f"  SP {sparkline(sp, width, plo, phi)}",
            f"  MV {sparkline(mv, width, mlo, mhi)}  {mlo:.4g} .. {mhi:.4g} {mu}",
            f"     {time_axis(lo, hi, transient, width)}  t {lo:.5g} .. {hi:.5g} s"]


def trend_width() -> int:
    """Trend columns for this terminal: :data:`WIDTH`, fewer on a narrow one (a trend
    line carries about 24 characters beside its columns)."""
    import shutil
    return max(20, min(WIDTH, shutil.get_terminal_size((WIDTH + 24, 24)).columns - 24))


#: The PV scale spans at least this fraction of the PV's magnitude: a PV at rest
#: (71 degF +- 1e-6) draws flat, not rounding differences blown up to full height.
MIN_SPAN = 1e-3
#: ... and at least this much, PV units (a PV resting at 0).
MIN_ABS_SPAN = 1e-6


def _pv_scale(values) -> tuple[float, float]:
    """``(lo, hi)`` of the PV and SP trend: their range, widened about its middle to at
    least :data:`MIN_SPAN` of their magnitude."""
    if not values:
        return 0.0, 1.0
    lo, hi = min(values), max(values)
    least = max(MIN_SPAN * max(abs(lo), abs(hi)), MIN_ABS_SPAN)
    if hi - lo < least:
        # The middle falls inside a bar, not on the edge between two (where 1e-9 of
        # jitter would flip it).
        mid = (lo + hi) / 2
        lo = mid - 0.45 * least
        hi = lo + least
    return lo, hi


def render(loop: str, desc: dict, ctl: dict | None, plant: dict | None, trend,
           sup: dict | None = None, transient: dict | None = None,
           width: int = WIDTH) -> str:
    """One frame as text (pure: no terminal needed).  ``trend``: ``(t, pv, sp, mv)``
    samples in time order (plant s, PV, SP, MV units; SP or MV None when unknown);
    ``transient``: the current or last transient ``{"t_start", "t2", "t4", "t5"}``
    (its change at ``t_start`` plant s, the switches s after it) or None."""
    pu, mu = desc.get("pv_units", ""), desc.get("mv_units", "")
    lines = [f"ddc watch  {loop} ({desc.get('name', '?')})" +
             (f"   t = {ctl['t']:.1f} s" if ctl and ctl.get("t") is not None else "")]
    if ctl is None:
        lines.append("  waiting for the controller's status...")
    else:
        lines += _controller_lines(ctl, pu, mu)
    if plant:
        lines.append(f"  plant {plant.get('mode', '')} {plant.get('condition', '')}"
                     + (f" at {plant['speed']:g}x" if plant.get("speed") else "")
                     + f"  MV held {fmt(plant.get('mv'), mu)}")
    if ctl is not None and not sup:
        lines.append("  supervisor: no status")
    if sup:
        lines.append(_supervisor_line(sup, pu))
    shown = step_view(ctl) or transient
    scale = trend_scale(ctl, shown, float(desc.get("dt") or 1.0))
    lines += trend_lines(list(trend), shown, scale, desc, width)
    return "\n".join(lines)


def _controller_lines(ctl: dict, pu: str, mu: str) -> list[str]:
    """PV, SP and MV; the mode with the countdown to its next switch and the plan;
    identification's progress; the model (of increases) if the controller has one."""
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
    if ctl.get("identification"):
        from controller.identification import progress_text
        lines.append(f"  {progress_text(ctl['identification'])}")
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


def transient_from_status(ctl: dict | None) -> dict | None:
    """The transient in progress as :func:`render` takes it, from a controller status
    alone: its ``switches`` (the plan in force: they follow a re-plan, an adaptation at
    t2 or a correction), else -- a controller that sends none -- the change time as the
    next switch's time less the time left to it."""
    ctl = ctl or {}
    sw = ctl.get("switches")
    if sw:
        z = sw["t_start"]
        return {"t_start": z, "t2": sw["t2"] - z, "t4": sw["t4"] - z, "t5": sw["t5"] - z}
    plan = ctl.get("plan")
    mode, left, t = ctl.get("mode"), ctl.get("time_left"), ctl.get("t")
    if not plan or left is None or t is None or mode not in NEXT or plan.get("segments"):
        return None
    nxt = plan[NEXT[mode][0]]
    return {"t_start": t + left - nxt, "t2": plan["t2"], "t4": plan["t4"], "t5": plan["t5"]}


class _Feed:
    """What the subscriptions gather for the frames (every method under the lock)."""

    def __init__(self) -> None:
        self.state = {"ctl": None, "plant": None, "sup": None}
        self.trend: deque = deque(maxlen=KEEP)
        self.transient: dict | None = None
        self.lock = threading.Lock()

    def take(self, slot: str, msg: dict) -> None:
        if slot == "pv":
            ctl = self.state["ctl"] or {}
            if self.trend and msg["t"] < self.trend[-1][0]:
                self.trend.clear()                     # a plant restart: time went back
            self.trend.append([msg["t"], msg["pv"], ctl.get("sp"), None])
        elif slot == "mv":
            for row in reversed(self.trend):           # the answer to its own sample
                if row[0] == msg["t"]:
                    row[3] = msg["mv"]
                    break
        elif slot == "event":
            if msg.get("kind") == "transient_started" and msg.get("plan"):
                p = msg["plan"]
                self.transient = {"t_start": msg.get("t_start", msg["t"]), "t2": p["t2"],
                                  "t4": p["t4"], "t5": p["t5"]}
        else:
            self.state[slot] = msg
            if slot == "ctl" and (msg.get("switches") or self.transient is None):
                # The status's switches are the plan in force: they move the marks when
                # the controller re-plans or adapts; the last transient's stay after it.
                self.transient = transient_from_status(msg) or self.transient

    def frame(self, loop: str, desc: dict) -> str:
        rows = [tuple(r) for r in self.trend]
        # An MV not (yet) seen for a sample: the one before it held.
        for i in range(1, len(rows)):
            if rows[i][3] is None and rows[i - 1][3] is not None:
                rows[i] = rows[i][:3] + (rows[i - 1][3],)
        return render(loop, desc, self.state["ctl"], self.state["plant"], rows,
                      self.state["sup"], self.transient, width=trend_width())


_KINDS = (("controller_status", "ctl", keys.controller_status),
          ("plant_status", "plant", keys.plant_status),
          ("supervisor_status", "sup", keys.supervisor_status),
          ("pv_sample", "pv", keys.pv), ("mv_command", "mv", keys.mv),
          ("transient_event", "event", keys.event))


def _describe(session, loop: str) -> dict:
    for reply in session.get(keys.plant_describe(loop), timeout=2.0):
        try:
            return codec.decode("plant_description", reply.ok.payload.to_bytes())
        except Exception:
            pass
    return {}


def run(args) -> int:
    site = site_of(args)
    info = site_info(site)
    loop = pick_loop(info, args.loop)
    session = connect(info)
    feed = _Feed()
    desc = _describe(session, loop)

    def cb(kind, slot):
        def f(sample):
            try:
                msg = codec.decode(kind, sample.payload.to_bytes(), loop=loop)
            except codec.WireError:
                return
            with feed.lock:
                feed.take(slot, msg)
        return f

    subs = [session.declare_subscriber(key(loop), cb(kind, slot)) for kind, slot, key in _KINDS]
    try:
        if args.once:
            _once(feed, loop, desc, args.interval)
            return 0
        while True:
            with feed.lock:
                text = feed.frame(loop, desc)
            sys.stdout.write("\x1b[H\x1b[2J" + text + "\n  (Ctrl-C to quit)\n")
            sys.stdout.flush()
            time.sleep(args.interval)
    except KeyboardInterrupt:
        return 0
    finally:
        for s in subs:
            s.undeclare()
        session.close()


def _once(feed: _Feed, loop: str, desc: dict, interval: float) -> None:
    """Print one frame: after at least a second of trend, once every status has come
    (by default each service sends one at least every second), at most 3 s."""
    start = time.monotonic()
    time.sleep(max(interval, 1.0))
    while time.monotonic() - start < 3.0:
        with feed.lock:
            if all(feed.state.values()):
                break
        time.sleep(0.05)
    with feed.lock:
        print(feed.frame(loop, desc))
