"""``ddc sim``: one set-point change on a named plant, in process (no services)."""
from __future__ import annotations

from dataclasses import dataclass

from controller.modes import DEFAULT_SWITCH_TIMING, SWITCH_TIMINGS
from plant_sim.catalog import make_plant, plant_names
from plant_sim.loads import parse_load
from plant_sim.noise import Disturbed
from ddc.inprocess import identify_by_step_test, run_change


from .common import CliError, arg_type, finite, fmt, model_arg, positive, print_json

#: An argparse type: one ``--load`` spec (:mod:`plant_sim.loads`).
load_arg = arg_type(parse_load)
LOAD_HELP = ("unmeasured load, repeatable: step:N:OFFSET:SIZE (SIZE load units, OFFSET s "
             "after transient N starts, negative: before) or walk:SD (load units per "
             "sqrt(s)); the load is the plant's load_name (input offset in MV units, "
             "water-tank inlet degF, reactor feed K)")


def add_parser(sub) -> None:
    p = sub.add_parser("sim", help="simulate one set-point change on a named plant",
                       description="One set-point change on a plant of method.md section 4, "
                       "in process. Figures are measured from the change at t = 0.")
    p.add_argument("--plant", required=True, help=f"one of: {', '.join(plant_names())}")
    p.add_argument("--r0", type=finite, help="initial PV at rest (plant default)")
    p.add_argument("--r", type=finite, help="new set point (plant default)")
    p.add_argument("--K", type=finite, help="upper MV limit (plant default)")
    p.add_argument("--k", type=finite, help="lower MV limit (plant default)")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--t2", type=finite, help="programmed sequence: first switch, s (with --t4)")
    how.add_argument("--step", action="store_true", help="a plain MV step to the final MV")
    how.add_argument("--auto", action="store_true", help="the full controller logic")
    how.add_argument("--pid", action="store_true", help="the SIMC-tuned PID alone")
    p.add_argument("--t4", type=finite, help="programmed sequence: second switch, s")
    p.add_argument("--model", type=model_arg, metavar="KP,T,B,D[,A]",
                   help="model for --auto/--pid/--handoff pid (default: identified by a step test)")
    p.add_argument("--handoff", choices=("none", "pid"), help="after t5: hold the final MV "
                   "open loop or hand over to the PID (default: pid with --auto, else none)")
    p.add_argument("--switch-timing", choices=SWITCH_TIMINGS, default=DEFAULT_SWITCH_TIMING,
                   help="--auto: the MV over the sample period containing a switch, the "
                        "planned MV's time-average (default) or the old bound until the "
                        "next sample (--t2/--t4 switch at exactly the times given, "
                        "between samples if need be; those are the times reported)")
    p.add_argument("--dt", type=positive, help="sample period, s (plant default)")
    p.add_argument("--duration", type=positive, help="run length after the change, s")
    p.add_argument("--noise", type=finite, default=0.0, help="PV measurement noise SD, PV units")
    p.add_argument("--seed", type=int, help="seed for the noise and the load walk")
    p.add_argument("--load", type=load_arg, action="append", default=[], metavar="SPEC",
                   help=LOAD_HELP + "; the change is transient 0 (t = 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--csv", metavar="FILE", help="write t,mv,pv,sp")
    p.add_argument("--png", metavar="FILE", help="draw m(t) and c(t) with t2, t4, t5 marks")
    # ddc sim makes one change: a step of another transient would never come.
    p.set_defaults(run=run, load_transients=(0,))


def build_plant(args):
    """The catalogue plant ``args.plant`` (MV limits ``args.K``/``args.k`` where the
    command has them), wrapped in ``args.noise`` measurement noise when > 0 and in the
    load schedule ``args.load`` (specs; ``args.load_transients``, when the command sets
    it, lists the transients a step may name), seeded by ``args.seed``."""
    over = {k: getattr(args, a) for k, a in (("mv_max", "K"), ("mv_min", "k"))
            if getattr(args, a, None) is not None}
    try:
        plant = make_plant(args.plant, **over)
    except KeyError:
        raise CliError(f"unknown plant {args.plant!r}; choose from {', '.join(plant_names())}")
    except (TypeError, ValueError) as e:
        raise CliError(str(e))
    if not plant.mv_max > plant.mv_min:
        raise CliError(f"need K > k (got K={plant.mv_max:g}, k={plant.mv_min:g})")
    if args.noise < 0:
        raise CliError("--noise must be >= 0")
    loads = list(getattr(args, "load", None) or [])
    _check_loads(loads, getattr(args, "load_transients", None))
    if args.noise > 0 or loads:
        try:
            plant = Disturbed(plant, noise_sd=args.noise, seed=args.seed, loads=loads)
        except ValueError as e:
            raise CliError(f"--load: {e}") from None
    return plant


def _check_loads(loads, transients) -> None:
    """Every step names one of ``transients`` (None: any)."""
    for spec in loads:
        n = getattr(spec, "transient", None)
        if transients is not None and n is not None and n not in transients:
            raise CliError(f"--load {spec}: transient {n} never comes here (the change "
                           f"is transient {', '.join(map(str, transients))})")


@dataclass(frozen=True)
class _Setup:
    """The change to simulate, with the plant's scenario filling what was not given."""

    r0: float
    r: float
    dt: float
    duration: float
    policy: str      # "programmed", "step", "auto" or "pid"
    handoff: bool    # hand over to the PID at t5


def run(args) -> int:
    _check_sequence(args)
    plant = build_plant(args)
    s = _setup(args, plant.scenario)
    model, ident, result = _simulate(args, plant, s)
    figs = result.metrics()
    true = _true_figures(result)
    out = {"plant": plant.name, "policy": s.policy, "r0": s.r0, "r": s.r, "dt": s.dt,
           "duration": s.duration, **figs, "true": true}
    if model is not None:
        out["model"] = model.to_dict()
    if ident is not None:
        out["identified"] = ident
    _write_files(args, plant, s, result)
    if args.json:
        print_json(out)
    else:
        _print_human(plant, s, model, ident, figs)
        _print_true(plant, figs, true)
    return 0


def _true_figures(result) -> dict:
    """The figures of the noise-free PV (``Run.pv_true``; the PV itself when the run
    has none), by the plain definitions (:func:`controller.metrics.summary`, noise 0)."""
    from controller.metrics import summary

    pv = getattr(result, "pv_true", None)
    return summary(result.t, result.pv if pv is None else pv, result.r0, result.r,
                   noise=0.0)


def _print_true(plant, figs: dict, true: dict) -> None:
    """With noise: the noise SD and bands the figures used, and the true figures."""
    if not figs["noise_sd"]:
        return
    u = plant.pv_units
    print(f"noise SD      {fmt(figs['noise_sd'], u)} measured at rest; bands +-"
          f"{fmt(figs['band_10'], u)} (10 %), +-{fmt(figs['band_2'], u)} (2 %)")
    print(f"true (noise-free PV): settling 10 % {fmt(true['settling_10'], 's')}, 2 % "
          f"{fmt(true['settling_2'], 's')}, overshoot {true['overshoot_pct']:.3g} %, IAE "
          f"{fmt(true['iae'], (u + ' s').strip())}")


def _check_sequence(args) -> None:
    """``--t2`` and ``--t4`` come together, in order."""
    if (args.t2 is None) != (args.t4 is None):
        raise CliError("--t2 and --t4 go together")
    if args.t2 is not None and not 0 <= args.t2 <= args.t4:
        raise CliError("need 0 <= t2 <= t4")


def _setup(args, sc) -> _Setup:
    """The change, the sampling and the policy from ``args`` and the scenario ``sc``."""
    r0 = sc.r0 if args.r0 is None else args.r0
    r = sc.r if args.r is None else args.r
    dt = args.dt or sc.dt
    duration = args.duration or sc.duration
    if duration / dt > 2_000_000:
        raise CliError("more than 2,000,000 samples: raise --dt or lower --duration")
    policy = ("programmed" if args.t2 is not None else "step" if args.step else
              "auto" if args.auto else "pid")
    handoff = (args.handoff or ("pid" if policy == "auto" else "none")) == "pid"
    return _Setup(r0, r, dt, duration, policy, handoff)


def _simulate(args, plant, s: _Setup):
    """Identify a model by a step test when one is needed and not given, then run the
    change: ``(model, identification or None, Run)``; a plant or model that cannot make
    the change exits 1."""
    model, ident = args.model, None
    try:
        if model is None and (s.policy in ("auto", "pid") or s.handoff):
            model, ident = identify_by_step_test(plant, s.r0, s.r, s.dt, s.duration)
        result = run_change(plant, s.r0, s.r, s.dt, s.duration, policy=s.policy,
                            t2=args.t2, t4=args.t4, model=model, handoff=s.handoff,
                            switch_timing=args.switch_timing, exact_switches=True)
    except ValueError as e:
        raise CliError(str(e), code=1) from None
    return model, ident, result


def _write_files(args, plant, s: _Setup, result) -> None:
    """``--csv`` and ``--png``."""
    if args.csv:
        write_csv(args.csv, result)
    if args.png:
        from .plots import transient_figure
        transient_figure(result.t, result.mv, result.pv, result.sp, args.png,
                         title=f"{plant.name}: {s.r0:g} -> {s.r:g} ({s.policy})",
                         marks={"t2": result.t2, "t4": result.t4, "t5": result.t5},
                         pv_label=f"{plant.pv_name} {plant.pv_units}".strip(),
                         mv_label=f"{plant.mv_name} {plant.mv_units}".strip())


def _print_human(plant, s: _Setup, model, ident, figs: dict) -> None:
    """The run's figures, one a line."""
    u = plant.pv_units
    print(f"{plant.name}: {s.r0:g} -> {s.r:g} {u}, {s.policy}, dt {s.dt:g} s")
    if model is not None:
        print(f"model         {model}" + ("   (identified by a step test)" if ident else ""))
    for key in ("t2", "t4", "t5"):
        if figs[key] is not None:
            print(f"{key:<14}{fmt(figs[key], 's')}")
    print(f"settling 10 % {fmt(figs['settling_10'], 's')}")
    print(f"settling 2 %  {fmt(figs['settling_2'], 's')}")
    print(f"overshoot     {figs['overshoot_pct']:.3g} %")
    print(f"IAE           {fmt(figs['iae'], (u + ' s').strip())}")
    print(f"final PV      {fmt(figs['final_pv'], u)}")


def write_csv(path: str, run) -> None:
    import numpy as np
    try:
        np.savetxt(path, np.column_stack([run.t, run.mv, run.pv, run.sp]), delimiter=",",
                   header="t,mv,pv,sp", comments="", fmt="%.10g")
    except OSError as e:
        raise CliError(f"cannot write {path}: {e.strerror}", code=1) from None
