"""The site's watchdog (``ddc up --supervise``): start again every process that dies.

``python -m ddc.watchdog --state DIR`` runs beside the site's processes (started by
``ddc up``, stopped first by ``ddc down``).  Every ``--poll`` s it looks at each process
of the site's recorded command lines (routers and services, ``site.json`` "commands")
by its pid file; one that has died is started again with its recorded command line
after the back-off of :class:`ddc.backoff.Backoff` (1 s, 2 s, 4 s ... 30 s; reset once
it has run 60 s).  Every death and restart is one line of ``logs/watchdog.log``: what
died, its exit code when known (only the processes the watchdog started are its
children), the attempt and the delay.  A process that exited with code 2 (a
configuration it cannot use) is not started again, as systemd's
``RestartPreventExitStatus=2``.  ``ddc restart`` and the watchdog take the process's
lock (:meth:`ddc.state.Site.lock`), so never both start one.

This watches processes, not their health: a process that runs but has lost its Zenoh
session is what ``ddc status`` shows (its liveliness token is missing).
"""
from __future__ import annotations

import subprocess
import sys
import time

from runtime.cli import CliError, Parser, positive, run_main, stop_on_signals
from runtime.reporting import logger

from .backoff import Backoff
from .state import WATCHDOG, Site

__all__ = ["Watchdog", "start_watchdog", "main"]

#: Seconds between two looks at the pid files.
POLL = 0.5
#: A process exiting with this code cannot use its configuration: not restarted.
NO_RESTART_CODE = 2


class Watchdog:
    """The restarts of one site's processes.

    Parameters
    ----------
    site : Site
        The state directory (pid files, logs, locks).
    commands : dict
        Process name -> argv after ``python`` (``site.json`` "commands").
    clock : callable
        ``clock()`` -> now, s (monotonic).
    say : callable
        One log line.
    """

    def __init__(self, site: Site, commands: dict[str, list[str]], clock=time.monotonic,
                 say=print) -> None:
        self.site, self.commands, self.say = site, dict(commands), say
        self.backoff = {name: Backoff(clock) for name in self.commands}
        self.children: dict[str, subprocess.Popen] = {}
        self.given_up: set[str] = set()
        for name, b in self.backoff.items():
            if site.is_running(name):
                b.started()

    def poll(self) -> None:
        """Look at every process once: note the dead, start those whose delay is over."""
        for child in self.children.values():
            child.poll()                        # reap: a zombie is dead, not running
        for name in self.commands:
            if name not in self.given_up:
                self._look(name)
            elif self.site.is_running(name):    # `ddc restart` after the fix: watch again
                self.given_up.discard(name)
                self.backoff[name].started()
                self.say(f"{name} runs again (pid {self.site.pid(name)}): watched again")

    def _look(self, name: str) -> None:
        b = self.backoff[name]
        with self.site.lock(name, wait=False) as mine:
            if not mine:                        # `ddc restart` is at it
                return
            if self.site.is_running(name):
                if b.due is not None:           # started again by someone else
                    self.say(f"{name} runs again (pid {self.site.pid(name)}): not restarted")
                    b.started()
                return
            if b.due is None:
                self._died(name, b)
            elif b.ready():
                self._restart(name, b)

    def _died(self, name: str, b: Backoff) -> None:
        pid, code = self.site.pid(name), self._exit_code(name)
        why = (f"pid {pid}" if pid else "no pid file") + ", " + (
            f"exit code {code}" if code is not None
            else "exit code unknown: not started by the watchdog")
        if code == NO_RESTART_CODE:
            self.given_up.add(name)
            self.say(f"{name} died ({why}: a configuration it cannot use); not restarted")
            return
        delay = b.died()
        self.say(f"{name} died ({why}); restart attempt {b.attempt} in {delay:g} s")

    def _restart(self, name: str, b: Backoff) -> None:
        p = self.site.start(name, self.commands[name])
        self.children[name] = p
        b.started()
        self.say(f"{name} restarted (attempt {b.attempt}): pid {p.pid}")

    def _exit_code(self, name: str) -> int | None:
        child = self.children.get(name)
        if child is None or child.pid != self.site.pid(name):
            return None
        return child.poll()


def start_watchdog(site: Site, timeout: float) -> int:
    """Start the watchdog of the site in ``site`` (its argv recorded in ``site.json``
    "watchdog") and return its pid once it watches; on failure stop the whole site and
    raise CliError."""
    argv = ["-m", "ddc.watchdog", "--state", str(site.dir)]
    info = site.info() or {}
    site.write_info({**info, "watchdog": argv})
    p = site.start(WATCHDOG, argv)
    end = time.monotonic() + timeout
    while not any("watching" in line for line in site.tail(WATCHDOG, 20)):
        if p.poll() is not None or time.monotonic() > end:
            tail = " | ".join(site.tail(WATCHDOG, 3)) or "no output"
            site.stop_all(timeout=5.0)
            raise CliError(f"the watchdog did not start: {tail}", code=1)
        time.sleep(0.05)
    print(f"  {WATCHDOG:<18} pid {p.pid:<8} log {site.logs / (WATCHDOG + '.log')}")
    return p.pid


def build_parser() -> Parser:
    p = Parser(prog="python -m ddc.watchdog",
               description="Start again every process of a site that dies, with back-off "
                           "(ddc up --supervise starts this).")
    p.add_argument("--state", metavar="DIR", required=True, help="the site's state directory")
    p.add_argument("--poll", type=positive, default=POLL, help="seconds between looks")
    return p


def run(argv=None) -> int:
    args = build_parser().parse_args(argv)
    site = Site(args.state)
    info = site.info()
    if not info or not info.get("commands"):
        raise CliError(f"no site in {site.dir}", code=2)
    say = logger(WATCHDOG)
    stop = stop_on_signals()
    dog = Watchdog(site, info["commands"], say=lambda text: say(_stamped(text)))
    say(_stamped(f"watching {', '.join(dog.commands)} every {args.poll:g} s"))
    while not stop.wait(args.poll):
        dog.poll()
    say(_stamped("stopped"))
    return 0


def _stamped(text: str) -> str:
    return f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text}"


def main(argv=None) -> int:
    return run_main("ddc watchdog", run, argv)


if __name__ == "__main__":
    sys.exit(main())
