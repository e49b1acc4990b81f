"""Zenoh connection arguments and session opening, shared by every service.

Defaults keep everything on this machine: peer mode, multicast scouting off (nothing is
discovered that was not named) and explicit loopback endpoints.  The service that owns a
loop's clock (the plant simulator) listens on ``tcp/127.0.0.1:7447`` by default; the
others connect there.  ``--zmode client`` connects to a Zenoh router instead (a session
opened in ``router`` mode is one; ``zenohd`` is not needed).  ``--user``/``--password``
(or ``--auth-file``) authenticate the session to a router that checks user names and
passwords and applies an ACL (:mod:`runtime.acl`, deploy/zenoh/README.md);
``--zenoh-config FILE`` adds what has no option of its own, such as TLS certificates.

Typical use in a service::

    parser = argparse.ArgumentParser()
    session.add_arguments(parser, role="listen")
    args = parser.parse_args()
    zs = session.open_session(session.settings_from_args(args))
"""
from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass, field

from .acl import check_credential, client_auth, read_auth_file

__all__ = ["DEFAULT_ENDPOINT", "ZMODES", "ARGUMENT_DESTS", "Settings", "check_endpoint",
           "parse_endpoints", "add_arguments", "settings_from_args", "load_config",
           "make_config", "open_session", "SessionError", "undeclare", "tls_config"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ZMODES = ("peer", "client", "router")
#: Attribute names of the options :func:`add_arguments` adds.
ARGUMENT_DESTS = ("listen", "connect", "zmode", "user", "password", "auth_file", "zenoh_config")

# <protocol>/<address>, and for the IP protocols a port: 'tcp/127.0.0.1:7447',
# 'tcp/[::1]:7447', 'tcp/localhost:7447'.  Zenoh checks the rest when it opens.
_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/[^\s,]+")
_IP_PORT = re.compile(r"(tcp|udp|tls|quic|ws)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})"
                      r"([?#].*)?")


@dataclass
class Settings:
    """How to open a session.

    Attributes
    ----------
    mode : str
        ``peer`` (default), ``client`` (connect to a router) or ``router``.
    listen, connect : list of str
        Endpoints, ``tcp/127.0.0.1:7447`` style.
    extra : dict
        Further Zenoh configuration, ``{"path/in/config": value}`` (JSON values).
    user, password : str or None
        Zenoh user/password authentication: both or neither.  The password is left out
        of ``repr`` so that it cannot reach a log by accident.
    config_file : str or None
        A Zenoh configuration file (JSON5 or JSON, as ``zenohd -c``) to start from: TLS
        certificates, timeouts...  Everything above is written over it.
    """

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    user: str | None = None
    password: str | None = field(default=None, repr=False)
    config_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in ZMODES:
            raise ValueError(f"zenoh mode must be one of {', '.join(ZMODES)} (got {self.mode!r})")
        for ep in (*self.listen, *self.connect):
            check_endpoint(ep)
        if self.mode == "client":
            if self.listen:
                raise ValueError("a client does not listen: use --connect ROUTER")
            if not self.connect:
                raise ValueError("client mode needs --connect ROUTER_ENDPOINT")
        if (self.user is None) != (self.password is None):
            raise ValueError("zenoh authentication needs both --user and --password "
                             "(or --auth-file)")
        if self.user is not None:
            check_credential(self.user, self.password)


def check_endpoint(ep: str) -> str:
    """``ep`` if it looks like a Zenoh endpoint, else ValueError."""
    if not isinstance(ep, str) or _ENDPOINT.fullmatch(ep) is None:
        raise ValueError(f"invalid endpoint {ep!r}: expected e.g. {DEFAULT_ENDPOINT}")
    m = _IP_PORT.fullmatch(ep)
    if ep.split("/", 1)[0] in ("tcp", "udp", "tls", "quic", "ws") and (
            m is None or int(m.group(3)) > 65535):
        raise ValueError(f"invalid endpoint {ep!r}: expected PROTO/HOST:PORT, "
                         f"e.g. {DEFAULT_ENDPOINT}")
    return ep


def parse_endpoints(text: str) -> list[str]:
    """Comma-separated endpoints -> list (argparse type)."""
    try:
        return [check_endpoint(e.strip()) for e in text.split(",") if e.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_arguments(parser: argparse.ArgumentParser, role: str = "connect") -> None:
    """Add ``--listen``, ``--connect``, ``--zmode``, the authentication options
    (``--user``, ``--password``, ``--auth-file``) and ``--zenoh-config`` to ``parser``.

    ``role`` says what a peer does when neither endpoint option is given: ``listen`` on
    :data:`DEFAULT_ENDPOINT` (the plant simulator) or ``connect`` to it (the others).
    """
    if role not in ("listen", "connect"):
        raise ValueError(f"role must be 'listen' or 'connect' (got {role!r})")
    g = parser.add_argument_group("zenoh connection")
    g.add_argument("--listen", type=parse_endpoints, metavar="ENDPOINTS", default=None,
                   help=f"comma-separated endpoints to listen on (peer default: "
                        f"{DEFAULT_ENDPOINT if role == 'listen' else 'none'})")
    g.add_argument("--connect", type=parse_endpoints, metavar="ENDPOINTS", default=None,
                   help=f"comma-separated endpoints to connect to (default: "
                        f"{'none' if role == 'listen' else DEFAULT_ENDPOINT}; "
                        f"client mode: the router, default {DEFAULT_ENDPOINT})")
    g.add_argument("--zmode", choices=("peer", "client"), default=None,
                   help="zenoh session mode (default peer; client connects to a router)")
    g.add_argument("--user", metavar="USER", default=None,
                   help="zenoh user name, for a router that checks user/password")
    g.add_argument("--password", metavar="PASS", default=None,
                   help="zenoh password of --user (visible to local users in the process "
                        "list: prefer --auth-file)")
    g.add_argument("--auth-file", metavar="FILE", default=None,
                   help="file holding one user:password line (instead of --user/--password)")
    g.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="zenoh configuration file (.json5/.json) to start from, e.g. TLS "
                        "certificates; the options above are written over it")
    parser.set_defaults(_zenoh_role=role)


def settings_from_args(args: argparse.Namespace, extra: dict | None = None) -> Settings:
    """Settings from the options added by :func:`add_arguments` (ValueError if unusable)."""
    mode = getattr(args, "zmode", None) or "peer"
    listen = list(args.listen or [])
    connect = list(args.connect or [])
    if mode == "client":
        connect = connect or [DEFAULT_ENDPOINT]
    elif not listen and not connect:
        if getattr(args, "_zenoh_role", "connect") == "listen":
            listen = [DEFAULT_ENDPOINT]
        else:
            connect = [DEFAULT_ENDPOINT]
    user, password = getattr(args, "user", None), getattr(args, "password", None)
    auth_file = getattr(args, "auth_file", None)
    if auth_file is not None:
        if user is not None or password is not None:
            raise ValueError("give --auth-file or --user/--password, not both")
        user, password = read_auth_file(auth_file)
    config_file = getattr(args, "zenoh_config", None)
    if config_file is not None:
        load_config(config_file)            # a bad file is a usage error, said now
    return Settings(mode, listen, connect, dict(extra or {}), user, password, config_file)


def tls_config(certs: str, name: str, listen: bool = False) -> dict:
    """A Zenoh configuration (JSON-ready, for a ``--zenoh-config`` file) for mutual TLS
    with the certificates of ``deploy/zenoh/make-certs.sh`` in directory ``certs``:
    trust ``ca.pem``, present ``NAME.pem`` (its CN is the identity) when connecting and,
    with ``listen`` (a router), also when accepting.  Absolute paths: a service may run
    from any directory."""
    import os

    def path(f):
        return os.path.abspath(os.path.join(certs, f))
    tls = {"root_ca_certificate": path("ca.pem"), "enable_mtls": True,
           "verify_name_on_connect": True,
           "connect_certificate": path(f"{name}.pem"),
           "connect_private_key": path(f"{name}-key.pem")}
    if listen:
        tls.update(listen_certificate=path(f"{name}.pem"),
                   listen_private_key=path(f"{name}-key.pem"),
                   # a link outlives no certificate: closed when it expires
                   close_link_on_expiration=True)
    return {"transport": {"link": {"tls": tls}}}


def load_config(path: str):
    """``zenoh.Config`` of the file ``path`` (ValueError with Zenoh's reason if not)."""
    import zenoh

    try:
        return zenoh.Config.from_file(path)
    except Exception as e:                  # zenoh.ZError: missing file, bad JSON5, ...
        raise ValueError(f"zenoh config {path}: {str(e).splitlines()[0]}") from None


def make_config(settings: Settings):
    """A ``zenoh.Config`` for ``settings`` (over ``settings.config_file`` if named)."""
    import zenoh

    cfg = zenoh.Config() if settings.config_file is None else load_config(settings.config_file)
    put = lambda key, value: cfg.insert_json5(key, json.dumps(value))  # noqa: E731
    put("mode", settings.mode)
    # Only what was named: no multicast discovery, and an empty listen list really
    # listens nowhere (Zenoh's own peer default is every interface).
    put("scouting/multicast/enabled", False)
    put("listen/endpoints", settings.listen)
    put("connect/endpoints", settings.connect)
    # A peer started before the one it connects to keeps retrying; on loopback a short
    # first period makes start-up order matter little.
    put("connect/retry", {"period_init_ms": 100, "period_max_ms": 1000,
                          "period_increase_factor": 2})
    if settings.user is not None:
        for key, value in client_auth(settings.user, settings.password).items():
            put(key, value)
    for key, value in settings.extra.items():
        put(key, value)
    return cfg


class SessionError(RuntimeError):
    """Zenoh refused to open a session (an endpoint in use or unusable, a router that
    cannot be reached or refuses the credentials); the message is one line."""


def open_session(settings: Settings):
    """Open a Zenoh session for ``settings``: the one way every service and command
    opens one.

    A wrong user or password, or credentials offered to a router that checks none,
    makes the connection fail like an unreachable router (Zenoh says no more).

    Raises
    ------
    SessionError
        ``"cannot open the Zenoh session: <what Zenoh said>"``, one line.
    """
    import zenoh

    try:
        return zenoh.open(make_config(settings))
    except Exception as e:                  # zenoh.ZError: port in use, bad endpoint, ...
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise SessionError(f"cannot open the Zenoh session: {first}") from None


def undeclare(*entities) -> None:
    """Undeclare each of ``entities`` (publishers, subscribers, queryables, liveliness
    tokens; None is skipped) when a service stops, each whatever the others do: the
    session may already be closing."""
    for ent in entities:
        if ent is not None:
            try:
                ent.undeclare()
            except Exception:
                pass


def drain(sub, handle, reject, limit: int = 4096, fatal=()) -> int:
    """Hand the samples waiting in channel subscriber ``sub`` to ``handle(key, payload
    bytes)``, at most ``limit`` (so a flood still lets a stop flag be seen); how many.
    An exception of ``handle`` is a bug on one odd message: ``reject(key, "Type:
    message")`` counts it and the rest go on -- except those of the ``fatal`` types,
    raised on (a disk error is the caller's to say)."""
    n = 0
    while n < limit and (sample := sub.try_recv()) is not None:
        n += 1
        key = str(sample.key_expr)
        try:
            handle(key, sample.payload.to_bytes())
        except fatal:
            raise
        except Exception as e:
            reject(key, f"{type(e).__name__}: {e}")
    return n
