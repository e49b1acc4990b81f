"""A plant site in one TOML file: its loops, and how they map to processes.

Example (deploy/site.example.toml is a complete one)::

    [site]
    name = "north-unit"            # shown by ddc status
    clock = "realtime"             # or "lockstep" (default: below)
    speed = 1.0                    # realtime: simulated s per wall s (default 1)
    processes = "shared"           # or "per-loop" (below)
    record = true                  # run the continuous recorder (default true)
    supervise = false              # ddc up also starts the watchdog (ddc up --supervise)
    # connect = "tcp/127.0.0.1:7447"   # the router; ddc up picks a free loopback port
    routers = 1                    # meshed routers (ddc up --routers N): the next ports
    tls = false                    # routers on tls/ with mutual TLS (ddc up --tls)
    # foxglove = 8765              # also the live Foxglove bridge on this port (true:
                                   # 8765; ddc up --foxglove); default false
    # foxglove_requests = true     # it takes set-point requests from Foxglove (default:
                                   # only without access control; ddc foxglove --help)

    [defaults]                     # any loop key: every loop starts from these
    plant = "water-tank"
    tuning = "robust"

    [[loop]]
    name = "TIC101"
    model = "12.09,151.8,0.5336,0.1627"
    mv_limits = [0.2, 1.8]
    pv_range = [60.0, 90.0]

    [[loop]]
    name = "TIC102"
    identify = true
    schedule = [[600, 72.0], [1800, 70.0]]
    load = ["step:1:120:-2.0", "walk:0.01"]   # unmeasured loads of the simulated plant

Each loop key goes to the service that uses it, as that service's own command-line
option, so a site file is validated by exactly the rules of the command line
(:data:`LOOP_KEYS`).  ``processes`` says how loops map to processes:

``shared`` (default)
    one process per service kind hosts every loop of a ``group`` (loop key, default
    ``main``): ``python -m controller --site FILE --group main`` runs the controllers
    of all those loops on one Zenoh session, which is what lets dozens of loops share
    a machine (the figures: ``python -m bench.loops_bench``, README "Many loops").
``per-loop``
    one process per service and loop (``--site FILE --loops NAME``): isolation at
    the cost of one Python interpreter (and its memory) per process.

The clock: a site file without ``clock`` runs lockstep, unlike ``ddc up`` from flags
(realtime at the plant's own speed, :func:`plant_sim.config.default_speed`).  A site's
``speed`` is one number for every loop, and its loops may be plants of time scales 10,000
times apart (the normalized SOPDT settles in 1 s, the water tank in 700 s): no one default
suits them all, so a site that runs in real time says so and at what speed.  Lockstep, the
old default of both, keeps batch and test sites as they were.

Pure parsing: no I/O beyond reading the file, no Zenoh.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from schemas import keys
from .session import check_endpoint

__all__ = ["SiteError", "LoopSpec", "SiteSpec", "load", "parse", "from_dict", "LOOP_KEYS", "SERVICES",
           "CLOCKS", "PROCESSES"]

SERVICES = ("plant", "controller", "supervisor", "recorder")
CLOCKS = ("lockstep", "realtime")
PROCESSES = ("shared", "per-loop")
DEFAULT_GROUP = "main"


class SiteError(ValueError):
    """A site file that cannot be used; the message names the file and the place."""


def _num(v) -> str:
    return repr(v) if isinstance(v, float) else str(v)     # repr round-trips exactly


def _pair(v, what: str) -> str:
    if not (isinstance(v, list) and len(v) == 2 and all(_is_num(x) for x in v)):
        raise ValueError(f"{what} must be [LO, HI] (two numbers)")
    return f"{_num(v[0])}:{_num(v[1])}"


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _model(v, what: str) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, dict) and {"Kp", "T"} <= set(v) <= {"Kp", "T", "b", "d", "a"} \
            and all(_is_num(x) for x in v.values()):
        return ",".join(_num(v.get(k, 0.0)) for k in ("Kp", "T", "b", "d", "a"))
    raise ValueError(f"{what} must be \"KP,T,B,D[,A]\" or a table {{Kp, T, b, d, a}}")


def _rows(v, width: int, what: str) -> str:
    if isinstance(v, str):
        return v
    if not (isinstance(v, list) and v and all(
            isinstance(r, list) and len(r) == width and all(_is_num(x) for x in r) for r in v)):
        raise ValueError(f"{what} must be a list of [{', '.join(['T', 'R'] if width == 2 else ['T', 'VALUE', 'COST'])}] rows "
                         "or the command line's text form")
    return ",".join(":".join(_num(x) for x in r) for r in v)


def _specs(v, what: str) -> list[str]:
    """A spec or a list of them, one option each (the plant's ``--load``, repeatable)."""
    if isinstance(v, str):
        return [v]
    if isinstance(v, list) and all(isinstance(x, str) for x in v):
        return list(v)
    raise ValueError(f"{what} must be a spec or a list of specs "
                     "(\"step:N:OFFSET:SIZE\", \"walk:SD\")")


def _scalar(v, what: str) -> str:
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise ValueError(f"{what} must be a number or a string")
    return _num(v)


def _flag(v, what: str) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"{what} must be true or false")
    return v


#: Loop key -> (service, option, converter).  A converter turns the TOML value into the
#: option's text (a list of texts: the option repeated); a flag (converter None) is
#: given when true.  ``plant`` table keys that are not options (``overrides``) are
#: handled apart.
LOOP_KEYS = {
    "plant": ("plant", "--plant", _scalar),
    "dt": ("plant", "--dt", _scalar),
    "noise": ("plant", "--noise", _scalar),
    "seed": ("plant", "--seed", _scalar),
    "load": ("plant", "--load", _specs),
    "r0": ("plant", "--r0", _scalar),
    "mv_timeout": ("plant", "--mv-timeout", _scalar),
    "failsafe": ("plant", "--failsafe", _scalar),
    "on_timeout": ("plant", "--on-timeout", _scalar),
    "model": ("controller", "--model", _model),
    "model_file": ("controller", "--model-file", _scalar),
    "identify": ("controller", "--identify", None),
    "per_direction": ("controller", "--per-direction", None),
    "mv_limits": ("controller", "--mv-limits", _pair),
    "tuning": ("controller", "--tuning", _scalar),
    "pv_timeout": ("controller", "--pv-timeout", _scalar),
    "step_size": ("controller", "--step-size", _scalar),
    "step_direction": ("controller", "--step-direction", _scalar),
    "step_return": ("controller", "--step-return", _scalar),
    "switch_timing": ("controller", "--switch-timing", _scalar),
    "rel_rms_limit": ("controller", "--rel-rms-limit", _scalar),
    "plan_classes": ("controller", "--plan-classes", None),
    "pv_range": ("supervisor", "--pv-range", _pair),
    "schedule": ("supervisor", "--schedule", lambda v, w: _rows(v, 2, w)),
    "optimizer": ("supervisor", "--optimizer", _scalar),
    "prices": ("supervisor", "--price-schedule", lambda v, w: _rows(v, 3, w)),
    "resolve_period": ("supervisor", "--resolve-period", _scalar),
    "deadband": ("supervisor", "--deadband", _scalar),
    "lockout": ("supervisor", "--lockout", _scalar),
}
#: Where a loop's initial model comes from: one of these (default: identify = true).
_MODEL_SOURCES = {"model", "model_file", "identify"}
#: Loop keys that are not service options.
_OTHER_KEYS = {"name", "group", "overrides"}
#: Controller and supervisor share the MV limits: both plan with them.
_ALSO = {"mv_limits": ("supervisor",)}
#: Controller settings a plant needs beyond the defaults, unless the loop says otherwise.
#: The reactor is nonlinear: a small step test in the heating direction (the paper's
#: 1 cc/s), and refits judged with the looser residual limit a linear model of a
#: nonlinear transient can meet.
PLANT_DEFAULTS = {
    "reactor": {"step_size": 0.05, "step_direction": "down", "rel_rms_limit": 0.05},
}


@dataclass
class LoopSpec:
    """One loop of a site: its name, process group, and each service's arguments."""

    name: str
    group: str
    args: dict[str, list[str]]          # service -> argv for its entry point
    overrides: dict = field(default_factory=dict)   # plant keyword overrides
    values: dict = field(default_factory=dict)      # the loop's keys as written

    @property
    def plant(self) -> str:
        return str(self.values.get("plant", ""))


@dataclass
class SiteSpec:
    """A parsed site file."""

    path: str
    name: str
    clock: str
    speed: float
    processes: str
    record: bool
    connect: str | None
    loops: list[LoopSpec]
    supervise: bool = False             # ddc up starts the watchdog (ddc.watchdog)
    routers: int = 1                    # meshed routers ddc up starts
    tls: bool = False                   # the routers listen on tls/ with mutual TLS
    foxglove: int | None = None         # ddc up starts the Foxglove bridge on this port
    foxglove_requests: bool | None = None   # it takes set-point requests (None: the rule)

    def loop(self, name: str) -> LoopSpec:
        for lp in self.loops:
            if lp.name == name:
                return lp
        raise SiteError(f"{self.path}: no loop {name!r} (loops: "
                        f"{', '.join(lp.name for lp in self.loops)})")

    def groups(self) -> list[str]:
        return sorted({lp.group for lp in self.loops})

    def select(self, group: str | None = None, loops: list[str] | None = None) -> list[LoopSpec]:
        """The loops of ``group``, or those named in ``loops`` (None: every loop)."""
        if loops:
            return [self.loop(n) for n in loops]
        if group is not None:
            chosen = [lp for lp in self.loops if lp.group == group]
            if not chosen:
                raise SiteError(f"{self.path}: no loop in group {group!r} (groups: "
                                f"{', '.join(self.groups())})")
            return chosen
        return list(self.loops)

    def clock_args(self) -> list[str]:
        """The plant's clock options for every loop."""
        if self.clock == "realtime":
            return ["--mode", "realtime", "--speed", _num(self.speed)]
        return ["--mode", "lockstep"]


def load(path) -> SiteSpec:
    """Read and parse the site file at ``path`` (SiteError if unusable)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise SiteError(f"cannot read site file {path}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise SiteError(f"site file {path} is not UTF-8 text") from None
    return parse(text, str(path))


def parse(text: str, path: str = "<site>") -> SiteSpec:
    """Parse site-file ``text`` (``path`` names it in errors)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SiteError(f"{path} is not TOML: {e}") from None
    return from_dict(doc, path)


def from_dict(doc: dict, path: str = "<site>") -> SiteSpec:
    """A site from the data of a site file (``path`` names it in errors)."""
    unknown = set(doc) - {"site", "defaults", "loop"}
    if unknown:
        raise SiteError(f"{path}: unknown section(s) {', '.join(sorted(unknown))} "
                        "(expected [site], [defaults], [[loop]])")
    site = _table(doc.get("site", {}), f"{path} [site]")
    defaults = _table(doc.get("defaults", {}), f"{path} [defaults]")
    loops = doc.get("loop")
    if not isinstance(loops, list) or not loops:
        raise SiteError(f"{path}: no loops (add [[loop]] tables)")
    head = _site_table(site, path)
    specs, seen = [], set()
    for i, raw in enumerate(loops):
        where = f"{path} [[loop]] #{i + 1}"
        raw = _table(raw, where)
        base = dict(defaults)
        if raw.keys() & _MODEL_SOURCES:     # the loop's own model source replaces the default's
            for k in _MODEL_SOURCES:
                base.pop(k, None)
        spec = _loop({**base, **raw}, where)
        if spec.name in seen:
            raise SiteError(f"{where}: loop name {spec.name!r} used twice")
        seen.add(spec.name)
        specs.append(spec)
    return SiteSpec(path, head["name"], head["clock"], head["speed"], head["processes"],
                    head["record"], head["connect"], specs, supervise=head["supervise"],
                    routers=head["routers"], tls=head["tls"], foxglove=head["foxglove"],
                    foxglove_requests=head["foxglove_requests"])


def _site_table(site: dict, path: str) -> dict:
    """The checked keys of ``[site]`` with their defaults (SiteError naming the bad one)."""
    where = f"{path} [site]"
    extra = set(site) - {"name", "clock", "speed", "processes", "record", "connect", "supervise",
                         "routers", "tls", "foxglove", "foxglove_requests"}
    if extra:
        raise SiteError(f"{where}: unknown key(s) {', '.join(sorted(extra))}")
    # In this order: a file of several bad keys is told of the first one only.
    clock = _site_choice(site, "clock", "lockstep", CLOCKS, where)
    speed = _site_speed(site, where)
    processes = _site_choice(site, "processes", "shared", PROCESSES, where)
    record = _site_flag(site, "record", True, where)
    supervise = _site_flag(site, "supervise", False, where)
    routers = _site_routers(site, where)
    tls = _site_flag(site, "tls", False, where)
    foxglove = _site_foxglove(site, where)
    requests = _site_flag(site, "foxglove_requests", None, where)
    connect = _site_connect(site, where)
    name = site.get("name", Path(path).stem)
    if not isinstance(name, str) or not name.strip():
        raise SiteError(f"{where}: name must be a non-empty string")
    return {"name": name, "clock": clock, "speed": speed, "processes": processes,
            "record": record, "connect": connect, "supervise": supervise,
            "routers": routers, "tls": tls, "foxglove": foxglove,
            "foxglove_requests": requests}


def _site_choice(site: dict, key: str, default: str, choices: tuple[str, ...],
                 where: str) -> str:
    """``[site]`` ``key``, one of ``choices`` (``default`` when absent)."""
    value = site.get(key, default)
    if value not in choices:
        raise SiteError(f"{where}: {key} must be one of {', '.join(choices)} (got {value!r})")
    return value


#: The Foxglove WebSocket port of ``foxglove = true``.
FOXGLOVE_PORT = 8765


def _site_foxglove(site: dict, where: str) -> int | None:
    """``[site] foxglove``: a port 1-65535, true (:data:`FOXGLOVE_PORT`) or false (None)."""
    value = site.get("foxglove", False)
    if value is True:
        return FOXGLOVE_PORT
    if value is False:
        return None
    if isinstance(value, int) and 1 <= value <= 65535:
        return value
    raise SiteError(f"{where}: foxglove must be a port 1-65535, true or false "
                    f"(got {value!r})")


def _site_flag(site: dict, key: str, default: bool | None, where: str) -> bool | None:
    value = site.get(key, default)
    if not isinstance(value, bool) and not (value is None and key not in site):
        raise SiteError(f"{where}: {key} must be true or false")
    return value


def _site_speed(site: dict, where: str) -> float:
    """``[site] speed``: plant seconds per wall-clock second, a finite number > 0."""
    speed = site.get("speed", 1.0)
    if not (_is_num(speed) and math.isfinite(speed) and speed > 0):
        raise SiteError(f"{where}: speed must be a number > 0 (got {speed!r})")
    return float(speed)


def _site_routers(site: dict, where: str) -> int:
    routers = site.get("routers", 1)
    if not (isinstance(routers, int) and not isinstance(routers, bool) and 1 <= routers <= 16):
        raise SiteError(f"{where}: routers must be a whole number from 1 to 16 (got {routers!r})")
    return routers


def _site_connect(site: dict, where: str) -> str | None:
    """``[site] connect``: a checked Zenoh endpoint, or None."""
    connect = site.get("connect")
    if connect is not None:
        try:
            check_endpoint(connect)
        except ValueError as e:
            raise SiteError(f"{where}: connect: {e}") from None
    return connect


def _table(v, where: str) -> dict:
    if not isinstance(v, dict):
        raise SiteError(f"{where} must be a table")
    return v


def _loop(values: dict, where: str) -> LoopSpec:
    name = _name(values.get("name"), where)
    where = f"{where} ({name})"
    group = _check_loop_keys(values, where)
    overrides = values.get("overrides", {})
    values = {**PLANT_DEFAULTS.get(str(values["plant"]), {}), **_model_source(values, where)}
    return LoopSpec(name, group, _service_args(name, values, where), dict(overrides),
                    dict(values))


def _name(name, where: str) -> str:
    if not isinstance(name, str):
        raise SiteError(f"{where}: every loop needs a name = \"...\"")
    try:
        return keys.check_loop(name)
    except ValueError as e:
        raise SiteError(f"{where}: {e}") from None


def _check_loop_keys(values: dict, where: str) -> str:
    """Check a loop's keys, its plant, group and overrides; returns its group."""
    unknown = set(values) - set(LOOP_KEYS) - _OTHER_KEYS
    if unknown:
        raise SiteError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    if "plant" not in values:
        raise SiteError(f"{where}: no plant (set plant = \"...\" here or in [defaults])")
    group = values.get("group", DEFAULT_GROUP)
    try:
        keys.check_loop(group)
    except (ValueError, TypeError):
        raise SiteError(f"{where}: group must be a name of A-Z a-z 0-9 _ - "
                        f"(got {group!r})") from None
    if not isinstance(values.get("overrides", {}), dict):
        raise SiteError(f"{where}: overrides must be a table of plant parameters")
    return group


def _model_source(values: dict, where: str) -> dict:
    """``values`` with exactly one model source: a model, a model file, or (by default)
    ``identify = true``."""
    given = [k for k in ("model", "model_file") if k in values]
    if len(given) + (values.get("identify") is True) > 1:
        raise SiteError(f"{where}: give one of model, model_file, identify = true")
    if values.get("identify") is False and not given:
        raise SiteError(f"{where}: identify = false needs a model or model_file")
    if not given and "identify" not in values:
        return {**values, "identify": True}
    return values


def _service_args(name: str, values: dict, where: str) -> dict[str, list[str]]:
    """Each service's command-line words for the loop's keys (:data:`LOOP_KEYS`)."""
    args = {s: ["--loop", name] for s in SERVICES}
    for key, v in values.items():
        if key in _OTHER_KEYS:
            continue
        service, option, conv = LOOP_KEYS[key]
        try:
            if conv is None:
                words = [option] if _flag(v, key) else []
            else:       # one token: a value may start with '-' (Kp < 0, LO < 0)
                text = conv(v, key)
                words = [f"{option}={x}" for x in (text if isinstance(text, list)
                                                   else [text])]
        except ValueError as e:
            raise SiteError(f"{where}: {e}") from None
        for s in (service, *_ALSO.get(key, ())):
            args[s] += words
    return args
