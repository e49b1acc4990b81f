"""The controller as a Zenoh service: an adapter around the mode logic.

All control logic is :class:`controller.modes.TimeOptimalController`; this module moves
messages (keys of :mod:`schemas.keys`, all under ``ddc/<loop>/``)::

    in   pv                 pv_sample          answered at once on mv (same seq and t)
         setpoint           setpoint           the ONLY source of set points (supervisor)
         plant/describe     plant_description  queried once at start (limits, dt, units)
    out  mv                 mv_command         the MV to hold until the next sample
         event              transient_event    every mode-logic event
         fit                fit_result         every refit / identification
         model              model_update       every adopted model, and once at start
         status/controller  controller_status  every 10 samples, >= every 0.5 s, on change
         alive/controller   liveliness token while running

Each callback decodes, hands the message to the parts below under one lock, and sends
what they return:

* :mod:`controller.arrivals` places each sample (re-sent, stale, a plant restart ...)
  and keeps the watchdog's condition;
* :class:`controller.recording.Recorder` keeps the transient's MCAP file, its pre-roll
  and the set point that started it;
* :class:`controller.identification.Identification` runs the ``--identify`` step test;
* :class:`controller.learning.Learning` fits every finished record in a worker thread
  and adopts the models (:mod:`controller.adapt`), and with ``plan_classes`` learns
  the planning model beyond the SOPDT (:mod:`controller.planlearn`);
* :class:`controller.outbox.Outbox` numbers, encodes and records the messages;
  :mod:`runtime.reporting` counts rejected input and paces the status.

Samples.  A re-sent sample is answered again with the same bytes; an older one is
ignored and counted (``stale_samples``), unless it is a plant restart.  The first sample
(also the first after a restart) sets the set point to the PV and takes over bumplessly
from the MV the plant holds: the sample's ``mv_applied``, else the MV in force of the
plant's description (asked again, without blocking, after a restart).

Watchdog.  No sample for ``pv_timeout`` wall s: condition BAD (published and logged);
no MV is sent (there is nothing to answer), so the plant holds its last MV or applies
its own fail-safe.  When samples return the condition is OK again and the loop carries
on where it was.  The mode logic is re-initialised from the new sample (set point = PV,
MV = its ``mv_applied``, bumpless) when the plant restarted, or when it is holding
an MV that is none of our recent answers or fallbacks (its fail-safe:
:class:`controller.arrivals.SampleOrder`).  With ``failsafe``
configured the controller itself goes to MANUAL at that MV when the timeout trips
(abandoning any transient), and stays there until the next set point.

Threads: Zenoh callbacks handle samples and set points under one lock; the caller's
thread runs :func:`run_controllers` (watchdog, periodic status and flushes); one worker
thread runs the fits.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

from runtime.reporting import Rejections, StatusPacer, logger
from runtime.session import undeclare
from schemas import codec, keys
from schemas.codec import WireError

from . import warmstart, wire
from .arrivals import ABORT_MIN, Arrival, Condition, SampleOrder, Watchdog
from .identification import Identification
from .learning import Learning
from .models import SOPDT
from .modes import DEFAULT_SWITCH_TIMING, TimeOptimalController
from .outbox import Outbox
from .recording import ENDS, PREROLL, STARTS, Recorder
from .tuning import DEFAULT_TAU_C

__all__ = ["ServiceConfig", "ControllerService", "run_controllers"]

STATUS_EVERY = 10       # samples between status messages
STATUS_PERIOD = 0.5     # longest wall time between status messages, s
TICK = 0.05             # watchdog period, s
#: The status's counters, in the order they have always been sent.
COUNTERS = ("pv_received", "resent_answered", "stale_samples", "mv_sent",
            "setpoints_received", "setpoints_stale", "refits", "refits_accepted",
            "models_adopted", "identifications", "watchdog_trips", "plant_restarts",
            "transients_aborted", "log_errors", "publish_errors")
_OWN = ("pv_received", "resent_answered", "stale_samples", "mv_sent", "setpoints_received",
        "setpoints_stale", "watchdog_trips", "plant_restarts", "publish_errors")


@dataclass
class ServiceConfig:
    """How the controller runs (wall times in s).

    ``models`` is ``{"up": SOPDT, "down": SOPDT}``, or None with ``identify``.
    ``step_size`` is the step test's MV step as a fraction of the MV span and
    ``step_direction`` its sign (``mid``: towards mid-range, ``up``, ``down``).
    ``step_return`` is how the PV goes back after the step test: ``optimal`` (a
    minimum-time change planned with the model just identified, itself refitted) or
    ``step`` (the MV stepped back open loop and held until settled: a second step test
    that identifies the other direction; see :mod:`controller.identification`).
    ``rel_rms_limit`` relaxes the refit's poor-fit test for a nonlinear plant (None:
    the refit's default; see :data:`controller.refit.NONLINEAR_REL_RMS_LIMIT`).
    ``mv_limits`` are the controller's output limits ``(lo, hi)``, MV units, inside the
    plant's physical range (None: the plant's range): the bang-bang bounds and the PID's
    clamp.  ``tau_c`` is the PID tuning rule (:func:`controller.tuning.simc`: "robust",
    "tight" or a closed-loop time constant in s).  ``switch_timing`` is the MV over a
    sample period that contains a switch: ``average`` (the planned MV's time-average
    over it) or ``sample`` (the old bound until the next sample, the paper's convention,
    for an on/off final control element); see :mod:`controller.modes`.
    ``plan_model`` is a planning model beyond the SOPDT (:mod:`controller.classes`;
    None: the closed form) that changes are planned on from the start (N bang segments,
    :mod:`controller.segments`); ``plan_classes`` learns it from the step test and every
    transient (:class:`controller.learning.Learning`).  The SOPDT ``models`` still tune
    the PID and run the estimator either way.
    ``abort_after`` is how long without a sample aborts a transient under way, wall s
    (None: ``pv_timeout``, at least :data:`controller.arrivals.ABORT_MIN`).
    ``resume`` starts from the warm-restart state of a controller that ran before
    (:mod:`controller.warmstart`: its adopted models, no step test; after a crash its
    set point too); False ignores it (and it is overwritten).
    """

    loop: str
    models: dict | None
    identify: bool = False
    per_direction: bool = False
    runs: Path = Path("runs")
    pv_timeout: float = 2.0
    failsafe: float | None = None
    step_size: float = 0.1
    step_direction: str = "mid"
    step_return: str = "optimal"
    rel_rms_limit: float | None = None
    mv_limits: tuple[float, float] | None = None
    tau_c: float | str = DEFAULT_TAU_C
    switch_timing: str = DEFAULT_SWITCH_TIMING
    plan_classes: bool = False
    plan_model: object | None = None
    resume: bool = True
    abort_after: float | None = None


class ControllerService:
    """Serve one loop on an open Zenoh ``session`` (see the module docstring).

    ``plant`` is the plant's description (:func:`runtime.startup.describe_plant`).
    ``worker`` runs the fits (default a thread of its own; see
    :class:`controller.learning.Learning`).
    """

    def __init__(self, session, cfg: ServiceConfig, plant: dict, worker=None) -> None:
        self.cfg, self.session, self.loop = cfg, session, cfg.loop
        self.mv_min, self.mv_max = cfg.mv_limits or (plant["mv_min"], plant["mv_max"])
        self.dt = plant["dt"]
        self._plant_mv = plant["mv"]
        # How long a bang runs on, in plant s, before the plant falls back (its MV
        # timeout); a lockstep plant waits instead.
        realtime = plant.get("mode") == "realtime" and plant.get("speed")
        # (+ dt: the plant applies it at its first step after the timeout)
        self._fallback_delay = (plant["mv_timeout"] * plant["speed"] + plant["dt"]
                                if realtime else 0.0)
        #: Plant s per wall s of a realtime plant (None in lockstep), and the last
        #: sample's (plant t, monotonic wall s): a burst of queued samples arrives far
        #: faster than its plant time passes.
        self._speed = plant["speed"] if realtime else None
        self._arrival: tuple[float, float] | None = None
        self._desc_mv, self._desc_wall = None, 0.0   # a re-description (plant restart)
        self._lock = threading.RLock()
        self._log = logger("controller", self.loop)
        self.ctl: TimeOptimalController | None = None
        self.counters = dict.fromkeys(_OWN, 0)
        self.rejections = Rejections(("pv_sample", "setpoint"), codec.CATEGORIES)
        self.pacer = StatusPacer(STATUS_PERIOD, min_gap=0.0)
        self.pacer.soon()
        self.watchdog = Watchdog(cfg.pv_timeout, time.monotonic())
        self.order = SampleOrder(1e-9 * (self.mv_max - self.mv_min),
                                 check_held=cfg.failsafe is None)
        self._sp_seq: int | None = None
        self._last_abort: dict | None = None     # the status's last_abort
        self._gap_open = False                   # BAD, and the transient not yet aborted
        self._n = 0
        self._last_mode = None
        res = self._warm_start(plant)
        models = res.models or cfg.models
        self.ident = Identification(
            cfg.identify and res.models is None, dt=self.dt, mv_min=self.mv_min, mv_max=self.mv_max,
            step_size=cfg.step_size, step_direction=cfg.step_direction,
            step_return=cfg.step_return, per_direction=cfg.per_direction, say=self._say,
            preroll=PREROLL, speed=self._speed)
        self.recorder = Recorder(cfg.runs, self.loop, plant, self._say)
        self.outbox = Outbox(self.loop, self._put)
        self.learning = Learning(
            self.loop, ident=self.ident, outbox=self.outbox, pacer=self.pacer,
            say=self._say, deliver=self._deliver, mv_min=self.mv_min, mv_max=self.mv_max,
            per_direction=cfg.per_direction, rel_rms_limit=cfg.rel_rms_limit,
            worker=worker, plan_classes=cfg.plan_classes, plan_model=self._plan_start)
        placeholder = SOPDT(1.0, PREROLL * self.dt)   # only until identified
        self.ctl = self._new_controller(
            models or {"up": placeholder, "down": placeholder}, self._plant_mv)
        if res.note:
            self._say(res.note)
        self._write_mv = codec.mv_command_encoder(self.loop)
        self._pub = {name: session.declare_publisher(key(self.loop)) for name, key in (
            ("mv", keys.mv), ("event", keys.event), ("fit", keys.fit),
            ("model", keys.model), ("status", keys.controller_status))}
        if models is not None:
            reason = ("resumed from the saved state " + str(self._state_path)
                      if res.models else "initial model")
            for d, m in self._start_models():
                self.learning.publish_model(m, d, "config", reason, plant["t"])
        self._subs = [session.declare_subscriber(keys.pv(self.loop), self._on_pv),
                      session.declare_subscriber(keys.setpoint(self.loop),
                                                 self._on_setpoint)]
        self._token = session.liveliness().declare_token(keys.alive(self.loop, "controller"))
        self._close_orphan()

    # -- helpers ------------------------------------------------------------------------

    def _warm_start(self, plant: dict) -> warmstart.Resume:
        """What this start takes from a controller that ran before
        (:mod:`controller.warmstart`), and the bookkeeping to keep its state."""
        cfg = self.cfg
        self._state_path = warmstart.state_path(cfg.runs, self.loop)
        self._identity = warmstart.identity(plant)
        self._run = plant.get("run")
        self._configured = (None if cfg.models is None else
                            {d: m.to_dict() for d, m in cfg.models.items()})
        self._saved: dict | None = None          # the state last handed to the writer
        self._state = warmstart.StateWriter(self._state_path, self._state_failed)
        doc, why = warmstart.load(self._state_path) if cfg.resume else (None, "")
        res = warmstart.resume(doc, plant, self._configured)
        self._orphan = (doc or {}).get("log_file")   # closed once publishing (_close_orphan)
        self._plan_start = res.plan_models if res.models else cfg.plan_model
        self._resume_sp = res.setpoint
        return res if res.note or not why else warmstart.Resume(note=why)

    def _say(self, text: str) -> None:
        t = None if self.ctl is None else self.ctl.t
        self._log(text if t is None else f"t={t:.6g} s: {text}")

    def _new_controller(self, models: dict, mv0: float, old=None,
                        setpoint: float | None = None) -> TimeOptimalController:
        # The planning models go on with the mode logic, as the SOPDT models do.
        plan = self._plan_start if old is None else dict(old.plan_models)
        ctl = TimeOptimalController(dict(models), self.mv_min, self.mv_max, dt=self.dt,
                                    preroll=PREROLL, mv0=mv0, tau_c=self.cfg.tau_c,
                                    switch_timing=self.cfg.switch_timing, plan_model=plan,
                                    setpoint=setpoint, fallback_delay=self._fallback_delay)
        if old is not None:                 # counters are totals since start
            ctl.counters = old.counters
            ctl.plan_evidence = dict(old.plan_evidence)   # it goes with plan_models
        self.ident.hold(ctl, mv0)           # the MV still until the step test
        return ctl

    def _start_models(self):
        up, down = self.ctl.models["up"], self.ctl.models["down"]
        return [("both", up)] if up == down else [("up", up), ("down", down)]

    def _put(self, name: str, data: bytes) -> None:
        try:
            self._pub[name].put(data)
        except Exception as e:              # the session may be closing
            self.counters["publish_errors"] += 1
            if self.counters["publish_errors"] == 1:
                self._say(f"publish on {name} failed: {e}")

    def _deliver(self, apply) -> None:
        """Run ``apply(ctl)`` for a fit just made (worker thread) and publish the events
        it returns."""
        with self._lock:
            self._handle_events(apply(self.ctl))

    def _guarded(self, what: str, handle, *args) -> None:
        """``handle(*args)`` under the lock; a bug in it is logged, the service goes on."""
        with self._lock:
            self._safely(what, handle, *args)

    def _safely(self, what: str, handle, *args) -> None:
        """``handle(*args)`` (lock held); a bug in it is logged, the service goes on."""
        try:
            handle(*args)
        except Exception as e:
            self._say(f"internal error {what}: {type(e).__name__}: {e}")

    def _reject(self, kind: str, e: WireError) -> None:
        line = self.rejections.count(kind, e.category, e.reason, time.monotonic())
        self.pacer.soon()
        if line is not None:
            self._say(line)

    # -- set points (Zenoh callback) ----------------------------------------------------

    def _on_setpoint(self, sample) -> None:
        self._guarded("handling a set point", self._setpoint, sample.payload.to_bytes())

    def _setpoint(self, data: bytes) -> None:
        self.counters["setpoints_received"] += 1
        try:
            msg = codec.decode("setpoint", data, self.loop)
        except WireError as e:
            return self._reject("setpoint", e)
        if self._sp_seq is not None and msg["seq"] <= self._sp_seq:
            self.counters["setpoints_stale"] += 1
            self.rejections.last = (f"setpoint seq {msg['seq']} not above {self._sp_seq}: "
                                    "ignored")
            self._say(self.rejections.last)
            self.pacer.soon()
            return
        r, ctl, refusal = msg["r"], self.ctl, self.ident.refusal
        if refusal is not None:
            ctl.counters["setpoints_refused"] += 1
            self._emit({"kind": "setpoint_refused", "t": ctl.t, "r": r, "reason": refusal})
        else:
            res = ctl.request_setpoint(r)
            if res is not None and res.usable:
                # The high-water mark is the last set point *applied*: a refused one
                # (out of range, put by anyone) must not block the next valid one.
                self._sp_seq = msg["seq"]
                self.recorder.setpoint(data)
                self._say(f"set point {r:.6g} (seq {msg['seq']}) accepted: {res.status}"
                          + (f", t2 {res.t2:.4g} t4 {res.t4:.4g} t5 {res.t5:.4g} s"
                             if res.ok else ""))
        self._handle_events(ctl.pop_events())
        self.pacer.soon()

    # -- samples (Zenoh callback) -------------------------------------------------------

    def _on_pv(self, sample) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            self.counters["pv_received"] += 1
            try:
                msg = codec.decode("pv_sample", data, self.loop)
            except WireError as e:
                return self._reject("pv_sample", e)
            self._safely("handling a sample", self._sample, msg, data)

    def _sample(self, msg: dict, data: bytes) -> None:
        seq, t, held = msg["seq"], msg["t"], msg.get("mv_applied")
        last = self.order.last
        how = self.order.classify(seq, t, held, self.watchdog.condition is Condition.BAD,
                                  self.ctl.mv)
        if how is Arrival.STALE:               # late, or repeated by the network
            self.counters["stale_samples"] += 1
            return
        if how is Arrival.RESENT:              # the same answer again
            self._put("mv", last[2])
            self.counters["resent_answered"] += 1
            self.recorder.add((t, data, last[2]))
        else:
            if how is Arrival.RESTART:
                # A restarted plant's first sample does not say what MV it holds: ask
                # it (without blocking this callback) and take over from the answer.
                held = held if held is not None else self._described_mv()
                if held is None:
                    return
                self.counters["plant_restarts"] += 1
                self._reinit(held, f"plant restarted (t {last[1]:.6g} -> {t:.6g} s, seq "
                                   f"{last[0]} -> {seq})")
            elif how is Arrival.FIRST:
                self._take_over(seq, t, msg["pv"], held)
            elif how is Arrival.FOREIGN:
                self._reinit(held, f"the plant holds MV {held:.6g}, not ours "
                                   f"{self.ctl.mv:.6g}")
            self._answer(seq, t, msg["pv"], data, msg.get("mv_applied"))
        if self.watchdog.seen(time.monotonic()):
            self._gap_open = False
            self.pacer.soon()
            self._say("PV samples arriving: condition OK")

    def _take_over(self, seq: int, t: float, pv: float, held: float | None) -> None:
        """The first sample: the mode logic afresh at the MV the plant holds."""
        mv0 = self._plant_mv if held is None else held
        sp, self._resume_sp = self._resume_sp, None
        self.ctl = self._new_controller(self.ctl.models, mv0, self.ctl, setpoint=sp)
        self._say(f"first sample seq {seq} t {t:.6g} s: taking over at the MV the "
                  f"plant holds, {mv0:.6g}, " + (f"set point = PV {pv:.6g}" if sp is None
                  else f"set point {sp:.6g} (restored; PV {pv:.6g})"))

    def _described_mv(self) -> float | None:
        """The MV in force from a plant description asked for since the last call
        that returned one; None (and a new query, at most every 0.5 s) until then."""
        mv, self._desc_mv = self._desc_mv, None
        if mv is None and time.monotonic() - self._desc_wall >= 0.5:
            self._desc_wall = time.monotonic()
            try:
                self.session.get(keys.plant_describe(self.loop), self._on_description,
                                 timeout=2.0)
            except Exception as e:
                self._say(f"cannot ask the plant for its description: {e}")
        return mv

    def _on_description(self, reply) -> None:
        if reply.ok is None:
            return
        try:
            d = codec.decode("plant_description", reply.ok.payload.to_bytes(), self.loop)
        except WireError as e:
            self._say(f"bad plant description: {e}")
            return
        with self._lock:
            self._desc_mv = d["mv"]

    def _reinit(self, held: float | None, why: str) -> None:
        """Start the mode logic afresh from the next sample (bumpless: set point = its
        PV, MV = what the plant holds), abandoning any transient."""
        self._abort(why)
        self.ident.restarted()
        self.ctl = self._new_controller(self.ctl.models, self.ctl.mv if held is None
                                        else held, self.ctl)
        self.recorder.forget()
        self.order.forget()
        self._say(f"{why}: mode logic re-initialised, set point = PV")

    def _abort(self, why: str) -> None:
        """Close the open transient (or step test) file without a refit."""
        if self.recorder.file is not None:
            self._emit({"kind": "transient_aborted", "t": self.ctl.t,
                        "reason": f"{why}; not refitted"})
            self.recorder.abort()

    def _catching_up(self, t: float) -> bool:
        """Whether the sample at plant time ``t`` came in a burst: after the last one
        by less than a quarter of the wall time its plant time takes (samples queued
        while a link was down, delivered at once when it is back)."""
        now, last = time.monotonic(), self._arrival
        self._arrival = (t, now)
        if self._speed is None or last is None:
            return False
        return now - last[1] < 0.25 * (t - last[0]) / self._speed

    def _answer(self, seq: int, t: float, pv: float, data: bytes,
                held: float | None = None) -> None:
        ctl = self.ctl
        mv = ctl.on_sample(t, pv, held, self._catching_up(t))
        fallback, plan = ctl.fallback_mv, ctl.fallback_plan
        if plan is None:
            mv_data = self._write_mv(seq, t, mv, ctl.mode, fallback)
        else:                                    # on a plan only: the full encoder
            mv_data = codec.encode("mv_command", {
                "loop": self.loop, "seq": seq, "t": t, "mv": mv, "mode": str(ctl.mode),
                "fallback": fallback, "fallback_plan": plan})
        self._put("mv", mv_data)                 # first: the plant waits for it
        self.counters["mv_sent"] += 1
        self.order.answered(seq, t, mv, mv_data, fallback, plan)
        sample = (t, data, mv_data)
        self._handle_events(ctl.pop_events(), sample)
        self.recorder.remember(sample)
        self._n += 1
        if self.ident.due(self.recorder.preroll_full):
            self._handle_events([self.ident.start(ctl)])
        if ctl.mode != self._last_mode or self._n % STATUS_EVERY == 0 or self.pacer.early:
            self._publish_status()

    # -- events and transient files ----------------------------------------------------

    def _emit(self, ev: dict) -> dict:
        """Publish one event (and write it to the open transient file)."""
        msg = wire.event_message(ev, self.recorder.path)
        msg = self.outbox.send("transient_event", msg, [self.recorder.file])
        self._say(wire.event_line(msg))
        if msg["kind"] == "transient_aborted":
            self._last_abort = {"t": msg["t"], "reason": msg["reason"],
                                "file": msg.get("file")}
        return msg

    def _handle_events(self, events: list, sample=None) -> None:
        """Publish ``events`` and keep the transient files in step.  ``sample`` is the
        current ``(t, pv bytes, mv bytes)``; it goes to the file of the record that holds
        it (the closing one when its record ends with it, else the open or new one)."""
        rec, pending = self.recorder, sample
        for ev in events:
            kind = ev["kind"]
            if kind in ENDS:
                if pending is not None and rec.add_last(pending, ev):
                    pending = None
                msg = self._emit(ev)
                lg = rec.take()
                if lg is not None:
                    self._handle_events(self.learning.finished(self.ctl, ev, msg, lg))
            elif kind == "transient_aborted":
                # The mode logic's own abort (a gap, the plant's fallback): the record
                # is closed unfitted; a step test under way starts over.
                self._emit(ev)
                rec.abort()
                if ev.get("record") == "step_test":
                    self.ident.interrupted()
            elif kind in STARTS:
                self._abort("superseded by a new transient")
                rec.open(*((ev["r0"], ev["r"]) if kind == "transient_started"
                           else (ev["c0"], None)), ev["t"])
                self._emit(ev)
                if pending is not None and rec.add(pending):
                    pending = None
            else:
                if kind == "replanned":
                    rec.replanned(ev["t"])
                self._emit(ev)
        if pending is not None:
            rec.add(pending)

    # -- status, watchdog ---------------------------------------------------------------

    def _counters(self) -> dict:
        have = {**self.counters, **self.learning.counters, **self.recorder.counters}
        return {k: have[k] for k in COUNTERS}

    def _publish_status(self) -> None:
        ctl, now = self.ctl, time.monotonic()
        extra = {"counters": self._counters(), "rejected": self.rejections.snapshot(),
                 "last_reject": self.rejections.last,
                 "pv_age": None if ctl.t is None else self.watchdog.age(now),
                 "per_direction": self.cfg.per_direction, "mv_min": self.mv_min,
                 "mv_max": self.mv_max, **self.recorder.units,
                 "last_fit": self.learning.last_fit, "last_abort": self._last_abort,
                 "log_file": None if self.recorder.path is None else str(self.recorder.path)}
        st = ctl.status()
        msg = wire.status_message(st, condition=self.watchdog.condition,
                                  identifying=self.ident.identifying,
                                  models_known=self.ident.models_known, extra=extra,
                                  progress=self.ident.progress(ctl.t, ctl.pv))
        self.outbox.send("controller_status", msg, [self.recorder.file])
        self._last_mode = ctl.mode
        self.pacer.sent(time.monotonic())
        self._keep_state(st)

    def _keep_state(self, st: dict, stopped: bool = False) -> None:
        """Write the warm-restart state (:mod:`controller.warmstart`) when what it holds
        changed (``st``: the mode logic's status): the models once known, the set
        point.  Checked at every status (a set point accepted makes one due at the next
        sample); written by the writer's thread, so a crash loses at most that."""
        if not self.ident.models_known or st["sp"] is None:
            return
        keep = {"models": st["models"], "plan_models": st.get("plan_models"),
                "setpoint": st["sp"], "configured": self._configured,
                "plant": self._identity, "stopped": stopped,
                "log_file": None if self.recorder.path is None else str(self.recorder.path)}
        if keep == self._saved:
            return
        self._saved = keep
        self._state.put({**keep, "t": st["t"], "run": self._run,
                         "saved": time.strftime("%Y-%m-%dT%H:%M:%S")})

    def _close_orphan(self) -> None:
        """The transient file a killed predecessor left open: closed, marked aborted
        (:func:`controller.warmstart.close_orphan`), and said on the wire and in the
        status's ``last_abort``."""
        path, self._orphan = self._orphan, None
        if not path:
            return
        reason = "the controller was restarted during it (killed or crashed); not refitted"
        try:
            done = warmstart.close_orphan(path, self.loop, reason)
        except Exception as e:             # unreadable: left as it is, for ddc log recover
            self._say(f"cannot close the transient file left open {path}: {e}")
            return
        if done is None:
            return
        with self._lock:
            self.recorder.counters["transients_aborted"] += 1
            self._emit({"kind": "transient_aborted", "t": done[0], "reason": reason})
            self._last_abort = {"t": done[0], "reason": reason, "file": path}
        self._say(f"closed {path} ({done[1]} messages), marked aborted")

    def _state_failed(self, text: str) -> None:
        """A warm-restart write failed (the writer's thread)."""
        with self._lock:
            self.recorder.counters["log_errors"] += 1
            self._say(text)

    def _watch(self, now: float) -> None:
        quiet = self.watchdog.check(now)
        if quiet is not None:
            self.counters["watchdog_trips"] += 1
            self._say(f"no PV sample for {quiet:.3g} s "
                      f"(> {self.cfg.pv_timeout:g} s): condition BAD, no MV sent")
            self.recorder.flush()
            self._gap_open = True
            if self.cfg.failsafe is not None and self.ctl.t is not None:
                self._abort("PV timeout: fail-safe")
                self.ctl.set_manual(self.cfg.failsafe)
                self._say(f"fail-safe: MANUAL at MV {self.cfg.failsafe:.6g}")
                self.ident.failsafe()
            self.pacer.soon()
        quiet = self.watchdog.age(now)
        if (self._gap_open and quiet > (self.cfg.abort_after or
                                        max(self.cfg.pv_timeout, ABORT_MIN))
                and self.cfg.failsafe is None and self.ctl.t is not None and self._speed):
            # The plant goes on without our answers (its plan or fallback, its own
            # policy): the plan under way is over here, whatever happens next.
            # (Lockstep: the plant waits, nothing moves, the plan goes on.)
            self._gap_open = False
            self.ctl.interrupt(f"no PV sample for {quiet:.3g} s (PV timeout)")
            self._handle_events(self.ctl.pop_events())
            self.pacer.soon()
        self.recorder.flush_idle()
        # Early statuses are not held back (min_gap 0): a trip is published at once.
        # ("early or": `now` was read before the lock, so a status sent meanwhile by a
        # sample callback can make the gap negative.)
        if self.pacer.early or self.pacer.due(now):
            self._publish_status()

    def watch(self, now: float) -> None:
        """Watchdog, idle flushes and periodic status (``now``: monotonic wall s)."""
        self._guarded("in the watchdog", self._watch, now)

    def close(self) -> None:
        """Stop taking input, finish the fits, close files, undeclare everything."""
        with self._lock:
            self.learning.closing = True         # a fit finishing now starts nothing
        undeclare(*self._subs)
        self.learning.close()
        with self._lock:
            self._abort("controller stopped")
            try:
                self._publish_status()
            except Exception:           # the session may already be closing
                pass
            self._keep_state(self.ctl.status(), stopped=True)
        self._state.close()
        undeclare(self._token, *self._pub.values())


def run_controllers(services: list[ControllerService], stop: threading.Event) -> None:
    """Watch every service of ``services`` (one process hosting many loops; the list may
    grow while this runs, as loops start) until ``stop`` is set; samples and set points
    are handled on Zenoh's threads."""
    while not stop.wait(TICK):
        now = time.monotonic()
        for s in list(services):
            s.watch(now)
