"""Helpers shared by the commands that talk to a running site (up, status, setpoint...)."""
from __future__ import annotations

from schemas import keys
from runtime.acl import read_auth_file
from runtime.session import Settings, open_session
from ddc.state import Site, default_state

from .common import CliError


def add_state_arg(p) -> None:
    p.add_argument("--state", metavar="DIR", default=None,
                   help="state directory (default $DDC_STATE, else ~/.local/state/ddc)")


def site_of(args) -> Site:
    return Site(args.state or default_state())


def site_info(site: Site) -> dict:
    info = site.info()
    if not info or not site.running().get("router"):
        raise CliError(f"no site is up in {site.dir} (start one with `ddc up`)", code=1)
    return info


def connect(info: dict):
    """A Zenoh client session to the site's router, as the operator when the site
    authenticates its clients (``ddc up --users``)."""
    user = password = None
    if info.get("auth_file"):
        try:
            user, password = read_auth_file(info["auth_file"])
        except (OSError, ValueError) as e:
            raise CliError(f"cannot read the operator's credentials: {e}", code=1)
    try:
        return open_session(Settings("client", connect=[info["endpoint"]], user=user,
                                     password=password))
    except Exception as e:
        raise CliError(f"cannot reach the site's router at {info['endpoint']}: {e}", code=1)


def alive_by_loop(session, loops, timeout: float = 1.0) -> dict[str, set[str]]:
    """``{loop: services whose liveliness tokens are present now}`` for every loop of
    ``loops`` (one query per loop, all in flight at once: per-loop keys are what an
    access-controlled router lets an operator read)."""
    pending = [(lp, session.liveliness().get(keys.alive_all(lp), timeout=timeout))
               for lp in loops]
    out: dict[str, set[str]] = {}
    for lp, replies in pending:
        got = out.setdefault(lp, set())
        for reply in replies:
            try:
                got.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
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
