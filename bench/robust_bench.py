"""Control quality on the true plant under noise, unmeasured loads and model error.

``python -m bench.robust_bench`` runs the scenarios of issue 11's acceptance in process,
seeded, and prints for every transient the figures on the noise-free PV beside the exact
time-optimum for the true plant and the SIMC PID alone on the same change.  The same
scenarios are asserted by ``tests/test_robust.py``.

Scenarios (water tank changes 73.299 <-> 70.139 degF, 2 % noise = SD 0.0632 degF):

* ``noise``: six alternating changes from a step-test model;
* ``loads``: +1 degF inlet step 60 s into transient 2 and 100 s before transient 4;
* ``walk``: an inlet random walk of 0.02 degF/sqrt(s);
* ``moving``: a change requested half a time constant after the previous t5;
* ``eq8``: the Eq 8 plant from the model (0.5, 20, 0.5, 0.3) (half gain, 3x dead time);
* ``reactor``: the reactor, per-direction models, its own defaults.
"""
from __future__ import annotations

import math
import statistics
import sys

import numpy as np

from controller.metrics import iae, overshoot_pct, settling_time
from controller.models import SOPDT, ModelState, propagate
from controller.modes import TimeOptimalController
from controller.plan import plan_from_state
from controller.refit import NONLINEAR_REL_RMS_LIMIT
from ddc.demo_rows import true_model
from ddc.inprocess import PREROLL, identify_by_step_test, run_campaign, run_change
from plant_sim.catalog import make_plant
from plant_sim.noise import Disturbed

NOISE = 0.0632          # 2 % of the water tank's 3.16 degF change, degF


def _adopted(row) -> SOPDT | None:
    """The model a campaign row adopted (a bounded step may stop short of the fit's)."""
    if not row.adopted:
        return None
    return SOPDT.from_dict(row.fit.get("adopted_model") or row.fit)


def _true(row) -> dict:
    """Figures of a campaign row on its noise-free PV (from the change)."""
    t = row.record[0]
    t0 = t[min(PREROLL, t.size - 1)]
    c = row.pv_true
    return {"settling_2": settling_time(t, c, row.r0, row.r, 0.02, t0),
            "overshoot_pct": overshoot_pct(t, c, row.r0, row.r, t0),
            "iae": iae(t, c, row.r, t0)}


def _optimum(name: str, r0: float, r: float, dt: float) -> dict:
    """The exact time-optimum from rest for the true plant (noise-free, no load)."""
    plant = make_plant(name)
    true = true_model(plant)
    run = run_change(plant, r0, r, dt, 8 * true.T, policy="auto", model=true)
    return run.metrics()


def _pid(name: str, r0: float, r: float, dt: float) -> dict:
    plant = make_plant(name)
    true = true_model(plant)
    return run_change(plant, r0, r, dt, 12 * true.T, policy="pid", model=true).metrics()


def _tank(noise: float = NOISE, seed: int = 1, loads=()):
    return Disturbed(make_plant("water-tank"), noise_sd=noise, seed=seed, loads=loads)


def _identified(seed: int):
    """The step test's model and its description (held out by the campaign)."""
    sc = make_plant("water-tank").scenario
    return identify_by_step_test(_tank(seed=seed + 100), sc.r0, sc.r, sc.dt, sc.duration)


def tank_campaign(seed: int = 1, loads=(), n: int = 6) -> dict:
    """Six alternating water-tank changes at 2 % noise, with ``loads``."""
    sc = make_plant("water-tank").scenario
    plant = _tank(seed=seed, loads=loads)
    model0, ident = _identified(seed)
    rows = run_campaign(plant, [sc.r, sc.r0] * (n // 2), model0, sc.dt, step_test=ident)
    opt = {d: _optimum("water-tank", a, b, sc.dt)["settling_2"]
           for d, (a, b) in {"down": (sc.r0, sc.r), "up": (sc.r, sc.r0)}.items()}
    true = true_model(make_plant("water-tank"))
    out = []
    for row in rows:
        fig = _true(row)
        o = opt["up" if row.r > row.r0 else "down"]
        used = row.model_used
        out.append({"r0": row.r0, "r": row.r, "true": fig, "optimum_2": o,
                    "ratio": fig["settling_2"] / o, "adopted": row.adopted,
                    "model": _adopted(row),
                    "used_err": (used.Kp / true.Kp - 1, used.T / true.T - 1)})
    final = rows[-1]
    last = _adopted(final) or final.model_used
    return {"rows": out, "final_err": (last.Kp / true.Kp - 1, last.T / true.T - 1)}


def adopted_errors(result: dict) -> list[tuple[float, float]]:
    """(Kp, T) relative errors of every adopted model of a :func:`tank_campaign`."""
    true = true_model(make_plant("water-tank"))
    return [(r["model"].Kp / true.Kp - 1, r["model"].T / true.T - 1)
            for r in result["rows"] if r["adopted"]]


def moving_change(seed: int = 1, noise: float = NOISE) -> dict:
    """Water tank: a change down, then one back up requested half a time constant
    after the first one's t5; the second's true 2 % settling beside the exact optimum
    from the true state at the request (the true SOPDT driven by the MV applied)."""
    plant = _tank(noise=noise, seed=seed)
    sc = plant.scenario
    true = true_model(plant)
    dt = sc.dt
    m0 = plant.steady_mv(sc.r0)
    plant.reset(m0)
    ctl = TimeOptimalController(true, plant.mv_min, plant.mv_max, dt=dt, mv0=m0,
                                setpoint=sc.r0, preroll=PREROLL)
    state, t, y = ModelState.at_rest(m0), 0.0, plant.pv
    t_req = None
    ts, cs = [], []
    while t < 2000.0:
        if abs(t - 200.0) < dt / 2:
            ctl.request_setpoint(sc.r)
        if t_req is None and ctl.transient is not None and ctl.mode == "REGULATING":
            t_req = ctl.transient.t5 + 0.5 * true.T
        if t_req is not None and abs(t - t_req) < dt / 2:
            ctl.request_setpoint(sc.r0)
            req_state, t_at = state, t
        mv = ctl.on_sample(t, y)
        ctl.pop_events()
        ts.append(t), cs.append(plant.pv)
        state = propagate(true, state, mv, dt)
        y = plant.step(dt, mv)
        t += dt
    ts, cs = np.array(ts), np.array(cs)
    r0_at = float(np.interp(t_at, ts, cs))
    got = settling_time(ts, cs, r0_at, sc.r0, 0.02, t_at)
    opt = _optimum_from(true, req_state, m0, sc.r0, sc.r0, plant, t_at, ts, cs, r0_at)
    return {"settling_2": got, "optimum_2": opt, "ratio": got / opt}


def _optimum_from(true, state, m0, c0, r, plant, t_at, ts, cs, r0_at) -> float:
    """2 % settling of the exact time-optimum plan from the true undelayed ``state``
    (the plant rests at PV ``c0`` under ``m0``): the PV before a dead time has passed is
    the one recorded (inputs already on their way), after it the plan's response."""
    mf = m0 + (r - c0) / true.Kp
    p = plan_from_state(true, state, mf, plant.mv_max, plant.mv_min)
    h = 0.05
    tau = np.arange(0.0, p.t5 + 8 * true.T, h)
    x = state
    y = np.empty(tau.size)
    for i, s in enumerate(tau):
        y[i] = (1 - true.a) * x.x2 + true.a * x.x1
        u = p.first_bound if s < p.t2 else p.second_bound if s < p.t4 else p.mf
        x = propagate(true, x, u, h)
    pv = c0 + true.Kp * (y - m0)
    t_pv = t_at + true.dead_time + tau
    before = (ts >= t_at) & (ts < t_at + true.dead_time)
    tt = np.concatenate([ts[before], t_pv])
    cc = np.concatenate([cs[before], pv])
    return settling_time(tt, cc, r0_at, r, 0.02, t_at)


def eq8(seed: int = 1) -> dict:
    """Eq 8 plant from a model with half the gain and three times the dead time: the
    first transient's IAE against the PID alone, the second's settling against the
    optimum."""
    sc = make_plant("second-order").scenario
    bad = SOPDT(0.5, 20.0, 0.5, 0.3)
    rows = run_campaign(make_plant("second-order"), [sc.r, sc.r0, sc.r], bad, sc.dt)
    pid = _pid("second-order", sc.r0, sc.r, sc.dt)
    opt = _optimum("second-order", sc.r0, sc.r, sc.dt)
    opt_back = _optimum("second-order", sc.r, sc.r0, sc.dt)
    return {"iae_1": rows[0].figures["iae"], "pid_iae": pid["iae"],
            "iae_ratio": rows[0].figures["iae"] / pid["iae"],
            "settling_2": [r.figures["settling_2"] for r in rows],
            "optimum_2": [opt["settling_2"], opt_back["settling_2"], opt["settling_2"]]}


def reactor(n: int = 6) -> dict:
    """The reactor in process with per-direction models: overshoot of every change."""
    plant = make_plant("reactor")
    sc = plant.scenario
    model, ident = identify_by_step_test(make_plant("reactor"), sc.r0, sc.r, sc.dt,
                                         sc.duration, direction=-1,
                                         rel_rms_limit=NONLINEAR_REL_RMS_LIMIT)
    rows = run_campaign(plant, [sc.r, sc.r0] * (n // 2), model, sc.dt, per_direction=True,
                        rel_rms_limit=NONLINEAR_REL_RMS_LIMIT, step_test=ident)
    return {"overshoot_pct": [r.figures["overshoot_pct"] for r in rows],
            "settling_2": [r.figures["settling_2"] for r in rows],
            "quenched": bool(getattr(plant, "quenched", False))}


def _print_campaign(name: str, res: dict) -> None:
    print(f"{name}:")
    for i, r in enumerate(res["rows"], 1):
        m = r["model"]
        print(f"  {i} {r['r0']:.3f}->{r['r']:.3f}  true 2% {r['true']['settling_2']:7.1f} s"
              f" ({r['ratio']:.2f}x optimum {r['optimum_2']:.1f} s)  true overshoot "
              f"{r['true']['overshoot_pct']:5.2f} %  model used Kp {r['used_err'][0]:+.1%} "
              f"T {r['used_err'][1]:+.1%}  {'adopted ' + str(m) if m else 'kept'}")
    ratios = [r["ratio"] for r in res["rows"]]
    print(f"  median {statistics.median(ratios):.2f}x, max {max(ratios):.2f}x optimum; "
          f"final model Kp {res['final_err'][0]:+.1%} T {res['final_err'][1]:+.1%}")


def run(seed: int = 1) -> list[dict]:
    """Every scenario's headline figures as benchmark rows (``python -m bench``): each
    beside the exact time-optimum for the true plant (``baseline``) and the PID alone
    (``pid``) where there is one."""
    pid = _pid("water-tank", 73.299, 70.139, 1.0)
    rows = []
    for name, loads in (("noise", ()), ("loads", ("step:2:60:1", "step:4:-100:1")),
                        ("walk", ("walk:0.02",))):
        res = tank_campaign(seed, loads=loads)
        after = [r for r in res["rows"][1:]]
        med = statistics.median(r["true"]["settling_2"] for r in after)
        opt = statistics.median(r["optimum_2"] for r in after)
        errs = adopted_errors(res)
        rows.append({"name": f"water tank {name}: median true 2 % settling, changes 2-6",
                     "value": med, "unit": "s", "baseline": opt,
                     "baseline_name": "exact time-optimum (true plant)",
                     "pid": pid["settling_2"], "target": 1.15 * opt,
                     "first": res["rows"][0]["ratio"],
                     "worst_adopted_error": max((max(map(abs, e)) for e in errs),
                                                default=0.0),
                     "transients": [_plain_row(r) for r in res["rows"]]})
    mv = moving_change(seed)
    rows.append({"name": "water tank: 2 % settling of a change asked for while moving",
                 "value": mv["settling_2"], "unit": "s", "baseline": mv["optimum_2"],
                 "baseline_name": "exact time-optimum from that state"})
    e = eq8(seed)
    rows.append({"name": "Eq 8 from (0.5, 20, 0.5, 0.3): first transient IAE",
                 "value": e["iae_1"], "unit": "PV s", "baseline": e["pid_iae"],
                 "baseline_name": "PID alone (SIMC, true model)"})
    rows.append({"name": "Eq 8 after one refit: 2 % settling", "value": e["settling_2"][1],
                 "unit": "s", "baseline": e["optimum_2"][1],
                 "baseline_name": "exact time-optimum (true plant)"})
    rx = reactor()
    rows.append({"name": "reactor per-direction: largest overshoot after the first change",
                 "value": max(rx["overshoot_pct"][1:]), "unit": "%", "quenched": rx["quenched"],
                 "overshoot_pct": rx["overshoot_pct"]})
    return rows


def _plain_row(r: dict) -> dict:
    return {"r0": r["r0"], "r": r["r"], "true_settling_2": r["true"]["settling_2"],
            "true_overshoot_pct": r["true"]["overshoot_pct"], "optimum_2": r["optimum_2"],
            "ratio": r["ratio"], "adopted": r["adopted"]}


def print_table(rows: list[dict]) -> None:
    for r in rows:
        ref = r.get("baseline")
        extra = f"  ({r['value'] / ref:.2f}x {r['baseline_name']} {ref:.4g})" if ref else ""
        if "first" in r:
            extra += (f"; first transient {r['first']:.2f}x; worst adopted model error "
                      f"{r['worst_adopted_error']:.1%}")
        print(f"{r['name']}: {r['value']:.4g} {r['unit']}{extra}")


def main(argv=None) -> int:
    seed = int((argv or sys.argv[1:] or ["1"])[0])
    pid = _pid("water-tank", 73.299, 70.139, 1.0)
    print(f"water tank, PID alone: 2% settling {pid['settling_2']:.1f} s, IAE {pid['iae']:.1f}")
    _print_campaign("noise (2 %)", tank_campaign(seed))
    _print_campaign("loads (+1 degF 60 s into 2, 100 s before 4)",
                    tank_campaign(seed, loads=("step:2:60:1", "step:4:-100:1")))
    walk = tank_campaign(seed, loads=("walk:0.02",))
    _print_campaign("walk (0.02 degF/sqrt(s))", walk)
    errs = adopted_errors(walk)
    worst = max((max(abs(a), abs(b)) for a, b in errs), default=math.nan)
    print(f"  adopted models: {len(errs)}, worst Kp/T error {worst:.1%}")
    mv = moving_change(seed)
    print(f"moving start: 2% settling {mv['settling_2']:.1f} s, optimum from that state "
          f"{mv['optimum_2']:.1f} s ({mv['ratio']:.2f}x)")
    e = eq8(seed)
    print(f"eq8 from (0.5, 20, 0.5, 0.3): first IAE {e['iae_1']:.3f} vs PID {e['pid_iae']:.3f} "
          f"({e['iae_ratio']:.2f}x); 2% settling {['%.1f' % s for s in e['settling_2']]} "
          f"vs optimum {['%.1f' % s for s in e['optimum_2']]}")
    rx = reactor()
    print(f"reactor per-direction: overshoot % {['%.2f' % o for o in rx['overshoot_pct']]}, "
          f"2% settling {['%.0f' % s for s in rx['settling_2']]}, quenched {rx['quenched']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
