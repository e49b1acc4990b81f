"""The controller as a Zenoh service: a thin adapter around the mode logic.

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

Samples.  A re-sent sample (same seq and t) is answered again with the same bytes; an
older one is ignored and counted (``stale_samples``), unless it is a plant restart:
seq 0 with an earlier t, or any earlier sample after a PV timeout.  The first sample
(also the first after a restart) sets the set point to the PV and takes over bumplessly
from the MV the plant holds: the sample's ``mv_applied``, else the MV in force of the
plant's description (asked again, without blocking, after a restart).

Watchdog.  No sample for ``pv_timeout`` wall s: condition BAD (published and logged);
no MV is sent (there is nothing to answer), so the plant holds its last MV or applies
its own fail-safe.  When samples return the condition is OK again and the loop carries
on where it was.  The mode logic is re-initialised from the new sample (set point = PV,
MV = its ``mv_applied``, bumpless) when the plant restarted, or when it is holding
an MV that is none of our last three answers (its fail-safe; the one before our
latest is still ours: that answer may have been in flight when samples stopped).  With ``failsafe`` configured the controller
itself goes to MANUAL at that MV when the timeout trips (abandoning any transient), and
stays there until the next set point.

Transients are recorded by :mod:`controller.transient_log` and learnt from by
:mod:`controller.learning` (step test, refits in a worker thread from the file read
back, the adoption checks of :mod:`controller.adapt`).  Threads: Zenoh callbacks
handle samples and set points under one lock; the caller's thread runs
:func:`run_controllers` (watchdog, periodic status and flushes); one worker
thread runs the fits.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from schemas import codec, keys
from runtime.startup import describe_plant  # noqa: F401  (re-exported)
from schemas.codec import WireError
from runtime.session import undeclare

from . import adapt, wire
from .learning import IDENTIFYING, MODEL_KNOWN, Learning
from .models import SOPDT
from .modes import DEFAULT_SWITCH_TIMING, TimeOptimalController
from .transient_log import TransientLog
from .tuning import DEFAULT_TAU_C

__all__ = ["ServiceConfig", "ControllerService", "run_controllers", "describe_plant"]

OK, BAD, WAITING = "OK", "BAD", "WAITING"
PREROLL = 20            # samples at rest opening each record (and before a step test)
STATUS_EVERY = 10       # samples between status messages
STATUS_PERIOD = 0.5     # longest wall time between status messages, s
TICK = 0.05             # watchdog period, s


@dataclass
class ServiceConfig:
    """How the controller runs (wall times in s).

    ``models`` is ``{"up": SOPDT, "down": SOPDT}``, or None with ``identify``.
    ``step_size`` is the step test's MV step as a fraction of the MV span and
    ``step_direction`` its sign (``mid``: towards mid-range, ``up``, ``down``).
    ``step_return`` is how the PV goes back after the step test: ``optimal`` (a
    minimum-time change planned with the model just identified, itself refitted) or
    ``step`` (the MV stepped back open loop and held until settled: a second step test
    that identifies the other direction, for a plant whose dynamics differ by direction
    so much that a minimum-time move on one direction's model could overshoot badly).
    ``rel_rms_limit`` relaxes the refit's poor-fit test for a nonlinear plant (None:
    the refit's default; see :data:`controller.refit.NONLINEAR_REL_RMS_LIMIT`).
    ``mv_limits`` are the controller's output limits ``(lo, hi)``, MV units, inside the
    plant's physical range (None: the plant's range): the bang-bang bounds and the PID's
    clamp.  ``tau_c`` is the PID tuning rule (:func:`controller.tuning.simc`: "robust",
    "tight" or a closed-loop time constant in s).  ``switch_timing`` is the MV over a
    sample period that contains a switch: ``average`` (the planned MV's time-average
    over it) or ``sample`` (the old bound until the next sample, the paper's convention,
    for an on/off final control element); see :mod:`controller.modes`.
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


def log(loop: str, text: str) -> None:
    print(f"controller[{loop}]: {text}", file=sys.stderr, flush=True)


class ControllerService(Learning):
    """Serve one loop on an open Zenoh ``session`` (see the module docstring).

    ``plant`` is the plant's description (:func:`describe_plant`).
    """

    def __init__(self, session, cfg: ServiceConfig, plant: dict) -> None:
        self.cfg, self.session, self.loop = cfg, session, cfg.loop
        self.mv_min, self.mv_max = cfg.mv_limits or (plant["mv_min"], plant["mv_max"])
        self.dt = plant["dt"]
        self.units = {"pv_units": plant["pv_units"], "mv_units": plant["mv_units"]}
        self._plant_mv = plant["mv"]
        self._desc_mv, self._desc_wall = None, 0.0   # a re-description (plant restart)
        self._lock = threading.RLock()
        self.condition = WAITING
        self._last = None                      # (seq, t, mv bytes) of the last answer
        self._recent_mvs: deque = deque(maxlen=3)   # MVs of the last answers
        self._last_pv_wall = time.monotonic()
        self._preroll: deque = deque(maxlen=PREROLL)
        self._log: TransientLog | None = None  # file of the transient being recorded
        self._sp_seq: int | None = None
        self._sp_data: bytes | None = None     # the set point that started a transient
        self._n = 0
        self._status_seq = self._event_seq = self._fit_seq = self._model_seq = 0
        self._status_soon = True
        self._last_status_wall = 0.0
        self._last_mode = None
        self.last_fit: dict | None = None
        self.counters = dict.fromkeys(
            ("pv_received", "resent_answered", "stale_samples", "mv_sent",
             "setpoints_received", "setpoints_stale", "refits", "refits_accepted",
             "models_adopted", "identifications", "watchdog_trips", "plant_restarts",
             "transients_aborted", "log_errors", "publish_errors"), 0)
        self.rejected = {k: dict.fromkeys(codec.CATEGORIES, 0)
                         for k in ("pv_sample", "setpoint")}
        self.last_reject: str | None = None
        # --identify: "preroll" -> "step" -> "fitting" [-> "step_back" -> "fitting_back"
        # with step_return "step"] -> None (done) or "failed".  A fit finishing after the
        # identification started over (plant restart, fail-safe) is dropped: _ident_gen.
        self._ident = "preroll" if cfg.identify else None
        self._ident_gen = 0
        self._ident_c0: float | None = None   # PV before the step test (step_return "step")
        self._ident_first = None              # the first step's model (step_return "step")
        self._closing = False
        placeholder = SOPDT(1.0, PREROLL * self.dt)   # only until identified
        self.ctl = self._new_controller(
            cfg.models or {"up": placeholder, "down": placeholder}, self._plant_mv)
        self._write_mv = codec.mv_command_encoder(self.loop)
        self._worker = adapt.Worker(lambda text: self._say(text))
        loop = self.loop
        self._pub = {k: session.declare_publisher(f(loop)) for k, f in (
            ("mv", keys.mv), ("event", keys.event), ("fit", keys.fit),
            ("model", keys.model), ("status", keys.controller_status))}
        if cfg.models is not None:
            for d, m in self._start_models():
                self._publish_model(m, d, "config", "initial model", plant["t"])
        self._subs = [session.declare_subscriber(keys.pv(loop), self._on_pv),
                      session.declare_subscriber(keys.setpoint(loop), self._on_setpoint)]
        self._token = session.liveliness().declare_token(keys.alive(loop, "controller"))

    # -- helpers ------------------------------------------------------------------------

    def _say(self, text: str) -> None:
        t = self.ctl.t if getattr(self, "ctl", None) is not None else None
        log(self.loop, text if t is None else f"t={t:.6g} s: {text}")

    def _new_controller(self, models: dict, mv0: float, old=None) -> TimeOptimalController:
        ctl = TimeOptimalController(dict(models), self.mv_min, self.mv_max, dt=self.dt,
                                    preroll=PREROLL, mv0=mv0, tau_c=self.cfg.tau_c,
                                    switch_timing=self.cfg.switch_timing)
        if old is not None:                 # counters are totals since start
            ctl.counters = old.counters
        if self._ident is not None:         # hold the MV still until the step test
            ctl.set_manual(mv0)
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

    def _send(self, kind: str, name: str, msg: dict, seq: int, logs=()) -> dict:
        msg = {"loop": self.loop, "seq": seq, **msg}
        data = codec.encode(kind, msg)
        self._put(name, data)
        for lg in logs:
            if lg is not None:
                lg.write(kind, data, msg.get("t"))
        return msg

    def _warn_log(self, text: str) -> None:
        self.counters["log_errors"] += 1
        self._say(text)

    # -- set points (Zenoh callback) ----------------------------------------------------

    def _on_setpoint(self, sample) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            try:
                self._setpoint(data)
            except Exception as e:
                self._say(f"internal error handling a set point: {type(e).__name__}: {e}")

    def _reject(self, kind: str, e: WireError) -> None:
        self.rejected[kind][e.category] += 1
        self.last_reject = f"{kind}: {e.reason}"[:300]
        self._status_soon = True
        self._say(f"rejected {kind} ({e.category}): {e.reason}")

    def _setpoint(self, data: bytes) -> None:
        self.counters["setpoints_received"] += 1
        try:
            msg = codec.decode("setpoint", data, self.loop)
        except WireError as e:
            return self._reject("setpoint", e)
        if self._sp_seq is not None and msg["seq"] <= self._sp_seq:
            self.counters["setpoints_stale"] += 1
            self.last_reject = (f"setpoint seq {msg['seq']} not above {self._sp_seq}: "
                                "ignored")
            self._say(self.last_reject)
            self._status_soon = True
            return
        self._sp_seq = msg["seq"]
        r = msg["r"]
        if self._ident is not None:
            self.ctl.counters["setpoints_refused"] += 1
            why = "identifying the initial model (step test): set points are refused"
            if self._ident == "failed":
                why = "no model: identification failed"
            self._emit({"kind": "setpoint_refused", "t": self.ctl.t, "r": r, "reason": why})
        else:
            res = self.ctl.request_setpoint(r)
            if res is not None and res.status in ("ok", "degenerate"):
                self._sp_data = data
                self._say(f"set point {r:.6g} (seq {msg['seq']}) accepted: {res.status}"
                          + (f", t2 {res.t2:.4g} t4 {res.t4:.4g} t5 {res.t5:.4g} s"
                             if res.ok else ""))
        self._handle_events(self.ctl.pop_events())
        self._status_soon = True

    # -- samples (Zenoh callback) -------------------------------------------------------

    def _on_pv(self, sample) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            self.counters["pv_received"] += 1
            try:
                msg = codec.decode("pv_sample", data, self.loop)
            except WireError as e:
                return self._reject("pv_sample", e)
            try:
                self._sample(msg, data)
            except Exception as e:
                self._say(f"internal error handling a sample: {type(e).__name__}: {e}")

    def _sample(self, msg: dict, data: bytes) -> None:
        seq, t, held = msg["seq"], msg["t"], msg.get("mv_applied")
        last, was_bad = self._last, self.condition == BAD
        if last is not None and (seq, t) == last[:2]:
            self._put("mv", last[2])             # a re-send: the same answer again
            self.counters["resent_answered"] += 1
            if self._log is not None:
                self._log.sample(t, data, last[2])
        elif last is not None and (t <= last[1] or seq <= last[0]):
            if seq != 0 and not was_bad:         # late, or repeated by the network
                self.counters["stale_samples"] += 1
                return
            # A restarted plant; its first sample does not say what MV it holds, so
            # ask it (without blocking this callback) and take over from the answer.
            held = held if held is not None else self._described_mv()
            if held is None:
                return
            self.counters["plant_restarts"] += 1
            self._reinit(held, f"plant restarted (t {last[1]:.6g} -> {t:.6g} s, seq "
                               f"{last[0]} -> {seq})")
            self._answer(seq, t, msg["pv"], data)
        else:
            if last is None:
                mv0 = self._plant_mv if held is None else held
                self.ctl = self._new_controller(self.ctl.models, mv0, self.ctl)
                self._say(f"first sample seq {seq} t {t:.6g} s: taking over at the MV the "
                          f"plant holds, {mv0:.6g}, set point = PV {msg['pv']:.6g}")
            elif (was_bad and self.cfg.failsafe is None and held is not None
                  and not self._ours(held)):
                self._reinit(held, f"the plant holds MV {held:.6g}, not ours "
                                   f"{self.ctl.mv:.6g}")
            self._answer(seq, t, msg["pv"], data)
        self._last_pv_wall = time.monotonic()
        self._set_condition(OK)

    def _ours(self, held: float) -> bool:
        """Whether ``held`` is one of the MVs we sent last: after a gap the plant may
        still hold the one before our latest (that answer was in flight when samples
        stopped), which is ours, not a fail-safe of its own."""
        tol = 1e-9 * (self.mv_max - self.mv_min)
        return any(abs(held - mv) <= tol for mv in (self.ctl.mv, *self._recent_mvs))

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
        self._ident_gen += 1
        if self._ident is not None:
            self._ident = "preroll"
        self.ctl = self._new_controller(self.ctl.models, self.ctl.mv if held is None
                                        else held, self.ctl)
        self._preroll.clear()
        self._last = None
        self._say(f"{why}: mode logic re-initialised, set point = PV")

    def _abort(self, why: str) -> None:
        """Close the open transient (or step test) file without a refit."""
        if self._log is not None:
            self.counters["transients_aborted"] += 1
            self._emit({"kind": "transient_aborted", "t": self.ctl.t,
                        "reason": f"{why}; not refitted"})
            self._log.close()
            self._log = None

    def _answer(self, seq: int, t: float, pv: float, data: bytes) -> None:
        ctl = self.ctl
        mv = ctl.on_sample(t, pv)
        mv_data = self._write_mv(seq, t, mv, ctl.mode)
        self._put("mv", mv_data)                 # first: the plant waits for it
        self.counters["mv_sent"] += 1
        self._last = (seq, t, mv_data)
        self._recent_mvs.append(mv)
        self._handle_events(ctl.pop_events(), (t, data, mv_data))
        self._preroll.append((t, data, mv_data))
        self._n += 1
        if self._ident == "preroll" and len(self._preroll) == PREROLL:
            self._start_step_test()
        if ctl.mode != self._last_mode or self._n % STATUS_EVERY == 0 or self._status_soon:
            self._publish_status()

    # -- events and transient files ----------------------------------------------------

    def _emit(self, ev: dict, file=None) -> dict:
        """Publish one event (and write it to the open transient file)."""
        self._event_seq += 1
        msg = wire.event_message(ev, file if file is not None else
                                 (self._log.path if self._log is not None else None))
        msg = self._send("transient_event", "event", msg, self._event_seq, [self._log])
        self._say(wire.event_line(msg))
        return msg

    def _handle_events(self, events: list, sample=None) -> None:
        """Publish ``events`` and keep the transient files in step.  ``sample`` is the
        current ``(t, pv bytes, mv bytes)``; it goes to the file of the transient whose
        record holds it (the closing one when its record ends with it, else the open or
        new one)."""
        pending = sample
        for ev in events:
            kind = ev["kind"]
            if kind in ("transient_done", "step_test_done"):
                rec_t = ev["transient"].t if kind == "transient_done" else ev["record"][0]
                if pending and self._log is not None and len(rec_t) \
                        and rec_t[-1] == pending[0]:
                    self._log.sample(*pending)
                    pending = None
                lg = self._log
                msg = self._emit(ev)
                self._log = None
                if lg is not None:
                    lg.flush()                   # the fit reads the file back
                    self._submit_fit(ev, msg, lg)
            elif kind == "transient_started":
                self._abort("superseded by a new transient")
                self._open_log(ev["r0"], ev["r"], ev)
                self._emit(ev)
                if pending:
                    self._log.sample(*pending)
                    pending = None
            else:
                if kind == "replanned" and self._log is not None and self._sp_data:
                    self._log.write("setpoint", self._sp_data, ev["t"])
                    self._sp_data = None
                self._emit(ev)
        if pending and self._log is not None:
            self._log.sample(*pending)

    def _open_log(self, r0: float, r: float | None, ev: dict | None = None) -> None:
        meta = {"transient": {"loop": self.loop, "r0": r0, "r": "" if r is None else r,
                              "controller": "timeopt-ddc", **self.units}}
        self._log = TransientLog(self.cfg.runs, self.loop, r0, r, metadata=meta,
                                 warn=self._warn_log)
        for t, pv_data, mv_data in self._preroll:
            self._log.sample(t, pv_data, mv_data)
        if r is not None:
            sp = self._sp_data or codec.encode("setpoint", {
                "loop": self.loop, "seq": 0, "r": r, "t": ev["t"], "source": "controller"})
            self._log.write("setpoint", sp, ev["t"])
            self._sp_data = None

    # -- status, watchdog ---------------------------------------------------------------

    def _set_condition(self, cond: str) -> None:
        if cond == self.condition:
            return
        self.condition = cond
        self._status_soon = True
        if cond == OK:
            self._say("PV samples arriving: condition OK")

    def _publish_status(self) -> None:
        ctl = self.ctl
        age = None if ctl.t is None else max(0.0, time.monotonic() - self._last_pv_wall)
        extra = {"counters": self.counters, "rejected": self.rejected,
                 "last_reject": self.last_reject, "pv_age": age,
                 "per_direction": self.cfg.per_direction, "mv_min": self.mv_min,
                 "mv_max": self.mv_max, **self.units, "last_fit": self.last_fit,
                 "log_file": None if self._log is None else str(self._log.path)}
        msg = wire.status_message(ctl.status(), condition=self.condition,
                                  identifying=self._ident in IDENTIFYING,
                                  models_known=self._ident is None
                                  or self._ident in MODEL_KNOWN, extra=extra)
        self._status_seq += 1
        self._send("controller_status", "status", msg, self._status_seq, [self._log])
        self._last_mode = ctl.mode
        self._status_soon = False
        self._last_status_wall = time.monotonic()

    def _watch(self, now: float) -> None:
        if self.condition != BAD and now - self._last_pv_wall > self.cfg.pv_timeout:
            self.condition = BAD
            self.counters["watchdog_trips"] += 1
            self._say(f"no PV sample for {now - self._last_pv_wall:.3g} s "
                      f"(> {self.cfg.pv_timeout:g} s): condition BAD, no MV sent")
            if self._log is not None:
                self._log.flush()
            if self.cfg.failsafe is not None and self.ctl.t is not None:
                self._abort("PV timeout: fail-safe")
                self.ctl.set_manual(self.cfg.failsafe)
                self._say(f"fail-safe: MANUAL at MV {self.cfg.failsafe:.6g}")
                self._end_identification_on_failsafe()
            self._status_soon = True
        if self._log is not None:
            self._log.flush_idle()
        if self._status_soon or now - self._last_status_wall >= STATUS_PERIOD:
            self._publish_status()

    def watch(self, now: float) -> None:
        """Watchdog, idle flushes and periodic status (``now``: monotonic wall s)."""
        with self._lock:
            try:
                self._watch(now)
            except Exception as e:
                self._say(f"internal error in the watchdog: {type(e).__name__}: {e}")

    def close(self) -> None:
        """Stop taking input, finish the fits, close files, undeclare everything."""
        with self._lock:
            self._closing = True                 # a fit finishing now starts nothing
        undeclare(*self._subs)
        self._worker.close()
        with self._lock:
            self._abort("controller stopped")
            try:
                self._publish_status()
            except Exception:           # the session may already be closing
                pass
        undeclare(self._token, *self._pub.values())


def run_controllers(services: list[ControllerService], stop: threading.Event) -> None:
    """Watch every service of ``services`` (one process hosting many loops; the list may
    grow while this runs, as loops start) until ``stop`` is set; samples and set points
    are handled on Zenoh's threads."""
    while not stop.wait(TICK):
        now = time.monotonic()
        for s in list(services):
            s.watch(now)
