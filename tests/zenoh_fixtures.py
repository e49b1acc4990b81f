"""Fixtures for tests that run real services over real Zenoh on loopback.

``router``: a Zenoh session in router mode, in the test process, listening on a free
``tcp/127.0.0.1`` port (a real router: zenohd is not needed).  ``services``: starts
service processes (``python -m ...``) as clients of that router and ends every one of
them when the test ends (SIGTERM, then SIGKILL).  ``client``: a Zenoh client session of
the test itself.  Import the fixtures in a test module with
``from zenoh_fixtures import router, services, client  # noqa: F401``.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from runtime.session import Settings, open_session

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Router:
    def __init__(self) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.session = open_session(Settings("router", listen=[self.endpoint]))

    @property
    def client_args(self) -> list[str]:
        """Connection arguments for a service that is a client of this router."""
        return ["--zmode", "client", "--connect", self.endpoint]

    def close(self) -> None:
        self.session.close()


class Services:
    """Service processes of one test; every one is ended at teardown."""

    def __init__(self, tmp_path) -> None:
        self.procs: list[tuple[subprocess.Popen, str]] = []
        self.tmp = tmp_path

    def start(self, *args: str, name: str | None = None, env: dict | None = None) -> subprocess.Popen:
        name = name or (args[1] if len(args) > 1 else "service")
        log = open(self.tmp / f"{name.replace('.', '_')}-{len(self.procs)}.log", "w")
        e = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        e["PYTHONPATH"] = ROOT + os.pathsep + e.get("PYTHONPATH", "")
        p = subprocess.Popen([sys.executable, *args], stdout=log, stderr=subprocess.STDOUT,
                             cwd=ROOT, env=e, start_new_session=True)
        p.log_path = log.name
        self.procs.append((p, log))
        return p

    def log(self, p) -> str:
        with open(p.log_path) as f:
            return f.read()

    def stop(self, p, timeout: float = 10.0) -> int:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    def close(self) -> None:
        for p, log in self.procs:
            end_group(p)
            log.close()


def end_group(p: subprocess.Popen) -> None:
    """End ``p``'s process group if ``p`` still runs: SIGTERM, SIGKILL after 5 s."""
    if p.poll() is not None:
        return
    try:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(5)
    except (subprocess.TimeoutExpired, ProcessLookupError):
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(5)


def process_alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie is not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def wait_for(pred, timeout: float = 10.0, interval: float = 0.02, what: str = "condition"):
    """Poll ``pred()`` until it returns a true value (returned) or fail after timeout."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def router():
    r = Router()
    try:
        yield r
    finally:
        r.close()


@pytest.fixture
def services(tmp_path):
    s = Services(tmp_path)
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def client(router):
    zs = open_session(Settings("client", connect=[router.endpoint]))
    try:
        yield zs
    finally:
        zs.close()
