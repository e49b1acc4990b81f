"""``ddc down``: stop every service of the site cleanly (SIGTERM, then kill)."""
from __future__ import annotations

from .common import positive
from .sitecmd import add_state_arg, site_of


def add_parser(sub) -> None:
    p = sub.add_parser("down", help="stop every service of the site",
                       description="SIGTERM to every process: the watchdog (ddc up "
                       "--supervise) first, so it restarts nothing being stopped, the "
                       "routers last; SIGKILL after the timeout; removes the pid files. No "
                       "orphans, no stale pid files.")
    add_state_arg(p)
    p.add_argument("--timeout", type=positive, default=10.0, help="seconds before SIGKILL")
    p.set_defaults(run=run)


def run(args) -> int:
    site = site_of(args)
    running = site.running()
    notes = site.stop_all(timeout=args.timeout)
    if not running:
        print(f"down: nothing was running in {site.dir}")
        return 0
    print(f"down: stopped {', '.join(sorted(running))}")
    for n in notes:
        print(f"  {n}")
    return 0
