"""The supervisor as a Zenoh service: a thin adapter around :mod:`supervisor.validation`
and the schedules of :mod:`supervisor.optimizer`.

Wire (``schemas.keys``)::

    in   ddc/<loop>/status/controller   controller_status  plant time, rest point, models
    in   ddc/<loop>/pv                  pv_sample          plant time (finer than status)
    in   ddc/<loop>/model               model_update       the model the controller adopted
    in   ddc/<loop>/plant/describe      (query at start)   MV limits, units
    in   ddc/<loop>/supervisor/request  queryable          setpoint_request -> setpoint_reply
    out  ddc/<loop>/setpoint            setpoint           accepted set points only
    out  ddc/<loop>/status/supervisor   supervisor_status  every status_period and at once
                                                           after a decision or bad input
    out  ddc/<loop>/alive/supervisor    liveliness token   while running

Plant time is the latest ``t`` seen in a PV sample or controller status, never the wall
clock, so a lockstep run at any speed sees the same schedule and lock-out.  The
controller is the authority on models: the supervisor only mirrors what it reports
(``model_update`` and the ``models`` of its status), starting from ``--model`` if given.

Concurrency: Zenoh callbacks run on Zenoh's threads; every piece of shared state is
under one lock, and a request is checked, published and logged under it, so two
concurrent requests cannot both pass a lock-out.  The schedule / optimizer runs on the
caller's thread (:func:`run_supervisors`), woken when plant time advances, so a
re-solve never delays a reply.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

from controller.models import SOPDT
from runtime.reporting import Rejections, StatusPacer, logger
from runtime.session import undeclare
from runtime.startup import operating_limits
from schemas import codec, keys
from schemas.codec import WireError

from .ledger import Ledger
from .requestlog import RequestLog, record
from .validation import (ACCEPTED, INVALID, REFUSED, Context, Decision, advance,
                         check_setpoint, observe_model, observe_status, reply_message,
                         validate_request)

__all__ = ["SupervisorConfig", "SupervisorService", "run_supervisors", "ConfigError"]

_REJECT_LOG_PERIOD = 5.0     # wall s between log lines about one kind of bad wire input
_STATUS_GAP = 0.1            # wall s: fewest between two statuses sent early (a flood of
                             # bad input must not become a flood of statuses)




class ConfigError(ValueError):
    """The configuration does not fit the plant found (e.g. the reactor optimizer on a
    water tank)."""


@dataclass
class SupervisorConfig:
    """What the supervisor does (simulated times in s, set points in PV units).

    Attributes
    ----------
    loop : str
    pv_range : (float, float) or None
        Allowed operator set points; None: any value feasible for the model.
    lockout : float
        Ramp lock-out after a change, plant s; 0: none.
    deadband : float or None
        Smallest optimizer move published, PV units (None: the optimizer's default).
    model : SOPDT or None
        Initial model for both directions, until the controller reports one.
    schedule : list of (t, r) or None
        Timed set points.
    optimizer : str or None
        ``"reactor"``: the reactor's steady-state economic optimum.
    prices : list of (t, product value, coolant cost) or None
        Price schedule for the optimizer.
    resolve_period : float
        Optimizer re-solve period, plant s.
    request_log : str or None
        JSON Lines file of every request.
    mv_limits : (float, float) or None
        The controller's output limits, MV units, when narrower than the plant's range
        (feasibility is judged with the limits the controller plans with).
    status_period : float
        Wall time between supervisor status messages, s.
    """

    loop: str
    pv_range: tuple[float, float] | None = None
    lockout: float = 0.0
    deadband: float | None = None
    model: SOPDT | None = None
    schedule: list | None = None
    optimizer: str | None = None
    prices: list | None = None
    resolve_period: float = 3600.0
    request_log: str | None = None
    mv_limits: tuple[float, float] | None = None
    status_period: float = 1.0


#: Message kinds the supervisor takes in (its rejected counters are by these).
_INPUTS = ("controller_status", "model_update", "pv_sample")


_log = logger("supervisor")


def _build_optimizer(cfg: SupervisorConfig, desc: dict):
    """The reactor optimizer for the plant described by ``desc``."""
    from plant_sim.reactor import CSTRParams, Reactor

    from .optimizer import PriceSchedule, ReactorEconomics, ReactorOptimizer

    if desc["name"] != "reactor":
        raise ConfigError(f"--optimizer reactor needs the reactor plant; loop "
                          f"{cfg.loop!r} runs {desc['name']!r}")
    params = (desc.get("extra") or {}).get("params")
    try:
        reactor = Reactor(mv_min=desc["mv_min"], mv_max=desc["mv_max"],
                          params=CSTRParams(**params) if params else None)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"cannot rebuild the reactor's steady-state model from its "
                          f"description: {e}") from None
    prices = PriceSchedule(cfg.prices) if cfg.prices else None
    kw = {} if cfg.deadband is None else {"deadband": cfg.deadband}
    # The plant's PV at start is the set point in force: an optimum within the dead band
    # of it is not a reason for a transient.
    return ReactorOptimizer(reactor, ReactorEconomics(), prices,
                            period=cfg.resolve_period, current=desc["pv"], **kw)


class SupervisorService:
    """Supervise loop ``cfg.loop`` on an open Zenoh ``session``.

    The subscribers are declared at construction (so no model update is missed while
    the plant is being asked for its description); :meth:`start` then takes the
    description, declares the publisher, the queryable and the liveliness token.
    """

    def __init__(self, session, cfg: SupervisorConfig, request_log: RequestLog,
                 wake: threading.Event | None = None) -> None:
        self.session, self.cfg, self.log = session, cfg, request_log
        loop = self.loop = keys.check_loop(cfg.loop)
        self._lock = threading.Lock()
        # Set when plant time advances; services hosted together share one (run_many).
        self._wake = wake or threading.Event()
        self.ctx = Context(loop, pv_range=cfg.pv_range, lockout=float(cfg.lockout))
        if cfg.model is not None:
            self.ctx.models = {"up": cfg.model, "down": cfg.model}
        self.desc: dict | None = None
        self.sources: list[tuple[str, object]] = []
        # Set-point numbers start from the wall clock in ms (see Ledger).
        self.ledger = Ledger(loop, time.time_ns() // 1_000_000)
        self.rejections = Rejections(_INPUTS, codec.CATEGORIES, _REJECT_LOG_PERIOD)
        self._waiting_said = False
        self._closed = False
        self._start_wall = time.monotonic()
        self._status_seq = 0
        self._pacer = StatusPacer(cfg.status_period, _STATUS_GAP)
        self._said_condition: str | None = None
        self._status_failing = False
        self._pub_status = None
        self._entities = [
            session.declare_subscriber(keys.controller_status(loop), self._on_status),
            session.declare_subscriber(keys.model(loop), self._on_model),
            session.declare_subscriber(keys.pv(loop), self._on_pv)]
        self._pub = self._queryable = self._token = None

    def _say(self, msg: str) -> None:
        _log(f"loop {self.loop}: {msg}")

    # -- start ----------------------------------------------------------------------------

    def start(self, desc: dict) -> None:
        """Take the plant description, build the set-point sources, start serving
        (ConfigError if the configuration does not fit the plant)."""
        cfg = self.cfg
        try:
            lo, hi = operating_limits(desc, cfg.mv_limits, cfg.loop)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        self.desc = desc
        sources = []
        if cfg.schedule:
            from .optimizer import SetpointSchedule
            sources.append(("schedule", SetpointSchedule(cfg.schedule)))
        if cfg.optimizer == "reactor":
            sources.append(("optimizer", _build_optimizer(cfg, desc)))
        with self._lock:
            self.ctx.mv_min, self.ctx.mv_max = lo, hi
            self.sources = sources
        import zenoh

        loop = self.loop
        self._req_key = keys.supervisor_request(loop)
        # Blocking, not Zenoh's default of dropping when the queue is full: an accepted
        # set point must reach the controller (a storm of requests lost 47 of 9,000 on a
        # small queue), and waiting slows the replies down instead.
        self._pub = self.session.declare_publisher(
            keys.setpoint(loop), congestion_control=zenoh.CongestionControl.BLOCK)
        self._pub_status = self.session.declare_publisher(keys.supervisor_status(loop))
        self._queryable = self.session.declare_queryable(self._req_key, self._on_request)
        self._token = self.session.liveliness().declare_token(keys.alive(loop, "supervisor"))
        pu, mu = desc["pv_units"] or "-", desc["mv_units"] or "-"
        model = self.cfg.model
        self._say(f"plant {desc['name']} (PV {desc['pv_name']} [{pu}], MV "
             f"{desc['mv_name']} {lo:g}..{hi:g} [{mu}]); "
             f"PV range {cfg.pv_range or 'any feasible'}; lock-out {cfg.lockout:g} s; "
             f"initial model {model or 'none (waiting for the controller)'}; sources "
             f"{', '.join(o for o, _ in sources) or 'operator only'}")
        self._wake.set()

    # -- inputs (Zenoh threads) -------------------------------------------------------------

    def _reject(self, topic: str, e: WireError) -> None:
        with self._lock:
            line = self.rejections.count(topic, e.category, e.reason, time.monotonic())
            self._pacer.soon()
        self._wake.set()                         # the status says so at once
        if line:
            self._say(line)

    def _decoded(self, kind: str, sample) -> dict | None:
        """The ``kind`` message of ``sample``, or None after counting why not."""
        try:
            return codec.decode(kind, sample.payload.to_bytes(), self.loop)
        except WireError as e:
            self._reject(kind, e)
            return None

    def _on_status(self, sample) -> None:
        msg = self._decoded("controller_status", sample)
        if msg is None:
            return
        with self._lock:
            lines = observe_status(self.ctx, msg)
        for line in lines:
            self._say(line)
        self._wake.set()

    def _on_model(self, sample) -> None:
        msg = self._decoded("model_update", sample)
        if msg is None:
            return
        with self._lock:
            advance(self.ctx, msg["t"])
            line = observe_model(self.ctx, msg["direction"], SOPDT.from_dict(msg["model"]),
                                 f"model_update seq {msg['seq']} ({msg['source']})")
        if line:
            self._say(line)
        self._wake.set()

    def _on_pv(self, sample) -> None:
        msg = self._decoded("pv_sample", sample)
        if msg is None:
            return
        with self._lock:
            advance(self.ctx, msg["t"])
        self._wake.set()

    # -- decisions (under the lock) ----------------------------------------------------------

    def _publish(self, d: Decision, origin: str) -> int | None:
        """Publish accepted decision ``d``; its seq, or None (``d`` turned refused)."""
        msg = self.ledger.setpoint(d, origin, self.ctx.t)
        try:
            self._pub.put(codec.encode("setpoint", msg))
        except Exception as e:
            d.status, d.category = REFUSED, "publish_failed"
            d.reason = f"could not publish the set point: {type(e).__name__}: {e}"
            return None
        self.ctx.last_change_t = self.ctx.t
        return self.ledger.published(msg, self.ctx.t)

    def _account(self, d: Decision, origin: str, seq: int | None) -> None:
        """Count, log to stderr and to the request log."""
        line = self.ledger.decided(d, origin, seq)
        self._pacer.soon()
        self._wake.set()                         # the status says so at once
        self._say(line)
        try:
            self.log.write(record(d, self.loop, origin, t=self.ctx.t, seq=seq))
        except (OSError, ValueError) as e:       # a full disk must not stop the service
            self._say(f"request log write failed: {e}")

    def _on_request(self, query) -> None:
        try:
            payload = query.payload
            data = None if payload is None else payload.to_bytes()
            with self._lock:
                if self._closed:                 # undeclaring does not wait for callbacks
                    d = Decision(REFUSED, "the supervisor is stopping: nothing published",
                                 "stopping")
                    seq = None
                else:
                    d = validate_request(data, self.ctx)
                    seq = self._publish(d, "operator") if d.status == ACCEPTED else None
                    self._account(d, "operator", seq)
                reply = reply_message(d, self.loop, seq=seq, t=self.ctx.t)
            query.reply(self._req_key, codec.encode("setpoint_reply", reply))
        except Exception as e:                   # a bug: still answer, never a hang
            self._say(f"internal error answering a request: {type(e).__name__}: {e}")
            try:
                msg = {"loop": self.loop, "status": INVALID, "category": "internal",
                       "reason": f"internal error: {type(e).__name__}: {e}"[:1000]}
                query.reply(self._req_key, codec.encode("setpoint_reply", msg))
            except Exception:
                pass

    # -- automatic sources (caller's thread) -------------------------------------------------

    def poll(self) -> None:
        """Advance the schedule / optimizer to the current plant time; publish what is
        due and feasible.  Waits (silently after one log line) until plant time, a model
        and a rest point are known, so nothing due is lost to start-up."""
        if not self.sources:
            return
        with self._lock:
            t = self.ctx.t
            ready = (t is not None and bool(self.ctx.models) and self.ctx.rest is not None
                     and self.ctx.busy is None)
        if not ready:
            if not self._waiting_said:
                self._waiting_said = True
                self._say("schedule waiting for plant time, a model and a ready controller")
            return
        for origin, src in self.sources:
            try:
                r = src.update(t)
            except Exception as e:               # e.g. an optimizer failure: keep serving
                self._say(f"{origin} update at t={t:g} s failed: {type(e).__name__}: {e}")
                continue
            if r is None:
                continue
            with self._lock:
                d = check_setpoint(float(r), self.ctx, apply_lockout=False)
                d.source = origin
                seq = self._publish(d, origin) if d.status == ACCEPTED else None
                self._account(d, origin, seq)

    # -- status (caller's thread) -----------------------------------------------------------

    def _condition(self) -> str:
        ctx = self.ctx
        if self._closed:
            return "stopped"
        if self.desc is None or ctx.t is None or not ctx.models or ctx.rest is None:
            return "waiting"
        return "busy" if ctx.busy is not None else "ready"

    def status(self) -> dict:
        """The supervisor_status message now (call with the lock held)."""
        ctx = self.ctx
        until = None
        if ctx.lockout > 0 and ctx.last_change_t is not None:
            end = ctx.last_change_t + ctx.lockout
            if (ctx.t is None or ctx.t < end) and math.isfinite(end):
                until = end
        return {"loop": self.loop, "seq": self._status_seq, "t": ctx.t,
                "wall_time": max(0.0, time.monotonic() - self._start_wall),
                "condition": self._condition(),
                "busy": None if ctx.busy is None else str(ctx.busy)[:200],
                "sources": [o for o, _ in self.sources], "lockout_until": until,
                "last_setpoint": self.ledger.last_setpoint,
                "last_decision": self.ledger.last_decision,
                "counters": dict(self.ledger.counters),
                "rejected": self.rejections.snapshot(),
                "last_reject": self.rejections.last}

    def publish_status(self, now: float | None = None) -> bool:
        """Publish the status now (once the service has started; ``now``: monotonic wall
        s, default the clock); False if the put failed (what it said is then still to
        be said)."""
        if self._pub_status is None:
            return True
        with self._lock:
            msg = self.status()
            # Sent as built: whatever happens from here on is said by the next status.
            self._pacer.sent(time.monotonic() if now is None else now)
        try:
            self._pub_status.put(codec.encode("supervisor_status", msg))
        except Exception as e:                   # the status is not worth stopping for
            with self._lock:
                self._pacer.soon()
                failing, self._status_failing = self._status_failing, True
            if not failing:
                self._say(f"status publish failed: {type(e).__name__}: {e}")
            return False
        with self._lock:
            self._status_seq += 1
            self._said_condition = msg["condition"]
            self._status_failing = False
        return True

    def housekeeping(self, now: float) -> None:
        """Publish the status if it is due (``now``: monotonic wall s): every status
        period, and early (at most every 0.1 s) after a decision, rejected input or a
        change of condition."""
        with self._lock:
            if self._condition() != self._said_condition:
                self._pacer.soon()
            due = self._pacer.due(now)
        if due:
            self.publish_status(now)

    def close(self) -> None:
        """Publish a last status (condition stopped), undeclare everything and say what
        happened."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        # Inputs first, so that nothing is decided after the last status says what was.
        undeclare(self._queryable, *self._entities)
        self.publish_status()                    # under the lock: after any decision
        undeclare(self._pub_status, self._token, self._pub)
        self._pub_status = None
        bad = {k: n for k, v in self.rejections.by_kind.items() if (n := sum(v.values()))}
        self._say(f"stopped: {self.ledger.summary(bad)}")
        self.log.close()



def run_supervisors(services: list[SupervisorService], stop: threading.Event) -> None:
    """Run the schedules / optimizers of ``services`` (one process hosting many loops,
    sharing one wake event) until ``stop`` is set: each is polled when plant time
    advances, at most ~50 times per wall second, and at least every 0.5 s; each
    publishes its status when due (at least every status period, within ~0.5 s)."""
    wakes = {id(s._wake): s._wake for s in services}
    if len(wakes) != 1:
        raise ValueError("services run together must share one wake event")
    (wake,) = wakes.values()
    period = min([0.5] + [s.cfg.status_period for s in services])
    while not stop.is_set():
        wake.wait(period)
        wake.clear()
        if stop.is_set():
            break
        now = time.monotonic()
        for s in services:
            s.poll()
            s.housekeeping(now)
        stop.wait(0.02)
