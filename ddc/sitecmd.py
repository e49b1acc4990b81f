"""Helpers shared by the commands that talk to a running site (up, status, setpoint...)."""
from __future__ import annotations

from schemas import keys
from runtime.acl import read_auth_file
from runtime.session import Settings, open_session
from ddc.state import WATCHDOG, Site, default_state, is_router

from .common import CliError


def add_state_arg(p) -> None:
    p.add_argument("--state", metavar="DIR", default=None,
                   help="state directory (default $DDC_STATE, else ~/.local/state/ddc)")


def site_of(args) -> Site:
    return Site(args.state or default_state())


def site_info(site: Site, router: bool = True) -> dict:
    """The site's info (``site.json``); CliError when no site is up (no info, or none
    of its processes runs) or, with ``router``, when none of its routers runs."""
    info = site.info()
    running = site.running()
    if not info or not set(running) & set(processes(info)):
        raise CliError(f"no site is up in {site.dir} (start one with `ddc up`)", code=1)
    if router and not any(is_router(n) for n in running):
        raise CliError(f"the site's router is not running in {site.dir} (`ddc status` "
                       "shows what runs; `ddc restart router` starts it again)", code=1)
    return info


def processes(info: dict) -> dict[str, list[str]]:
    """Process name -> recorded argv (after ``python``) of every process of the site:
    the routers, the services and the watchdog (``ddc up --supervise``)."""
    out = dict(info.get("commands") or {})
    if info.get("watchdog"):
        out[WATCHDOG] = info["watchdog"]
    return out


def hosted_loops(info: dict, argv: list[str]) -> list[str]:
    """The loops a service process with command line ``argv`` hosts: its ``--loop``, the
    loops of its ``--group`` in the site file, else every loop of the site."""
    def value(opt):
        return argv[argv.index(opt) + 1] if opt in argv[:-1] else None
    loop, group, site_file = value("--loop"), value("--group"), value("--site")
    if loop:
        return [loop]
    if group and site_file:
        from runtime import sitefile
        try:
            return [lp.name for lp in sitefile.load(site_file).select(group)]
        except sitefile.SiteError:
            pass                                    # the frozen copy is gone: say all
    return loops_of(info)


def tokens_of(info: dict, name: str) -> list[str]:
    """The liveliness tokens process ``name`` declares while it runs (a router its
    ``ddc/_site/alive/NAME``, a service one per loop it hosts; the watchdog none)."""
    if is_router(name):
        return [keys.router_alive(name)]
    argv = processes(info).get(name)
    role = name.partition("-")[0]               # SERVICE, SERVICE-GROUP, SERVICE-LOOP
    if argv is None or role not in keys.SERVICES:
        return []
    return [keys.alive(lp, role) for lp in hosted_loops(info, argv)]


def connect(info: dict):
    """A Zenoh client session to the site's routers (every one of ``endpoints``: the
    session uses the first that answers and fails over to another), as the operator
    when the site authenticates its clients (``ddc up --users``), with the operator's
    certificate over TLS (``ddc up --tls``: ``zenoh_config``)."""
    user = password = None
    if info.get("auth_file"):
        try:
            user, password = read_auth_file(info["auth_file"])
        except (OSError, ValueError) as e:
            raise CliError(f"cannot read the operator's credentials: {e}", code=1)
    eps = list(info.get("endpoints") or [info["endpoint"]])
    try:
        return open_session(Settings("client", connect=eps, user=user, password=password,
                                     config_file=info.get("zenoh_config")))
    except Exception as e:
        where = "router at" if len(eps) == 1 else "routers at"
        raise CliError(f"cannot reach the site's {where} {', '.join(eps)}: {e}", code=1)


def alive_by_loop(session, loops, timeout: float = 1.0) -> dict[str, set[str]]:
    """``{loop: services whose liveliness tokens are present now}`` for every loop of
    ``loops`` (one query per loop, all in flight at once: per-loop keys are what an
    access-controlled router lets an operator read)."""
    out: dict[str, set[str]] = {lp: set() for lp in loops}
    for key in _tokens(session, [keys.alive_all(lp) for lp in loops], timeout):
        _, lp, _, service = key.split("/", 3)
        out.setdefault(lp, set()).add(service)
    return out


def present_tokens(session, loops, timeout: float = 1.0) -> set[str]:
    """Every liveliness token present now: the site's (routers) and those of ``loops``."""
    return _tokens(session, [keys.site_all(), *(keys.alive_all(lp) for lp in loops)], timeout)


def _tokens(session, exprs: list[str], timeout: float) -> set[str]:
    """The keys of the liveliness tokens matching any of ``exprs`` (the queries all in
    flight at once)."""
    pending = [session.liveliness().get(e, timeout=timeout) for e in exprs]
    out = set()
    for replies in pending:
        for reply in replies:
            try:
                out.add(str(reply.ok.key_expr))
            except Exception:
                continue
    return out


def loops_of(info: dict) -> list[str]:
    """The loops of a running site (site.json of any version)."""
    return list(info.get("loops") or [info["loop"]])


def pick_loop(info: dict, loop: str | None) -> str:
    """``loop`` if given and valid, else the site's only loop (CliError when it has
    several and none is named)."""
    loops = loops_of(info)
    if loop is None:
        if len(loops) > 1:
            shown = ", ".join(loops[:8]) + (", ..." if len(loops) > 8 else "")
            raise CliError(f"this site has {len(loops)} loops ({shown}): say which with "
                           "--loop NAME")
        return loops[0]
    try:
        keys.check_loop(loop)
    except ValueError as e:
        raise CliError(str(e))               # unusable argument: exit 2
    if loop not in loops:
        raise CliError(f"no loop {loop!r} in this site (loops: {', '.join(loops[:8])}"
                       f"{', ...' if len(loops) > 8 else ''})", code=1)
    return loop
