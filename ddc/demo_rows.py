"""The demo's table: one row per transient, beside the PID alone and the exact optimum."""
from __future__ import annotations

import math

from controller.models import SOPDT
from plant_sim.catalog import make_plant
from ddc.inprocess import run_change


def true_model(plant) -> SOPDT | None:
    """The plant's exact SOPDT when it is one (linear SOPDT plants, the water tank)."""
    if getattr(plant, "reference_model", None):
        return SOPDT.from_dict(plant.reference_model)
    lin = getattr(plant, "linearization", None)
    if callable(lin):
        Kp, T1, T2, D = lin()
        return SOPDT(Kp, T1, T2 / T1, D / T1)
    return None


def comparisons(plant_name: str, r0: float, r: float, dt: float, model: SOPDT,
                true: SOPDT | None, t5: float):
    """Figures of the same change answered by the SIMC-tuned PID alone (tuned from the
    true model when known, else ``model``) and by the exact time-optimum (None without a
    true model).  Both noise-free, in process."""
    horizon = 6 * max(t5, model.T)
    pid = run_change(make_plant(plant_name), r0, r, dt, horizon, policy="pid",
                     model=true or model).metrics()
    opt = (run_change(make_plant(plant_name), r0, r, dt, 2 * t5 + true.T, policy="auto",
                      model=true).metrics() if true else None)
    return pid, opt


def header() -> str:
    head = (f"{'#':>2} {'r0 -> r':>17} {'t2/t4 used, s':>17} {'2% settle':>9} {'10%':>7} "
            f"{'oversh%':>7} | {'PID 2%':>8} {'optimum 2%':>10} | refit")
    return head + "\n" + "-" * len(head)


def _s(fig) -> str:
    if fig is None:
        return "-"
    v = fig["settling_2"]
    return "never" if not math.isfinite(v) else f"{v:.4g}"


def row_line(i: int, r0: float, r: float, plan: dict, fig: dict, pid: dict, opt,
             verdict: str) -> str:
    return (f"{i:>2} {r0:>8.4g} -> {r:<7.4g} {plan['t2']:>8.4g}/{plan['t4']:<8.4g} "
            f"{_s(fig):>9} {fig['settling_10']:>7.4g} {fig['overshoot_pct']:>7.3g} | "
            f"{_s(pid):>8} {_s(opt):>10} | {verdict}")
