"""``ddc status``: every process and every loop of the site: services alive, PV, SP, MV,
mode, condition and model.

Every process of the site (routers, services, the watchdog of ``ddc up --supervise``)
is alive or down: alive when the pid of its pid file is a running process of ours and,
where a router answers, every liveliness token it declares is present.  With every
router down the processes are still listed by pid, and the liveliness and loop status
are said to be unavailable, and why.

``--json``: for a site of one loop (or with ``--loop``) one object ``{loop, plant,
endpoint, endpoints, alive, controller_status, plant_status, supervisor_status,
processes, process_status, down, liveliness}``; for a site of several loops ``{site,
endpoint, endpoints, processes, process_status, down, liveliness, loops: [{loop, plant, alive,
controller_status, plant_status, supervisor_status}, ...]}``.  ``processes`` is
``{name: pid}`` of those running; ``process_status`` ``{name: {pid, running,
tokens_missing, alive, why}}``; ``down`` the names of those not alive; ``liveliness``
"ok" or why no router answered.

Exit codes: 0 every process alive and every service of every loop shown alive; 1
anything down (named on the ``down:`` line), or no site (no site info, or none of its
processes runs); 2 unusable arguments.
"""
from __future__ import annotations

import threading

from schemas import codec, keys

from .common import CliError, fmt, print_json
from .sitecmd import (add_state_arg, connect, loops_of, pick_loop, present_tokens, processes,
                      site_info, site_of, tokens_of)
from .state import WATCHDOG, is_router

SERVICES = ("plant", "controller", "supervisor", "recorder")
KINDS = {"controller_status": keys.controller_status, "plant_status": keys.plant_status,
         "supervisor_status": keys.supervisor_status}
#: Who reports rejected wire input, by status kind (the "bad input" figures).
_REPORTERS = (("plant", "plant_status"), ("controller", "controller_status"),
              ("supervisor", "supervisor_status"))


def add_parser(sub) -> None:
    p = sub.add_parser("status", help="every loop: services alive, PV, SP, MV, mode, model")
    add_state_arg(p)
    p.add_argument("--loop", help="one loop only (default: every loop of the site)")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("--wait", type=float, default=2.0, help="seconds to wait for status messages")
    p.set_defaults(run=run)


def latest_status(session, loops: list[str], wait: float) -> dict[str, dict]:
    """``{loop: {kind: message}}``: the first status of each kind of :data:`KINDS` of
    each loop seen within ``wait`` s (returns as soon as every loop has all of them)."""
    got: dict[str, dict] = {lp: {} for lp in loops}
    lock, done = threading.Lock(), threading.Event()
    complete = [0]

    def on(loop, kind):
        def cb(sample):
            try:
                msg = codec.decode(kind, sample.payload.to_bytes(), loop=loop)
            except codec.WireError:
                return
            with lock:
                if kind not in got[loop]:
                    got[loop][kind] = msg
                    if len(got[loop]) == len(KINDS):
                        complete[0] += 1
                        if complete[0] == len(loops):
                            done.set()
        return cb

    subs = [session.declare_subscriber(key(lp), on(lp, kind))
            for lp in loops for kind, key in KINDS.items()]
    done.wait(wait)
    for s in subs:
        s.undeclare()
    with lock:
        return {lp: dict(v) for lp, v in got.items()}


def collect(info: dict, loops: list[str], wait: float) -> tuple[list[dict], set | None, str | None]:
    """One object per loop (its services alive and its latest status messages), the
    liveliness tokens present (None when no router answers) and why not (None if it
    did)."""
    try:
        session = connect(info)
    except CliError as e:
        tokens, st, why = None, {}, str(e)
    else:
        try:
            tokens, st, why = present_tokens(session, loops), latest_status(session, loops, wait), None
        finally:
            session.close()
    plants = info.get("plants") or {}
    return [{"loop": lp, "plant": plants.get(lp, info.get("plant")),
             "alive": sorted(k.rsplit("/", 1)[-1] for k in tokens or ()
                             if k.startswith(keys.alive_all(lp)[:-1])), **st.get(lp, {})}
            for lp in loops], tokens, why


def _expected(info: dict) -> set[str]:
    return set(info.get("services") or SERVICES)


def process_states(site, info: dict, tokens: set | None) -> dict[str, dict]:
    """``{process: {pid, running, tokens_missing, alive, why}}`` for every process of the
    site: alive when its pid runs and (where a router answered) every liveliness token
    it declares is present."""
    out = {}
    for name in sorted(processes(info), key=_order):
        pid, running = site.pid(name), site.is_running(name)
        missing = [] if tokens is None else [k for k in tokens_of(info, name) if k not in tokens]
        why = (None if running and not missing else
               "no pid file" if pid is None else f"pid {pid} not running" if not running
               else f"no liveliness token {', '.join(missing[:3])}"
                    + (" ..." if len(missing) > 3 else ""))
        out[name] = {"pid": pid, "running": running, "tokens_missing": missing,
                     "alive": why is None, "why": why}
    return out


def _order(name: str) -> tuple:
    """Routers first, then the services, the watchdog last."""
    return (not is_router(name), name == WATCHDOG, name)


def run(args) -> int:
    site = site_of(args)
    info = site_info(site, router=False)
    loops = [pick_loop(info, args.loop)] if args.loop else loops_of(info)
    rows, tokens, why = collect(info, loops, args.wait)
    procs = process_states(site, info, tokens)
    down = [n for n, p in procs.items() if not p["alive"]]
    want = _expected(info)
    ok = not down and tokens is not None and all(want <= set(r["alive"]) for r in rows)
    if args.json:
        _print_json(site, info, rows, procs, down, why)
    else:
        _print_processes(site, info, procs, down)
        _print_loops(rows, tokens, why, want, args.wait)
    return 0 if ok else 1


def _print_json(site, info: dict, rows: list[dict], procs: dict[str, dict], down: list[str],
                why: str | None) -> None:
    """The ``--json`` object: one loop's merged with the site's head, or the site's with
    a list of loops."""
    head = {"endpoint": info["endpoint"], "endpoints": _endpoints(info),
            "processes": site.running(), "process_status": procs, "down": down,
            "liveliness": why or "ok"}
    if len(rows) == 1:
        print_json({**rows[0], **head})
    else:
        print_json({"site": info.get("site"), **head, "loops": rows})


def _print_loops(rows: list[dict], tokens: set | None, why: str | None, want: set[str],
                 wait: float) -> None:
    """One loop in detail, several as a table, or (no router answered) their names only."""
    if tokens is None:
        print(f"liveliness and loop status unavailable: {why}")
        shown = [f"{r['loop']} ({r['plant']})" for r in rows[:10]]
        print(f"loops: {', '.join(shown)}" + (" ..." if len(rows) > 10 else ""))
    elif len(rows) == 1:
        _one(rows[0], want, wait)
    else:
        _table(rows, want, wait)


def _endpoints(info: dict) -> list[str]:
    return list(info.get("endpoints") or [info["endpoint"]])


def _print_processes(site, info: dict, procs: dict[str, dict], down: list[str]) -> None:
    """The site's head line, one line per process (alive, or DOWN and why), the down."""
    eps = _endpoints(info)
    print(f"{info.get('site') or 'site'} in {site.dir}: {len(loops_of(info))} loop(s), "
          f"router{'s' if len(eps) > 1 else ''} {', '.join(eps)}, "
          f"up since {info.get('started', '?')}")
    for proc, p in procs.items():
        state = "alive" if p["alive"] else f"DOWN ({p['why']})"
        print(f"  {proc:<20} {'pid ' + str(p['pid']) if p['pid'] else '':<10} {state}")
    if down:
        print(f"down: {', '.join(down)}")


def _count(x) -> int:
    """Total of the counters in a ``rejected`` object (flat or by message kind)."""
    return sum(_count(v) for v in x.values()) if isinstance(x, dict) else int(x)


def bad_input(r: dict) -> dict[str, int | None]:
    """Rejected wire payloads so far by the service that rejected them (services whose
    status was seen; None when a status does not carry its counters)."""
    return {who: None if r[kind].get("rejected") is None else _count(r[kind]["rejected"])
            for who, kind in _REPORTERS if r.get(kind)}


def _one(r: dict, want: set[str], wait: float) -> None:
    missing = want - set(r["alive"])
    print(f"loop {r['loop']} ({r['plant']}): alive {', '.join(r['alive']) or 'nothing'}"
          + (f"; missing {', '.join(sorted(missing))}" if missing else ""))
    c, p = r.get("controller_status"), r.get("plant_status")
    if p:
        print(f"plant       t {fmt(p.get('t'), 's')}  PV {fmt(p.get('pv'))}  MV {fmt(p.get('mv'))}"
              f"  {p.get('mode', '')}{_speed(p)} {p.get('condition', '')}")
    if c:
        _print_controller(c)
    s = r.get("supervisor_status")
    if s:
        print(_supervisor_line(s))
    _print_bad_input(r)
    if not c and not p and not s:
        print(f"no status messages within {wait:g} s")


def _speed(p: dict) -> str:
    """A realtime plant's speed, `` at 30x`` (nothing in lockstep)."""
    return f" at {p['speed']:g}x" if p.get("speed") else ""


def _print_controller(c: dict) -> None:
    """The controller's mode, SP, PV and MV, identification's progress while it runs,
    and its model (of increases) if it has one."""
    model = (c.get("models") or {}).get("up") or {}
    print(f"controller  mode {c.get('mode')}  {c.get('condition', '')}  SP {fmt(c.get('sp'))}"
          f"  PV {fmt(c.get('pv'))}  MV {fmt(c.get('mv'))}")
    if c.get("identification"):
        from controller.identification import progress_text
        print(f"            {progress_text(c['identification'])}")
    if model:
        print(f"model       Kp {fmt(model.get('Kp'))}  T {fmt(model.get('T'), 's')}  "
              f"b {fmt(model.get('b'))}  d {fmt(model.get('d'))}")
    plan = (c.get("plan_models") or {}).get("up")
    if plan:
        print(f"planning    {_plan_text(plan)}  (N-segment plans)")
    ab = c.get("last_abort")
    if ab:
        n = (c.get("counters") or {}).get("transients_aborted")
        print(f"aborted     {n if n is not None else '?'} transient(s); last at t "
              f"{fmt(ab.get('t'), 's')}: {ab.get('reason')}")


def _supervisor_line(s: dict) -> str:
    """The supervisor's condition, request counters and last set point."""
    n, last = s["counters"], s.get("last_setpoint")
    busy = f" ({s['busy']})" if s.get("busy") else ""
    return (f"supervisor  {s['condition']}{busy}  requests {n['requests']} ({n['accepted']} "
            f"accepted, {n['refused']} refused, {n['invalid']} invalid)  set points "
            f"{n['published']}" + (f", last {fmt(last['r'])} from {last['source']}"
                                   if last else ""))


def _print_bad_input(r: dict) -> None:
    """Rejected wire input by service, then each service's own latest reason."""
    bad = bad_input(r)
    if not bad:
        return
    print("bad input   " + ", ".join(f"{who} {'?' if n is None else n}"
                                     for who, n in bad.items()) + " rejected")
    for who, kind in _REPORTERS:
        why = (r.get(kind) or {}).get("last_reject")
        if bad.get(who) and why:
            print(f"            {who}: {why[:120]}")


def _table(rows: list[dict], want: set[str], wait: float) -> None:
    order = [s for s in SERVICES if s in want]
    print(f"{'loop':<14} {'plant':<13} {'alive':<6} {'cond':<8} {'mode':<11} "
          f"{'SP':>10} {'PV':>10} {'MV':>10} {'t, s':>10} {'bad':>5}  model Kp, T")
    for r in rows:
        print(_table_row(r, order))
    silent = [r["loop"] for r in rows if not r.get("controller_status")]
    if silent:
        print(f"no controller status within {wait:g} s from: {', '.join(silent[:10])}"
              + (" ..." if len(silent) > 10 else ""))
    print(f"alive: {' '.join(f'{s[0].upper()}={s}' for s in order)}")


def _table_row(r: dict, order: list[str]) -> str:
    """One loop's line of the table: the controller's figures, the plant's where the
    controller has not reported."""
    alive = "".join(s[0].upper() if s in r["alive"] else "-" for s in order)
    c, p = r.get("controller_status") or {}, r.get("plant_status") or {}
    m = (c.get("models") or {}).get("up") or {}
    cond = c.get("condition") or ("?" if not p else p.get("condition", "?"))
    model = f"{fmt(m.get('Kp'))}, {fmt(m.get('T'))}" if m else "-"
    return (f"{r['loop']:<14} {str(r['plant']):<13} {alive:<6} {cond:<8} "
            f"{str(c.get('mode', '-')):<11} {fmt(c.get('sp')):>10} {fmt(c.get('pv', p.get('pv'))):>10} "
            f"{fmt(c.get('mv', p.get('mv'))):>10} {fmt(p.get('t', c.get('t'))):>10} "
            f"{_bad_total(r):>5}  {model}")


def _bad_total(r: dict) -> str:
    """Rejected wire input of every service of a loop, "?" if a count is unknown, "-"
    without any status."""
    bad = bad_input(r)
    if not bad:
        return "-"
    return "?" if None in bad.values() else str(sum(bad.values()))


def _plan_text(d: dict) -> str:
    """A planning model in words; the model classes (numpy) are imported only when a
    status carries one, so ``ddc status`` starts as fast as before."""
    from controller.wire import plan_model_text
    return plan_model_text(d)
