"""``ddc plan``: the numerical minimum-time plan (:mod:`controller.mintime`) for one
set-point change on a linear model given as JSON or a catalogue plant's own model.

The model
---------
``--model`` takes one JSON object, ``kind`` one of::

    {"kind": "sopdt", "Kp", "T", "b", "d", "a"}      Kp (aTs+1) e^(-dTs) / ((Ts+1)(bTs+1))
    {"kind": "lags", "Kp", "taus", "dead", "zero"}   Kp (zero s+1) e^(-dead s) / prod(tau s+1)
    {"kind": "underdamped", "Kp", "wn", "zeta", "dead"}
                                                     Kp wn^2 e^(-dead s) / (s^2+2 zeta wn s+wn^2)
    {"kind": "ss", "A", "B", "C", "D", "dead"}       x' = Ax + Bu(t-dead), y = Cx + Du(t-dead)

``sopdt`` parameters as ``ddc times`` takes them (``b``, ``d``, ``a`` fractions of ``T``;
``d``, ``a`` default 0); times in s; ``zero``, ``dead`` and ``D`` default 0.  Every kind
takes an optional ``"offset"`` (PV units, default 0): the PV at rest with the MV at 0,
so ``y = offset + G(s) u``.

The start
---------
By default the plan starts from rest at ``r0``: ``m0 = (r0 - offset) / gain`` (``gain``
the model's steady-state gain), every state at its rest value for ``m0``.  Without an
offset this is ``ddc times``'s default ``m0 = r0/Kp`` (the paper's deviation variables);
``--m0`` instead makes the model linear about the rest point (``r0``, ``m0``), i.e.
``offset = r0 - gain m0``, as ``ddc times --m0`` does.  ``--state '{"x": [...],
"u_hist": ...}'`` starts from any state instead, in the model's own state coordinates
(:func:`controller.mintime.minimum_time`: ``x`` the delayed state, ``u_hist`` the MV of
the last dead time, a number or ``[[t, mv], ...]`` with ``t <= 0`` s); ``u_hist`` may be
left out when the model has neither dead time nor feedthrough.

``--plant NAME`` plans on the catalogue plant's own exact model: a linear plant's
matrices, dead time and PV offset; for the water tank its linearisation (an SOPDT from
``linearization()``, offset the PV at zero heater power); the plant's MV limits, and its
scenario's r0 and r, fill in ``--K``, ``--k``, ``--r0``, ``--r`` when they are not given.
A plant without a linear model of its own (the reactor) is refused: give ``--model``.

The LP grid ``--dt`` defaults to the model's time scale / 200, the time scale being the
sum of the ``1/|Re lambda|`` of A's eigenvalues plus the dead time.  The rest objective's
switch times are then solved continuously, so they do not depend on the grid.

Exit 0 ok, 1 infeasible or invalid plan (the reason on one line), 2 unusable arguments.
numpy, scipy and the planner are imported only when a plan is made (not for ``--help``).
"""
from __future__ import annotations

import json
import math

from plant_sim.catalog import make_plant, plant_names

from .common import CliError, finite, fmt, positive, print_json

#: The LP grid period is this fraction of the model's time scale (module docstring).
DT_FRACTION = 1.0 / 200.0


def add_parser(sub) -> None:
    p = sub.add_parser("plan", help="numerical minimum-time switching sequence for a "
                       "set-point change on a linear model",
                       description="Minimum-time MV sequence r0 -> r with k <= m <= K on a "
                       "linear model with dead time (LP on a grid, switch times polished "
                       "continuously). Exit 0 ok, 1 infeasible/invalid, 2 unusable arguments.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", metavar="JSON", help='one JSON object: {"kind": "sopdt", '
                     '"Kp", "T", "b", "d", "a"}, {"kind": "lags", "Kp", "taus": [...], '
                     '"dead", "zero"}, {"kind": "underdamped", "Kp", "wn", "zeta", "dead"} '
                     'or {"kind": "ss", "A", "B", "C", "D", "dead"}; optional "offset" '
                     '(PV at rest at MV 0, default 0); times in s, sopdt b, d, a '
                     'fractions of T')
    src.add_argument("--plant", metavar="NAME", help="the catalogue plant's own linear "
                     f"model (water tank: its linearisation); one of: {', '.join(plant_names())}")
    c = p.add_argument_group("change and limits (--plant: its own by default)")
    c.add_argument("--r0", type=finite, help="PV at rest now (not with --state)")
    c.add_argument("--r", type=finite, help="new set point")
    c.add_argument("--K", type=finite, help="upper MV limit")
    c.add_argument("--k", type=finite, help="lower MV limit")
    c.add_argument("--m0", type=finite, help="--model: MV at rest at r0 (default "
                   "(r0 - offset)/gain, i.e. r0/gain without an offset)")
    p.add_argument("--state", metavar="JSON", help='start from {"x": [...], "u_hist": MV '
                   'or [[t, mv], ...]} (model state coordinates) instead of rest at r0')
    p.add_argument("--objective", choices=("rest", "band"), default="rest",
                   help="minimum time to rest at r (default) or into the band and staying")
    p.add_argument("--band", type=finite, default=0.02,
                   help="band half-width, fraction of the change (default 0.02)")
    p.add_argument("--rate", type=positive, metavar="MV_PER_S",
                   help="MV rate limit, MV units per s (the plan is then the LP's grid "
                        "sequence, not bang-bang)")
    p.add_argument("--dt", type=positive, help="LP grid period, s (default: time scale/200)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


# ------------------------------------------------------------------- the model as JSON

def _load_json(text: str, what: str):
    try:
        return json.loads(text)
    except ValueError as e:
        raise CliError(f"{what} is not JSON: {e}") from None


def parse_model(text: str) -> dict:
    """The ``--model`` JSON as a checked dict (CliError, exit 2, saying what is wrong)."""
    d = _load_json(text, "--model")
    if not isinstance(d, dict):
        raise CliError("--model must be one JSON object")
    build_model(d)
    return d


def build_model(d: dict):
    """The :class:`~controller.mintime.LinearModel` of a model dict (its optional
    ``"offset"`` the PV at rest with the MV at 0); CliError with the reason when the dict
    is unusable (:func:`controller.classes.from_dict`)."""
    from controller import classes

    try:
        model = classes.from_dict(d, extra=("offset",))
        lm = classes.linear(model, c0=_offset(d), m0=0.0)
    except ValueError as e:
        raise CliError(str(e)) from None
    bad = lm.problem()
    if bad:
        raise CliError(f"model {d['kind']}: {bad}")
    return lm


def _offset(d: dict) -> float:
    v = d.get("offset", 0.0)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"model: offset must be a finite number (got {v!r})")
    return float(v)


# ------------------------------------------------------------------- a catalogue plant

def plant_model(name: str):
    """``(LinearModel, model dict, plant)`` of catalogue plant ``name`` (module docstring)."""
    from controller.mintime import LinearModel
    from controller.models import SOPDT
    from plant_sim.linear import LinearPlant

    try:
        plant = make_plant(name)
    except KeyError:
        raise CliError(f"unknown plant {name!r}; choose from {', '.join(plant_names())}") from None
    if isinstance(plant, LinearPlant):
        model = LinearModel.build(plant.A, plant.B, plant.C, plant.D, dead=plant.dead_time,
                                  offset=plant.pv_offset)
        d = {"kind": "ss", "A": plant.A, "B": plant.B, "C": plant.C, "D": plant.D,
             "dead": plant.dead_time, "offset": plant.pv_offset}
    elif callable(getattr(plant, "linearization", None)):
        Kp, T1, T2, dead = plant.linearization()
        sop = SOPDT(Kp, T1, T2 / T1, dead / T1)
        off = plant.steady_pv(0.0)
        model = LinearModel.from_sopdt(sop, c0=off, m0=0.0)
        d = {"kind": "sopdt", **sop.to_dict(), "offset": off, "linearisation": True}
    else:
        raise CliError(f"plant {name!r} has no linear model of its own; give --model")
    return model, {**d, "plant": name}, plant


# ------------------------------------------------------------------- the start

def _start(model, args, offset_given: bool):
    """``(x0, u_hist)`` of the plan's start (module docstring), and the model, whose
    offset ``--m0`` may set."""
    if args.state is None:
        if args.r0 is None:
            raise CliError("missing --r0 (or give --state)")
        if args.m0 is not None:
            if offset_given:
                raise CliError("give --m0 or the model's offset, not both")
            model = type(model).build(model.A, model.B, model.C, model.D, dead=model.dead,
                                      offset=args.r0 - model.gain * args.m0)
        m0 = (args.r0 - model.offset) / model.gain
        return model, model.rest_per_mv * m0, m0
    if args.r0 is not None or args.m0 is not None:
        raise CliError("--state gives the start: --r0 and --m0 are not used with it")
    x, u_hist = _state(model, args.state)
    return model, x, u_hist


def _state(model, text: str):
    """``(x, u_hist)`` of ``--state`` (CliError, exit 2, when unusable)."""
    s = _load_json(text, "--state")
    if not isinstance(s, dict) or "x" not in s or set(s) - {"x", "u_hist"}:
        raise CliError('--state must be one JSON object {"x": [...], "u_hist": ...}')
    x = s["x"]
    if (not isinstance(x, list) or len(x) != model.order or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) for v in x)):
        raise CliError(f"--state: x must be a list of {model.order} numbers (got {x!r})")
    if "u_hist" not in s and (model.dead > 0 or model.D != 0):
        raise CliError("--state: u_hist is needed (the model has a dead time or feedthrough)")
    return x, s.get("u_hist", 0.0)


def _dt(model) -> float:
    """Default LP grid: the model's time scale (:func:`controller.classes.time_scale`:
    sum of 1/|Re lambda| + dead time) * DT_FRACTION, s."""
    from controller.classes import time_scale

    return time_scale(model) * DT_FRACTION


# ------------------------------------------------------------------- the command

def _inputs(args):
    """``(model, model dict, r, K, k)`` from ``--model`` or ``--plant`` (the plant's
    defaults filled in)."""
    if args.model is not None:
        d = parse_model(args.model)
        model = build_model(d)
        missing = [f"--{k}" for k in ("r", "K", "k") if getattr(args, k) is None]
        if missing:
            raise CliError(f"missing {', '.join(missing)}")
        return model, d, args.r, args.K, args.k
    if args.m0 is not None:
        raise CliError("--m0 is for --model: the plant's rest point is its own")
    model, d, plant = plant_model(args.plant)
    if args.r0 is None and args.state is None:
        args.r0 = plant.scenario.r0
    pick = lambda given, own: own if given is None else given      # noqa: E731
    return (model, d, pick(args.r, plant.scenario.r), pick(args.K, plant.mv_max),
            pick(args.k, plant.mv_min))


def run(args) -> int:
    from controller.mintime import minimum_time, output_at

    model, d, r, K, k = _inputs(args)
    model, x0, u_hist = _start(model, args, "offset" in d and args.model is not None)
    dt = _dt(model) if args.dt is None else args.dt
    res = minimum_time(model, x0, u_hist, r, K, k, dt, objective=args.objective,
                       band=args.band, rate=args.rate)
    try:                                     # the PV now, with the MV of the last instant
        last = u_hist if isinstance(u_hist, (int, float)) else u_hist[-1][1]
        y0 = float(output_at(model, x0, u_hist, [(0.0, last)], [0.0])[0])
    except (ValueError, TypeError, IndexError, KeyError):     # a bad u_hist: res says why
        y0 = None
    out = {"status": res.status, "switches": [{"t": t, "mv": m} for t, m in res.switches],
           "mf": res.mf, "t_rest": res.t_rest, "t_band": res.t_band, "model": d,
           "reason": res.reason, "objective": args.objective, "r0": y0, "r": r, "K": K,
           "k": k, "dt": dt, "polished": res.polished, "rate": args.rate}
    if args.json:
        print_json(out)
    else:
        print_human(out)
    return 0 if res.status == "ok" else 1


def print_human(out: dict) -> None:
    """The plan as a short table: each switch's time and MV, then the settling."""
    print(f"status      {out['status']}" + (f": {out['reason']}" if out["reason"] else ""))
    print(f"change      {fmt(out['r0'])} -> {fmt(out['r'])}   MV limits [{fmt(out['k'])}, "
          f"{fmt(out['K'])}]   mf {fmt(out['mf'])}")
    if out["status"] != "ok":
        return
    print(f"{'t (s)':>12}  MV")
    last = len(out["switches"]) - 1
    for i, s in enumerate(out["switches"]):
        print(f"{fmt(s['t']):>12}  {fmt(s['mv'])}" + ("   held (final MV)" if i == last else ""))
    rest = ("PV at rest at r (dead time included)" if out["objective"] == "rest" else
            "last switch plus the dead time (the band plan's PV converges to r inside "
            "the band from t_band)")
    print(f"t_rest      {fmt(out['t_rest'], 's')}   {rest}")
    print(f"t_band      {fmt(out['t_band'], 's')}   last exit from the band")
    print(f"grid        dt {fmt(out['dt'], 's')}, objective {out['objective']}, "
          f"times {'polished continuously' if out['polished'] else 'on the grid'}")
