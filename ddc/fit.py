"""``ddc fit``: refit the model to a recorded transient and revise the switching times."""
from __future__ import annotations

import csv
import math

import numpy as np

from controller import identify
from controller.models import PARAMS
from controller.refit import refit
from controller.switching import switching_times

from .common import CliError, finite, fmt, open_input, print_json



def add_parser(sub) -> None:
    p = sub.add_parser("fit", help="refit the model to a recorded transient",
                       description="Fit Kp, T, b, d (and a) to a record -- a transient's "
                       "MCAP file, or a CSV with header t,mv,pv (the process at rest over the "
                       "first rows; each row's mv held until the next row) -- and print the "
                       "revised switching times for that record's change. Exit 0 accepted, "
                       "1 rejected or unreadable.")
    p.add_argument("file", metavar="FILE", help="MCAP or CSV file (- for CSV on stdin)")
    p.add_argument("--K", type=finite, help="upper MV limit (default: largest recorded mv)")
    p.add_argument("--k", type=finite, help="lower MV limit (default: smallest recorded mv)")
    p.add_argument("--r", type=finite, help="set point of the change (default: the settled final PV)")
    p.add_argument("--fit-a", action="store_true", help="also fit the numerator a")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def read_record(path: str):
    """``(t, mv, pv)`` arrays from a transient's MCAP file (PV samples joined with the MV
    commands answering them) or a CSV with (at least) the columns t, mv, pv."""
    if path != "-":
        rec = _read_mcap(path)
        if rec is not None:
            return rec
    rows = _csv_rows(path)
    cols = _columns(path, rows[0])
    data = [_numbers(path, n, row, cols) for n, row in enumerate(rows[1:], start=2) if row]
    if len(data) < 2:
        raise CliError(f"{path}: fewer than two data rows", code=1)
    t, m, c = np.array(data).T
    if not np.all(np.diff(t) > 0):
        raise CliError(f"{path}: t must increase strictly", code=1)
    return t, m, c


def _read_mcap(path: str):
    """``(t, mv, pv)`` when ``path`` is an MCAP file, else None."""
    from schemas.mcaplog import is_mcap, read_record as read_mcap
    try:
        mcap = is_mcap(path)
    except OSError as e:
        raise CliError(f"cannot read {path}: {e.strerror}") from None
    if not mcap:
        return None
    rec = read_mcap(path)
    if rec["t"].size < 2:
        raise CliError(f"{path}: fewer than two PV samples with their MV", code=1)
    return rec["t"], rec["mv"], rec["pv"]


def _csv_rows(path: str) -> list[list[str]]:
    """Every row of the CSV file ``path`` (- for stdin), the header first."""
    f = open_input(path)
    try:
        rows = list(csv.reader(f))
    except (csv.Error, UnicodeDecodeError) as e:
        raise CliError(f"{path}: not a readable CSV file ({e})", code=1) from None
    if not rows:
        raise CliError(f"{path}: empty file", code=1)
    return rows


def _columns(path: str, header: list[str]) -> list[int]:
    """The indices of the columns t, mv, pv in ``header``."""
    header = [h.strip() for h in header]
    try:
        return [header.index(k) for k in ("t", "mv", "pv")]
    except ValueError:
        raise CliError(f"{path}: the header must name the columns t, mv, pv "
                       f"(got {','.join(header)})", code=1) from None


def _numbers(path: str, n: int, row: list[str], cols: list[int]) -> list[float]:
    """Line ``n``'s finite t, mv, pv."""
    try:
        vals = [float(row[i]) for i in cols]
    except (ValueError, IndexError):
        raise CliError(f"{path}: line {n}: expected numbers in t, mv, pv", code=1) from None
    if not all(math.isfinite(v) for v in vals):
        raise CliError(f"{path}: line {n}: non-finite value", code=1)
    return vals


def run(args) -> int:
    t, m, c = read_record(args.file)
    fit = refit(t, m, c, fit_a=args.fit_a)
    out = fit.to_dict()
    out.update(t2=None, t4=None, t5=None, r0=None, r=None, m0=None, K=None, k=None)
    if fit.model is not None:
        out.update(_revised_times(args, fit, t, m, c))
    if args.json:
        print_json(out)
    else:
        _print_human(fit, out)
    return 0 if fit.accepted else 1


def _revised_times(args, fit, t, m, c) -> dict:
    """The switching times for the record's change with the fitted model: from the
    fitted rest PV to the settled final PV (or ``--r``), the MV limits the recorded
    extremes (or ``--K``/``--k``)."""
    rest = identify.rest_values(t, m, c)
    K = float(m.max()) if args.K is None else args.K
    k = float(m.min()) if args.k is None else args.k
    r0 = fit.c0
    r = rest.c_final if args.r is None else args.r
    sw = switching_times(fit.model, r0, r, K, k, m0=rest.m0)
    return dict(t2=sw.t2, t4=sw.t4, t5=sw.t5, r0=r0, r=r, m0=rest.m0, K=K, k=k,
                times_status=sw.status, times_reason=sw.reason)


def _print_human(fit, out: dict) -> None:
    """The verdict, the fitted parameters with their standard errors, and the revised
    times."""
    print(f"verdict       {fit.verdict}: {fit.reason}")
    if fit.model is None:
        return
    for p in PARAMS:
        se = fit.stderr.get(p)
        print(f"{p:<14}{fmt(getattr(fit.model, p))}" +
              (f"  +- {fmt(se, digits=2)}" if se is not None and math.isfinite(se) and se > 0 else ""))
    print(f"dead time     {fmt(fit.model.dead_time, 's')}")
    print(f"rms residual  {fmt(fit.rms)}  (noise {fmt(fit.noise)}, {fit.n} samples, "
          f"cond {fit.cond:.3g})")
    if out["t2"] is not None:
        print(f"revised times for {fmt(out['r0'])} -> {fmt(out['r'])} with MV "
              f"{fmt(out['k'])}..{fmt(out['K'])}: t2 {fmt(out['t2'], 's')}, "
              f"t4 {fmt(out['t4'], 's')}, t5 {fmt(out['t5'], 's')}")
    else:
        print(f"revised times: {out['times_status']}: {out['times_reason']}")
