"""A site's state directory: pid files, service logs, endpoints and the runs directory.

``--state DIR`` (default ``$DDC_STATE``, else ``~/.local/state/ddc``) holds::

    site.json            loop, plant, router endpoint, services and their command lines
    pids/<process>.pid   one per running process (routers, services, the watchdog)
    logs/<process>.log   each process's stdout and stderr
    locks/<process>.lock held while a process is stopped or started again, so ``ddc
                         restart`` and the watchdog (``ddc up --supervise``) never both
                         start one
    runs/                transient MCAP files (unless --runs says otherwise)

so two sites (or two test runs) with different state directories never touch each other.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["default_state", "Site", "WATCHDOG", "is_router"]

#: The process name of the site's watchdog (``ddc up --supervise``, :mod:`ddc.watchdog`).
WATCHDOG = "watchdog"


def is_router(name: str) -> bool:
    """Whether process ``name`` is one of the site's routers (``router``, ``router-2``...)."""
    return name.startswith("router")


def default_state() -> Path:
    env = os.environ.get("DDC_STATE")
    return Path(env) if env else Path.home() / ".local" / "state" / "ddc"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie (our own child not yet reaped) is not alive.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


class Site:
    """The state directory of one site."""

    def __init__(self, state) -> None:
        self.dir = Path(state).expanduser()
        self.pids = self.dir / "pids"
        self.logs = self.dir / "logs"

    @property
    def info_path(self) -> Path:
        return self.dir / "site.json"

    def info(self) -> dict | None:
        try:
            return json.loads(self.info_path.read_text())
        except (OSError, ValueError):
            return None

    def write_info(self, info: dict) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.info_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(info, indent=1))
        os.replace(tmp, self.info_path)

    def pid(self, name: str) -> int | None:
        """The pid in process ``name``'s pid file (running or not), None without one."""
        try:
            return int((self.pids / f"{name}.pid").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return None

    def is_running(self, name: str) -> bool:
        """Whether process ``name``'s pid file names a live process of ours."""
        pid = self.pid(name)
        return pid is not None and _alive(pid) and self._is_ours(pid, name)

    def running(self) -> dict[str, int]:
        """``{process: pid}`` of processes whose pid file names a live process of ours."""
        names = sorted(f.stem for f in self.pids.glob("*.pid")) if self.pids.exists() else []
        return {n: self.pid(n) for n in names if self.is_running(n)}

    @contextlib.contextmanager
    def lock(self, name: str, wait: bool = True):
        """Hold process ``name``'s lock file while stopping or starting it (yields False,
        holding nothing, when ``wait`` is False and another holds it)."""
        d = self.dir / "locks"
        d.mkdir(parents=True, exist_ok=True)
        with open(d / f"{name}.lock", "a") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            except BlockingIOError:
                yield False
                return
            try:
                yield True
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def stop(self, name: str, timeout: float = 10.0) -> list[str]:
        """Stop process ``name`` if it runs (SIGTERM, SIGKILL after ``timeout`` s) and
        remove its pid file; a note if it had to be killed."""
        notes = _stop({name: self.pid(name)}, timeout) if self.is_running(name) else []
        (self.pids / f"{name}.pid").unlink(missing_ok=True)
        return notes

    def _is_ours(self, pid: int, service: str) -> bool:
        # A recycled pid would not carry our state directory on its command line.
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            return True
        return "python" in cmd or "ddc" in cmd

    def start(self, service: str, argv: list[str]) -> subprocess.Popen:
        """Start ``python argv...`` in the background, detached, logging to logs/."""
        self.pids.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(parents=True, exist_ok=True)
        log = open(self.logs / f"{service}.log", "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen([sys.executable, *argv], stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        log.close()
        (self.pids / f"{service}.pid").write_text(f"{p.pid}\n")
        return p

    def tail(self, service: str, n: int = 5) -> list[str]:
        try:
            return (self.logs / f"{service}.log").read_text(errors="replace").splitlines()[-n:]
        except OSError:
            return []

    def stop_all(self, timeout: float = 10.0) -> list[str]:
        """SIGTERM every running process -- the watchdog first (it would start again what
        is being stopped), then the services, the routers last -- then SIGKILL what is
        still there after ``timeout`` s; remove every pid file.  Returns notes on
        processes that had to be killed."""
        # The rest is looked at once the watchdog is gone: it may have started one more.
        notes = self.stop(WATCHDOG, timeout)
        running = self.running()
        routers = [s for s in running if is_router(s)]
        for group in ([s for s in running if s not in routers], routers):
            notes += _stop({s: running[s] for s in group}, timeout)
        for f in self.pids.glob("*.pid") if self.pids.exists() else []:
            f.unlink(missing_ok=True)
        return notes


def _stop(pids: dict[str, int], timeout: float) -> list[str]:
    """SIGTERM every process of ``pids`` (``{service: pid}``), wait up to ``timeout`` s for
    them to exit, then SIGKILL the process group of each one still alive; a note per
    service killed."""
    for pid in pids.values():
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    end = time.monotonic() + timeout
    while time.monotonic() < end and any(_alive(pid) for pid in pids.values()):
        time.sleep(0.05)
    notes = []
    for s, pid in pids.items():
        if _alive(pid):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pid, signal.SIGKILL)
            notes.append(f"{s} did not stop in {timeout:g} s: killed")
    return notes
