"""``ddc table``: t2/t4 over a grid of r0 and r for one model (the paper's table for
switching by hand), as text, JSON or a PNG chart."""
from __future__ import annotations

from controller.models import SOPDT
from controller.switching import switching_times_batch

from .common import CliError, number, print_json, values


def add_parser(sub) -> None:
    p = sub.add_parser("table", help="t2/t4 over a grid of r0 and r for one model",
                       description="Switching times t2/t4 (s) for every r0 (rows) and r "
                       "(columns). Lists are a,b,c or lo:hi:n.")
    p.add_argument("--Kp", type=number, required=True, help="process gain")
    p.add_argument("--T", type=number, required=True, help="major time constant, s")
    p.add_argument("--b", type=number, required=True, help="minor time constant / T")
    p.add_argument("--d", type=number, default=0.0, help="dead time / T")
    p.add_argument("--K", type=number, required=True, help="upper MV limit")
    p.add_argument("--k", type=number, required=True, help="lower MV limit")
    p.add_argument("--r0", type=values, required=True, help="initial PVs: a,b,c or lo:hi:n")
    p.add_argument("--r", type=values, required=True, help="new set points: a,b,c or lo:hi:n")
    p.add_argument("--m0", type=number, help="MV at rest at the first r0 (default r0/Kp); "
                   "the others follow the model's gain")
    p.add_argument("--json", action="store_true", help="one JSON object with the grid")
    p.add_argument("--png", metavar="FILE", help="also draw t2 and t4 against r, one curve per r0")
    p.set_defaults(run=run)


def compute(args) -> list[list]:
    model = SOPDT(args.Kp, args.T, args.b, args.d)
    why = model.problem() or (None if args.K > args.k else "need K > k")
    if why:
        raise CliError(why, code=1)
    pairs = [(r0, r) for r0 in args.r0 for r in args.r]
    m0 = [None if args.m0 is None else args.m0 + (r0 - args.r0[0]) / args.Kp for r0, _ in pairs]
    res = switching_times_batch(args.Kp, args.T, args.b, [p[0] for p in pairs],
                                [p[1] for p in pairs], args.K, args.k, d=args.d,
                                m0=[float("nan") if m is None else m for m in m0])
    n = len(args.r)
    return [res[i * n:(i + 1) * n] for i in range(len(args.r0))]


def run(args) -> int:
    grid = compute(args)
    if args.json:
        print_json({"r0": args.r0, "r": args.r,
                    "cells": [[c.to_dict() for c in row] for row in grid]})
    else:
        w = 17
        print(f"t2/t4 in s for Kp={args.Kp:g} T={args.T:g} b={args.b:g} d={args.d:g}, "
              f"MV {args.k:g}..{args.K:g} ('-' = r == r0, 'x' = infeasible)")
        print("r0 \\ r".ljust(10) + "".join(f"{r:>{w}.5g}" for r in args.r))
        for r0, row in zip(args.r0, grid):
            cells = []
            for c in row:
                cell = (f"{c.t2:.4g}/{c.t4:.4g}" if c.ok else
                        "-" if c.status == "degenerate" else "x")
                cells.append(f"{cell:>{w}}")
            print(f"{r0:<10.5g}" + "".join(cells))
    if args.png:
        from .plots import table_figure
        table_figure(args, grid, args.png)
        if not args.json:
            print(f"chart written to {args.png}")
    return 0
