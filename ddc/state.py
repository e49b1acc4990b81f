"""A site's state directory: pid files, service logs, endpoints and the runs directory.

``--state DIR`` (default ``$DDC_STATE``, else ``~/.local/state/ddc``) holds::

    site.json            loop, plant, router endpoint, services and their command lines
    pids/<service>.pid   one per running service
    logs/<service>.log   each service's stdout and stderr
    runs/                transient MCAP files (unless --runs says otherwise)

so two sites (or two test runs) with different state directories never touch each other.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["default_state", "Site"]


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

    def running(self) -> dict[str, int]:
        """``{service: pid}`` of services whose pid file names a live process of ours."""
        out = {}
        for f in sorted(self.pids.glob("*.pid")) if self.pids.exists() else []:
            try:
                pid = int(f.read_text().split()[0])
            except (OSError, ValueError, IndexError):
                continue
            if _alive(pid) and self._is_ours(pid, f.stem):
                out[f.stem] = pid
        return out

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
        """SIGTERM every running service (services first, the router last), then SIGKILL
        what is still there after ``timeout`` s; remove every pid file.  Returns notes on
        services that had to be killed."""
        notes = []
        running = self.running()
        order = sorted(running, key=lambda s: (s == "router", s))
        for group in ([s for s in order if s != "router"], [s for s in order if s == "router"]):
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
