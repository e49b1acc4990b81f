"""``ddc foxglove``: watch the running site live in Foxglove (the bridge,
:mod:`foxglove_bridge`, in the foreground as the operator), and the bridge's command
line ``ddc up --foxglove`` starts in the background."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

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
    p.add_argument("--layout", metavar="FILE",
                   help="write the Foxglove layout (deploy/foxglove/ddc-loop.json) for "
                        "--loop L (default: the site's only loop) to FILE and exit: "
                        "Foxglove takes no variables in topic names, so a layout names "
                        "its loop")
    p.set_defaults(run=run)


#: The shipped layout, for loop ``loop1``.
LAYOUT = Path(__file__).resolve().parents[1] / "deploy" / "foxglove" / "ddc-loop.json"


def layout_for(loop: str) -> str:
    """The shipped layout's text with every topic and the request's loop renamed from
    ``loop1`` to ``loop`` (a checked loop name: it cannot hold a quote or a slash)."""
    from schemas import keys
    keys.check_loop(loop)
    text = LAYOUT.read_text(encoding="utf-8")
    return (text.replace("ddc/loop1/", f"ddc/{loop}/")
            .replace('\\"loop\\": \\"loop1\\"', f'\\"loop\\": \\"{loop}\\"'))


def _write_layout(args) -> int:
    from .common import CliError
    loop = (args.loop or [None])[0]
    if loop is None or len(args.loop) > 1:
        info = site_info(site_of(args), router=False) if loop is None else {}
        loops = args.loop or info.get("loops") or [info.get("loop")]
        if len(loops) != 1:
            raise CliError(f"--layout: name one loop with --loop (a layout names its loop; "
                           f"loops: {', '.join(map(str, loops))})")
        loop = loops[0]
    try:
        text = layout_for(loop)
    except ValueError as e:
        raise CliError(f"--layout: {e}")
    except OSError as e:
        raise CliError(f"--layout: cannot read the shipped layout {LAYOUT}: {e.strerror}", 1)
    try:
        Path(args.layout).write_text(text, encoding="utf-8")
    except OSError as e:
        raise CliError(f"--layout: cannot write {args.layout}: {e.strerror}", 1)
    print(f"layout for loop {loop} -> {args.layout} (Foxglove: Layouts, Import from file)")
    return 0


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
    if args.layout:
        return _write_layout(args)
    from foxglove_bridge.cli import run as bridge
    from .common import CliError
    info = site_info(site_of(args))
    loops = args.loop or info.get("loops") or [info["loop"]]
    unknown = sorted(set(loops) - set(info.get("loops") or [info["loop"]]))
    if unknown:
        raise CliError(f"no loop {', '.join(unknown)} in this site "
                       f"(loops: {', '.join(info.get('loops') or [info['loop']])})")
    return bridge(bridge_argv(info, loops, args.port, args.host, args.requests))
