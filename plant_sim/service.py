"""The plant simulator as a Zenoh service: a thin adapter around one :class:`Plant`.

All the process math stays in the plant; this module only moves PV samples and MV
commands (``schemas.keys``: ``ddc/<loop>/pv``, ``ddc/<loop>/mv``), keeps the clock and
counts what went wrong.

Clock modes (one sample period ``dt``, simulated s, per run):

``lockstep``
    Publish the PV sample ``seq = n`` at ``t``, wait for the MV command answering
    ``seq = n``, hold it for ``dt``, publish sample ``n + 1``.  The step runs in the MV
    subscriber's callback, so a round trip is one Zenoh delivery each way and nothing
    else.  Commands for any other seq are ignored (``mv_stale``).  The first sample is
    published when a subscriber matches and re-published (``resent``) every
    ``resend_period`` until answered, so a late controller still gets it.
``realtime``
    A wall-clock timer with absolute deadlines ``t0 + k dt / speed`` (no drift), each
    tick applying the latest valid MV received.  A step starting more than one period
    after its deadline is a missed deadline; the largest lateness is reported.

MV timeout: when no valid MV arrives for ``mv_timeout`` s of wall time the plant holds
the last MV, or takes ``failsafe`` when one is configured, and says so in its status
(``condition: mv_timeout``).  In realtime the held/fail-safe MV is applied to the steps
that follow; in lockstep simulated time is frozen (a stall: the plant keeps re-sending
the pending sample and serving its queryable) and the answer to the pending sample
resumes it.  A payload that is not a valid ``mv_command`` for this loop is counted by
reason and never applied; an MV beyond the limits is clipped by the plant and flagged.
"""
from __future__ import annotations

import bisect
import heapq
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from schemas import codec, keys
from schemas.codec import WireError
from runtime.session import undeclare

from .base import Plant

__all__ = ["ServiceConfig", "PlantService", "run_plants", "LOCKSTEP", "REALTIME"]

LOCKSTEP, REALTIME = "lockstep", "realtime"
WAITING, RUNNING, MV_TIMEOUT, STOPPED = "waiting", "running", "mv_timeout", "stopped"
#: Realtime steps over which the lateness and MV-latency percentiles are reported.
LATENCY_WINDOW = 1024
#: Upper edges (wall s) of the lateness and MV-latency histograms in the plant status;
#: the last bin takes everything above the one before.  Counts are totals since start,
#: so the distribution over any interval is the difference of two statuses.
LATENCY_BINS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, math.inf)

# Fields of the plant's describe() that the description carries at top level.
_BASE_FIELDS = {"name", "pv_name", "pv_units", "mv_name", "mv_units", "mv_min", "mv_max",
                "t", "noise_sd"}


@dataclass
class ServiceConfig:
    """How the service runs a plant (wall times in s, simulated times in s).

    Attributes
    ----------
    loop : str
        Loop name (the ``<loop>`` of every key).
    mode : str
        ``lockstep`` or ``realtime``.
    dt : float
        Sample period, simulated s.
    speed : float
        Realtime only: simulated s per wall s.
    mv_timeout : float
        Wall time without a valid MV before the hold / fail-safe, s.
    failsafe : float or None
        MV to go to on a timeout (MV units); None holds the last MV.
    duration : float or None
        Stop after the sample at this simulated time; None runs until stopped.
    status_period : float
        Wall time between plant status messages, s.
    resend_period : float
        Lockstep: wall time between re-sends of an unanswered sample, s.
    """

    loop: str
    mode: str = LOCKSTEP
    dt: float = 0.01
    speed: float = 1.0
    mv_timeout: float = 2.0
    failsafe: float | None = None
    duration: float | None = None
    status_period: float = 1.0
    resend_period: float = 0.2

    def __post_init__(self) -> None:
        keys.check_loop(self.loop)
        if self.mode not in (LOCKSTEP, REALTIME):
            raise ValueError(f"mode must be {LOCKSTEP} or {REALTIME} (got {self.mode!r})")
        for name in ("dt", "speed", "mv_timeout", "status_period", "resend_period"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0 (got {v!r})")
        if self.duration is not None and not (math.isfinite(self.duration)
                                              and self.duration > 0):
            raise ValueError(f"duration must be finite and > 0 (got {self.duration!r})")
        if self.failsafe is not None and not math.isfinite(self.failsafe):
            raise ValueError(f"failsafe must be finite (got {self.failsafe!r})")


def _jsonable(v):
    """Plain JSON data from a describe() value (numpy, tuples; non-finite -> None)."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if v is None or isinstance(v, str):
        return v
    return str(v)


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
    cfg : ServiceConfig
    mv0 : float
        The MV the plant rests at, MV units: in force until the first valid command.
    seed, noise_sd : optional
        Reported in the description only.
    """

    def __init__(self, plant: Plant, session, cfg: ServiceConfig, mv0: float, *,
                 noise_sd: float = 0.0, seed: int | None = None) -> None:
        self.plant, self.session, self.cfg = plant, session, cfg
        self.noise_sd, self.seed = float(noise_sd), seed
        self._lo, self._hi = float(plant.mv_min), float(plant.mv_max)
        self._dt = float(cfg.dt)
        self._lockstep = cfg.mode == LOCKSTEP
        self._lock = threading.Lock()
        self._finished = threading.Event()
        self._done = False              # finished or closing: take no more MVs
        self._fatal: str | None = None
        self._closed = False
        d = cfg.duration
        # The sample at (about) the duration is the last one.
        self._t_end = math.inf if d is None else d - 1e-9 * max(1.0, d)
        # Clock and MV state.
        self._seq = 0
        self._t = float(plant.t)
        self._pv = float(plant.pv)
        self._mv = min(max(float(mv0), self._lo), self._hi)
        self._mv_source = "initial"
        self._last_cmd = self._mv       # latest valid command (realtime), MV units
        self._cmd_seq = -1              # its seq
        self._saturated = False
        self._applied = self._mv        # MV held over the step that ended at _t
        self._condition = WAITING
        self._start_wall = time.monotonic()
        self._last_mv_wall: float | None = None
        self._sent_wall = self._start_wall
        self._matching = False
        self._first_sent = False
        self._status_soon = True
        self._max_late = 0.0
        # Realtime: lateness of the recent steps after their deadlines, and the latency
        # of the MVs answering in time (sample published -> MV received), wall s.
        self._lateness: deque = deque(maxlen=LATENCY_WINDOW)
        self._latency: deque = deque(maxlen=LATENCY_WINDOW)
        self._late_hist = [0] * len(LATENCY_BINS)
        self._latency_hist = [0] * len(LATENCY_BINS)
        self._next_status = self._start_wall
        self.counters = dict.fromkeys(
            ("samples", "resent", "mv_received", "mv_accepted", "mv_stale", "saturated",
             "timeouts", "stalls", "missed_deadlines", "mv_late"), 0)
        self.rejected = dict.fromkeys(codec.CATEGORIES, 0)
        self._last_reject: str | None = None
        self._status_seq = 0
        # Wire.
        loop = cfg.loop
        self._write_pv = codec.pv_sample_encoder(loop)
        self._describe_key = keys.plant_describe(loop)
        self._pub_pv = session.declare_publisher(keys.pv(loop))
        self._pub_status = session.declare_publisher(keys.plant_status(loop))
        self._sub_mv = session.declare_subscriber(keys.mv(loop), self._on_mv)
        self._queryable = session.declare_queryable(self._describe_key, self._on_describe)
        self._token = session.liveliness().declare_token(keys.alive(loop, "plant"))

    # -- MV input (Zenoh callback thread) -------------------------------------------------

    def _on_mv(self, sample) -> None:
        try:
            data = sample.payload.to_bytes()
            try:
                msg = codec.decode("mv_command", data, self.cfg.loop)
            except WireError as e:
                with self._lock:
                    self.counters["mv_received"] += 1
                    self.rejected[e.category] += 1
                    self._last_reject = e.reason[:300]
                return
            with self._lock:
                self.counters["mv_received"] += 1
                if self._done:
                    self.counters["mv_stale"] += 1
                elif self._lockstep:
                    self._take_lockstep(msg)
                else:
                    self._take_realtime(msg)
        except Exception as e:          # a bug, or the plant failed: stop, say why
            self._fail(f"MV handling failed: {type(e).__name__}: {e}")

    def _take_lockstep(self, msg: dict) -> None:
        if msg["seq"] != self._seq:
            self.counters["mv_stale"] += 1
            return
        self.counters["mv_accepted"] += 1
        self._last_mv_wall = now = time.monotonic()
        self._mv_source = "controller"
        self._step(msg["mv"], now)
        if self._condition != RUNNING:
            self._condition = RUNNING
            self._status_soon = True

    def _take_realtime(self, msg: dict) -> None:
        seq = msg["seq"]
        if not self._cmd_seq < seq <= self._seq:
            self.counters["mv_stale"] += 1
            return
        self.counters["mv_accepted"] += 1
        self._cmd_seq, self._last_cmd = seq, msg["mv"]
        self._last_mv_wall = now = time.monotonic()
        if seq == self._seq:
            lat = now - self._sent_wall
            self._latency.append(lat)
            self._latency_hist[bisect.bisect_left(LATENCY_BINS, lat)] += 1
        else:                               # the next sample had gone out already
            self.counters["mv_late"] += 1
        self._mv_source = "controller"     # in force from the next tick
        if self._condition != RUNNING:
            self._condition = RUNNING
            self._status_soon = True

    # -- the step (under the lock) --------------------------------------------------------

    def _step(self, mv: float, now: float) -> None:
        """Hold ``mv`` for dt, publish the next sample (``now``: monotonic wall s)."""
        pv = self.plant.step(self._dt, mv)
        if not math.isfinite(pv):           # never published, never stored
            raise ValueError(f"the plant produced a non-finite PV ({pv!r})")
        sat = self._saturated = self.plant.saturated
        applied = self._mv = self._applied = min(max(mv, self._lo), self._hi)
        self._seq += 1
        self._t = t = self.plant.t
        self._pv = pv
        if sat:
            self.counters["saturated"] += 1
        self._pub_pv.put(self._write_pv(self._seq, t, pv, applied, sat))
        self.counters["samples"] += 1
        self._sent_wall = now
        if t >= self._t_end:
            self._done = True
            self._finished.set()

    def _resend(self, now: float) -> None:
        # The same sample as first sent (the MV in force may have changed since).
        self._pub_pv.put(self._write_pv(self._seq, self._t, self._pv,
                                        self._applied if self._seq else None,
                                        self._saturated if self._seq else None, True))
        self.counters["resent"] += 1
        self._sent_wall = now

    # -- watchdog (main thread, under the lock) -------------------------------------------

    def _watch(self, now: float) -> None:
        cfg = self.cfg
        last = self._last_mv_wall
        if self._condition == RUNNING and last is not None and now - last > cfg.mv_timeout:
            self._condition = MV_TIMEOUT
            self.counters["timeouts"] += 1
            if self._lockstep:
                self.counters["stalls"] += 1
            if cfg.failsafe is not None:
                self._mv_source = "failsafe"
                self._mv = self._last_cmd = min(max(cfg.failsafe, self._lo), self._hi)
            else:
                self._mv_source = "hold"
            self._status_soon = True
        if self._lockstep and self._condition != RUNNING and not self._finished.is_set():
            # Waiting for an answer: (re-)send the pending sample when a subscriber
            # appears and every resend_period, so a late or restarted controller gets it.
            matching = _matching(self._pub_pv)
            if not self._first_sent:
                if matching:
                    self._pub_pv.put(self._write_pv(0, self._t, self._pv))
                    self.counters["samples"] += 1
                    self._sent_wall = now
                    self._first_sent = True
            elif (matching and not self._matching) or now - self._sent_wall >= cfg.resend_period:
                self._resend(now)
            self._matching = matching

    # -- status and description -----------------------------------------------------------

    def status(self) -> dict:
        """The plant_status message now (call with the lock held or from one thread)."""
        now = time.monotonic()
        msg = {"loop": self.cfg.loop, "seq": self._status_seq, "t": self._t,
               "plant": self.plant.name, "mode": self.cfg.mode,
               "condition": STOPPED if self._closed else self._condition,
               "mv": self._mv, "mv_source": self._mv_source, "pv": self._pv,
               "last_mv_age": None if self._last_mv_wall is None
               else max(0.0, now - self._last_mv_wall),
               "wall_time": max(0.0, now - self._start_wall),
               "counters": dict(self.counters), "rejected": dict(self.rejected),
               "last_reject": self._last_reject}
        if not self._lockstep:
            msg["speed"] = float(self.cfg.speed)
            msg["max_lateness"] = self._max_late
            msg["lateness_hist"] = list(self._late_hist)
            msg["mv_latency_hist"] = list(self._latency_hist)
            for name, window in (("lateness_p99", self._lateness),
                                 ("mv_latency_p99", self._latency)):
                if window:
                    msg[name] = float(np.percentile(np.fromiter(window, float, len(window)), 99))
        return msg

    def description(self) -> dict:
        """The plant_description message now."""
        p, cfg = self.plant, self.cfg
        d = p.describe()
        extra = {k: _jsonable(v) for k, v in d.items() if k not in _BASE_FIELDS}
        return {"loop": cfg.loop, "name": p.name, "pv_name": p.pv_name,
                "pv_units": p.pv_units, "mv_name": p.mv_name, "mv_units": p.mv_units,
                "mv_min": self._lo, "mv_max": self._hi, "dt": self._dt, "mode": cfg.mode,
                "speed": None if self._lockstep else float(cfg.speed),
                "mv_timeout": float(cfg.mv_timeout), "failsafe": cfg.failsafe,
                "noise_sd": self.noise_sd, "seed": self.seed, "t": self._t,
                "seq": self._seq, "condition": STOPPED if self._closed else self._condition,
                "state": _jsonable(np.asarray(p.state, dtype=float).ravel()),
                "pv": self._pv, "mv": self._mv, "extra": extra}

    def _on_describe(self, query) -> None:
        try:
            with self._lock:
                msg = self.description()
            query.reply(self._describe_key, codec.encode("plant_description", msg))
        except Exception as e:          # the queryable must keep answering something
            try:
                query.reply_err(f"describe failed: {type(e).__name__}: {e}")
            except Exception:
                pass

    def publish_status(self) -> None:
        with self._lock:
            msg = self.status()
            self._status_seq += 1
            self._status_soon = False
        self._pub_status.put(codec.encode("plant_status", msg))

    # -- running --------------------------------------------------------------------------

    def _fail(self, reason: str) -> None:
        if self._fatal is None:
            self._fatal = reason
            print(f"plant_sim: error: loop {self.cfg.loop}: {reason}; this loop stops",
                  file=sys.stderr, flush=True)
        self._done = True
        self._condition = STOPPED
        self._status_soon = True
        self._finished.set()

    @property
    def fatal(self) -> str | None:
        """Why the service stopped by itself on an error, or None."""
        return self._fatal

    def _tick(self) -> float:
        c = self.cfg
        return min(0.05, c.resend_period / 2, c.mv_timeout / 4, c.status_period / 2)

    def _housekeeping(self, now: float) -> None:
        with self._lock:
            self._watch(now)
            due = self._status_soon or now >= self._next_status
        if due:
            self.publish_status()
            self._next_status = now + self.cfg.status_period

    def _begin(self, now: float, phase: float = 0.0) -> None:
        """Start the clock at wall time ``now``; realtime ticks fall at ``now + phase +
        k period`` (``phase``: a fraction of the period)."""
        self._status_soon = True
        self._start_wall = self._next_status = now
        self._period = self._dt / self.cfg.speed
        self._t0 = now + phase * self._period
        self._k = 1
        if not self._lockstep:
            with self._lock:
                self._pub_pv.put(self._write_pv(0, self._t, self._pv))
                self.counters["samples"] += 1
                self._sent_wall = now

    @property
    def _deadline(self) -> float:
        return self._t0 + self._k * self._period

    def _tick_realtime(self, now: float) -> None:
        """The realtime step due at :attr:`_deadline` (``now`` >= it)."""
        late = now - self._deadline
        with self._lock:
            self._watch(now)
            if late > self._period:
                self.counters["missed_deadlines"] += 1
            if late > self._max_late:
                self._max_late = late
            self._lateness.append(late)
            self._late_hist[bisect.bisect_left(LATENCY_BINS, late)] += 1
            try:
                self._step(self._last_cmd, now)
            except Exception as e:
                self._fail(f"step failed: {type(e).__name__}: {e}")
            due = self._status_soon or now >= self._next_status
        self._k += 1
        if due:
            self.publish_status()
            self._next_status = now + self.cfg.status_period

    def close(self) -> None:
        """Publish a last status (condition stopped) and undeclare everything."""
        with self._lock:
            if self._closed:
                return
            self._closed = self._done = True
        try:
            self.publish_status()
        except Exception:               # the session may already be closing
            pass
        undeclare(self._token, self._sub_mv, self._queryable, self._pub_pv,
                  self._pub_status)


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
    def guarded(s: PlantService, action, *args) -> None:
        # One loop's failure (a plant error, a publish that fails) stops that loop only.
        try:
            action(*args)
        except Exception as e:
            s._fail(f"{getattr(action, '__name__', 'service')} failed: {type(e).__name__}: {e}")
            try:
                s.publish_status()          # condition stopped: say so once
            except Exception:
                pass

    now = time.monotonic()
    n = len(services)
    for i, s in enumerate(services):
        guarded(s, s._begin, now, i / n)
    heap = [(s._deadline, i) for i, s in enumerate(services)
            if not s._lockstep and not s._finished.is_set()]
    heapq.heapify(heap)
    tick = min(s._tick() for s in services)
    next_house = now
    while not stop.is_set():
        now = time.monotonic()
        if now >= next_house:
            if all(s._finished.is_set() for s in services):
                break
            for s in services:
                if not s._finished.is_set():
                    guarded(s, s._housekeeping, now)
            next_house = now + tick
        if heap and now >= heap[0][0]:
            _, i = heapq.heappop(heap)
            s = services[i]
            if not s._finished.is_set():
                guarded(s, s._tick_realtime, now)
                heapq.heappush(heap, (s._deadline, i))
            continue
        wake = min(next_house, heap[0][0]) if heap else next_house
        if wake > now:
            stop.wait(wake - now)
