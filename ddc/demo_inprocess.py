"""``ddc demo --in-process``: the adaptive campaign in one process (no services).

Identifies an initial model by a step test, then makes a series of set-point changes
(up and down) on one continuously running plant, each bang-bang with the current model
and refitted after it.  For every transient it prints the achieved figures beside the
same change answered by the SIMC-tuned PID alone and by the exact time-optimum for the
true plant (when the plant is exactly an SOPDT), and writes a CSV record and a PNG plot.
The step test, the refit's residual limit and per-direction models follow the plant's
defaults (:func:`ddc.demo.plant_defaults`, the same the services demo gets) unless
``--per-direction``/``--rel-rms-limit`` say otherwise.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from controller.models import SOPDT
from ddc.inprocess import PREROLL, STEP_SIZE, identify_by_step_test, run_campaign

from .common import CliError
from .demo_rows import (comparisons, header, noise_note, record_figures, refit_json,
                        row_line, transient_json, true_model)
from .sim import build_plant

#: ``step_direction`` of the plant defaults -> the sign of the step test's MV step
#: (``mid`` or none: towards the MV that holds the first set point).
_DIRECTION = {"up": 1, "down": -1}


def run(args) -> tuple[int, dict]:
    """The campaign in process: identify (or --model), then the changes.
    ``(exit code, the JSON report)``."""
    from .demo import plant_defaults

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
    defaults = plant_defaults(args.plant)
    rel = args.rel_rms_limit if args.rel_rms_limit is not None else defaults["rel_rms_limit"]
    classes_on = getattr(args, "plan_classes", None)
    classes_on = defaults["plan_classes"] if classes_on is None else classes_on
    true = true_model(plant)
    print(f"timeopt-ddc demo: {plant.name}, dt {dt:g} s, set points {', '.join(f'{c:g}' for c in changes)}"
          + (", one model per direction" if args.per_direction else ""))
    model0, ident = _initial_model(args, plant, dt, defaults, rel)
    if true is not None:
        print(f"true plant:                 {true}")
    print()
    noisy = args.noise > 0
    print(header(noisy))
    failures, report = [], []

    def on_row(row):
        item, failed = _row(len(report) + 1, row, args, plant, dt, true, runs)
        report.append(item)
        failures.extend(failed)

    try:
        run_campaign(plant, changes, model0, dt, on_row=on_row,
                     per_direction=args.per_direction, rel_rms_limit=rel,
                     step_test=ident, plan_classes=classes_on)
    except (ValueError, RuntimeError) as e:
        raise CliError(str(e), code=1) from None
    print()
    if noisy:
        print(noise_note())
    print(f"records (CSV t,mv,pv, refit with `ddc fit FILE`) and plots (PNG) in {runs}/")
    print(f"done in {time.monotonic() - t_start:.1f} s" + (f"; FAILED: {'; '.join(failures)}"
                                                           if failures else ""))
    return (1 if failures else 0), {"plant": plant.name, "ok": not failures,
                                    "transients": report}


def _initial_model(args, plant, dt: float, defaults: dict, rel) -> tuple[SOPDT, dict | None]:
    """``--model``, else the model of a step test on a fresh plant (printed), and the
    step test's description (None with ``--model``)."""
    if args.model is not None:
        print(f"initial model (given):      {args.model}")
        return args.model, None
    sc = plant.scenario
    try:
        model0, ident = identify_by_step_test(
            build_plant(args), sc.r0, sc.r, dt, sc.duration,
            size=defaults["step_size"] or STEP_SIZE,
            direction=_DIRECTION.get(defaults["step_direction"]), rel_rms_limit=rel)
    except ValueError as e:
        raise CliError(f"step test failed: {e}", code=1) from None
    print(f"step test ({ident['dm']:+.3g} {plant.mv_units}): initial model "
          f"{model0}   [fit {ident['fit']['verdict']}]")
    return model0, ident


def _row(i: int, row, args, plant, dt: float, true, runs: Path) -> tuple[dict, list[str]]:
    """Print, record and plot one finished transient; ``(its JSON, failures)``."""
    t, m, c = row.record
    # The record opens with the controller's pre-roll; the change is the first sample
    # after it (CampaignRow does not carry the time zero).
    t0 = getattr(row, "t_start", None)
    t0 = float(t[min(PREROLL, t.size - 1)]) if t0 is None else float(t0)
    pv_true = getattr(row, "pv_true", None)
    if pv_true is None and args.noise == 0:
        pv_true = c                     # no noise: the measured PV is the true one
    fig, true_fig, _ = record_figures(t, c, row.r0, row.r, t0, pv_true)
    start = row.start                   # the controller's own: what it planned from
    plan = row.plan
    pid, opt = comparisons(args.plant, row.r0, row.r, dt, row.model_used, true, plan["t5"])
    fit = row.fit or {}
    # A bounded step adopts less than the fit: the decision's model is the one in use.
    verdict = ("adopted " + str(SOPDT.from_dict(fit.get("adopted_model") or fit))
               if row.adopted else
               f"kept model ({(fit.get('adoption') or fit.get('reason', ''))[:60]})")
    if row.plan_model is not None:
        from controller import classes
        verdict = (f"planned on {classes.describe(classes.from_dict(row.plan_model))} "
                   f"({len(plan.get('segments', []))} segments); SOPDT {verdict}")
    print(row_line(i, row.r0, row.r, plan, fig, pid, opt, verdict, true_fig,
                   noisy=args.noise > 0))
    stem = runs / f"transient-{i:02d}-{row.r0:.4g}-to-{row.r:.4g}"
    np.savetxt(f"{stem}.csv", np.column_stack([t - t[0], m, c]), delimiter=",",
               header="t,mv,pv", comments="", fmt="%.10g")
    from .plots import transient_figure
    transient_figure(t - t[0], m, c, np.full(t.size, row.r), f"{stem}.png",
                     title=f"{plant.name} transient {i}: {row.r0:.4g} -> {row.r:.4g}, "
                           f"model {row.model_used}", pv_legend="PV")
    item = transient_json(i, row.r0, row.r, start, plan, fig, true_fig, pid, opt,
                          row.model_used, refit_json(row.fit, row.adopted))
    if row.plan_model is not None:
        item.update(segments=plan.get("segments"), plan_model=row.plan_model,
                    plan_fit=row.plan_fit)
    return item, ([] if math.isfinite(fig["settling_2"]) else [f"transient {i} did not settle"])
