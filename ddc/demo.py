"""``ddc demo``: the main job end to end.

Starts the services on loopback (plant simulator, controller, supervisor, recorder)
with the water tank, identifies an initial model by a step test, then makes a series of
set-point changes (up and down) through the supervisor, each bang-bang with the current
model and refitted after it.  For every transient it prints the achieved figures beside
the same change answered by the SIMC-tuned PID alone and by the exact time-optimum for
the true plant (both simulated in process), writes the MCAP files and PNG plots, stops
everything, and exits 0 only if every step succeeded.  ``--in-process`` runs the same
campaign in one process, without services.
"""
from __future__ import annotations

from plant_sim.catalog import plant_names

from . import demo_inprocess, demo_services
from .common import finite, model_arg, positive, values


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="the main job end to end: services, identification, "
                       "time-optimum set-point changes, refits",
                       description=__doc__.split("\n\n")[1])
    p.add_argument("--plant", default=None, help=f"one of: {', '.join(plant_names())} "
                   "(default water-tank; second-order with --in-process)")
    p.add_argument("--changes", type=values, help="set points in order (default: down and up "
                   "around the plant's scenario)")
    p.add_argument("--dt", type=positive, help="sample period, s (plant default)")
    p.add_argument("--noise", type=finite, default=0.0, help="PV noise SD, PV units")
    p.add_argument("--seed", type=int, default=1, help="noise seed")
    p.add_argument("--model", type=model_arg, metavar="KP,T,B,D[,A]",
                   help="start from this model instead of identifying one by a step test")
    p.add_argument("--runs", metavar="DIR", help="where records and plots go "
                   "(default runs/demo-<plant>-<time>)")
    p.add_argument("--state", metavar="DIR", help="services: state directory (default: a "
                   "fresh temporary one, removed afterwards)")
    p.add_argument("--in-process", action="store_true", help="no services: one process")
    p.set_defaults(run=run)


def run(args) -> int:
    if args.in_process:
        args.plant = args.plant or "second-order"
        return demo_inprocess.run(args)
    args.plant = args.plant or "water-tank"
    return demo_services.run(args)
