"""``python -m foxglove_bridge``: the live Foxglove bridge's command line
(:mod:`foxglove_bridge.service`).

    python -m foxglove_bridge --loop NAME [--loop NAME ...] [--host H] [--port P]
        [--tls-cert PEM --tls-key PEM] [--listen ...] [--connect ...] [--zmode ...]
        [--user U --password P | --auth-file F] [--zenoh-config F]

Serves ``ws://HOST:PORT`` (``wss://`` with a certificate) for Foxglove, loopback by
default.  Exit codes: 0 stopped by SIGTERM/SIGINT, 1 a runtime failure (Zenoh refused,
the port taken, unreadable certificate), 2 unusable arguments.
"""
from __future__ import annotations

import logging
import re
import sys
import time

from runtime import session
from runtime.cli import (CliError, integer, loop_name, Parser, run_main, Usage,
                         stop_on_signals, service_session)

PROG = "python -m foxglove_bridge"
#: Foxglove's conventional WebSocket port.
PORT = 8765


#: An argparse type: a TCP port, 0 (any free one) to 65535.
port_number = integer(0, 65535, "a port")


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Bridge loops (ddc/<loop>/**) live to Foxglove over "
               "its WebSocket protocol; set-point requests Foxglove publishes go through "
               "the supervisor.")
    p.add_argument("--loop", type=loop_name, action="append", required=True,
                   help="loop to bridge (repeatable)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=port_number, default=PORT,
                   help=f"WebSocket port (default {PORT}; 0: any free port)")
    p.add_argument("--requests", action="store_true",
                   help="accept set-point requests Foxglove clients publish (the "
                        "clientPublish capability), sent to the supervisor with this "
                        "bridge's Zenoh identity: anyone who reaches the port may then ask "
                        "as that identity (default: view only)")
    p.add_argument("--tls-cert", metavar="PEM", help="serve wss:// with this certificate")
    p.add_argument("--tls-key", metavar="PEM", help="the certificate's PKCS#8 key")
    session.add_arguments(p, role="connect")
    return p


def _tls(args) -> tuple[bytes, bytes] | None:
    if bool(args.tls_cert) != bool(args.tls_key):
        raise Usage("--tls-cert and --tls-key go together")
    if not args.tls_cert:
        return None
    try:
        with open(args.tls_cert, "rb") as c, open(args.tls_key, "rb") as k:
            return c.read(), k.read()
    except OSError as e:
        raise CliError(f"cannot read the certificate: {e.filename}: {e.strerror}", 1) from None


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    loops = list(dict.fromkeys(args.loop))
    tls = _tls(args)
    try:
        zsettings = session.settings_from_args(args)
    except ValueError as e:
        raise Usage(str(e)) from None
    stop = stop_on_signals()
    zs = service_session(zsettings)
    try:
        return _serve(zs, loops, args, tls, stop, zsettings)
    finally:
        zs.close()


def _serve(zs, loops, args, tls, stop, zsettings) -> int:
    import zenoh
    from schemas import keys
    from .service import Bridge, CHANNEL, run_bridge, say
    _sdk_log()
    bridge = Bridge(loops, zs, accept_requests=args.requests)
    try:
        port = bridge.start(args.host, args.port, tls)
    except Exception as e:                     # the SDK's error: port taken, bad PEM
        raise CliError(f"cannot serve on {args.host}:{args.port}: {e}", 1) from None
    subs, workers = [], []
    try:
        for lp in loops:
            # A ring, not a FIFO: a viewer falling behind loses its oldest samples
            # rather than stall the session its supervisor queries share.
            subs.append(zs.declare_subscriber(keys.loop_all(lp),
                                              zenoh.handlers.RingChannel(CHANNEL)))
        workers = bridge.workers(stop) if args.requests else []
        scheme = "wss" if tls else "ws"
        say(f"serving {scheme}://{args.host}:{port} for loop(s) {', '.join(loops)}; "
            f"{'set-point requests accepted' if args.requests else 'view only'}; "
            f"zenoh {zsettings.mode} {', '.join(zsettings.connect or zsettings.listen)}")
        run_bridge(bridge, subs, stop)
    finally:
        stop.set()
        session.undeclare(*subs)
        bridge.stop()
        for w in workers:
            w.join(timeout=bridge.reply_timeout + 1)
        say(f"stopped: {bridge.summary()}")
    return 0


class _Paced(logging.Filter):
    """At most one SDK log line of a kind (its text without numbers) per second: a
    client can make the SDK warn once per frame it sends."""

    def __init__(self) -> None:
        from .requests import Notices
        super().__init__()
        self._pace = Notices(1.0)

    def filter(self, record) -> bool:
        text = record.getMessage()
        line = self._pace.text(re.sub(r"\d+", "#", text)[:120], text, time.monotonic())
        if line is None:
            return False
        record.msg, record.args = line, ()
        return True


def _sdk_log() -> None:
    """The SDK's warnings on stderr as ``foxglove-sdk: ...`` lines, paced."""
    import foxglove
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("foxglove-sdk: %(message)s"))
    handler.addFilter(_Paced())
    logging.getLogger().addHandler(handler)
    foxglove.set_log_level("WARNING")


def main(argv: list[str] | None = None) -> int:
    return run_main(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
