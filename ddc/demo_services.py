"""``ddc demo`` with the real services (see :mod:`ddc.demo`)."""
from __future__ import annotations

import argparse
import json
import math
import queue
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from controller.models import SOPDT
from plant_sim.catalog import make_plant, plant_names
from schemas import codec, keys
from schemas.mcaplog import read_record

from . import down, up
from .common import CliError
from .demo_rows import (comparisons, header, noise_note, record_figures, refit_json,
                        row_line, transient_json, true_model)
from .setpoint import request
from .sitecmd import connect

TRANSIENT_TIMEOUT = 60.0     # wall s for one transient in lockstep (normally ~1 s)

#: ``ddc demo --plant reactor``: coolant price (the product value stays 2 $/mol) per
#: simulated hour, so the optimizer moves the temperature set point up and back down.
REACTOR_PRICES = "0:2.0:0.001,3600:2.0:0.003,7200:2.0:0.001,10800:2.0:0.003,14400:2.0:0.001"
REACTOR_CHANGES = 4


def default_changes(plant) -> list[float]:
    """Down and up around the scenario's r0 -> r: r, r0, the midpoint, r0."""
    sc = plant.scenario
    return [sc.r, sc.r0, 0.5 * (sc.r0 + sc.r), sc.r0]


def _listen(session, loop: str):
    """A queue of (kind, msg) for the controller's fits, models, events and status and the
    supervisor's status."""
    q: queue.Queue = queue.Queue()

    def sub(key, kind):
        def cb(sample):
            try:
                q.put((kind, codec.decode(kind, sample.payload.to_bytes(), loop=loop)))
            except codec.WireError:
                pass
        return session.declare_subscriber(key, cb)

    subs = [sub(keys.fit(loop), "fit_result"), sub(keys.model(loop), "model_update"),
            sub(keys.event(loop), "transient_event"),
            sub(keys.controller_status(loop), "controller_status"),
            sub(keys.supervisor_status(loop), "supervisor_status")]
    return q, subs


def _wait(q, pred, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            kind, msg = q.get(timeout=max(0.01, end - time.monotonic()))
        except queue.Empty:
            break
        if pred(kind, msg):
            return kind, msg
    raise CliError(f"timed out after {timeout:g} s waiting for {what}", code=1)


def _fit_in(path: Path) -> dict | None:
    fits = read_record(path)["messages"].get("fit_result") or []
    return fits[-1] if fits else None


def _first_refitted(folder: Path, timeout: float):
    """The first transient file (not the step test's) that holds its fit result."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for f in sorted(folder.glob("*-to-*.mcap")):
            fit = _fit_in(f)
            if fit:
                return f, fit
        time.sleep(0.2)
    raise CliError(f"timed out after {timeout:g} s waiting for the return after the step "
                   f"test in {folder}", code=1)


def run(args) -> tuple[int, dict]:
    """The demo over the services; ``(exit code, the JSON report)``.  The figures are
    read from the transient files the controller wrote; the plant publishes no
    noise-free PV, so the "true" figures are null."""
    t_start = time.monotonic()
    plant, changes, optimizer = _scenario(args)
    true = true_model(plant)
    dt = args.dt or plant.scenario.dt
    runs = Path(args.runs or f"runs/demo-{args.plant}-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    tmp_state = args.state is None
    state = args.state or tempfile.mkdtemp(prefix="ddc-demo-")
    loop = "demo"
    what = ("set points chosen by the economic optimizer as coolant prices change hourly"
            if optimizer else f"set points {', '.join(f'{c:g}' for c in changes)} {plant.pv_units}")
    print(f"timeopt-ddc demo: {plant.name} over Zenoh (lockstep, loopback), dt {dt:g} s, {what}"
          + (", one model per direction" if args.per_direction else ""))
    report: list[dict] = []
    noisy = args.noise > 0

    def row(i, path: Path, fit: dict) -> list[str]:
        return _row(i, path, args.plant, dt, true, fit, plant, report, noisy)

    try:
        up.run(_up_args(args, state, loop, runs, optimizer))
        failures = _transients(args.model, Path(state), loop, runs / loop, optimizer, changes,
                               true, row, noisy)
    finally:
        down.run(argparse.Namespace(state=state, timeout=10.0))
        if tmp_state:
            shutil.rmtree(state, ignore_errors=True)
    print()
    if noisy:
        print(noise_note())
    print(f"MCAP files (open in Foxglove; `ddc log show FILE`) and PNG plots in {runs / loop}/")
    print(f"done in {time.monotonic() - t_start:.1f} s" +
          (f"; FAILED: {'; '.join(failures)}" if failures else ""))
    return (1 if failures else 0), {"plant": plant.name, "ok": not failures,
                                    "transients": report}


def _scenario(args):
    """``(plant, operator set-point changes, optimizer on)``; CliError before anything
    starts for an unknown plant or a set point the plant cannot hold at rest."""
    if args.plant not in plant_names():
        raise CliError(f"unknown plant {args.plant!r}; choose from {', '.join(plant_names())}")
    plant = make_plant(args.plant)
    optimizer = args.plant == "reactor" and not args.changes
    changes = args.changes or ([] if optimizer else default_changes(plant))
    for r in changes:
        if plant.steady_mv(r) is None:
            raise CliError(f"set point {r:g} {plant.pv_units} cannot be held at rest with "
                           f"{plant.mv_min:g}..{plant.mv_max:g} {plant.mv_units}", code=1)
    return plant, changes, optimizer


def _up_args(args, state: str, loop: str, runs: Path, optimizer: bool) -> argparse.Namespace:
    """``ddc up`` of the demo's one lockstep loop (a step test first without --model)."""
    return argparse.Namespace(
        state=state, config=None, users=None, acl_per_loop=False, plant=args.plant, loop=loop, lockstep=True, speed=None, dt=args.dt,
        model=args.model, identify=args.model is None,
        per_direction=bool(args.per_direction),
        plan_classes=bool(getattr(args, "plan_classes", None)),
        noise=args.noise, seed=args.seed, load=list(args.load), runs=str(runs), port=None,
        timeout=60.0,
        supervisor_args=(f"--optimizer reactor --price-schedule {REACTOR_PRICES}"
                         if optimizer else ""))


def _transients(model, state: Path, loop: str, folder: Path, optimizer: bool,
                changes: list[float], true, row, noisy: bool = False) -> list[str]:
    """Print the table of the demo's transients (the return after the step test, the
    optimizer's set-point changes, then the operator's); the failures."""
    info = {"endpoint": json.loads((state / "site.json").read_text())["endpoint"]}
    session = connect(info)
    q, subs = _listen(session, loop)
    try:
        failures, seen = _table_start(model, folder, loop, true, row, noisy)
        if model is not None:
            # No step test to wait for: the first request must still wait until the
            # supervisor knows where the process rests (it refuses before).
            _wait(q, lambda k, m: k == "supervisor_status" and m["condition"] == "ready",
                  60.0, "the supervisor to be ready for set points")
        if optimizer:
            failures += _optimizer_changes(q, seen, row)
        failures += _operator_changes(session, q, loop, changes, row)
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    return failures


def _table_start(model, folder: Path, loop: str, true, row,
                 noisy: bool = False) -> tuple[list[str], set[str]]:
    """Print the identified and true models and the table header; with a step test also
    the row of the return after it.  ``(failures, transient files shown)``."""
    if model is not None:
        print()
        print(header(noisy))
        return [], set()
    # Lockstep is fast: the step test and the controller's return to the operating point
    # may be over before this client subscribed, so take them from the files the
    # controller wrote.
    path, fit = _first_refitted(folder, 120.0)
    steps = sorted(folder.glob(f"{loop}-*-steptest-*.mcap"))
    ident = _fit_in(steps[0]) if steps else None
    if ident:
        print(f"step test: initial model {SOPDT.from_dict(ident)}")
    if true is not None:
        print(f"true plant:            {true}")
    print()
    print(header(noisy))
    return row(0, path, fit), {str(path)}


def _optimizer_changes(q, seen: set[str], row) -> list[str]:
    """The rows of the economic optimizer's set-point changes (``seen`` grows)."""
    failures = []
    for i in range(1, REACTOR_CHANGES + 1):
        _, fit = _wait(q, lambda k, m: k == "fit_result" and m.get("file")
                       and m.get("source") != "identify"
                       and str(Path(m["file"])) not in seen, 4 * TRANSIENT_TIMEOUT,
                       f"the optimizer's set-point change {i}")
        seen.add(str(Path(fit["file"])))
        failures += row(i, Path(fit["file"]), fit)
    return failures


def _operator_changes(session, q, loop: str, changes: list[float], row) -> list[str]:
    """Request each set point of ``changes`` in turn and print the row of its transient."""
    failures = []
    for i, r in enumerate(changes, 1):
        while not q.empty():          # only what this change causes counts
            q.get_nowait()
        rep = request(session, loop, r, source="ddc demo")
        if rep["status"] != "accepted":
            failures.append(f"set point {r:g} {rep['status']}: {rep['reason']}")
            print(f"{i:>2} set point {r:g}: {rep['status']}: {rep['reason']}")
            continue
        tol = 1e-9 * max(1.0, abs(r))
        _, fit = _wait(q, lambda k, m: k == "fit_result" and m.get("file")
                       and abs((m.get("r") if m.get("r") is not None
                                else math.inf) - r) <= tol,
                       TRANSIENT_TIMEOUT, f"the refit of transient {i}")
        failures += row(i, Path(fit["file"]), fit)
    return failures


def _verdict(fit: dict, rec: dict) -> tuple[bool, dict, str]:
    """Whether refit ``fit`` (a ``fit_result``) was adopted, the fit with the model
    adopted (the file's ``model_update``: a bounded step stops short of the fit), and
    the table's words for it (a kept fit: the adoption's reason)."""
    adopted = fit.get("adopted", fit.get("verdict") == "accepted")
    updates = rec["messages"].get("model_update", [])
    if adopted and updates and updates[-1].get("model"):
        fit = {**fit, "adopted_model": updates[-1]["model"]}
    verdict = (f"adopted {SOPDT.from_dict(fit.get('adopted_model') or fit)}" if adopted
               else f"kept model ({(fit.get('adoption') or fit.get('reason', ''))[:50]})")
    return adopted, fit, verdict


def _row(i, path: Path, plant_name: str, dt: float, true, fit: dict, plant,
         report: list | None = None, noisy: bool = False) -> list[str]:
    """Print the row of transient ``i`` (its file ``path``, its refit ``fit``), plot it
    and append its JSON to ``report``; the failures."""
    rec = read_record(path)
    events = rec["messages"].get("transient_event", [])
    started = next((e for e in events if e.get("kind") == "transient_started"), None)
    if started is None or rec["t"].size == 0:
        return [f"transient {i}: {path.name} has no transient_started event or samples"]
    plan = started.get("plan") or {}
    r0, r = plan.get("r0", started.get("r0")), plan.get("r", started.get("r"))
    model = SOPDT.from_dict(started.get("model") or fit)
    fig, _, start = record_figures(rec["t"], rec["pv"], r0, r, started["t"])
    start = started.get("start", start)   # the controller's own decision when it says
    pid, opt = comparisons(plant_name, r0, r, dt, model, true, plan["t5"])
    adopted, fit, verdict = _verdict(fit, rec)
    print(row_line(i, r0, r, plan, fig, pid, opt, verdict, None, noisy))
    if report is not None:
        report.append(transient_json(i, r0, r, start, plan, fig, None, pid, opt, model,
                                     refit_json(fit, adopted)))
    from .plots import transient_figure
    t = rec["t"] - started["t"]
    transient_figure(t, rec["mv"], rec["pv"], np.where(t >= 0, r, r0), str(path.with_suffix(".png")),
                     title=f"{plant_name} transient {i}: {r0:.4g} -> {r:.4g}, model {model}",
                     marks={k: plan.get(k) for k in ("t2", "t4", "t5")},
                     pv_label=f"{plant.pv_name} {plant.pv_units}".strip(),
                     mv_label=f"{plant.mv_name} {plant.mv_units}".strip())
    return [] if math.isfinite(fig["settling_2"]) else [f"transient {i} did not settle"]
