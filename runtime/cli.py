"""Command-line plumbing shared by every service entry point (``python -m plant_sim``,
``controller``, ``supervisor``, ``recorder``) and ``ddc``.

Bad arguments give one line on stderr and exit 2; an unexpected error gives one line and
exit 1 (``DDC_DEBUG=1`` shows the traceback); never a traceback by default.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

from schemas import keys

__all__ = ["Parser", "CliError", "Usage", "number", "parse_number", "finite", "positive", "nonnegative", "loop_name", "arg_type", "run_main",
           "parse_range", "internal_error", "read_json", "add_site_arguments", "site_loops", "site_settings", "close_hosted"]


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``PROG: error: ... (see --help)``), exit code 2."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


class CliError(Exception):
    """A request the command cannot carry out: one line on stderr, exit ``code`` (2:
    unusable arguments, 1: understood but refused or failed)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


class Usage(CliError):
    """Arguments that parse but cannot be used: one line, exit 2."""

    def __init__(self, message: str) -> None:
        super().__init__(message, 2)


def arg_type(parse):
    """An argparse type from a parser that raises ValueError (its message is shown)."""
    def typed(text: str):
        try:
            return parse(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    typed.__name__ = getattr(parse, "__name__", "value")
    return typed


def parse_number(text, what: str = "", check=None, rule: str = "") -> float:
    """``text`` as a finite float passing ``check`` (``rule`` says it, e.g. ``" > 0"``);
    otherwise ValueError, its message starting with ``what`` when given.  The one
    number parser of every command line and option string."""
    pre = f"{what}: " if what else ""
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{pre}not a number: {text!r}") from None
    if not (math.isfinite(v) and (check is None or check(v))):
        raise ValueError(f"{pre}must be a finite number{rule}: {text!r}")
    return v


def number(check=None, what: str = "", finite: bool = True):
    """An argparse type: :func:`parse_number` with ``check`` (``what`` names the rule,
    e.g. ``" > 0"``).  ``finite=False`` passes NaN and inf on, for a library that says
    itself why they are invalid."""
    if not finite:
        return arg_type(_float)
    return arg_type(lambda text: parse_number(text, check=check, rule=what))


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"not a number: {text!r}") from None


#: The argparse number types every command line uses.
finite = number()
positive = number(lambda v: v > 0, " > 0")
nonnegative = number(lambda v: v >= 0, " >= 0")


def integer(lo: int, hi: int, what: str):
    """An argparse type: an integer ``lo``..``hi``; the error says ``expected WHAT
    LO-HI``."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = lo - 1
        if not lo <= n <= hi:
            raise ValueError(f"expected {what} {lo}-{hi}, got {text!r}")
        return n
    parse.__name__ = what
    return arg_type(parse)


def parse_range(text: str, what: str = "PV range") -> tuple[float, float]:
    """``"LO:HI"`` -> ``(lo, hi)``, finite with ``lo < hi`` (ValueError naming ``what``)."""
    parts = str(text).split(":")
    if len(parts) != 2:
        raise ValueError(f"{what}: expected LO:HI, got {text!r}")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{what}: not a number in {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{what}: must be finite: {text!r}")
    if not lo < hi:
        raise ValueError(f"{what}: need LO < HI (got {text!r})")
    return lo, hi


def loop_name(text: str) -> str:
    """An argparse type: a valid loop name (:func:`schemas.keys.check_loop`)."""
    try:
        return keys.check_loop(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def run_main(prog: str, run, argv=None, interrupted: int = 0) -> int:
    """Call ``run(argv)`` and turn errors into one line and an exit code, the one
    convention of every entry point: :class:`CliError` its code (``Usage`` 2),
    argparse's exit its code (``--help`` 0, a usage error 2), Ctrl-C ``interrupted``
    (0 for a service, whose stop it is; 130 for an operator command), a closed pipe 0,
    anything else 1 (:func:`internal_error`).  A caller such as ``ddc plant`` gets the
    code back instead of an exit."""
    try:
        return run(argv)
    except CliError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return e.code
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 2
    except KeyboardInterrupt:
        return interrupted
    except BrokenPipeError:                 # `ddc ... | head`
        return 0
    except Exception as e:                  # a bug: still one line, not a traceback
        return internal_error(prog, e)


def internal_error(prog: str, e: Exception) -> int:
    """Say an unexpected error in one line and return exit code 1 (re-raised with its
    traceback when ``DDC_DEBUG`` is set; call from an ``except`` block)."""
    if os.environ.get("DDC_DEBUG"):
        raise e
    print(f"{prog}: internal error: {type(e).__name__}: {e} "
          "(DDC_DEBUG=1 shows the traceback)", file=sys.stderr)
    return 1


def read_json(path: str, what: str):
    """The JSON document in file ``path`` (Usage naming ``what`` if it cannot be read or
    is not JSON)."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except OSError as e:
        raise Usage(f"cannot read {what} {path}: {e.strerror}") from None
    except ValueError as e:
        raise Usage(f"{what} {path} is not JSON: {e}") from None


# -- site files: many loops in one process -----------------------------------------------

def add_site_arguments(parser) -> None:
    """``--site FILE`` with ``--group G`` or ``--loops A,B``: host several loops of a site
    file (:mod:`runtime.sitefile`) in this one process."""
    g = parser.add_argument_group("site file (several loops in one process)")
    g.add_argument("--site", metavar="FILE",
                   help="serve the loops of this site file (TOML) instead of --loop")
    one = g.add_mutually_exclusive_group()
    one.add_argument("--group", metavar="NAME",
                     help="--site: only the loops of this process group (default: all)")
    one.add_argument("--loops", type=arg_type(_names), metavar="A,B,...",
                     help="--site: only these loops")


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError("expected loop names, comma-separated")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"loop named twice: {', '.join(twice)}")
    return [keys.check_loop(n) for n in names]


def site_loops(args, service: str, build_parser, allow=()):
    """``(SiteSpec, [(LoopSpec, Namespace)])``: each loop of ``args.site`` chosen by
    ``--group`` / ``--loops``, its options for ``service`` parsed by ``build_parser()``
    exactly as a command line would be (so the same rules apply).

    The options named in ``allow`` (attribute names: the process's own, such as the
    runs directory) are taken from the command line into every loop's namespace; any
    other loop option beside ``--site`` is a usage error: the site file is the one place
    a hosted loop is configured."""
    from . import sitefile
    from .session import ARGUMENT_DESTS

    parser = build_parser()
    skip = {"site", "group", "loops", "help", *ARGUMENT_DESTS, *allow}
    given = [a.option_strings[-1] for a in parser._actions if a.option_strings
             and a.dest not in skip and getattr(args, a.dest, None) != a.default]
    if given:
        raise Usage(f"with --site the loops are configured in the site file; "
                    f"remove {', '.join(given)}")
    try:
        site = sitefile.load(args.site)
        chosen = site.select(args.group, args.loops)
    except sitefile.SiteError as e:
        raise Usage(str(e)) from None
    out = []
    for spec in chosen:
        p = build_parser()

        def error(message, _name=spec.name):
            raise Usage(f"site {args.site}, loop {_name}: {message}")
        p.error = error
        argv = spec.args[service] + (site.clock_args() if service == "plant" else [])
        ns = p.parse_args(argv)
        for dest in allow:
            setattr(ns, dest, getattr(args, dest))
        out.append((spec, ns))
    return site, out


def site_settings(args, site, extra=None):
    """Zenoh settings for a hosted process: the command line's, else a client of the
    site's router (``[site] connect``) when the command line names no endpoint."""
    from . import session

    if site.connect and not (args.listen or args.connect or args.zmode):
        args.zmode, args.connect = "client", [site.connect]
    return session.settings_from_args(args, extra)


def close_hosted(stop, threads, services, session, say=None) -> None:
    """End a service process: set ``stop``, join its start-up ``threads``, close every
    service (calling ``say(service)`` first), and close the Zenoh ``session`` last
    whatever failed before (an open session keeps the process alive)."""
    try:
        stop.set()
        for t in threads:
            t.join(5)
        for service in list(services):
            if say is not None:
                say(service)
            service.close()
    finally:
        session.close()


def stop_on_signals():
    """A ``threading.Event`` that SIGTERM and SIGINT set: a service's stop flag.  Install
    it before anything slow, so a SIGTERM during start-up still ends cleanly; the
    handler only sets the flag (the service's loop sees it and closes its files)."""
    import signal
    import threading
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def service_session(settings):
    """A service's Zenoh session (:func:`runtime.session.open_session`); refused by Zenoh
    (port in use, no router, bad credentials): :class:`CliError` with its one line,
    exit 1."""
    from . import session
    try:
        return session.open_session(settings)
    except session.SessionError as e:
        raise CliError(str(e), 1) from None
