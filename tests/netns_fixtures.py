"""Several hosts on one machine: Linux network namespaces joined only to each other.

:class:`Hosts` makes a router namespace and one namespace per other host, each joined to
the router's by one veth pair with private /30 addresses (``10.213.X.0/30`` and up, X
chosen from the pid).  The pairs are created inside the namespaces (never in the host's
one), no namespace gets a default route, and each has its loopback up, so what runs in
them reaches nothing but the other namespaces.  Names carry the pid and a counter, so
two runs (or two tests) never share a namespace.  :meth:`Hosts.close` ends every
process still inside (those are ours: the namespaces are) and deletes the namespaces.

Run as a program (``python tests/netns_fixtures.py --connect EP --loop L`` inside a
namespace) it is a probe of one loop: every status and event message of the loop is
printed as one JSON line ``{"key": KEY, "msg": MESSAGE}``, and each stdin line
``{"r": R}`` becomes one set-point request whose reply is printed as ``{"reply": ...}``.
:class:`Probe` runs one and keeps what it printed.
"""
from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import threading

import pytest

from zenoh_fixtures import end_group

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_runs = itertools.count()


def _ip(*args: str, ns: str | None = None) -> subprocess.CompletedProcess:
    argv = ["ip", *(["netns", "exec", ns, "ip"] if ns else []), *args]
    return subprocess.run(argv, capture_output=True, text=True, timeout=20)


def _must(*args: str, ns: str | None = None) -> None:
    p = _ip(*args, ns=ns)
    if p.returncode:
        raise RuntimeError(f"ip {' '.join(args)} (in {ns or 'the host'}): {p.stderr.strip()}")


class Hosts:
    """A router namespace and ``others`` namespaces, each linked only to the router's.

    Attributes
    ----------
    ns : dict
        Role -> namespace name (``"router"`` and each of ``others``).
    router_addr, addr, dev : dict
        Role -> the router's address on that role's link, the role's own address, and
        the role's end of the link (interface name inside its namespace).
    """

    def __init__(self, others: tuple[str, ...]) -> None:
        tag = f"ddc{os.getpid()}-{next(_runs)}"
        subnet = os.getpid() % 250 + 1            # 10.213.<subnet>.<4 k + 1, 2>/30
        self.ns = {role: f"{tag}-{role}" for role in ("router", *others)}
        self.router_addr, self.addr, self.dev = {}, {}, {}
        self._made: list[str] = []
        self._procs: list[subprocess.Popen] = []
        try:
            for role in self.ns:
                _must("netns", "add", self.ns[role])
                self._made.append(self.ns[role])
                _must("link", "set", "lo", "up", ns=self.ns[role])
            for k, role in enumerate(others):
                self._link(k, role, f"10.213.{subnet}.{4 * k + 1}", f"10.213.{subnet}.{4 * k + 2}")
        except BaseException:
            self.close()
            raise

    def _link(self, k: int, role: str, raddr: str, addr: str) -> None:
        """A veth pair from the router's namespace to ``role``'s, made in the former
        (so it never exists in the host's namespace), with a /30 on each end."""
        rdev, dev = f"r{k}", f"h{k}"
        rns, ns = self.ns["router"], self.ns[role]
        _must("link", "add", rdev, "type", "veth", "peer", "name", dev, "netns", ns, ns=rns)
        _must("addr", "add", f"{raddr}/30", "dev", rdev, ns=rns)
        _must("addr", "add", f"{addr}/30", "dev", dev, ns=ns)
        _must("link", "set", rdev, "up", ns=rns)
        _must("link", "set", dev, "up", ns=ns)
        self.router_addr[role], self.addr[role], self.dev[role] = raddr, addr, dev

    def link(self, role: str, up: bool) -> None:
        """Take ``role``'s link down or up (inside its namespace)."""
        _must("link", "set", self.dev[role], "up" if up else "down", ns=self.ns[role])

    def routes(self, role: str) -> str:
        """``ip route`` inside ``role``'s namespace."""
        return _ip("route", ns=self.ns[role]).stdout

    def start(self, role: str, argv: list[str], log_path, **kw) -> subprocess.Popen:
        """``python argv`` in ``role``'s namespace (cwd the repository), output to
        ``log_path``; ended by :meth:`close`."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
        with open(log_path, "w") as log:
            p = subprocess.Popen(["ip", "netns", "exec", self.ns[role], sys.executable, *argv],
                                 stdout=kw.pop("stdout", log), stderr=log, cwd=ROOT,
                                 env=env, start_new_session=True, **kw)
        p.log_path = str(log_path)
        self._procs.append(p)
        return p

    def close(self) -> None:
        """End every process started (SIGTERM, then SIGKILL) and anything else left in
        the namespaces, then delete them."""
        for p in self._procs:
            end_group(p)
        for ns in self._made:
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True,
                                  text=True).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns)
        self._made = []


def netns_reason() -> str | None:
    """Why network namespaces cannot be used here (None if they can): found by making
    one and deleting it again."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = f"ddc{os.getpid()}-probe"
    made = _ip("netns", "add", name)
    if made.returncode:
        return f"`ip netns add` failed: {made.stderr.strip() or made.returncode}"
    _ip("netns", "del", name)
    return None


@pytest.fixture
def hosts():
    """Factory: ``hosts(("plant", "control"))`` -> :class:`Hosts` (skipped with the
    reason where namespaces are not available); every one closed at teardown."""
    reason = netns_reason()
    if reason:
        pytest.skip(f"network namespaces unavailable: {reason}")
    made: list[Hosts] = []

    def make(others: tuple[str, ...]) -> Hosts:
        made.append(Hosts(others))
        return made[-1]
    try:
        yield make
    finally:
        for h in made:
            h.close()


class Probe:
    """The probe program (this module run as a script) in a namespace; what it printed
    is in :attr:`lines` (decoded JSON, in order), appended by a reader thread."""

    def __init__(self, hosts: Hosts, role: str, endpoint: str, loop: str, log_path) -> None:
        self.loop = loop
        self.lines: list[dict] = []
        self._lock = threading.Lock()
        self.proc = hosts.start(role, [os.path.abspath(__file__), "--connect", endpoint,
                                       "--loop", loop], log_path,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self._copy = open(f"{log_path}.jsonl", "w")     # what it saw, for a failure
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._copy.write(line)
            with self._lock:
                self.lines.append(json.loads(line))
        self._copy.close()

    def request(self, r: float) -> None:
        """Ask for set point ``r`` (the reply comes as a ``{"reply": ...}`` line)."""
        self.proc.stdin.write(json.dumps({"r": r}) + "\n")
        self.proc.stdin.flush()

    def messages(self, suffix: str) -> list[dict]:
        """Messages received on ``ddc/<loop>/<suffix>``, oldest first."""
        key = f"ddc/{self.loop}/{suffix}"
        with self._lock:
            return [x["msg"] for x in self.lines if x.get("key") == key]

    def last(self, suffix: str) -> dict | None:
        got = self.messages(suffix)
        return got[-1] if got else None

    def replies(self) -> list[dict]:
        with self._lock:
            return [x["reply"] for x in self.lines if "reply" in x]


def _probe_main() -> None:
    import argparse

    sys.path.insert(0, ROOT)
    from ddc.setpoint import request
    from runtime.session import Settings, open_session
    from schemas import codec, keys

    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--loop", required=True)
    a = p.parse_args()
    out = threading.Lock()

    def say(obj: dict) -> None:
        with out:
            sys.stdout.write(json.dumps(obj) + "\n")
            sys.stdout.flush()

    def on_sample(sample) -> None:
        key = str(sample.key_expr)
        topic = keys.topic_of(key)
        if topic is not None:
            kind = topic[1]
            say({"key": key, "msg": codec.decode(kind, sample.payload.to_bytes())})

    zs = open_session(Settings("client", connect=[a.connect]))
    subs = [zs.declare_subscriber(f"ddc/{a.loop}/{suffix}", on_sample)
            for suffix in ("status/*", "event")]
    for line in sys.stdin:
        say({"reply": request(zs, a.loop, float(json.loads(line)["r"]), timeout=10.0,
                              source="netns probe")})
    del subs
    zs.close()


if __name__ == "__main__":
    _probe_main()
