"""``python -m plant_sim``: run one simulated plant as a Zenoh service.

    python -m plant_sim --plant NAME --loop NAME [--mode lockstep|realtime] [--speed N]
        [--dt S] [--mv-timeout S] [--on-timeout fallback|hold|failsafe] [--failsafe MV]
        [--noise SD] [--load SPEC ...] [--seed N] [--r0 PV]
        [--duration S] [--status-period S] [--listen ENDPOINTS] [--connect ENDPOINTS]
        [--zmode peer|client] [--config FILE]
    python -m plant_sim --site FILE [--group NAME | --loops A,B] [zenoh options]

``--load`` (repeatable) gives the plant unmeasured loads (:mod:`plant_sim.loads`):
``step:N:OFFSET:SIZE`` steps the load ``OFFSET`` s after the N-th set point the plant
sees on the loop's set-point key (N >= 1; ``OFFSET >= 0``: a service cannot know a set
point before it comes), ``walk:SD`` is a random walk seeded by ``--seed``.

MV timeout (:mod:`plant_sim.mv_watchdog`), on in every clock mode: after
``--mv-timeout S`` wall s without a valid MV (default: realtime ``max(0.5, 3 dt /
speed)``, lockstep 2) the plant goes to what ``--on-timeout`` says: ``fallback`` (the
default) the latest fallback MV the controller sent (its planned final MV in a
transient, the PID's steady output in regulation; none received yet: hold), ``hold``
the last MV, ``failsafe`` the ``--failsafe MV`` (given alone, ``--failsafe`` implies
``--on-timeout failsafe``).  In lockstep nothing can be applied: simulated time stands
still, and the plant says in its status and log that it waits for an MV.

``--site`` serves several loops of a site file (:mod:`runtime.sitefile`) in this one
process on one Zenoh session, their realtime ticks phased evenly over the period.

``--config FILE`` is a JSON object whose keys are the long options (``"mode"``,
``"mv_timeout"``, ``"listen"``: a list or a comma-separated string, ``"load"``: a list,
one option each, ...) plus
``"overrides"`` (keyword overrides for the plant, e.g. ``{"T": 2.0}``) and ``"zenoh"``
(further Zenoh configuration, ``{"path/in/config": value}``); options given on the
command line win.  Exit codes: 0 stopped (SIGTERM, SIGINT or end of ``--duration``),
1 a runtime failure (Zenoh refused to open, the plant failed), 2 unusable arguments.
Errors are one line on stderr (``DDC_DEBUG=1`` shows a traceback).
"""
from __future__ import annotations

import argparse
import gc
import signal
import sys
import threading

from runtime import session
from runtime.cli import (add_site_arguments, finite, loop_name, nonnegative,
                         positive, Parser,
                         read_json, run_main, site_loops, site_settings, Usage, service_session)

PROG = "python -m plant_sim"
_CONFIG_DICTS = ("overrides", "zenoh")


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= v < 2**63:
        raise argparse.ArgumentTypeError(f"seed must be in [0, 2**63): {text!r}")
    return v


def _load(text: str):
    """One ``--load`` spec a service can apply: a step on a set point to come (N >= 1,
    OFFSET >= 0) or a walk."""
    from plant_sim.loads import LoadStep, parse_load     # light: no numpy

    try:
        spec = parse_load(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    if isinstance(spec, LoadStep) and spec.offset < 0:
        raise argparse.ArgumentTypeError(
            f"load {text!r}: OFFSET must be >= 0 in a plant service (it cannot know a "
            "set point before it arrives)")
    if isinstance(spec, LoadStep) and spec.transient < 1:
        raise argparse.ArgumentTypeError(
            f"load {text!r}: N must be >= 1 in a plant service (the N-th set point it "
            "sees; there is no transient 0)")
    return spec


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Run a simulated plant as a Zenoh service "
                "(PV samples out on ddc/<loop>/pv, MV commands in on ddc/<loop>/mv).")
    p.add_argument("--plant", help="catalogue name (--list shows them)")
    p.add_argument("--loop", type=loop_name, help="loop name: 1-64 of A-Z a-z 0-9 _ -")
    p.add_argument("--list", action="store_true", help="list the plants and exit")
    # The values of plant_sim.config.Mode, spelled out: importing it (dataclasses) would
    # slow every parser that ddc up builds.
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="clock: lockstep (wait for each MV) or realtime (wall-clock timer)")
    p.add_argument("--speed", type=positive, default=1.0,
                   help="realtime: simulated s per wall s (default 1)")
    p.add_argument("--dt", type=positive, help="sample period, simulated s "
                   "(default: the plant's scenario dt)")
    p.add_argument("--mv-timeout", type=positive, metavar="S",
                   help="wall s without a valid MV before the --on-timeout policy applies "
                        "(default: realtime max(0.5, 3 dt / speed); lockstep 2, where "
                        "simulated time stands still and the plant says it waits)")
    # The values of plant_sim.mv_watchdog.OnTimeout, spelled out (as --mode's).
    p.add_argument("--on-timeout", choices=("fallback", "hold", "failsafe"),
                   help="MV on an MV timeout: fallback (default: the controller's latest "
                        "fallback MV, its planned final MV or the PID's steady output; "
                        "hold until one is received), hold (the last MV) or failsafe "
                        "(--failsafe MV; the default when --failsafe is given)")
    p.add_argument("--failsafe", type=finite, metavar="MV",
                   help="the fail-safe MV of --on-timeout failsafe (alone, it implies "
                        "that policy)")
    p.add_argument("--noise", type=nonnegative, default=0.0, metavar="SD",
                   help="measurement noise standard deviation, PV units")
    p.add_argument("--seed", type=_seed,
                   help="seed for the noise and the load walk (default: fresh)")
    p.add_argument("--load", type=_load, action="append", default=[], metavar="SPEC",
                   help="unmeasured load in the plant's load units, repeatable: "
                        "step:N:OFFSET:SIZE (SIZE, OFFSET >= 0 s after the N-th set point "
                        "seen) or walk:SD (per sqrt(s)); see the module doc")
    p.add_argument("--r0", type=finite, metavar="PV",
                   help="start at rest at this PV (default: the plant's scenario r0)")
    p.add_argument("--duration", type=positive, metavar="S",
                   help="stop after this much simulated time (default: run until stopped)")
    p.add_argument("--status-period", type=positive, default=1.0, metavar="S",
                   help="wall s between plant status messages (default 1)")
    p.add_argument("--config", metavar="FILE", help="JSON file of options (see module doc)")
    session.add_arguments(p, role="listen")
    add_site_arguments(p)
    return p


def _config_argv(path: str, parser: Parser) -> tuple[list[str], dict]:
    """Options from a JSON config file as argv (parsed before the command line)."""
    cfg = read_json(path, "config")
    if not isinstance(cfg, dict):
        raise Usage(f"config {path} must be a JSON object")
    options = {a.dest: a for a in parser._actions if a.option_strings}
    argv, dicts = [], {}
    for key, value in cfg.items():
        if key in _CONFIG_DICTS:
            if not isinstance(value, dict):
                raise Usage(f"config {path}: {key!r} must be an object")
            dicts[key] = value
            continue
        act = options.get(str(key).replace("-", "_"))
        if act is None or key in ("config", "list", "help"):
            raise Usage(f"config {path}: unknown key {key!r}")
        argv += _option_words(act, key, value, path)
    return argv, dicts


def _option_words(act, key: str, value, path: str) -> list[str]:
    """The command-line words of config key ``key`` (its option ``act``) = ``value``: a
    list is one comma-separated value, or for a repeatable option one option each."""
    option = act.option_strings[-1]
    if isinstance(value, list) and act.dest == "load":
        return [f"{option}={v}" for v in value]
    if isinstance(value, list):
        value = ",".join(str(v) for v in value)
    if isinstance(value, (dict, bool)) or value is None:
        raise Usage(f"config {path}: bad value for {key!r}: {value!r}")
    return [option, str(value)]


def _check_policy(args) -> None:
    """``--on-timeout`` and ``--failsafe`` go together (Usage if not): in words of the
    command line, before the config's own check."""
    if args.on_timeout == "failsafe" and args.failsafe is None:
        raise Usage("--on-timeout failsafe needs --failsafe MV")
    if args.failsafe is not None and args.on_timeout not in (None, "failsafe"):
        raise Usage(f"--failsafe MV is the MV of --on-timeout failsafe only "
                    f"(got --on-timeout {args.on_timeout})")


def _build_plant(args, overrides: dict):
    from plant_sim.catalog import make_plant
    from plant_sim.noise import Disturbed

    _check_policy(args)
    try:
        plant = make_plant(args.plant, **overrides)
    except KeyError as e:
        raise Usage(str(e.args[0])) from None
    except (TypeError, ValueError) as e:
        raise Usage(f"plant {args.plant}: {e}") from None
    r0 = plant.scenario.r0 if args.r0 is None else args.r0
    mv0 = plant.steady_mv(r0)
    if mv0 is None:
        if args.r0 is not None:
            raise Usage(f"no MV within [{plant.mv_min:g}, {plant.mv_max:g}] holds "
                         f"{plant.name} at rest at r0 = {r0:g}")
        mv0 = 0.5 * (plant.mv_min + plant.mv_max)
    if args.failsafe is not None and not plant.mv_min <= args.failsafe <= plant.mv_max:
        raise Usage(f"--failsafe {args.failsafe:g} is outside the MV limits "
                     f"[{plant.mv_min:g}, {plant.mv_max:g}]")
    if args.noise or args.seed is not None or args.load:
        try:
            plant = Disturbed(plant, noise_sd=args.noise, seed=args.seed, loads=args.load)
        except ValueError as e:
            raise Usage(f"--load: {e}") from None
    plant.reset(mv0)
    return plant, mv0


def run(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    pre = Parser(prog=PROG, add_help=False)
    pre.add_argument("--config")
    known, _ = pre.parse_known_args(argv)
    dicts: dict = {}
    if known.config:
        file_argv, dicts = _config_argv(known.config, parser)
        argv = file_argv + argv
    args = parser.parse_args(argv)
    if args.list:
        from plant_sim.catalog import plant_names
        print("\n".join(plant_names()))
        return 0
    if args.site:
        site, loops = site_loops(args, "plant", build_parser,
                                 allow=("status_period", "duration"))
        items = [(ns, spec.overrides) for spec, ns in loops]
    else:
        if not args.plant or not args.loop:
            raise Usage("--plant and --loop are required (or --site FILE)")
        site, items = None, [(args, dicts.get("overrides", {}))]
    try:
        zsettings = (site_settings(args, site, dicts.get("zenoh")) if site else
                     session.settings_from_args(args, dicts.get("zenoh")))
    except ValueError as e:
        raise Usage(str(e)) from None
    plants = [prepare_loop(ns, overrides) for ns, overrides in items]

    # Handlers first: a SIGTERM during start-up still ends cleanly.
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        return _serve(plants, zsettings, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def prepare_loop(args, overrides: dict):
    """``(plant, mv0, PlantServiceConfig, args)`` of one loop's options (Usage if
    unusable; also how ``ddc up`` checks a site before starting it)."""
    from plant_sim.config import PlantServiceConfig

    plant, mv0 = _build_plant(args, overrides)
    try:
        cfg = PlantServiceConfig(loop=args.loop, mode=args.mode,
                                 dt=args.dt or plant.scenario.dt, speed=args.speed,
                                 mv_timeout=args.mv_timeout, failsafe=args.failsafe,
                                 on_timeout=args.on_timeout,
                                 duration=args.duration,
                                 status_period=args.status_period)
    except ValueError as e:
        raise Usage(f"loop {args.loop}: {e}") from None
    return plant, mv0, cfg, args


def _serve(plants, zsettings, stop) -> int:
    from plant_sim.service import PlantService, run_plants
    from runtime.reporting import logger

    say = logger("plant_sim")

    zs = service_session(zsettings)
    services = []
    try:
        for plant, mv0, cfg, args in plants:
            services.append(PlantService(plant, zs, cfg, mv0, noise_sd=args.noise,
                                         seed=args.seed))
            say(f"{plant.name} on loop {cfg.loop} ({cfg.mode}, dt {cfg.dt:g} s"
                f"{'' if cfg.lockstep else f', speed {cfg.speed:g}'}), on an MV timeout "
                f"of {cfg.mv_timeout:g} s: {cfg.on_timeout}")
        # Everything built so far lives for the whole run: out of the collector's way, so
        # its passes over the young objects of each sample stay short (latency).
        gc.freeze()
        say(f"{len(services)} loop(s), zenoh {zsettings.mode} listen {zsettings.listen} "
            f"connect {zsettings.connect}")
        run_plants(services, stop)
        return 1 if any(s.fatal for s in services) else 0
    finally:
        for service in services:
            service.close()
        zs.close()


def main(argv: list[str] | None = None) -> int:
    return run_main(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
