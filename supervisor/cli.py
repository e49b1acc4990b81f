"""``python -m supervisor``: the supervisor service of one loop.

    python -m supervisor --loop NAME [--schedule T:SP,T:SP,...]
        [--optimizer reactor [--price-schedule T:VALUE:COST,...] [--resolve-period S]]
        [--pv-range LO:HI] [--deadband X] [--lockout S] [--model KP,T,B,D[,A]]
        [--request-log FILE] [--describe-timeout S] [--listen ...] [--connect ...]
        [--zmode peer|client] [--mv-limits LO:HI] [--status-period S]
    python -m supervisor --site FILE [--group NAME | --loops A,B] [--status-period S]
        [zenoh options]

``--site`` supervises several loops of a site file (:mod:`runtime.sitefile`) in this one
process, on one Zenoh session (request logs: ``--request-log`` is then a directory,
one ``<loop>.jsonl`` file per loop; ``--status-period`` applies to every loop).

Times (schedule, lock-out, re-solve period) are plant simulated seconds.  Values may
start with a minus sign (``--pv-range -5:5``, ``--model -2.5,60,0.3,0.1``).  Exit codes: 0 stopped (SIGTERM
or SIGINT), 1 a runtime failure (Zenoh refused to open, no plant description), 2
unusable arguments (or an optimizer that does not fit the plant found).  Errors are one
line on stderr (``DDC_DEBUG=1`` shows a traceback).
"""
from __future__ import annotations

import re
import sys
import threading

from runtime import session
from runtime.reporting import logger
from runtime.cli import (CliError, add_site_arguments, arg_type, close_hosted, nonnegative,
                         parse_range, Parser, positive, run_main, site_loops,
                         site_settings, Usage, stop_on_signals, service_session)
from schemas import keys

from . import options

PROG = "python -m supervisor"


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Supervisor of one loop: publishes set points on "
                "ddc/<loop>/setpoint from a schedule, the reactor optimizer and validated "
                "operator requests (queryable ddc/<loop>/supervisor/request).")
    p.add_argument("--loop", type=arg_type(keys.check_loop),
                   help="loop name: 1-64 of A-Z a-z 0-9 _ - (required without --site)")
    p.add_argument("--schedule", type=arg_type(options.parse_schedule), metavar="T:SP,...",
                   help="timed set points: plant s and PV units")
    p.add_argument("--optimizer", choices=("reactor",),
                   help="steady-state economic optimizer choosing the set point")
    p.add_argument("--price-schedule", type=arg_type(options.parse_price_schedule),
                   metavar="T:VALUE:COST,...",
                   help="optimizer prices from plant time T s: product value $/mol, "
                        "coolant cost $/cc (default: constant default prices)")
    p.add_argument("--resolve-period", type=positive, default=3600.0, metavar="S",
                   help="optimizer re-solve period, plant s (default 3600)")
    p.add_argument("--deadband", type=nonnegative, metavar="X",
                   help="smallest optimizer set-point move published, PV units "
                        "(default: the optimizer's, 0.5 K)")
    p.add_argument("--pv-range", type=arg_type(options.parse_range), metavar="LO:HI",
                   help="operator set points allowed, PV units (default: any feasible)")
    p.add_argument("--lockout", type=nonnegative, default=0.0, metavar="S",
                   help="ramp lock-out: refuse requests for S plant s after a change "
                        "(default 0: none)")
    p.add_argument("--model", type=arg_type(options.parse_model), metavar="KP,T,B,D[,A]",
                   help="initial model until the controller reports one")
    p.add_argument("--mv-limits", type=arg_type(lambda t: parse_range(t, "MV limits")),
                   metavar="LO:HI", help="the controller's output limits when narrower than "
                   "the plant's MV range (feasibility is judged with them)")
    p.add_argument("--request-log", metavar="FILE",
                   help="append every request to FILE (JSON Lines)")
    p.add_argument("--describe-timeout", type=positive, default=30.0, metavar="S",
                   help="wall s to wait for the plant's description at start (default 30)")
    p.add_argument("--status-period", type=positive, default=1.0, metavar="S",
                   help="wall s between supervisor status messages (default 1)")
    session.add_arguments(p, role="connect")
    add_site_arguments(p)
    # argparse takes "-2.5,60,..." or "-5:5" for an option unless it looks like a plain
    # negative number; reverse-acting plants (the reactor, Kp < 0) need such values.
    p._negative_number_matcher = re.compile(r"^-\.?\d")
    return p


def loop_config(args, request_log: str | None):
    from .service import SupervisorConfig

    if args.price_schedule and args.optimizer is None:
        raise Usage(f"loop {args.loop}: --price-schedule needs --optimizer reactor")
    if args.schedule and args.optimizer:
        raise Usage(f"loop {args.loop}: give --schedule or --optimizer, not both")
    return SupervisorConfig(loop=args.loop, pv_range=args.pv_range, lockout=args.lockout,
                            deadband=args.deadband, model=args.model,
                            schedule=args.schedule, optimizer=args.optimizer,
                            prices=args.price_schedule, resolve_period=args.resolve_period,
                            request_log=request_log, mv_limits=args.mv_limits,
                            status_period=args.status_period)


def _configs(args):
    """``(site or None, [(SupervisorConfig, describe timeout s), ...])`` of the command
    line (Usage if unusable)."""
    if args.site:
        site, loops = site_loops(args, "supervisor", build_parser,
                                 allow=("request_log", "describe_timeout", "status_period"))
        logdir = args.request_log
        return site, [(loop_config(ns, None if logdir is None else f"{logdir}/{ns.loop}.jsonl"),
                       ns.describe_timeout) for _, ns in loops]
    if not args.loop:
        raise Usage("--loop is required (or --site FILE)")
    return None, [(loop_config(args, args.request_log), args.describe_timeout)]


def _request_logs(cfgs) -> list:
    """One open request log per loop (Usage, the opened ones closed, if one cannot be)."""
    from .requestlog import RequestLog

    logs = []
    try:
        for cfg, _ in cfgs:
            logs.append(RequestLog(cfg.request_log))
    except OSError as e:
        for lg in logs:
            lg.close()
        raise Usage(f"cannot open the request log {e.filename}: {e.strerror or e}") from None
    return logs


def _start(zs, services, cfgs, site, stop) -> tuple[int | None, list]:
    """Start each service once its plant describes itself: ``(exit code or None to go
    on, describe threads)``.  One loop waits here (no plant within the timeout -> 1); a
    site's loops each start as soon as their plant answers."""
    from runtime.startup import describe_once, start_when_described

    from .service import ConfigError

    if site is None:
        (service,), ((cfg, timeout),) = services, cfgs
        desc = describe_once(PROG, zs, cfg.loop, timeout, stop)
        if isinstance(desc, int):          # no description (1) or stopped (0)
            return desc, []
        try:
            service.start(desc)
        except ConfigError as e:
            raise Usage(str(e)) from None
        return None, []
    by_loop = {s.loop: s for s in services}
    return None, start_when_described(
        zs, list(by_loop), cfgs[0][1], stop, lambda loop, desc: by_loop[loop].start(desc),
        lambda loop, text: logger("supervisor")(f"loop {loop}: {text}"))


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    site, cfgs = _configs(args)
    try:
        zsettings = site_settings(args, site) if site else session.settings_from_args(args)
    except ValueError as e:
        raise Usage(str(e)) from None

    from .service import SupervisorService, run_supervisors

    logs = _request_logs(cfgs)
    # Handlers first: a SIGTERM during start-up (waiting for the plant) still ends cleanly.
    stop = stop_on_signals()
    try:
        zs = service_session(zsettings)
    except CliError:
        for lg in logs:
            lg.close()
        raise
    wake = threading.Event()
    services = [SupervisorService(zs, cfg, lg, wake) for (cfg, _), lg in zip(cfgs, logs)]
    threads = []
    try:
        code, threads = _start(zs, services, cfgs, site, stop)
        if code is not None:
            return code
        run_supervisors(services, stop)
        return 0
    finally:
        close_hosted(stop, threads, services, zs)


def main(argv: list[str] | None = None) -> int:
    return run_main(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
