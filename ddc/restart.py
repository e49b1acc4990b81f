"""``ddc restart SERVICE [--loop L]``: stop one process of the site and start it again
with its recorded command line.

SERVICE is a router (``router``, ``router-2`` ...), ``plant``, ``controller``,
``supervisor``, ``recorder`` or ``watchdog``, or a process name as ``ddc status`` lists
it (``controller-east``, ``plant-TIC101``); ``--loop L`` picks the process of that
service hosting loop L.  A process still running is sent SIGTERM, and SIGKILL after
``--timeout`` s; the new one is waited for until its pid runs and every liveliness token
it declares is present.  One line says what happened.

The plant simulator keeps its process state in memory only: a restarted plant starts
again from rest at its initial state (the output says so).
"""
from __future__ import annotations

import time

from .common import CliError, positive
from .sitecmd import (add_state_arg, connect, hosted_loops, pick_loop, present_tokens,
                      processes, site_info, site_of, tokens_of)
from .foxglove import FOXGLOVE, log_size, wait_serving
from .state import WATCHDOG, is_router

PLANT_NOTE = ("the plant simulator restarts from rest at its initial state; it cannot "
              "resume the process state")


def add_parser(sub) -> None:
    p = sub.add_parser("restart", help="stop one service of the site and start it again "
                       "with its recorded command line",
                       description="Stops the process (SIGTERM, SIGKILL after --timeout) "
                       "if it still runs, starts it again with the command line ddc up "
                       "recorded, and waits until it is alive (pid and liveliness token).")
    add_state_arg(p)
    p.add_argument("service", metavar="SERVICE",
                   help="router (router-2 ...), plant, controller, supervisor, recorder, "
                        "watchdog, or a process name as ddc status lists it")
    p.add_argument("--loop", help="the process of SERVICE that hosts this loop")
    p.add_argument("--timeout", type=positive, default=10.0,
                   help="seconds before SIGKILL of the old process")
    p.add_argument("--wait", type=positive, default=60.0,
                   help="seconds to wait for the new process to be alive")
    p.set_defaults(run=run)


def pick_process(info: dict, service: str, loop: str | None) -> str:
    """The process name of ``service`` (for ``loop``); CliError (exit 2) naming the
    choices when there is none or more than one."""
    procs = processes(info)
    if loop is None and service in procs:
        return service
    mine = [n for n in procs if n.partition("-")[0] == service]
    if loop is not None:
        loop = pick_loop(info, loop)
        mine = [n for n in mine if not is_router(n) and n != WATCHDOG
                and loop in hosted_loops(info, procs[n])]
    if len(mine) == 1:
        return mine[0]
    if not mine:
        raise CliError(f"no process {service!r}" + (f" for loop {loop}" if loop else "")
                       + f" in this site (processes: {', '.join(procs)})")
    raise CliError(f"{service}: several processes ({', '.join(mine)}): name one, or say "
                   "which loop with --loop L")


def run(args) -> int:
    site = site_of(args)
    info = site_info(site, router=False)
    name = pick_process(info, args.service, args.loop)
    argv = processes(info)[name]
    with site.lock(name):
        old = site.pid(name) if site.is_running(name) else None
        notes = site.stop(name, timeout=args.timeout)
        since = log_size(site)
        p = site.start(name, argv)
        _wait_alive(site, info, name, p, args.wait)
        if name == FOXGLOVE and wait_serving(site, p, argv, since, args.wait):
            raise CliError(f"{name} (pid {p.pid}) does not serve: "
                           + (" | ".join(site.tail(name, 2)) or "no output"), code=1)
    how = ("was not running" if old is None else
           f"was pid {old}, " + ("killed" if notes else "stopped"))
    note = f"; {PLANT_NOTE}" if name.partition("-")[0] == "plant" else ""
    print(f"restart: {name} alive again, pid {p.pid} ({how}){note}")
    return 0


def _wait_alive(site, info: dict, name: str, p, wait: float) -> None:
    """Wait until the new process ``p`` runs and every liveliness token of ``name`` is
    present (CliError with its log's last lines if it exits or is not alive in time)."""
    want = set(tokens_of(info, name))
    loops = sorted({k.split("/")[1] for k in want} - {"_site"})
    end = time.monotonic() + wait
    session = None
    try:
        while True:
            if p.poll() is not None:
                raise CliError(f"{name} exited with code {p.returncode}: "
                               + (" | ".join(site.tail(name, 3)) or "no output"), code=1)
            if not want:
                return
            if session is None:
                try:
                    session = connect(info)
                except CliError:
                    pass                        # a router restarting: try again
            if session is not None and want <= present_tokens(session, loops, timeout=0.5):
                return
            if time.monotonic() > end:
                raise CliError(f"{name} (pid {p.pid}) runs but is not alive after "
                               f"{wait:g} s: " + (" | ".join(site.tail(name, 2)) or "no output"),
                               code=1)
            time.sleep(0.1)
    finally:
        if session is not None:
            session.close()
