"""``ddc times``: switching times for one set-point change, or a JSON Lines batch."""
from __future__ import annotations

import json
import math
import sys

import orjson
from json.encoder import encode_basestring_ascii as _quote

from controller.models import SOPDT
from controller.switching import SwitchingResult, switching_times, switching_times_batch

from .common import CliError, fmt, number, open_input, print_json

KEYS = ("Kp", "T", "b", "d", "a", "r0", "r", "K", "k", "m0")
REQUIRED = ("Kp", "T", "b", "r0", "r", "K", "k")
_KEYS, _REQUIRED = frozenset(KEYS), frozenset(REQUIRED)


def add_parser(sub) -> None:
    p = sub.add_parser("times", help="switching times t2, t4, t5 for a set-point change",
                       description="Time-optimum switching times for r0 -> r on the model "
                       "Kp (aTs+1) exp(-dTs)/((Ts+1)(bTs+1)) with k <= m <= K. "
                       "Exit 0 ok/degenerate, 1 infeasible/invalid, 2 unusable arguments.")
    g = p.add_argument_group("model (b, d and a are fractions of T)")
    g.add_argument("--Kp", type=number, help="process gain, PV units per MV unit (sign matters)")
    g.add_argument("--T", type=number, help="major time constant, s")
    g.add_argument("--b", type=number, help="minor time constant / T (b > 1 is swapped)")
    g.add_argument("--d", type=number, default=0.0, help="dead time / T (default 0)")
    g.add_argument("--a", type=number, default=0.0,
                   help="numerator time constant / T (default 0; does not change the times)")
    c = p.add_argument_group("change and limits")
    c.add_argument("--r0", type=number, help="PV at rest now")
    c.add_argument("--r", type=number, help="new set point")
    c.add_argument("--K", type=number, help="upper MV limit")
    c.add_argument("--k", type=number, help="lower MV limit")
    c.add_argument("--m0", type=number, help="MV at rest now (default r0/Kp)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--batch", metavar="FILE|-",
                   help="JSON Lines of requests (keys Kp,T,b,d,a,r0,r,K,k,m0); one result "
                        "object per line out, in order")
    p.set_defaults(run=run)


def run(args) -> int:
    if args.batch is not None:
        return run_batch(args.batch)
    missing = [f"--{k}" for k in REQUIRED if getattr(args, k) is None]
    if missing:
        raise CliError(f"missing {', '.join(missing)} (or use --batch)")
    res = switching_times(SOPDT(args.Kp, args.T, args.b, args.d, args.a), args.r0,
                          args.r, args.K, args.k, args.m0)
    if args.json:
        print_json(res.to_dict())
    else:
        print_human(res)
    return 0 if res.usable else 1


def print_human(res: SwitchingResult) -> None:
    print(f"status        {res.status}" + (f": {res.reason}" if res.reason else ""))
    if res.ok:
        print(f"t2            {fmt(res.t2, 's')}   MV at first bound {fmt(res.first_bound)}")
        print(f"t4            {fmt(res.t4, 's')}   MV at second bound {fmt(res.second_bound)}")
        print(f"t5            {fmt(res.t5, 's')}   PV at rest at r; hand back to PID")
    if res.m0 is not None:
        print(f"m0 -> mf      {fmt(res.m0)} -> {fmt(res.mf)}")
    for w in res.warnings:
        print(f"warning       {w}")


def _parse_line(line: bytes) -> tuple[dict | None, str]:
    try:
        obj = orjson.loads(line)
    except orjson.JSONDecodeError:
        # orjson is strict; the stdlib reads NaN and 1e400 (then refused by the solver
        # with its own reason) and says why a line is not JSON as it always did.
        try:
            obj = json.loads(line)
        except ValueError as e:
            return None, f"not JSON: {e}"
    if not isinstance(obj, dict):
        return None, "each line must be a JSON object"
    if not _REQUIRED.issubset(obj):
        return None, f"missing key(s) {', '.join(k for k in REQUIRED if k not in obj)}"
    if not _KEYS.issuperset(obj):
        return None, f"unknown key(s) {', '.join(sorted(set(obj) - _KEYS))}"
    out = {}
    for k in KEYS:
        v = obj.get(k, None if k == "m0" else 0.0)
        if v is None and k == "m0":
            out[k] = math.nan
            continue
        if v.__class__ is not float and (isinstance(v, bool) or not isinstance(v, (int, float))):
            return None, f"{k} must be a number (got {v!r})"
        out[k] = float(v)
    return out, ""


_FLOATS = ("t2", "t4", "t5", "first_bound", "second_bound", "m0", "mf")


def _line(res: SwitchingResult) -> str:
    """``json.dumps(res.to_dict())``, byte for byte, written field by field: the batch's
    one call per request, where the generic encoder costs more than the solve."""
    parts = [f'{{"status": {_quote(str(res.status))}']
    for k in _FLOATS:
        v = getattr(res, k)
        if v is None:
            parts.append(f'"{k}": null')
        elif type(v) is float and v - v == 0.0:          # finite: what json writes
            parts.append(f'"{k}": {float.__repr__(v)}')
        else:                                             # NaN, inf, numpy, int
            parts.append(f'"{k}": {json.dumps(v)}')
    parts.append(f'"reason": {_quote(res.reason)}')
    parts.append(f'"warnings": [{", ".join(_quote(w) for w in res.warnings)}]}}')
    return ", ".join(parts)


def run_batch(path: str) -> int:
    """Solve every JSON Lines request of ``path`` (``-``: stdin) in one vectorised call
    and write one result line per request, in order; exit 1 if any is not usable."""
    f = open_input(path)
    rows, parsed = [], []
    for line in (f.buffer if hasattr(f, "buffer") else f):
        if not line.strip():
            continue
        req, why = _parse_line(line)
        rows.append(why)
        if req is not None:
            parsed.append(req)
    cols = {k: [p[k] for p in parsed] for k in KEYS}
    solved = iter(switching_times_batch(cols["Kp"], cols["T"], cols["b"], cols["r0"],
                                        cols["r"], cols["K"], cols["k"], d=cols["d"],
                                        a=cols["a"], m0=cols["m0"]) if parsed else [])
    worst = 0
    out = []
    for why in rows:
        res = SwitchingResult("invalid", reason=why) if why else next(solved)
        if not res.usable:
            worst = 1
        out.append(_line(res))
    if out:
        sys.stdout.write("\n".join(out) + "\n")
    return worst
