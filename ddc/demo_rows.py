"""The demo's table and JSON: one row per transient, beside the PID alone and the exact
optimum.

Every figure is :func:`controller.metrics.summary` under its noise rule: the settling
band ``max(band |r - r0|, 3 sigma)`` and the overshoot with the noise discounted, sigma
the PV noise SD measured at rest before the change.  "True" figures are the same of the
noise-free PV (simulation only; the plain definitions, ``noise = 0``).
"""
from __future__ import annotations

import functools
import math

from controller.metrics import start_state, summary
from controller.models import PARAMS, SOPDT
from plant_sim.catalog import make_plant
from ddc.inprocess import run_change

#: The figure keys of a JSON transient taken from :func:`controller.metrics.summary`.
FIGURES = ("settling_2", "settling_10", "overshoot_pct", "iae")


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
    true model when known, else ``model``) and by the exact time-optimum: the closed form
    on the true SOPDT, or for another linear plant its minimum-time bound
    (:func:`plant_sim.bound.bound`: ``settling_2`` the least 2 % settling any admissible
    MV achieves; None for a nonlinear plant without a true model).  Noise-free, from rest
    at ``r0``, in process."""
    horizon = 6 * max(t5, model.T)
    pid = run_change(make_plant(plant_name), r0, r, dt, horizon, policy="pid",
                     model=true or model).metrics()
    if true is not None:
        opt = run_change(make_plant(plant_name), r0, r, dt, 2 * t5 + true.T, policy="auto",
                         model=true).metrics()
    else:
        opt = _bound(plant_name, round(r0, 9), round(r, 9))
    return pid, opt


@functools.lru_cache(maxsize=16)
def _bound(plant_name: str, r0: float, r: float) -> dict | None:
    """The minimum-time bound's 2 % figure of a linear catalogue plant (None for others),
    cached: a campaign repeats its changes."""
    from plant_sim.bound import bound
    from plant_sim.linear import LinearPlant

    plant = make_plant(plant_name)
    if not isinstance(plant, LinearPlant):
        return None
    return {"settling_2": bound(plant, r0, r).t_band}


def record_figures(t, pv, r0: float, r: float, t_change: float, pv_true=None):
    """``(figures, true figures or None, start)`` of one recorded transient: the
    measured PV's under the noise rule (noise measured on the pre-roll), the noise-free
    PV's (``pv_true``, aligned with ``pv``) with ``noise = 0``, and
    :func:`controller.metrics.start_state` (``rest``/``moving``) of the measured PV."""
    fig = summary(t, pv, r0, r, t_change=t_change)
    true = None if pv_true is None else summary(t, pv_true, r0, r, t_change=t_change,
                                                noise=0.0)
    return fig, true, start_state(t, pv, r0, r, t_change, noise=fig["noise_sd"])


def _model_dict(d: dict | None) -> dict | None:
    """The SOPDT parameters of ``d`` (a fit or a model), None when it has none."""
    if not d or d.get("Kp") is None:
        return None
    return {k: d.get(k) for k in PARAMS}


def refit_json(fit: dict | None, adopted: bool) -> dict:
    """``{"verdict", "adopted", "reason", "model"}`` of a transient's refit: ``reason``
    the adoption decision's (else the fit's), ``model`` the model adopted (a bounded
    step stops short of the fit), else the fitted parameters (null when none)."""
    fit = fit or {}
    model = fit.get("adopted_model") if adopted else None
    return {"verdict": fit.get("verdict"), "adopted": bool(adopted),
            "reason": fit.get("adoption") or fit.get("reason"),
            "model": model or _model_dict(fit)}


def transient_json(index: int, r0: float, r: float, start: str, plan: dict, fig: dict,
                   true: dict | None, pid: dict, opt: dict | None, model: SOPDT,
                   refit: dict) -> dict:
    """One transient of ``ddc demo --json``.

    Keys: ``index``, ``r0``, ``r`` (PV units); ``start`` (``rest``/``moving``,
    the controller's own decision, :mod:`controller.modes`; from the record by
    :func:`controller.metrics.start_state` for a file without it); ``t2``, ``t4``,
    ``t5`` (s from the change,
    the plan in force); ``settling_2``, ``settling_10`` (s, null: never settled),
    ``overshoot_pct``, ``iae`` as measured under the noise rule, with ``noise_sd``,
    ``band_2``, ``band_10`` (PV units) used; ``true_*`` the same four of the noise-free
    PV (null outside simulation); ``pid_settling_2``, ``pid_iae`` (the SIMC PID alone on
    the same change from rest); ``optimum_settling_2`` (the exact time-optimum for the
    true linear plant from rest at ``r0``, no load; null without one, e.g. the reactor);
    ``model`` (the model used) and ``refit`` (:func:`refit_json`); with a planning
    model beyond the SOPDT (``ddc demo --plan-classes``) also ``segments`` (the plan's
    ``[[t, mv], ...]``), ``plan_model`` (its class and parameters) and ``plan_fit`` (what
    the plan learner decided after the transient).  Non-finite numbers become null when
    printed (:func:`schemas.plain.plain`).
    """
    out = {"index": index, "r0": r0, "r": r, "start": start,
           **{k: plan.get(k) for k in ("t2", "t4", "t5")},
           **{k: fig[k] for k in FIGURES},
           **{k: fig[k] for k in ("noise_sd", "band_2", "band_10")},
           **{f"true_{k}": (true or {}).get(k) for k in FIGURES},
           "pid_settling_2": pid["settling_2"], "pid_iae": pid["iae"],
           "optimum_settling_2": opt["settling_2"] if opt else None,
           "model": model.to_dict(), "refit": refit}
    return out


def header(noisy: bool = False) -> str:
    """The table's header (``noisy``: with the measured noise SD and the true 2 %
    settling beside the measured figures)."""
    extra = f" {'noise SD':>8} {'true 2%':>8}" if noisy else ""
    head = (f"{'#':>2} {'r0 -> r':>17} {'t2/t4 used, s':>17} {'2% settle':>9} {'10%':>7} "
            f"{'oversh%':>7}{extra} | {'PID 2%':>8} {'optimum 2%':>10} | refit")
    return head + "\n" + "-" * len(head)


def noise_note() -> str:
    """The lines under a noisy table that say how its figures were read."""
    return ("figures under the noise rule of controller/metrics.py: settling band "
            "max(band x |r - r0|, 3 noise SD), overshoot less 3 noise SD, the noise SD "
            "measured at rest before each change;\n* the noise widened the band past "
            "2 % (10 %): that figure is settling to within 3 noise SD; 'true': the "
            "noise-free PV in the plain 2 % band ('-': not known)")


def _s(fig, key: str = "settling_2", frac: float = 0.02, dr: float = 0.0,
       fmt: str = ".4g") -> str:
    """A settling figure: ``never`` when not settled, ``*`` when the band is the noise's
    (wider than ``frac |dr|``)."""
    if fig is None:
        return "-"
    v = fig[key]
    text = "never" if not math.isfinite(v) else f"{v:{fmt}}"
    band = fig.get("band_" + key.rsplit("_", 1)[1])
    return text + "*" if band is not None and band > frac * abs(dr) * (1 + 1e-9) else text


def row_line(i: int, r0: float, r: float, plan: dict, fig: dict, pid: dict, opt,
             verdict: str, true: dict | None = None, noisy: bool = False) -> str:
    """One row of the table under :func:`header` (same ``noisy``)."""
    dr = r - r0
    extra = f" {fig['noise_sd']:>8.3g} {_s(true, dr=dr):>8}" if noisy else ""
    return (f"{i:>2} {r0:>8.4g} -> {r:<7.4g} {plan['t2']:>8.4g}/{plan['t4']:<8.4g} "
            f"{_s(fig, dr=dr):>9} {_s(fig, 'settling_10', 0.10, dr):>7} "
            f"{fig['overshoot_pct']:>7.3g}{extra} | "
            f"{_s(pid, dr=dr):>8} {_s(opt, dr=dr):>10} | {verdict}")
