"""The plant simulator as a Zenoh service: an adapter around its loop logic.

All the process math stays in the plant and every decision in
:class:`~plant_sim.loop.PlantLoop`; this module decodes MV commands (``schemas.keys``:
``ddc/<loop>/mv``), hands them to the loop with the wall-clock time, and encodes and
publishes what the loop returns: PV samples on ``ddc/<loop>/pv``, statuses, the
description queryable.  A plant whose loads wait for set points (``--load step:...``)
also listens on ``ddc/<loop>/setpoint`` and tells the loop of each one.

Clock modes (one sample period ``dt``, simulated s, per run):

``lockstep``
    Publish the PV sample ``seq = n`` at ``t``, wait for the MV command answering
    ``seq = n``, hold it for ``dt``, publish sample ``n + 1``.  The step runs in the MV
    subscriber's callback, so a round trip is one Zenoh delivery each way and nothing
    else.  Commands for any other seq are ignored (``mv_stale``).  The first sample is
    published when a subscriber matches and re-published (``resent``) every
    ``resend_period`` until answered, so a late controller still gets it; so is any
    sample left unanswered that long (it or its answer lost, as when a router dies).
``realtime``
    A wall-clock timer with absolute deadlines ``t0 + k dt / speed`` (no drift), each
    tick applying the latest valid MV received.  A step starting more than one period
    after its deadline is a missed deadline; the largest lateness is reported.

MV timeout (:mod:`plant_sim.mv_watchdog`), on in every clock mode: when no valid MV
arrives for ``mv_timeout`` s of wall time (default realtime ``max(0.5, 3 dt / speed)``,
lockstep 2) the plant goes to the MV of its policy ``on_timeout``: ``fallback`` (the
default: the latest ``fallback`` the controller sent with its commands, its planned
final MV or the PID's steady output; the last MV until one is received), ``hold`` or
``failsafe``; it says so in its status (``condition: mv_timeout``, ``mv_source``) and in
one log line naming the MV and why.  In realtime that MV is applied to the steps that
follow; in lockstep simulated time is frozen (a stall: the plant keeps re-sending the
pending sample and serving its queryable, its status says ``waiting_for_mv``) and the
answer to the pending sample resumes it.  A payload that is not a valid ``mv_command`` for this
loop is counted by reason and never applied; an MV beyond the limits is clipped by the
plant and flagged.
"""
from __future__ import annotations

import heapq
import threading
import time
import uuid

from runtime.reporting import Rejections, StatusPacer, logger
from runtime.session import undeclare
from schemas import codec, keys
from schemas.codec import WireError

from .base import Plant
from .config import PlantServiceConfig
from .loop import PlantLoop

__all__ = ["PlantService", "run_plants"]

_say = logger("plant_sim")


def _matching(publisher) -> bool:
    """Whether a subscriber matches ``publisher`` (zenoh-python 1.x returns a
    MatchingStatus object, not a bool, whatever its stubs say)."""
    ms = publisher.matching_status
    return bool(getattr(ms, "matching", ms))


class PlantService:
    """Serve ``plant`` on a Zenoh ``session`` as configured by ``cfg``.

    Parameters
    ----------
    plant : Plant
        At rest with the MV at ``mv0`` and ``t = 0`` (owned by the service from now on).
    session : zenoh.Session
        Open session; the service declares its entities on it and undeclares them in
        :meth:`close` (the session itself is the caller's).
    cfg : PlantServiceConfig
    mv0 : float
        The MV the plant rests at, MV units: in force until the first valid command.
    seed, noise_sd : optional
        Reported in the description only.

    The Zenoh callbacks (MV commands, description queries) and the thread running
    :func:`run_plants` share the loop under one lock.
    """

    def __init__(self, plant: Plant, session, cfg: PlantServiceConfig, mv0: float, *,
                 noise_sd: float = 0.0, seed: int | None = None) -> None:
        self.cfg = cfg
        # No minimum gap between statuses: a change of condition goes out at the next
        # housekeeping, as it always has.
        self._loop = PlantLoop(plant, cfg, mv0, time.monotonic(),
                               rejections=Rejections(("mv_command",), codec.CATEGORIES),
                               pacer=StatusPacer(cfg.status_period, min_gap=0.0),
                               noise_sd=noise_sd, seed=seed, run=uuid.uuid4().hex[:12])
        self._lock = threading.Lock()
        self._fatal: str | None = None
        self._closed = False
        loop = cfg.loop
        self._write_pv = codec.pv_sample_encoder(loop)
        self._describe_key = keys.plant_describe(loop)
        self._pub_pv = session.declare_publisher(keys.pv(loop))
        self._pub_status = session.declare_publisher(keys.plant_status(loop))
        self._sub_mv = session.declare_subscriber(keys.mv(loop), self._on_mv)
        self._queryable = session.declare_queryable(self._describe_key, self._on_describe)
        self._token = session.liveliness().declare_token(keys.alive(loop, "plant"))
        self._sub_sp = (session.declare_subscriber(keys.setpoint(loop), self._on_setpoint)
                        if self._loop.wants_setpoints else None)

    # -- what run_plants reads ------------------------------------------------------------

    @property
    def counters(self) -> dict[str, int]:
        """The status counters now (totals since start)."""
        with self._lock:
            return self._loop.counters()

    @property
    def fatal(self) -> str | None:
        """Why the service stopped by itself on an error, or None."""
        return self._fatal

    @property
    def finished(self) -> bool:
        """Ran to its duration or failed: nothing more to do."""
        return self._loop.finished

    @property
    def realtime(self) -> bool:
        """Whether it steps at deadlines (else in its MV callback)."""
        return not self.cfg.lockstep

    @property
    def deadline(self) -> float:
        """Realtime: when the next step is due, monotonic wall s."""
        return self._loop.deadlines.deadline

    @property
    def housekeeping_period(self) -> float:
        """Wall time between two :meth:`housekeeping` calls, s: short against every
        period it serves."""
        c = self.cfg
        return min(0.05, c.resend_period / 2, c.mv_timeout / 4, c.status_period / 2)

    # -- Zenoh callbacks ------------------------------------------------------------------

    def _on_mv(self, sample) -> None:
        try:
            data = sample.payload.to_bytes()
            try:
                msg = codec.decode("mv_command", data, self.cfg.loop)
            except WireError as e:
                with self._lock:
                    self._loop.reject(e.category, e.reason, time.monotonic())
                return
            with self._lock:
                self._put_pv(self._loop.take(msg, time.monotonic()))
        except Exception as e:          # a bug, or the plant failed: stop, say why
            self.fail(f"MV handling failed: {type(e).__name__}: {e}")

    def _on_setpoint(self, sample) -> None:
        try:
            msg = codec.decode("setpoint", sample.payload.to_bytes(), self.cfg.loop)
        except WireError:
            return          # not the plant's input: the controller counts and refuses it
        try:
            with self._lock:
                self._loop.setpoint(msg["seq"])
        except Exception as e:          # a bug, or the plant failed: stop, say why
            self.fail(f"set-point handling failed: {type(e).__name__}: {e}")

    def _on_describe(self, query) -> None:
        try:
            with self._lock:
                msg = self._loop.description()
            query.reply(self._describe_key, codec.encode("plant_description", msg))
        except Exception as e:          # the queryable must keep answering something
            try:
                query.reply_err(f"describe failed: {type(e).__name__}: {e}")
            except Exception:
                pass

    def _put_pv(self, sample: tuple | None) -> None:
        if sample is not None:
            self._pub_pv.put(self._write_pv(*sample))

    # -- driven by run_plants -------------------------------------------------------------

    def begin(self, now: float, phase: float = 0.0) -> None:
        """Start the clock at wall time ``now``; realtime ticks fall at ``now + phase +
        k period`` (``phase``: a fraction of the period)."""
        with self._lock:
            self._put_pv(self._loop.begin(now, phase))

    def housekeeping(self, now: float) -> None:
        """MV timeout, lockstep (re-)sends and the status when due, at ``now``."""
        with self._lock:
            said = self._watch(now)
            due = self._loop.pacer.due(now)
        if said:
            _say(said)
        if due:
            self.publish_status(now)

    def tick(self, now: float) -> None:
        """The realtime step due at :attr:`deadline` (``now`` >= it)."""
        with self._lock:
            said = self._watch(now)
            try:
                self._put_pv(self._loop.tick(now))
            except Exception as e:
                self.fail(f"step failed: {type(e).__name__}: {e}")
            due = self._loop.pacer.due(now)
        if said:
            _say(said)
        if due:
            self.publish_status(now)

    def _watch(self, now: float) -> str | None:
        # Under the lock; the timeout's log line, if it fired, is said after it.
        # Matching is asked of Zenoh only while waiting for an answer.
        loop = self._loop
        said = loop.watch(now)
        if loop.awaiting_answer:
            self._put_pv(loop.offer(now, _matching(self._pub_pv)))
        else:
            self._put_pv(loop.overdue(now))
        return said

    def publish_status(self, now: float | None = None) -> None:
        """Publish the plant status (paced from ``now``, default the time it is built)."""
        with self._lock:
            wall = time.monotonic()
            msg = self._loop.status(wall)
            self._loop.status_sent(wall if now is None else now)
        self._pub_status.put(codec.encode("plant_status", msg))

    def fail(self, reason: str) -> None:
        """Stop this loop on an error (``reason``), saying so once on stderr."""
        if self._fatal is None:
            self._fatal = reason
            _say(f"error: loop {self.cfg.loop}: {reason}; this loop stops")
        self._loop.stop(finished=True)

    def close(self) -> None:
        """Publish a last status (condition stopped) and undeclare everything."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._loop.stop()
        try:
            self.publish_status()
        except Exception:               # the session may already be closing
            pass
        undeclare(self._token, self._sub_mv, self._queryable, self._pub_pv,
                  self._pub_status, self._sub_sp)


def _guarded(s: PlantService, action, *args) -> None:
    """``action(*args)``; one loop's failure (a plant error, a publish that fails) stops
    that loop only, with a last status saying so."""
    try:
        action(*args)
    except Exception as e:
        s.fail(f"{getattr(action, '__name__', 'service')} failed: {type(e).__name__}: {e}")
        try:
            s.publish_status()          # condition stopped: say so once
        except Exception:
            pass


def _begin(services: list[PlantService], now: float) -> list:
    """Start every clock at ``now``, plant ``i`` of ``n`` phased ``i / n`` of a period;
    the heap of realtime deadlines ``(deadline, i)``."""
    n = len(services)
    for i, s in enumerate(services):
        _guarded(s, s.begin, now, i / n)
    heap = [(s.deadline, i) for i, s in enumerate(services)
            if s.realtime and not s.finished]
    heapq.heapify(heap)
    return heap


def _housekeeping(services: list[PlantService], now: float) -> bool:
    """Housekeeping of every unfinished service at ``now``; False when all have
    finished."""
    if all(s.finished for s in services):
        return False
    for s in services:
        if not s.finished:
            _guarded(s, s.housekeeping, now)
    return True


def _step_earliest(services: list[PlantService], heap: list, now: float) -> None:
    """Step the realtime plant whose deadline is earliest (due by ``now``)."""
    _, i = heapq.heappop(heap)
    s = services[i]
    if not s.finished:
        _guarded(s, s.tick, now)
        heapq.heappush(heap, (s.deadline, i))


def run_plants(services: list[PlantService], stop: threading.Event) -> None:
    """Serve every plant of ``services`` from this one thread until ``stop`` is set or
    every one has finished (duration reached, or a fatal error of its own: the others
    carry on; a failed loop's last status says ``stopped`` when it is closed).

    Lockstep plants step in their MV callbacks; here they only get their housekeeping
    (watchdog, re-sends, status).  Realtime plants step at absolute deadlines, earliest
    first; plant ``i`` of ``n`` is phased ``i / n`` of a period after the first, so a
    host of many loops spreads its steps (and its controllers' answers) over the period
    instead of bursting them at one instant.
    """
    now = time.monotonic()
    heap = _begin(services, now)
    tick = min(s.housekeeping_period for s in services)
    next_house = now
    while not stop.is_set():
        now = time.monotonic()
        if now >= next_house:
            if not _housekeeping(services, now):
                break
            next_house = now + tick
        if heap and now >= heap[0][0]:
            _step_earliest(services, heap, now)
            continue
        wake = min(next_house, heap[0][0]) if heap else next_house
        if wake > now:
            stop.wait(wake - now)
