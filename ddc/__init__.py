"""``ddc``: the operator's and engineer's command line.

Each sub-command lives in its own module with ``add_parser(subparsers)`` and
``run(args) -> int``, imported only when that command is chosen, so ``ddc --help`` and
every command start without loading what the others need (numpy, scipy, Zenoh, mcap).
Exit codes, errors and interrupts follow :func:`runtime.cli.run_main`: 0 success, 1 the
request was understood but refused or failed (infeasible, invalid, rejected), 2 unusable
arguments; errors are one line on stderr, never a traceback (``DDC_DEBUG=1`` shows one).
"""
from __future__ import annotations

import importlib
import sys

from runtime.cli import Parser, run_main

from .plant import FOREGROUND        # light: argparse only

#: Sub-command -> (module under ddc, the one line ``ddc --help`` shows).  The line is the
#: module's own ``help=`` (tests/test_cli.py keeps the two equal), written here too so
#: listing the commands imports none of them.
COMMANDS = {
    "times": ("times", "switching times t2, t4, t5 for a set-point change"),
    "table": ("table", "t2/t4 over a grid of r0 and r for one model"),
    "plan": ("plan", "numerical minimum-time switching sequence for a set-point change "
                     "on a linear model"),
    "sim": ("sim", "simulate one set-point change on a named plant"),
    "fit": ("fit", "refit the model to a recorded transient"),
    "demo": ("demo", "the main job end to end: services, identification, time-optimum "
                     "set-point changes, refits"),
    "up": ("up", "start the plant simulator, controller, supervisor and recorder as "
                 "background services"),
    "status": ("status", "every loop: services alive, PV, SP, MV, mode, model"),
    "setpoint": ("setpoint", "request a new set point through the supervisor"),
    "watch": ("watch", "live view: PV, SP, MV, mode, countdown, trend"),
    "foxglove": ("foxglove", "serve the site's loops live to Foxglove (WebSocket)"),
    "down": ("down", "stop every service of the site"),
    "restart": ("restart", "stop one service of the site and start it again with its "
                           "recorded command line"),
    **{name: ("plant", text) for name, (text, _) in FOREGROUND.items()},
    "log": ("log", "transient MCAP files: list, show, plot, follow, recover"),
}


def build_parser(chosen: str | None = None) -> Parser:
    """ddc's parser, with the full sub-parser of ``chosen`` only (None: all of them,
    which imports every command module)."""
    p = Parser(prog="ddc", description="Time-optimum supervisory DDC (Latour, Koppel & "
               "Coughanowr 1967): switching times, simulation, model refit.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    done: set[str] = set()
    for name, (module, text) in COMMANDS.items():
        if name in done:
            continue
        if chosen is None or name == chosen:
            mod = importlib.import_module(f"{__name__}.{module}")
            before = set(sub.choices)
            mod.add_parser(sub)
            done |= set(sub.choices) - before
        else:
            sub.add_parser(name, help=text, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    chosen = argv[0] if argv and argv[0] in COMMANDS else None
    if chosen in FOREGROUND:                     # every option belongs to the service
        from .plant import run_service
        return run_service(chosen, argv[1:])
    return run_main(f"ddc {chosen}" if chosen else "ddc", lambda a: _run(chosen, a), argv,
                    interrupted=130)


def _run(chosen: str | None, argv: list[str]) -> int:
    parser = build_parser(chosen or "")
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
