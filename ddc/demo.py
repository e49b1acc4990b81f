"""``ddc demo``: the main job end to end.

Starts the services on loopback (plant simulator, controller, supervisor, recorder)
with the water tank, identifies an initial model by a step test, then makes a series of
set-point changes (up and down) through the supervisor, each bang-bang with the current
model and refitted after it.  For every transient it prints the achieved figures beside
the same change answered by the SIMC-tuned PID alone and by the exact time-optimum for
the true plant (both simulated in process), writes the MCAP files and PNG plots, stops
everything, and exits 0 only if every step succeeded.  ``--in-process`` runs the same
campaign in one process, without services.

Figures follow the noise rule of :mod:`controller.metrics` (settling band ``max(band |r -
r0|, 3 sigma)``, overshoot with the noise discounted, sigma measured at rest before each
change); a transient that did not settle by that figure makes the demo exit 1.  In
simulation the same figures of the noise-free PV are shown too, labelled "true".

``--json`` prints one JSON object instead of the table (everything else goes to stderr):
``{"plant", "ok", "transients": [...]}``, each transient :func:`ddc.demo_rows.transient_json`.
"""
from __future__ import annotations

import contextlib
import json
import sys

from plant_sim.catalog import plant_names
from runtime.cli import number
from schemas.plain import plain

from . import demo_inprocess, demo_services
from .common import CliError, finite, model_arg, positive, values
from .sim import LOAD_HELP, load_arg

#: ``--rel-rms-limit``: the refit's relative residual limit, as the controller's option
#: (:func:`controller.refit.refit` needs it strictly inside (0, 1)).
rel_rms = number(lambda v: 0 < v < 1, " in (0, 1)")

#: What the demo does per plant beyond the defaults of ``ddc up``, which are
#: :data:`runtime.sitefile.PLANT_DEFAULTS` (the controller's step test and refit
#: settings).  The reactor is nonlinear, its dynamics differ by direction, so it learns
#: one model per direction (as the services demo did when its optimizer drove).
DEMO_DEFAULTS = {
    # The nonlinear plants are planned on their SOPDT (the paper's model; the richer
    # classes are linear, and their plans skip the fast finish those loops rely on).
    "reactor": {"per_direction": True, "plan_classes": False},
    "water-tank": {"plan_classes": False},
}


def plant_defaults(plant: str) -> dict:
    """The per-plant settings both demo modes read: ``step_size`` (fraction of the MV
    span, None: the mode's default), ``step_direction`` (``up``/``down``: the sign of
    the step-test MV step; ``mid``: the mode's default), ``rel_rms_limit`` (None: the
    refit's default), ``per_direction`` and ``plan_classes`` (in process: learn a
    planning model beyond the SOPDT, :class:`controller.planlearn.PlanLearner`).  ``ddc up`` applies the same
    :data:`runtime.sitefile.PLANT_DEFAULTS`; :data:`DEMO_DEFAULTS` adds the rest."""
    from runtime.sitefile import PLANT_DEFAULTS

    out = {"step_size": None, "step_direction": "mid", "rel_rms_limit": None,
           "per_direction": False, "plan_classes": True}
    out.update(PLANT_DEFAULTS.get(plant, {}))
    out.update(DEMO_DEFAULTS.get(plant, {}))
    return out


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
    p.add_argument("--seed", type=int, default=1, help="seed of the noise and the load walk")
    p.add_argument("--load", type=load_arg, action="append", default=[], metavar="SPEC",
                   help=LOAD_HELP + "; the first change of the demo is transient 1 (with "
                   "the services: the first set point the plant sees, and OFFSET >= 0)")
    p.add_argument("--model", type=model_arg, metavar="KP,T,B,D[,A]",
                   help="start from this model instead of identifying one by a step test")
    p.add_argument("--per-direction", action="store_true", default=None,
                   help="separate models for increases and decreases (default: the "
                        "plant's, on for the reactor)")
    p.add_argument("--no-per-direction", dest="per_direction", action="store_false",
                   help="one model for both directions, even on the reactor")
    p.add_argument("--rel-rms-limit", type=rel_rms, metavar="FRAC",
                   help="--in-process: the refit's residual limit as a fraction of the "
                        "excursion (default: the plant's, 0.05 for the reactor, else 0.02)")
    p.add_argument("--plan-classes", action="store_true", default=None,
                   help="plan on the model class that fits best (lag chains, Strejc's "
                        "equal lags, underdamped) with the numerical planner, re-chosen "
                        "after every transient (in process: default on for linear plants; "
                        "services: off unless given, ddc-controller --plan-classes)")
    p.add_argument("--sopdt-only", dest="plan_classes", action="store_false",
                   help="--in-process: plan every change on the SOPDT model (the paper's)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object {plant, ok, transients} and nothing else")
    p.add_argument("--runs", metavar="DIR", help="where records and plots go "
                   "(default runs/demo-<plant>-<time>)")
    p.add_argument("--state", metavar="DIR", help="services: state directory (default: a "
                   "fresh temporary one, removed afterwards)")
    p.add_argument("--in-process", action="store_true", help="no services: one process")
    p.set_defaults(run=run)


def run(args) -> int:
    if args.in_process:
        args.plant = args.plant or "second-order"
        mode = demo_inprocess
    else:
        args.plant = args.plant or "water-tank"
        if args.rel_rms_limit is not None:
            raise CliError("--rel-rms-limit needs --in-process (the services take the "
                           "plant's default; a site file sets rel_rms_limit per loop)")
        mode = demo_services
    if args.per_direction is None:
        args.per_direction = plant_defaults(args.plant)["per_direction"]
    if not args.json:
        return mode.run(args)[0]
    out = sys.stdout
    # Everything the run says (and what `ddc up`/`ddc down` say) goes to stderr: stdout
    # holds the one JSON object.
    with contextlib.redirect_stdout(sys.stderr):
        code, report = mode.run(args)
    print(json.dumps(plain(report), allow_nan=False), file=out)
    return code
