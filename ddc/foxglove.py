"""``ddc foxglove``: watch the running site live in Foxglove (the bridge,
:mod:`foxglove_bridge`, in the foreground as the operator), and the bridge's command
line ``ddc up --foxglove`` starts in the background."""
from __future__ import annotations

import argparse
import time

from .sitecmd import add_state_arg, site_info, site_of

#: Foxglove's conventional WebSocket port.
PORT = 8765
#: The bridge's process name in a site (ddc up --foxglove).
FOXGLOVE = "foxglove"


def add_parser(sub) -> None:
    from foxglove_bridge.cli import port_number
    p = sub.add_parser("foxglove", help="serve the site's loops live to Foxglove (WebSocket)",
                       description="Bridges every loop of the running site (or --loop) to "
                       "a Foxglove WebSocket server until Ctrl-C: one channel per key with "
                       "its JSON Schema, the topics of the MCAP files, log time = plant "
                       "time. In Foxglove: Open connection, Foxglove WebSocket, "
                       "ws://localhost:PORT; layout deploy/foxglove/ddc-loop.json. "
                       "Set-point requests published on ddc/<loop>/supervisor/request go "
                       "through the supervisor; replies on ddc/<loop>/supervisor/reply.")
    add_state_arg(p)
    p.add_argument("--loop", action="append", default=None,
                   help="loop to bridge, repeatable (default: every loop of the site)")
    p.add_argument("--port", type=port_number, default=PORT,
                   help=f"WebSocket port (default {PORT})")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--requests", action=argparse.BooleanOptionalAction, default=None,
                   help="accept set-point requests from Foxglove (sent to the supervisor as "
                        "the operator). Default: yes on a site without access control "
                        "served on loopback (nobody can ask who could not already), no "
                        "behind the ACL (ddc up --users: anyone reaching the port would "
                        "ask as the operator)")
    p.set_defaults(run=run)


def requests_by_default(info: dict, host: str) -> bool:
    """Whether the bridge takes set-point requests unless told: only where it widens
    nothing -- a site with no access control (any local process may already ask over
    Zenoh), served on loopback.  Behind the ACL anyone reaching the WebSocket would ask
    as the operator, whose credentials are the site owner's alone."""
    return not info.get("auth_file") and host in ("127.0.0.1", "localhost", "::1")


def bridge_argv(info: dict, loops, port: int, host: str = "127.0.0.1",
                requests: bool | None = None) -> list[str]:
    """The bridge's arguments (after ``python -m foxglove_bridge``) for ``loops`` of the
    site of ``info``: a client of every router, with the operator's identity and
    certificate where the site has them, taking set-point requests if ``requests``
    (None: :func:`requests_by_default`)."""
    argv = [a for lp in loops for a in ("--loop", lp)]
    if requests_by_default(info, host) if requests is None else requests:
        argv.append("--requests")
    argv += ["--host", host, "--port", str(port), "--zmode", "client",
             "--connect", ",".join(info.get("endpoints") or [info["endpoint"]])]
    if info.get("auth_file"):
        argv += ["--auth-file", info["auth_file"]]
    if info.get("zenoh_config"):
        argv += ["--zenoh-config", info["zenoh_config"]]
    return argv


def log_size(site) -> int:
    """The size of the bridge's log now, bytes (the log is appended to)."""
    try:
        return (site.logs / f"{FOXGLOVE}.log").stat().st_size
    except OSError:
        return 0


def wait_serving(site, proc, argv: list[str], since: int, timeout: float) -> str | None:
    """Wait until the bridge process ``proc`` (command line ``argv``) says in its log,
    after byte ``since``, that it serves its port: None then, ``"exited"`` if it exits
    first (the port taken, say), else ``"not serving"`` after ``timeout`` s.  Its start
    line is the sign, not a probe connection: that would leave a failed handshake in
    the log."""
    port = argv[argv.index("--port") + 1]
    line = f":{port} for loop(s) ".encode()
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            return "exited"
        try:
            with open(site.logs / f"{FOXGLOVE}.log", "rb") as f:
                f.seek(since)
                if line in f.read():
                    return None
        except OSError:
            pass
        time.sleep(0.1)
    return "not serving"


def run(args) -> int:
    from foxglove_bridge.cli import run as bridge
    from .common import CliError
    info = site_info(site_of(args))
    loops = args.loop or info.get("loops") or [info["loop"]]
    unknown = sorted(set(loops) - set(info.get("loops") or [info["loop"]]))
    if unknown:
        raise CliError(f"no loop {', '.join(unknown)} in this site "
                       f"(loops: {', '.join(info.get('loops') or [info['loop']])})")
    return bridge(bridge_argv(info, loops, args.port, args.host, args.requests))
