"""``ddc up``: start a site's services in the background and wait until they are alive.

One loop from flags (``ddc up --plant water-tank``), or a whole site from a TOML site file
(``ddc up --config site.toml``, :mod:`runtime.sitefile`).  Either way the Zenoh routers
are started first (one, or ``--routers N`` meshed ones, over TLS with ``--tls``:
:mod:`ddc.routers`) and every service connects to all of them as a client.  How loops map to processes
is the site file's ``processes``: ``shared`` (one plant, controller, supervisor and
recorder process per loop group, each hosting its loops) or ``per-loop``.

The clock of one loop from flags: ``--lockstep`` (the plant waits for each MV: tests and
batch runs), ``--speed N``, or by default realtime at the plant's own speed
(:func:`plant_sim.config.default_speed`: its scenario run in 50 wall s, at most 50 samples
per wall s; the water tank at 30x, so a set-point change takes about 4 s to watch).  A
site file says its clock itself (``[site] clock``, lockstep when absent:
:mod:`runtime.sitefile`).
"""
from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

from plant_sim.catalog import plant_names
from runtime import acl, sitefile
from runtime.cli import integer
from schemas import keys

from . import routers
from .common import CliError, model_arg, positive
from .foxglove import FOXGLOVE, bridge_argv, log_size, wait_serving
from .sitecmd import add_state_arg, alive_by_loop, connect, present_tokens, site_of

#: The single-loop flags (not allowed beside --config, where the site file says it all).
_LOOP_FLAGS = ("plant", "loop", "lockstep", "speed", "dt", "model", "identify",
               "per_direction", "plan_classes", "noise", "seed", "load", "supervisor_args")
_MODULES = {"plant": "plant_sim", "controller": "controller", "supervisor": "supervisor",
            "recorder": "recorder"}


def add_parser(sub) -> None:
    p = sub.add_parser("up", help="start the plant simulator, controller, supervisor and "
                       "recorder as background services",
                       description="Starts a Zenoh router and the services of one loop "
                       "(flags) or of every loop of a site file (--config), as background "
                       "processes with pid files and logs in the state directory, and returns "
                       "once every one is alive (liveliness tokens) -- or fails with the "
                       "reason and leaves nothing running.  Without --lockstep or --speed "
                       "the plant runs in real time at its own default speed: its scenario's "
                       "run (a change and its settling) in 50 s of wall time, at most 50 "
                       "samples per wall s -- the water tank at 30x, a change in about 4 s "
                       "(the up: line says the speed).")
    add_state_arg(p)
    p.add_argument("--config", metavar="SITE.toml",
                   help="site file with many loops (deploy/site.example.toml); the "
                        "single-loop flags below are then not used")
    p.add_argument("--plant", default=None, help=f"plant to simulate: {', '.join(plant_names())} "
                   "(default water-tank)")
    p.add_argument("--loop", default=None, help="loop name (default loop1)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true",
                       help="the plant waits for each MV, as fast as the loop goes (tests and "
                            "batch runs; default: real time at the plant's own speed)")
    clock.add_argument("--speed", type=positive,
                       help="real time at N times real speed (default: the plant's scenario "
                            "run in 50 wall s, at most 50 samples/s; water tank 30)")
    p.add_argument("--dt", type=positive, help="sample period, s (plant default)")
    m = p.add_mutually_exclusive_group()
    m.add_argument("--model", type=model_arg, metavar="KP,T,B,D[,A]", help="initial model")
    m.add_argument("--identify", action="store_true",
                   help="identify the initial model by a step test (default without --model)")
    p.add_argument("--per-direction", action="store_true", help="separate models for increases and decreases")
    p.add_argument("--plan-classes", action="store_true",
                   help="the controller learns a planning model beyond the SOPDT and plans "
                        "changes on it with N bang segments (site key plan_classes)")
    p.add_argument("--noise", type=float, default=None, help="PV measurement noise SD, PV units")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the plant's noise and load walk (default 1, so a run repeats)")
    p.add_argument("--load", action="append", default=None, metavar="SPEC",
                   help="unmeasured load of the plant, repeatable: step:N:OFFSET:SIZE (a "
                        "step of SIZE load units OFFSET >= 0 s after the N-th set point the "
                        "plant sees) or walk:SD (load units per sqrt(s))")
    _add_site_options(p)
    p.set_defaults(run=run)


def _add_site_options(p) -> None:
    """The options of where the site keeps its files, how it connects and who may do
    what, and what it runs beside the loops."""
    p.add_argument("--runs", metavar="DIR", help="transient MCAP files (default STATE/runs)")
    p.add_argument("--port", type=int, help="router port on 127.0.0.1 (default: a free one); "
                   "with --routers N: PORT, PORT+1, ...")
    p.add_argument("--routers", type=_count, default=None, metavar="N",
                   help="run N meshed routers (site key routers, default 1): every service "
                        "and operator command connects to all of them and fails over when "
                        "one dies")
    p.add_argument("--tls", action="store_true",
                   help="routers on tls/127.0.0.1:PORT with mutual TLS (site key tls): "
                        "certificates made by deploy/zenoh/make-certs.sh in STATE/tls, "
                        "every client presents its role's")
    p.add_argument("--tls-dir", metavar="DIR", default=None,
                   help="with --tls: existing certificates (make-certs.sh DIR) instead")
    p.add_argument("--timeout", type=positive, default=60.0, help="seconds to wait for the services")
    p.add_argument("--users", metavar="FILE",
                   help="user:password lines for the roles plant, controller, supervisor, "
                        "recorder and operator (deploy/zenoh/users.txt): the router then "
                        "authenticates every client and applies the site ACL; each service "
                        "and the operator commands use their role's identity")
    p.add_argument("--acl-per-loop", action="store_true",
                   help="with --users and a per-loop site: the plant, controller and "
                        "supervisor of loop L are the users plant-L, controller-L, "
                        "supervisor-L, so one loop's processes cannot write another's keys")
    p.add_argument("--supervise", action="store_true",
                   help="also start the watchdog: a process that dies is started again "
                        "with its recorded command line, with back-off (site key "
                        "supervise; python -m ddc.watchdog, log logs/watchdog.log)")
    p.add_argument("--foxglove", nargs="?", type=_port, const=8765, default=None,
                   metavar="PORT",
                   help="also serve the loops live to Foxglove on ws://127.0.0.1:PORT "
                        "(default 8765; site key foxglove; the bridge of ddc foxglove, as "
                        "the operator, log logs/foxglove.log)")
    p.add_argument("--foxglove-requests", action=argparse.BooleanOptionalAction,
                   default=None,
                   help="with --foxglove: take set-point requests from Foxglove (site key "
                        "foxglove_requests; default: yes without --users, no behind the "
                        "ACL: see ddc foxglove --help)")
    p.add_argument("--supervisor-args", default=None,
                   help="extra arguments for the supervisor, quoted (single loop only)")


#: argparse types: a router count, a TCP port.
_count = integer(1, 16, "a router count")
_port = integer(1, 65535, "a port")


def _one_loop(args) -> sitefile.SiteSpec:
    """The site of the single-loop flags."""
    loop = {"name": args.loop or "loop1", "plant": args.plant or "water-tank"}
    if args.dt:
        loop["dt"] = args.dt
    if args.model:
        m = args.model
        loop["model"] = {"Kp": m.Kp, "T": m.T, "b": m.b, "d": m.d, "a": m.a}
    if args.per_direction:
        loop["per_direction"] = True
    if getattr(args, "plan_classes", False):      # callers building their own args
        loop["plan_classes"] = True
    loop.update(_disturbances(args))
    clock = "lockstep" if args.lockstep else "realtime"
    speed = args.speed or (1.0 if args.lockstep else _default_speed(loop["plant"], args.dt))
    site = {"clock": clock, "speed": speed, "processes": "per-loop"}
    return sitefile.from_dict({"site": site, "loop": [loop]}, "the command line")


def _default_speed(plant: str, dt: float | None) -> float:
    """The plant's default realtime speed (:func:`plant_sim.config.default_speed`) at its
    scenario's sample period or ``dt``."""
    from plant_sim.catalog import make_plant
    from plant_sim.config import default_speed

    scenario = make_plant(plant).scenario
    return default_speed(scenario.duration, dt or scenario.dt)


def _clock_defaulted(args) -> bool:
    """Whether the plant's rule chose the clock (one loop from flags, no clock flag)."""
    return not (args.config or args.lockstep or args.speed)


def clock_text(site_spec: sitefile.SiteSpec, default: bool) -> str:
    """The clock in words for the ``up:`` line (``default``: chosen by the plant's rule)."""
    if site_spec.clock != "realtime":
        return "lockstep"
    text = f"realtime at {site_spec.speed:g}x"
    if default:
        from plant_sim.config import MAX_SAMPLE_RATE, SCENARIO_WALL
        text += (f" (default: the plant's scenario run in {SCENARIO_WALL:g} wall s, at most "
                 f"{MAX_SAMPLE_RATE:g} samples/s)")
    return text


def _disturbances(args) -> dict:
    """The single-loop flags' noise, loads and their seed, as site-file loop keys."""
    out = {}
    if args.noise:
        out["noise"] = args.noise
    if args.load:
        out["load"] = [str(spec) for spec in args.load]
    if args.noise or args.load or args.seed is not None:
        out["seed"] = 1 if args.seed is None else args.seed
    return out


def _load(args) -> sitefile.SiteSpec:
    if args.config:
        given = [f"--{f.replace('_', '-')}" for f in _LOOP_FLAGS
                 if getattr(args, f) not in (None, False)]
        if given:
            raise CliError(f"--config: the loops are configured in the site file; remove "
                           f"{', '.join(given)}")
        try:
            site = sitefile.load(args.config)
        except sitefile.SiteError as e:
            raise CliError(str(e))
    else:
        if args.plant and args.plant not in plant_names():
            raise CliError(f"unknown plant {args.plant!r}; choose from {', '.join(plant_names())}")
        try:
            site = _one_loop(args)
        except sitefile.SiteError as e:
            raise CliError(str(e).replace("the command line [[loop]] #1", "--loop"))
    check_site(site)
    return site


def _parsers():
    from controller.cli import build_parser as controller
    from plant_sim.cli import build_parser as plant
    from supervisor.cli import build_parser as supervisor
    from recorder.cli import build_parser as recorder
    return {"plant": plant, "controller": controller, "supervisor": supervisor,
            "recorder": recorder}


def check_site(site: sitefile.SiteSpec) -> None:
    """Everything about every loop that can be known before starting (CliError naming
    the loop if not): the plant exists and can be built with its overrides, every
    service's options parse and fit together, and the MV limits lie inside the plant's
    range."""
    from plant_sim.cli import prepare_loop
    from runtime.cli import Usage
    from runtime.startup import operating_limits
    from supervisor.cli import loop_config

    parsers = _parsers()
    for lp in site.loops:
        if lp.plant not in plant_names():
            raise CliError(f"{site.path}: loop {lp.name}: unknown plant {lp.plant!r}; "
                           f"choose from {', '.join(plant_names())}")
        ns = {}
        for service, build in parsers.items():
            p = build()

            def error(message, _s=service):
                raise CliError(f"{site.path}: loop {lp.name} ({_s}): {message}")
            p.error = error
            ns[service] = p.parse_args(_loop_argv(site, lp, service))
        try:
            plant = prepare_loop(ns["plant"], lp.overrides)[0]
            loop_config(ns["supervisor"], None)
            for s in ("controller", "supervisor"):
                operating_limits({"mv_min": plant.mv_min, "mv_max": plant.mv_max},
                                 ns[s].mv_limits, lp.name)
        except (Usage, ValueError) as e:
            raise CliError(f"{site.path}: {e if str(e).startswith('loop ') else f'loop {lp.name}: {e}'}")


def _loop_argv(site, lp, service: str) -> list[str]:
    return lp.args[service] + (site.clock_args() if service == "plant" else [])


def _services(site) -> tuple[str, ...]:
    return tuple(s for s in sitefile.SERVICES if s != "recorder" or site.record)


def commands(site: sitefile.SiteSpec, site_file: str | None, runs: str, requests: str,
             zargs: list[str], supervisor_args: list[str]) -> dict[str, list[str]]:
    """Process name -> argv (after ``python``) of every service process of ``site``
    (transient files under ``runs``, every set-point request logged under ``requests``,
    one JSON Lines file per loop)."""
    own = {"controller": ["--runs", runs], "recorder": ["--runs", runs],
           "supervisor": ["--request-log", requests]}
    cmds = {}
    for service in _services(site):
        if site.processes == "shared":
            groups = site.groups()
            for g in groups:
                name = service if len(groups) == 1 else f"{service}-{g}"
                cmds[name] = ["-m", _MODULES[service], "--site", site_file, "--group", g,
                              *own.get(service, []), *zargs]
        else:
            for lp in site.loops:
                name = service if len(site.loops) == 1 else f"{service}-{lp.name}"
                extra = supervisor_args if service == "supervisor" else []
                mine = own.get(service, [])
                if service == "supervisor":
                    mine = ["--request-log", f"{requests}/{lp.name}.jsonl"]
                cmds[name] = ["-m", _MODULES[service], *_loop_argv(site, lp, service),
                              *mine, *extra, *zargs]
    return cmds


def _auth(users_file: str, auth_dir: Path, loops: list[str],
          per_loop: bool = False) -> dict[str, str]:
    """One ``user:password`` file per identity the ACL of ``loops`` names (a role, or
    ``role-LOOP`` with ``per_loop``) in ``auth_dir`` (mode 600) from the users file;
    ``{user name: path}``."""
    try:
        users = acl.read_users(users_file)
    except (OSError, ValueError) as e:
        raise CliError(f"--users {users_file}: {getattr(e, 'strerror', None) or e}")
    names = acl.usernames(loops, per_loop)
    missing = acl.missing_users(users, loops, per_loop)
    if missing:
        raise CliError(f"--users {users_file}: no password for {', '.join(missing)} "
                       f"(needs {', '.join(names)})")
    auth_dir.mkdir(parents=True, exist_ok=True)
    auth_dir.chmod(0o700)
    out = {}
    for name in names:
        path = auth_dir / f"{name}.auth"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(f"{name}:{users[name]}\n")
        out[name] = str(path)
    return out


def run(args) -> int:
    site_spec = _load(args)
    site = site_of(args)
    if site.running():
        raise CliError(f"a site is already up in {site.dir} ({', '.join(site.running())}); "
                       "`ddc down` first or use another --state", code=1)
    tls = bool(getattr(args, "tls", False) or getattr(args, "tls_dir", None) or site_spec.tls)
    eps = routers.endpoints(getattr(args, "routers", None) or site_spec.routers, args.port,
                            site_spec.connect, tls)
    runs = args.runs or str(site.dir / "runs")
    zargs = ["--zmode", "client", "--connect", ",".join(eps)]
    site.dir.mkdir(parents=True, exist_ok=True)
    loops = [lp.name for lp in site_spec.loops]
    per_loop = _acl_per_loop(args, site_spec)
    auth, acl_args, router_auth = _access(args.users, site.dir / "auth", eps, loops, per_loop)
    tls_files = routers.prepare_tls(getattr(args, "tls_dir", None), site.dir) if tls else {}
    router_cmds = routers.commands(eps, acl_args, router_auth, tls_files.get("router"))
    site_file = _frozen_site_file(args.config, site)
    requests = str(site.dir / "requests")
    cmds = commands(site_spec, site_file, runs, requests, zargs,
                    (args.supervisor_args or "").split())
    _add_identities(cmds, auth, loops, per_loop, tls_files)
    operator = {"endpoint": eps[0], "endpoints": eps, "auth_file": auth and auth["operator"],
                "zenoh_config": tls_files.get("operator")}
    fox = _foxglove_port(args, site_spec)
    if fox:                   # after the services: it serves what they publish
        asked = getattr(args, "foxglove_requests", None)
        cmds[FOXGLOVE] = ["-m", "foxglove_bridge", *bridge_argv(
            operator, loops, fox,
            requests=site_spec.foxglove_requests if asked is None else asked)]
    _write_site_info(site, site_spec, site_file, operator, tls, runs,
                     {**router_cmds, **cmds})
    procs = _start_services(site, router_cmds, cmds, operator, loops,
                            set(_services(site_spec)), args.timeout, fox)
    _print_started(site, site_spec, eps, [*router_cmds, *cmds], procs, runs, requests,
                   clock_text(site_spec, _clock_defaulted(args)), fox)
    if getattr(args, "supervise", False) or site_spec.supervise:
        from .watchdog import start_watchdog
        start_watchdog(site, args.timeout)       # stops the site if it cannot start
    return 0


def _add_identities(cmds: dict[str, list[str]], auth: dict[str, str] | None,
                    loops: list[str], per_loop: bool, tls_files: dict[str, str]) -> None:
    """Give each service process its identity's credentials (``auth``, with ``--users``)
    and its role's certificate (``tls_files``, with TLS), in place."""
    if auth:
        _add_auth_files(cmds, auth, loops, per_loop)
    for name, argv in cmds.items() if tls_files else ():
        argv += ["--zenoh-config", tls_files[name.partition("-")[0]]]


def _access(users_file: str | None, auth_dir: Path, eps: list[str], loops: list[str],
            per_loop: bool) -> tuple[dict[str, str] | None, list[str], str | None]:
    """Without ``--users`` nothing; with it the auth files of every identity, the
    routers' ACL arguments and (meshed routers) the routers' own auth file."""
    if not users_file:
        return None, [], None
    auth = _auth(users_file, auth_dir, loops, per_loop)
    dictionary, router_auth = users_file, None
    if len(eps) > 1:            # the routers authenticate to each other as "router"
        dictionary, router_auth = routers.mesh_users(users_file, auth_dir)
    return auth, _router_acl_args(dictionary, loops, per_loop), router_auth


def _write_site_info(site, site_spec, site_file: str | None, operator: dict, tls: bool,
                     runs: str, argvs: dict[str, list[str]]) -> None:
    """The site info the other commands read: its loops, processes, endpoints, the
    operator's credentials and every process's command."""
    loops = [lp.name for lp in site_spec.loops]
    site.write_info({"site": site_spec.name, "config": site_file, "loops": loops,
                     "loop": loops[0], "plants": {lp.name: lp.plant for lp in site_spec.loops},
                     "plant": site_spec.loops[0].plant, "processes": site_spec.processes,
                     "clock": site_spec.clock,
                     "speed": site_spec.speed if site_spec.clock == "realtime" else None,
                     "endpoint": operator["endpoint"],
                     "endpoints": operator["endpoints"],
                     "tls": tls, "zenoh_config": operator["zenoh_config"], "runs": runs,
                     "auth_file": operator["auth_file"],
                     "services": list(_services(site_spec)),
                     "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                     "commands": argvs})


def _acl_per_loop(args, site_spec) -> bool:
    """``--acl-per-loop``, refused without ``--users`` or for processes hosting several loops."""
    per_loop = bool(args.acl_per_loop)
    if per_loop and not args.users:
        raise CliError("--acl-per-loop needs --users FILE")
    if per_loop and site_spec.processes != "per-loop":
        raise CliError("--acl-per-loop needs a site of one process per service and loop "
                       "(processes = \"per-loop\"): a process hosting several loops has "
                       "one identity")
    return per_loop


def _router_acl_args(users_file: str, loops: list[str], per_loop: bool) -> list[str]:
    """The router's arguments to authenticate every client and apply the site ACL."""
    return (["--users", str(Path(users_file).resolve()), "--acl", ",".join(loops)]
            + (["--acl-per-loop"] if per_loop else []))


def _frozen_site_file(config: str | None, site) -> str | None:
    """The services read a frozen copy of the site file (None without one): editing the
    file later changes nothing running."""
    if not config:
        return None
    site_file = str((site.dir / "site.toml").resolve())
    shutil.copyfile(config, site_file)
    return site_file


def _add_auth_files(cmds: dict[str, list[str]], auth: dict[str, str], loops: list[str],
                    per_loop: bool) -> None:
    """Give each service process the credentials of its identity (in place)."""
    for name, argv in cmds.items():         # name: SERVICE, SERVICE-GROUP, SERVICE-LOOP
        role, _, rest = name.partition("-")
        loop = rest or (loops[0] if len(loops) == 1 else None)
        argv += ["--auth-file", auth[acl.username(role, loop, per_loop)]]


def _start_services(site, router_cmds: dict[str, list[str]], cmds: dict[str, list[str]],
                    operator: dict, loops: list[str], want: set[str], timeout: float,
                    foxglove: int | None = None) -> dict:
    """Start the routers, then (once every one answers) every service process, and wait
    until every service of every loop is alive, and the Foxglove bridge serves on port
    ``foxglove`` (None: none); ``{process name: Popen}``.  On any failure everything
    started is stopped again."""
    since = log_size(site)
    procs = {name: site.start(name, argv) for name, argv in router_cmds.items()}
    try:
        session = _connect_router(site, procs, operator, timeout)
        # The plants own the clock: start them first, the controllers ask them for limits.
        for name, argv in cmds.items():
            procs[name] = site.start(name, argv)
        missing = _wait_alive(session, loops, want, timeout, procs)
        session.close()
        if not missing and foxglove:
            why = wait_serving(site, procs[FOXGLOVE], cmds[FOXGLOVE], since, timeout)
            missing = {"exited": {FOXGLOVE}} if why == "exited" else {FOXGLOVE: {why}} if why else {}
        if missing:
            when = ("during start-up" if "exited" in missing
                    else f"not alive after {timeout:g} s")
            raise CliError(f"{when}: {_why(site, missing, cmds)}", code=1)
    except BaseException:
        site.stop_all(timeout=5.0)
        raise
    return procs


def _foxglove_port(args, site_spec) -> int | None:
    """The Foxglove bridge's port: ``--foxglove``, else the site file's, else None."""
    return getattr(args, "foxglove", None) or site_spec.foxglove


def _connect_router(site, started: dict, operator: dict, timeout: float):
    """An operator session once every router of ``started`` (``{name: Popen}``) answers
    (its liveliness token is seen, so the routers are joined too); CliError if one exits
    or they do not answer within ``timeout`` s."""
    end = time.monotonic() + timeout
    session = None
    while True:
        dead = [n for n, p in started.items() if p.poll() is not None]
        if dead or time.monotonic() > end:
            names = dead or sorted(started)
            raise CliError("the router did not start: " + "; ".join(
                f"{n}: {' | '.join(site.tail(n, 3)) or 'no output'}" for n in names), 1)
        try:
            session = session or connect(operator)
        except CliError:
            time.sleep(0.2)
            continue
        seen = present_tokens(session, [], timeout=1.0)
        if all(keys.router_alive(n) in seen for n in started):
            return session
        time.sleep(0.1)


def _print_started(site, site_spec, eps: list[str], names: list[str], procs: dict, runs: str,
                   requests: str, clock: str, foxglove: int | None = None) -> None:
    loops = [lp.name for lp in site_spec.loops]
    what = (f"loop {loops[0]} on {site_spec.loops[0].plant}" if len(loops) == 1 else
            f"site {site_spec.name}: {len(loops)} loops in {len(names) - len(eps)} service "
            f"processes ({site_spec.processes})")
    print(f"up: {what}, {clock}, router{'s' if len(eps) > 1 else ''} {', '.join(eps)}, "
          f"state {site.dir}")
    for name in names:
        print(f"  {name:<18} pid {procs[name].pid:<8} log {site.logs / (name + '.log')}")
    print(f"  transients -> {runs}; set-point requests -> {requests}")
    if foxglove:
        print(f"  live in Foxglove: ws://127.0.0.1:{foxglove} (Open connection, Foxglove "
              "WebSocket; layout deploy/foxglove/ddc-loop.json)")


def _wait_alive(session, loops, want, timeout, procs) -> dict[str, set[str]]:
    """Wait until every service of every loop is alive; ``{loop: missing}`` (empty on
    success; a process that exits ends the wait at once)."""
    end = time.monotonic() + timeout
    missing = {lp: set(want) for lp in loops}
    while time.monotonic() < end:
        alive = alive_by_loop(session, loops)
        missing = {lp: want - alive.get(lp, set()) for lp in loops}
        missing = {lp: m for lp, m in missing.items() if m}
        if not missing:
            return {}
        dead = [n for n, p in procs.items() if p.poll() is not None]
        if dead:
            return {"exited": set(dead)}
        time.sleep(0.2)
    return missing


def _why(site, missing: dict, cmds: dict) -> str:
    if "exited" in missing:
        names = sorted(missing["exited"])
        return "; ".join(f"{n} exited: {' | '.join(site.tail(n, 3)) or 'no output'}"
                         for n in names)
    parts = [f"{lp}: {', '.join(sorted(m))}" for lp, m in sorted(missing.items())]
    shown = "; ".join(parts[:5]) + (f"; and {len(parts) - 5} more loops" if len(parts) > 5 else "")
    logs = sorted({n for n in cmds for lp, m in missing.items() for s in m
                   if n == s or n.startswith(f"{s}-")})[:3]
    tails = "; ".join(f"{n}: {' | '.join(site.tail(n, 2)) or 'no output'}" for n in logs)
    return f"{shown}" + (f" [{tails}]" if tails else "")
