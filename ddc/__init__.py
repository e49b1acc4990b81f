"""``ddc``: the operator's and engineer's command line.

Each sub-command lives in its own module with ``add_parser(subparsers)`` and
``run(args) -> int``.  Exit codes: 0 success, 1 the request was understood but refused
or failed (infeasible, invalid, rejected), 2 unusable arguments.  Errors are one line on
stderr, never a traceback (set ``DDC_DEBUG=1`` to see one).
"""
from __future__ import annotations

import sys

from . import demo, down, fit, log, plant, setpoint, sim, status, table, times, up, watch
from runtime.cli import internal_error

from .common import CliError, Parser

COMMANDS = (times, table, sim, fit, demo, up, status, setpoint, watch, down, plant, log)


def build_parser() -> Parser:
    p = Parser(prog="ddc", description="Time-optimum supervisory DDC (Latour, Koppel & "
               "Coughanowr 1967): switching times, simulation, model refit.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for mod in COMMANDS:
        mod.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] and argv[0] in plant.FOREGROUND:  # every option belongs to the service
        return plant.run_service(argv[0], argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    try:
        return int(args.run(args) or 0)
    except CliError as e:
        print(f"ddc {args.command}: error: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    except Exception as e:                        # a bug: still one line, not a traceback
        return internal_error(f"ddc {args.command}", e)


if __name__ == "__main__":
    sys.exit(main())
