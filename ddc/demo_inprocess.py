"""``ddc demo --in-process``: the adaptive campaign in one process (no services).

Identifies an initial model by a step test, then makes a series of set-point changes
(up and down) on one continuously running plant, each bang-bang with the current model
and refitted after it.  For every transient it prints the achieved figures beside the
same change answered by the SIMC-tuned PID alone and by the exact time-optimum for the
true plant (when the plant is exactly an SOPDT), and writes a CSV record and a PNG plot.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from controller.models import SOPDT
from ddc.inprocess import identify_by_step_test, run_campaign

from .common import CliError
from .demo_rows import comparisons, header, row_line, true_model
from .sim import build_plant


def run(args) -> int:
    """The campaign in process: identify (or --model), then the changes."""
    t_start = time.monotonic()
    plant = build_plant(args)
    sc = plant.scenario
    dt = args.dt or sc.dt
    changes = args.changes or [sc.r, sc.r0, sc.r, sc.r0]
    runs = Path(args.runs or f"runs/demo-{args.plant}-{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        runs.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"cannot create {runs}: {e.strerror}", code=1) from None
    true = true_model(plant)
    print(f"timeopt-ddc demo: {plant.name}, dt {dt:g} s, set points {', '.join(f'{c:g}' for c in changes)}")
    if args.model is not None:
        model0 = args.model
        print(f"initial model (given):      {model0}")
    else:
        try:
            model0, ident = identify_by_step_test(build_plant(args), sc.r0, sc.r, dt, sc.duration)
        except ValueError as e:
            raise CliError(f"step test failed: {e}", code=1) from None
        print(f"step test ({ident['dm']:+.3g} {plant.mv_units}): initial model {model0}"
              f"   [fit {ident['fit']['verdict']}]")
    if true is not None:
        print(f"true plant:                 {true}")
    print()
    print(header())
    failures = []

    def on_row(row):
        i = len(done) + 1
        fig, plan = row.figures, row.plan
        pid, opt = comparisons(args.plant, row.r0, row.r, dt, row.model_used, true, plan["t5"])
        fit = row.fit
        verdict = ("adopted " + str(SOPDT.from_dict(fit)) if row.adopted
                   else f"kept model ({fit['reason'][:60]})")
        print(row_line(i, row.r0, row.r, plan, fig, pid, opt, verdict))
        if not math.isfinite(fig["settling_2"]):
            failures.append(f"transient {i} did not settle")
        t, m, c = row.record
        stem = runs / f"transient-{i:02d}-{row.r0:.4g}-to-{row.r:.4g}"
        np.savetxt(f"{stem}.csv", np.column_stack([t - t[0], m, c]), delimiter=",",
                   header="t,mv,pv", comments="", fmt="%.10g")
        from .plots import transient_figure
        transient_figure(t - t[0], m, c, np.full(t.size, row.r), f"{stem}.png",
                         title=f"{plant.name} transient {i}: {row.r0:.4g} -> {row.r:.4g}, "
                               f"model {row.model_used}", pv_legend="PV")
        done.append(row)

    done: list = []
    try:
        run_campaign(plant, changes, model0, dt, on_row=on_row)
    except (ValueError, RuntimeError) as e:
        raise CliError(str(e), code=1) from None
    print()
    print(f"records (CSV t,mv,pv, refit with `ddc fit FILE`) and plots (PNG) in {runs}/")
    print(f"done in {time.monotonic() - t_start:.1f} s" + (f"; FAILED: {'; '.join(failures)}"
                                                           if failures else ""))
    return 1 if failures else 0
