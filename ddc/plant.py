"""``ddc plant ...`` and ``ddc router ...``: run the plant simulator service or a Zenoh
router in the foreground (the same entry points as ``python -m plant_sim`` and
``python -m runtime.router``, with the same options)."""
from __future__ import annotations

import argparse

#: ddc sub-command -> (help, module whose main(argv) it runs).
FOREGROUND = {
    "plant": ("run the plant simulator service (python -m plant_sim)", "plant_sim.cli"),
    "router": ("run a Zenoh router (python -m runtime.router; zenohd in production)",
               "runtime.router"),
}


def add_parser(sub) -> None:
    for name, (text, module) in FOREGROUND.items():
        p = sub.add_parser(name, help=text, add_help=False,
                           description=f"Runs `python -m {module.removesuffix('.cli')}` "
                           f"in the foreground with every option passed on (see `ddc {name} "
                           "--help`).")
        p.add_argument("args", nargs=argparse.REMAINDER)
        p.set_defaults(run=lambda args, _n=name: run_service(_n, args.args))


def run_service(name: str, argv: list[str]) -> int:
    # Dispatched before ddc's own parsing (argparse cannot pass "--opt" words through a
    # sub-command untouched), so `ddc plant --help` is the plant service's help.
    import importlib
    return importlib.import_module(FOREGROUND[name][1]).main(argv)
