"""The routers ``ddc up`` starts for a site: their endpoints, names, command lines, and
what every client needs to reach them (several meshed routers, TLS).

With ``--routers N`` router ``k`` (``router``, ``router-2``, ...) listens on its own
endpoint and dials the ones before it, so the routers form a full mesh; every service and
the operator commands connect to all N endpoints as Zenoh clients and fail over when
their router dies (deploy/zenoh/README.md, "Several routers", has the measured times).
With ``--tls`` the routers listen on ``tls/127.0.0.1:PORT`` with mutual authentication,
the certificates from ``deploy/zenoh/make-certs.sh``; each role gets a Zenoh
configuration file naming its own certificate (``STATE/tls/zenoh-ROLE.json``).
"""
from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import socket
import subprocess
from pathlib import Path

from runtime import acl
from runtime.session import tls_config

from .common import CliError

__all__ = ["names", "endpoints", "commands", "mesh_users", "prepare_tls", "MAKE_CERTS"]

MAKE_CERTS = Path(__file__).resolve().parent.parent / "deploy" / "zenoh" / "make-certs.sh"
#: The certificate identities a site needs (make-certs.sh's clients, and the routers').
TLS_ROLES = ("router", *acl.ROLES)
_HOST_PORT = re.compile(r"(tcp|tls)/(.+):(\d+)")


def names(n: int) -> list[str]:
    """The process names of ``n`` routers: ``router``, ``router-2``, ``router-3``, ..."""
    return ["router"] + [f"router-{k}" for k in range(2, n + 1)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoints(n: int, port: int | None, connect: str | None, tls: bool) -> list[str]:
    """The listen endpoints of ``n`` routers: from the site file's ``connect`` (its port,
    then the next ones on the same host), else ``127.0.0.1`` at ``port``, ``port + 1``,
    ... (free ports without one); ``tls/`` with ``tls``."""
    proto = "tls" if tls else "tcp"
    if connect:
        m = _HOST_PORT.fullmatch(connect)
        if m is None:
            raise CliError(f"site connect {connect!r}: ddc up runs routers on tcp/HOST:PORT "
                           "or tls/HOST:PORT only")
        if (m.group(1) == "tls") != tls:
            raise CliError(f"site connect {connect!r} is {m.group(1)}/, but the site "
                           f"{'has' if tls else 'has no'} TLS: use {proto}/{m.group(2)}:"
                           f"{m.group(3)}")
        host, first = m.group(2), int(m.group(3))
        ports = [first + k for k in range(n)]
    else:
        host = "127.0.0.1"
        ports = [port + k for k in range(n)] if port else _distinct_free_ports(n)
    if ports[-1] > 65535:
        raise CliError(f"--routers {n} from port {ports[0]}: past 65535")
    return [f"{proto}/{host}:{p}" for p in ports]


def _distinct_free_ports(n: int) -> list[int]:
    ports: list[int] = []
    while len(ports) < n:
        p = _free_port()
        if p not in ports:
            ports.append(p)
    return ports


def _zid() -> str:
    """A random Zenoh id: 128 bits in hex without a leading zero (Zenoh's syntax)."""
    return format(secrets.randbits(128) | (1 << 127), "x")


def commands(eps: list[str], acl_args: list[str], auth_file: str | None,
             tls_file: str | None) -> dict[str, list[str]]:
    """Router name -> argv (after ``python``) for routers on ``eps``.

    Each router after the first dials every one before it (a full mesh: any one may
    die and the others stay joined).  With several, each has a fixed Zenoh id and
    ``--mesh``; ``acl_args`` (``--users``, ``--acl`` ...) go to every router,
    ``auth_file`` is the routers' own ``router:PASSWORD`` when they check passwords,
    ``tls_file`` the routers' Zenoh configuration for TLS.
    """
    ids = [_zid() for _ in eps]
    out = {}
    for k, (name, ep) in enumerate(zip(names(len(eps)), eps)):
        argv = ["-m", "runtime.router", "--name", name, "--listen", ep]
        if len(eps) > 1:
            argv += ["--id", ids[k], "--mesh"]
            if k:
                argv += ["--connect", ",".join(eps[:k])]
                if acl_args and not tls_file:
                    argv += ["--trust-ids", ",".join(ids[:k])]
            if auth_file:
                argv += ["--auth-file", auth_file]
        if tls_file:
            argv += ["--config", tls_file]
        out[name] = argv + acl_args
    return out


def mesh_users(users_file: str, auth_dir: Path) -> tuple[str, str]:
    """(dictionary, router credentials) for meshed routers that check passwords: the
    users file with a ``router`` line added (a random password unless it has one) in
    ``auth_dir/users.txt``, and that line alone in ``auth_dir/router.auth``; mode 600."""
    users = acl.read_users(users_file)
    users.setdefault(acl.ROUTER, secrets.token_urlsafe(24))
    dictionary = auth_dir / "users.txt"
    _private(dictionary, "".join(f"{u}:{p}\n" for u, p in users.items()))
    cred = auth_dir / "router.auth"
    _private(cred, f"{acl.ROUTER}:{users[acl.ROUTER]}\n")
    return str(dictionary.resolve()), str(cred.resolve())


def _private(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def prepare_tls(tls_dir: str | None, state: Path) -> dict[str, str]:
    """``{role: Zenoh configuration file}`` for every role and the routers, over the
    certificates in ``tls_dir`` (checked), else in ``STATE/tls`` (made by make-certs.sh
    the first time, kept for the next ``ddc up``)."""
    certs = Path(tls_dir) if tls_dir else state / "tls"
    if not tls_dir and not (certs / "ca-key.pem").exists():
        _make_certs(certs)
    missing = [f for r in ("ca", *TLS_ROLES) for f in
               ([f"{r}.pem"] if r == "ca" else [f"{r}.pem", f"{r}-key.pem"])
               if not (certs / f).is_file()]
    if missing:
        raise CliError(f"--tls-dir {certs}: missing {', '.join(missing)} (make them with "
                       f"deploy/zenoh/make-certs.sh DIR)")
    out = {}
    for role in TLS_ROLES:
        path = state / "tls" / f"zenoh-{role}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(tls_config(str(certs), role, listen=role == "router"),
                                   indent=1))
        out[role] = str(path.resolve())
    return out


def _make_certs(certs: Path) -> None:
    if shutil.which("openssl") is None:
        raise CliError("--tls needs openssl to make the site's certificates (or give "
                       "existing ones with --tls-dir DIR)", code=1)
    r = subprocess.run(["sh", str(MAKE_CERTS), str(certs)], capture_output=True, text=True)
    if r.returncode != 0:
        raise CliError(f"make-certs.sh failed: {(r.stderr or r.stdout).strip()[:300]}", 1)
