"""``python -m runtime.router``: a Zenoh router for one site (every service connects
to it as a client).

A Zenoh session opened in ``router`` mode is a real router; in production run
``zenohd`` with the same configuration instead (deploy/zenoh/README.md).  Loopback only
by default; multicast scouting off.  Exits 0 on SIGTERM/SIGINT.

Access control: ``--users FILE`` makes the router accept only the clients named in that
usrpwd dictionary (``user:password`` lines), and ``--acl LOOPS`` adds the site's ACL for
those loops (:func:`runtime.acl.acl_config`: only the supervisor puts set points, only the
plant PV samples, only the controller MV commands).  ``--config FILE`` is a Zenoh
configuration (JSON5 or JSON, as ``zenohd -c``) used as the base; the options given here
are written over it (``--listen``/``--connect`` only when given, or when the file names
no endpoints).  ``--print-config`` prints the resulting configuration for ``zenohd -c``.

Several routers (``ddc up --routers N``, deploy/zenoh/README.md): each has a ``--name``
(its liveliness token ``ddc/_site/alive/NAME``) and a fixed ``--id``, dials the ones
before it (``--connect``), and with ``--acl`` and ``--mesh`` lets the others' traffic
through its ACL (:func:`runtime.acl.router_subjects`): ``--auth-file`` is its own
``router:PASSWORD`` for the routers it dials, ``--trust-ids`` their Zenoh ids.
"""
from __future__ import annotations

import argparse
import re
import sys

from runtime import acl
from runtime.cli import Parser, Usage, run_main, service_session
from runtime.reporting import logger
from runtime.session import DEFAULT_ENDPOINT, Settings, load_config, parse_endpoints
from schemas import keys
from .cli import stop_on_signals

PROG = "python -m runtime.router"
# Zenoh's id syntax: up to 128 bits in lowercase hex, no leading zero.
_ZID = re.compile(r"[1-9a-f][0-9a-f]{0,31}")


def _zids(text: str) -> list[str]:
    """Comma-separated Zenoh ids (argparse type)."""
    ids = [t.strip() for t in text.split(",") if t.strip()]
    bad = [z for z in ids if _ZID.fullmatch(z) is None]
    if bad or not ids:
        raise argparse.ArgumentTypeError(f"invalid Zenoh id {(bad or [text])[0]!r}: "
                                         "1-32 lowercase hex digits, no leading zero")
    return ids


def _name(text: str) -> str:
    try:
        return keys.check_service(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _loops(text: str) -> list[str]:
    """Comma-separated loop names (argparse type)."""
    try:
        return acl.check_loops(t.strip() for t in text.split(",") if t.strip())
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> Parser:
    p = Parser(prog=PROG, description=__doc__,
               formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", type=parse_endpoints, default=None, metavar="ENDPOINTS",
                   help=f"endpoints to listen on (default: the file's, else {DEFAULT_ENDPOINT})")
    p.add_argument("--connect", type=parse_endpoints, default=None, metavar="ENDPOINTS",
                   help="other routers to connect to")
    p.add_argument("--config", metavar="FILE",
                   help="Zenoh configuration file (.json5 or .json) to start from")
    p.add_argument("--users", metavar="FILE",
                   help="usrpwd dictionary: accept only these user:password clients")
    p.add_argument("--acl", type=_loops, metavar="LOOPS",
                   help="comma-separated loops: enable the site ACL for them (needs --users)")
    p.add_argument("--acl-per-loop", action="store_true",
                   help="one plant/controller/supervisor identity per loop (plant-LOOP, ...)")
    p.add_argument("--name", type=_name, default="router",
                   help="this router's name among the site's (liveliness token "
                        "ddc/_site/alive/NAME; default router)")
    p.add_argument("--id", type=lambda t: _zids(t)[0], default=None, metavar="ZID",
                   help="this router's Zenoh id (hex), so that the others can name it "
                        "(default: a random one)")
    p.add_argument("--mesh", action="store_true",
                   help="one of several routers of the site: with --acl, let the other "
                        "routers relay through this one (they authenticate as the user "
                        "router, over TLS by a certificate with CN router)")
    p.add_argument("--trust-ids", type=_zids, default=None, metavar="ZIDS",
                   help="with --mesh and no TLS: the Zenoh ids of the routers in --connect")
    p.add_argument("--auth-file", metavar="FILE",
                   help="this router's own user:password line, for routers it dials that "
                        "check passwords")
    p.add_argument("--print-config", action="store_true",
                   help="print the whole resulting Zenoh configuration as JSON (for "
                        "zenohd -c) and exit")
    return p


def config_json(settings: Settings) -> str:
    """The whole Zenoh configuration of ``settings`` as JSON text, for ``zenohd -c``.

    Zenoh's own serialisation (every key, unset ones null), so zenohd of the same
    Zenoh version reads it back unchanged; without the random session id, which must
    differ between routers.
    """
    import json

    from runtime.session import make_config

    cfg = json.loads(str(make_config(settings)))
    if "id" not in settings.extra:
        cfg.pop("id", None)
    return json.dumps(cfg, indent=2)


def _file_config(path: str | None):
    """(zenoh.Config or None, listen endpoints the file names, connect endpoints)."""
    if path is None:
        return None, [], []
    import json

    import zenoh

    base = load_config(path)
    # An unset endpoint list reads back as Zenoh's own default (every interface for a
    # router): take the file's lists only when they differ from that default.
    default = zenoh.Config()
    named = [json.loads(base.get_json(k)) if base.get_json(k) != default.get_json(k) else []
             for k in ("listen/endpoints", "connect/endpoints")]
    for k, v in zip(("listen", "connect"), named):
        if not isinstance(v, list):
            raise ValueError(f"config {path}: give {k}/endpoints as a list for the router")
    return base, named[0], named[1]


def settings_from_args(args) -> tuple[Settings, str]:
    """(Settings, one-line description of the access control); ValueError if unusable."""
    base, file_listen, file_connect = _file_config(args.config)
    listen = args.listen or file_listen or [DEFAULT_ENDPOINT]
    connect = file_connect if args.connect is None else args.connect
    extra, notes = ({"id": args.id} if args.id else {}), []
    users = _add_users(args, extra, notes)
    _add_acl(args, base, listen, users, extra, notes)
    if args.trust_ids and not args.mesh:
        raise ValueError("--trust-ids needs --mesh")
    user = password = None
    if args.auth_file:
        user, password = acl.read_auth_file(args.auth_file)
    return (Settings("router", listen=listen, connect=connect, extra=extra, user=user,
                     password=password, config_file=args.config), "; ".join(notes))


def _add_users(args, extra: dict, notes: list[str]) -> dict | None:
    """The users of ``--users`` (None without), their authentication added to ``extra``
    and their count to ``notes`` (in place); ValueError for a file of no user."""
    if not args.users:
        return None
    users = acl.read_users(args.users)       # Zenoh's own error names no line
    if not users:
        raise ValueError(f"{args.users}: no user:password line")
    extra.update(acl.router_auth(args.users))
    notes.append(f"{len(users)} users")
    return users


def _add_acl(args, base, listen: list[str], users: dict | None, extra: dict,
             notes: list[str]) -> None:
    """The access control of ``--acl`` added to ``extra`` and described in ``notes`` (in
    place); ValueError for an ACL without authentication or ``--acl-per-loop`` without it."""
    if not args.acl:
        if args.acl_per_loop:
            raise ValueError("--acl-per-loop needs --acl LOOPS")
        return
    has_dict = base is not None and base.get_json(f"{acl.USRPWD}/dictionary_file") != "null"
    if not (args.users or has_dict):
        # The ACL names users: without authentication no client is anyone, and the
        # default deny would silently drop everything.
        raise ValueError("--acl needs --users FILE (or a usrpwd dictionary in --config)")
    tls = all(ep.startswith("tls/") for ep in listen)
    routers = acl.router_subjects(tls, args.trust_ids or ()) if args.mesh else None
    extra["access_control"] = acl.acl_config(args.acl, args.acl_per_loop, routers)
    notes.append(f"ACL for {', '.join(args.acl)}" + (" (meshed)" if args.mesh else ""))
    if args.users:
        missing = acl.missing_users(users, args.acl, args.acl_per_loop)
        if missing:
            notes.append(f"no password for {', '.join(missing)}")


def run(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        settings, notes = settings_from_args(args)
    except ValueError as e:
        raise Usage(str(e)) from None
    if args.print_config:
        try:
            print(config_json(settings))
        except Exception as e:                     # zenoh refuses a value
            raise Usage(str(e).splitlines()[0]) from None
        return 0
    stop = stop_on_signals()
    session = service_session(settings)            # zenoh refuses: port in use, bad endpoint
    say = logger(args.name)                        # router-2: ... in a site's logs
    say(f"listening on {', '.join(settings.listen)}" + (f" ({notes})" if notes else ""))
    token = session.liveliness().declare_token(keys.router_alive(args.name))
    stop.wait()
    token.undeclare()
    session.close()
    say("stopped")
    return 0


def main(argv=None) -> int:
    return run_main(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
