"""``python -m controller``: the time-optimal controller of one loop as a Zenoh service.

    python -m controller --loop NAME (--model KP,T,B,D[,A] | --model-file FILE.json |
        --identify) [--per-direction] [--runs DIR] [--pv-timeout S] [--failsafe MV] [--no-resume]
        [--step-size FRAC] [--step-direction mid|up|down] [--step-return optimal|step]
        [--mv-limits LO:HI] [--tuning robust|tight|TAU_C] [--switch-timing average|sample]
        [--plan-classes] [--describe-timeout S] [--listen ..] [--connect ..] [--zmode ..]
    python -m controller --site FILE [--group NAME | --loops A,B] [zenoh options]

``--site`` runs the controllers of several loops of a site file
(:mod:`runtime.sitefile`) in this one process, on one Zenoh session.

``--model`` gives b, d and a as fractions of T (the paper's convention).  ``--model-file``
is a JSON object ``{"Kp":, "T":, "b":, "d":, "a":}``, or ``{"up": {...}, "down": {...}}``
for direction-specific models, or ``{"model": <either of those>, "plan_model": {"kind":
...}}``, or a model_update message (its ``model`` and, version 2, ``plan_model``).  The
SOPDT model is always required: it tunes the PID and runs the estimator.  A
``plan_model`` (the JSON form of :mod:`controller.classes`: kind ``lags``,
``underdamped`` or ``ss``; null: none) is what changes are planned on from the first,
with as many bang segments as it needs.  ``--plan-classes`` learns the planning model
from the step test and every transient (:mod:`controller.planlearn`).  Exit codes:
0 stopped by SIGTERM/SIGINT, 1 a runtime failure (Zenoh refused to open, the plant never
described itself), 2 unusable arguments.  Errors are one line on stderr (``DDC_DEBUG=1``
shows a traceback).  See :mod:`controller.service` for what is published where.
"""
from __future__ import annotations

import sys
import threading
from pathlib import Path

from runtime import session
from schemas import keys
from runtime.reporting import logger
from runtime.cli import (add_site_arguments, arg_type, close_hosted, finite,
                         loop_name, number, parse_range, Parser, positive, read_json,
                         run_main, site_loops, site_settings, Usage, stop_on_signals,
                         service_session)

from .arrivals import default_pv_timeout
from .models import PARAMS, SOPDT
from .modes import DEFAULT_SWITCH_TIMING, SWITCH_TIMINGS

PROG = "python -m controller"

_model = arg_type(SOPDT.parse)
_mv_limits = arg_type(lambda text: parse_range(text, "MV limits"))


def log(loop: str, text: str) -> None:
    """One line on stderr in the name of loop ``loop``'s controller."""
    logger("controller", loop)(text)


def _tuning(text: str):
    from .tuning import ROBUST, TIGHT
    if text in (ROBUST, TIGHT):
        return text
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"expected {ROBUST}, {TIGHT} or a closed-loop time constant in s, "
                         f"got {text!r}") from None
    if not (v >= 0 and v < float("inf")):
        raise ValueError(f"a closed-loop time constant must be finite and >= 0: {text!r}")
    return v


def _model_of(d, where: str) -> SOPDT:
    if not isinstance(d, dict) or not {"Kp", "T"} <= set(d) <= set(PARAMS):
        raise Usage(f"{where}: expected an object with Kp, T and optionally b, d, a")
    try:
        m = SOPDT.from_dict(d)
    except (TypeError, ValueError):
        raise Usage(f"{where}: model parameters must be numbers") from None
    why = m.problem()
    if why:
        raise Usage(f"{where}: invalid model: {why}")
    return m


#: The largest planning model a model_update can carry (its schema's taus, A, B, C).
MAX_PLAN_ORDER = 16


def _plan_model_of(d, where: str):
    """The planning model of a model file's ``plan_model`` (None for null)."""
    if d is None:
        return None
    from . import classes
    if not isinstance(d, dict) or d.get("kind") not in (set(classes.KINDS) - {"sopdt"}):
        raise Usage(f"{where}: plan_model must be an object with kind lags, underdamped "
                    "or ss (the SOPDT is \"model\")")
    try:
        model = classes.from_dict(d)
    except ValueError as e:
        raise Usage(f"{where}: plan_model: {e}") from None
    # What model_update can carry (its schema's maxItems): found here, not at start-up.
    if classes.linear(model).order > MAX_PLAN_ORDER:
        raise Usage(f"{where}: plan_model: at most {MAX_PLAN_ORDER} states "
                    f"(got {classes.linear(model).order})")
    return model


def _model_file(path: str) -> tuple[dict, object | None]:
    """``({"up": SOPDT, "down": SOPDT}, planning model or None)`` of a model file."""
    d = read_json(path, "model file")
    plan = None
    if isinstance(d, dict) and "model" in d:
        plan = _plan_model_of(d.get("plan_model"), path)
        d = d["model"]
    if isinstance(d, dict) and {"up", "down"} <= set(d):
        return {k: _model_of(d[k], f"{path} [{k}]") for k in ("up", "down")}, plan
    m = _model_of(d, path)
    return {"up": m, "down": m}, plan


fraction = number(lambda v: 0 < v <= 1, " in (0, 1]")


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Time-optimum set-point changes with an adaptive "
                "SOPDT model, as a Zenoh service (PV in on ddc/<loop>/pv, MV out on "
                "ddc/<loop>/mv, set points from ddc/<loop>/setpoint only).")
    p.add_argument("--loop", type=loop_name,
                   help="loop name: 1-64 of A-Z a-z 0-9 _ - (required without --site)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--model", type=_model, metavar="KP,T,B,D[,A]",
                     help="initial model (b, d, a as fractions of T)")
    src.add_argument("--model-file", metavar="FILE",
                     help="initial model(s) from a JSON file (see the module doc)")
    src.add_argument("--identify", action="store_true",
                     help="identify the initial model by an open-loop step test at start")
    p.add_argument("--per-direction", action="store_true",
                   help="keep and refit separate models for increases and decreases")
    p.add_argument("--runs", default="runs", metavar="DIR",
                   help="runs directory; transient files go to DIR/<loop>/ (default runs)")
    p.add_argument("--pv-timeout", type=positive, default=None, metavar="S",
                   help="wall s without a PV sample before the condition is BAD "
                        "(default: three sample periods of a realtime plant, at least "
                        "0.1 and at most 2 s; 2 s in lockstep); a transient under way "
                        "is aborted after it (by default after at least 2 s)")
    p.add_argument("--failsafe", type=finite, metavar="MV",
                   help="on a PV timeout go to MANUAL at this MV (default: abort a "
                        "transient under way and, when samples return, regulate at the "
                        "set point bumplessly from the MV the plant holds)")
    p.add_argument("--no-resume", dest="resume", action="store_false",
                   help="ignore the warm-restart state RUNS/<loop>/controller-state.json "
                        "(by default a restarted controller resumes with the models it "
                        "had adopted, no step test, and after a crash its set point)")
    p.add_argument("--step-size", type=fraction, default=0.1, metavar="FRAC",
                   help="--identify: MV step as a fraction of the MV span (default 0.1)")
    p.add_argument("--step-direction", choices=("mid", "up", "down"), default="mid",
                   help="--identify: step the MV towards mid-range (default), up or down")
    p.add_argument("--step-return", choices=("optimal", "step"), default="optimal",
                   help="--identify: back to the pre-test PV by a minimum-time change "
                        "(default) or by stepping the MV back: a second step test, whose "
                        "model is adopted for its direction with --per-direction (safer "
                        "on a strongly nonlinear plant)")
    p.add_argument("--rel-rms-limit", type=fraction, metavar="FRAC",
                   help="refits: largest residual RMS as a fraction of the excursion "
                        "(default 0.02; 0.05 suits a nonlinear plant such as the reactor)")
    p.add_argument("--mv-limits", type=_mv_limits, metavar="LO:HI",
                   help="output limits inside the plant's MV range: the bang-bang bounds "
                        "and the PID clamp (default: the plant's range)")
    p.add_argument("--tuning", type=arg_type(_tuning), default="robust",
                   metavar="robust|tight|TAU_C",
                   help="PID tuning: SIMC with the robust (default) or tight closed-loop "
                        "time constant, or TAU_C in s")
    p.add_argument("--switch-timing", choices=SWITCH_TIMINGS, default=DEFAULT_SWITCH_TIMING,
                   help="the MV over the sample period that contains a switch: the "
                        "planned MV's time-average over it (default; exact to first "
                        "order in dt) or the old bound until the next sample (the "
                        "paper's; for on/off final control elements)")
    p.add_argument("--plan-classes", action="store_true",
                   help="learn a planning model beyond the SOPDT (lag chains, underdamped, "
                        "state space) from the step test and every transient, and plan "
                        "changes on it with as many bang segments as it needs (the SOPDT "
                        "still tunes the PID)")
    p.add_argument("--describe-timeout", type=positive, default=30.0, metavar="S",
                   help="wall s to wait for the plant's description at start (default 30)")
    session.add_arguments(p, role="connect")
    add_site_arguments(p)
    return p


def _models(args) -> tuple[dict | None, object | None]:
    """``(the initial SOPDT models or None, the initial planning model or None)``."""
    if args.model is not None:
        return {"up": args.model, "down": args.model}, None
    if args.model_file:
        return _model_file(args.model_file)
    return None, None


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    site, chosen = _chosen(args)
    specs = [(ns, *_models(ns)) for ns in chosen]         # usage errors before Zenoh
    try:
        zsettings = site_settings(args, site) if site else session.settings_from_args(args)
    except ValueError as e:
        raise Usage(str(e)) from None

    from .service import run_controllers

    stop = stop_on_signals()
    zs = service_session(zsettings)
    services: list = []
    threads = []
    try:
        if site is None:                     # one loop: no plant within the timeout -> 1
            code = _start_one(zs, *specs[0], zsettings, stop, services)
            if code is not None:
                return code
        else:                                # each loop as soon as its plant answers
            threads = _start_site(zs, specs, zsettings, args.describe_timeout, stop,
                                  services)
        run_controllers(services, stop)
        return 0
    finally:
        close_hosted(stop, threads, services, zs, lambda s: log(s.loop, "stopping"))


def _chosen(args):
    """``(site file or None, the namespaces of the loops to run)``; Usage when a loop
    has no model."""
    if not args.site:
        if not args.loop or not (args.model or args.model_file or args.identify):
            raise Usage("--loop and one of --model, --model-file, --identify are required "
                        "(or --site FILE)")
        return None, [args]
    site, loops = site_loops(args, "controller", build_parser,
                             allow=("runs", "describe_timeout"))
    chosen = [ns for _, ns in loops]
    for ns in chosen:
        if not (ns.model or ns.model_file or ns.identify):
            raise Usage(f"site {args.site}, loop {ns.loop}: no model: give model, "
                        "model_file or identify = true")
    return site, chosen


def _start_one(zs, args, models, plan, zsettings, stop, services: list) -> int | None:
    """Wait for the plant of the one loop and start its controller into ``services``;
    an exit code when there is none to run (1: no description, 0: stopped)."""
    from runtime.startup import describe_once

    from .service import ControllerService

    log(args.loop, f"waiting for the plant to describe itself on "
                   f"{keys.plant_describe(args.loop)}")
    plant = describe_once(PROG, zs, args.loop, args.describe_timeout, stop)
    if isinstance(plant, int):
        return plant
    try:
        cfg = _config(args, models, plan, plant, zsettings)
    except ValueError as e:
        raise Usage(str(e)) from None
    services.append(ControllerService(zs, cfg, plant))
    return None


def _start_site(zs, specs, zsettings, timeout: float, stop, services: list) -> list:
    """Start each loop's controller into ``services`` as soon as its plant describes
    itself; the threads waiting for them."""
    from runtime.startup import start_when_described

    from .service import ControllerService

    by_loop = {ns.loop: (ns, models, plan) for ns, models, plan in specs}
    lock = threading.Lock()

    def start(loop, plant):
        ns, models, plan = by_loop[loop]
        svc = ControllerService(zs, _config(ns, models, plan, plant, zsettings), plant)
        with lock:
            services.append(svc)
    return start_when_described(zs, list(by_loop), timeout, stop, start, log)


def _config(args, models, plan, plant: dict, zsettings):
    """The ServiceConfig of one loop for its plant's description ``plant`` (ValueError
    if the options do not fit the plant)."""
    from runtime.startup import operating_limits

    from .service import ServiceConfig

    lo, hi = operating_limits(plant, args.mv_limits, args.loop)
    if args.failsafe is not None and not lo <= args.failsafe <= hi:
        raise ValueError(f"loop {args.loop}: --failsafe {args.failsafe:g} is outside the MV "
                         f"limits [{lo:g}, {hi:g}]")
    cfg = ServiceConfig(args.loop, models, identify=args.identify,
                        per_direction=args.per_direction, runs=Path(args.runs),
                        pv_timeout=args.pv_timeout or default_pv_timeout(
                            plant["dt"], plant["speed"] if plant["mode"] == "realtime"
                            else None),
                        failsafe=args.failsafe,
                        step_size=args.step_size, step_direction=args.step_direction,
                        step_return=args.step_return,
                        rel_rms_limit=args.rel_rms_limit, mv_limits=args.mv_limits,
                        tau_c=args.tuning, switch_timing=args.switch_timing,
                        plan_classes=args.plan_classes, plan_model=plan,
                        resume=args.resume, abort_after=args.pv_timeout)
    what = ("identifying the model by a step test" if args.identify else
            f"model {models['up']}" if models["up"] == models["down"] else
            f"models up {models['up']} / down {models['down']}")
    if plan is not None:
        what += f", planning on {plan}"
    if args.plan_classes:
        what += ", learning the planning model (--plan-classes)"
    log(args.loop, f"plant {plant['name']} (MV [{lo:g}, {hi:g}], dt {plant['dt']:g} s, "
                   f"{plant['mode']}); {what}; tuning {args.tuning}; switch timing "
                   f"{args.switch_timing}; runs "
                   f"{Path(args.runs) / args.loop}; zenoh {zsettings.mode} connect "
                   f"{zsettings.connect}")
    return cfg


def main(argv: list[str] | None = None) -> int:
    return run_main(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
