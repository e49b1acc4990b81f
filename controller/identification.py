"""The ``--identify`` step test as a state machine: from rest, an open-loop MV step, its
fit, and the way back to the pre-test PV.

Phases (:class:`Phase`)::

    PREROLL -> STEP -> FITTING -> KNOWN                    step_return "optimal"
                               -> STEP_BACK -> FITTING_BACK -> KNOWN    "step"
    any phase but KNOWN -> FAILED                           no model (set points refused)

With ``step_return`` ``optimal`` the loop goes back by a minimum-time change planned
with the model just identified (itself refitted like any change).  With ``step`` the MV
is stepped back open loop and held until settled: a second step test that identifies
the other direction, for a plant whose dynamics differ by direction so much that a
minimum-time move on one direction's model could overshoot badly; with
``per_direction`` its model is adopted for the direction the PV moved.

A plant restart starts identification over (``PREROLL``); a fit still running for the
old one is recognised by its :class:`Ticket` and dropped.  A fail-safe trip ends it:
with the first model known that model stays, else identification fails (a new step
test from the fail-safe jump would start from a PV still moving and fit nonsense, a
gain of the wrong sign).

Progress (:meth:`Identification.progress`, the status's ``identification``): the phase,
the plant time into it, how long it is expected to take and how long until set points are
taken.  The step test ends when settled (the mode logic's rule, between :data:`STEP_MIN`
and :data:`STEP_MAX` sample periods), so its length is estimated from the response so far
(:func:`expected_step`, on the PV the service shows it at each status): the increments of
the PV over the last two thirds of the elapsed time give the slowest time constant, and
the first time the settling rule holds on that exponential is the expected end; unknown
until the response bends (dead time, an S-shaped start).  The fit itself takes wall
time, not plant time; a step back is expected to take as long as the first step.

Pure logic: the mode logic it drives (:class:`controller.modes.TimeOptimalController`)
is passed in, the fits are made elsewhere (:mod:`controller.learning`), and the events
it returns are published by the service.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

__all__ = ["Phase", "Ticket", "Identification", "STEP_MIN", "STEP_MAX", "expected_step",
           "progress_text"]

#: Step test duration bounds, in sample periods: at least long enough that noise alone
#: cannot look settled, at most long enough for any plant sampled at T/100 or faster.
STEP_MIN, STEP_MAX = 200, 20000


class Phase(StrEnum):
    """Where identification stands."""

    PREROLL = "preroll"             #: at rest in MANUAL, before the step
    STEP = "step"                   #: the step test runs
    FITTING = "fitting"             #: its record is being fitted
    STEP_BACK = "step_back"         #: the step back runs (the first model adopted)
    FITTING_BACK = "fitting_back"   #: its record is being fitted
    KNOWN = "known"                 #: a model is known: set points are taken
    FAILED = "failed"               #: no model: set points are refused


#: The phases while identification runs (set points are refused) ...
IDENTIFYING = frozenset({Phase.PREROLL, Phase.STEP, Phase.FITTING, Phase.STEP_BACK,
                         Phase.FITTING_BACK})
#: ... and those of them in which the first step's model is already adopted.
FIRST_KNOWN = frozenset({Phase.STEP_BACK, Phase.FITTING_BACK})


@dataclass(frozen=True)
class Ticket:
    """The fit of one step test: its phase and the identification it belongs to."""

    phase: Phase
    generation: int


class Identification:
    """The step test of one loop (see the module docstring).

    Parameters
    ----------
    enabled : bool
        Identify at start (``--identify``); False: the model is known from the start.
    dt : float
        Sample period, s.
    mv_min, mv_max : float
        The controller's MV limits (the step is a fraction of their span).
    step_size : float
        The MV step as a fraction of the MV span.
    step_direction : {"mid", "up", "down"}
        Its sign: towards mid-range, up or down.
    step_return : {"optimal", "step"}
        How the PV goes back to the pre-test PV (module docstring).
    per_direction : bool
        Whether the step back's model is adopted for its direction.
    say : callable, optional
        ``say(text)``: one log line per decision.
    preroll : int
        Samples at rest before the step (the recorder's pre-roll), for the progress.
    speed : float or None
        The plant's realtime speed (plant s per wall s) for the progress's wall times;
        None in lockstep or unknown.
    """

    def __init__(self, enabled: bool, *, dt: float, mv_min: float, mv_max: float,
                 step_size: float = 0.1, step_direction: str = "mid",
                 step_return: str = "optimal", per_direction: bool = False,
                 say=None, preroll: int = 20, speed: float | None = None) -> None:
        self.phase = Phase.PREROLL if enabled else Phase.KNOWN
        self.generation = 0
        self.dt, self.mv_min, self.mv_max = float(dt), float(mv_min), float(mv_max)
        self.step_size, self.step_direction = float(step_size), step_direction
        self.step_return, self.per_direction = step_return, bool(per_direction)
        self._say = say or (lambda text: None)
        self._c0: float | None = None       # the pre-test PV (step_return "step")
        self._first = None                  # the first step's model (step_return "step")
        self.preroll, self.speed = int(preroll), speed
        self._since: float | None = None    # plant time the phase began (progress)
        self._seen: tuple | None = None     # (phase, generation) _since belongs to
        self._points: list[tuple[float, float]] = []   # (t, pv) of the step under way
        self._first_len: float | None = None           # the first step's length, s
        self._est: tuple | None = None      # (the step's first point, elapsed, estimate)

    # -- what the service asks ----------------------------------------------------------

    @property
    def identifying(self) -> bool:
        """Whether identification runs (the status's ``identifying``)."""
        return self.phase in IDENTIFYING

    @property
    def models_known(self) -> bool:
        """Whether the mode logic's models are real ones, not the placeholder."""
        return self.phase is Phase.KNOWN or self.phase in FIRST_KNOWN

    @property
    def refusal(self) -> str | None:
        """Why a set point is refused now, or None when set points are taken."""
        if self.phase is Phase.KNOWN:
            return None
        if self.phase is Phase.FAILED:
            return "no model: identification failed"
        return "identifying the initial model (step test): set points are refused"

    def hold(self, ctl, mv0: float) -> None:
        """A new mode logic ``ctl``: until a model is known it holds ``mv0`` in MANUAL."""
        if self.phase is not Phase.KNOWN:
            ctl.set_manual(mv0)

    def due(self, preroll_full: bool) -> bool:
        """Whether the step test is to start now (a whole pre-roll seen at rest)."""
        return self.phase is Phase.PREROLL and preroll_full

    # -- the steps ----------------------------------------------------------------------

    def start(self, ctl, dm: float | None = None) -> dict:
        """Start the step test on ``ctl`` (``dm`` given, MV units: the step back);
        returns its ``step_test_started`` event."""
        back = dm is not None
        if not back:
            dm = self._sign(ctl.mv) * self.step_size * (self.mv_max - self.mv_min)
        ctl.start_step_test(dm, STEP_MAX * self.dt, STEP_MIN * self.dt)
        self.phase = Phase.STEP_BACK if back else Phase.STEP
        self._points = [(ctl.t, ctl.pv)]
        return {"kind": "step_test_started", "t": ctl.t, "dm": dm, "m0": ctl.mv,
                "c0": ctl.pv}

    def _sign(self, mv: float) -> float:
        mid = 0.5 * (self.mv_max + self.mv_min)
        return {"up": 1.0, "down": -1.0}.get(self.step_direction, 1.0 if mv <= mid else -1.0)

    def fitting(self, ev: dict) -> tuple[Ticket, float]:
        """The step test ``ev`` (``step_test_done``) goes to its fit: its ticket, and
        the PV the loop is to end up at (the pre-test PV)."""
        back = self.phase is Phase.STEP_BACK
        if not back and ev.get("t") is not None and self._points:
            self._first_len = ev["t"] - self._points[0][0]
        self.phase = Phase.FITTING_BACK if back else Phase.FITTING
        return Ticket(self.phase, self.generation), self._c0 if back else ev["c0"]

    def current(self, ticket: Ticket) -> bool:
        """Whether the fit of ``ticket`` still counts (identification not started over)."""
        return (self.phase, self.generation) == (ticket.phase, ticket.generation)

    def record_lost(self, ctl, ev: dict) -> list[dict]:
        """The step test's file failed (nothing to fit): after the step back regulate
        at the pre-test PV with the first model; after the first step fail, holding
        the pre-test MV.  Returns the events to publish."""
        if self.phase is Phase.STEP_BACK:
            return self.regulate(ctl, "the step back's file failed")
        self.phase = Phase.FAILED
        ctl.set_manual(ev["m0"])
        return []

    def identified(self, ctl, ev: dict, model, why: str) -> tuple[bool, str]:
        """The first step's fit gave ``model`` (None: no usable model; ``why``: the
        adoption reason).  Returns ``(adopted, reason)``."""
        if model is None:
            self.phase = Phase.FAILED
            ctl.set_manual(ev["m0"])
            return False, why + f"; holding the pre-test MV {ev['m0']:.6g} in MANUAL"
        ctl.set_model(model)
        # The step test's record, for the first transient's refit within it
        # (TimeOptimalController.hold_evidence), as the in-process campaign does.
        if ev.get("record") is not None and "m0" in ev:
            ctl.hold_evidence(*ev["record"], ev["m0"])
        ctl.retune_pid()
        self.phase = Phase.KNOWN
        self._first = model
        return True, why

    def go_back(self, ctl, ev: dict) -> list[dict]:
        """After the first step's model was adopted: back to the pre-test PV, by the
        step back or a minimum-time change.  Returns the events to publish."""
        if self.step_return == "step":
            self._c0 = ev["c0"]
            self._say(f"stepping the MV back to {ev['m0']:.6g} (identifies the other "
                      f"direction; the PV returns to {ev['c0']:.6g} without a "
                      f"minimum-time move on a one-direction model)")
            return [self.start(ctl, -ev["dm"])]
        res = ctl.request_setpoint(ev["c0"])
        self._say(f"returning to the pre-test PV {ev['c0']:.6g}: {res.status}")
        return ctl.pop_events()

    def stepped_back(self, ctl, ev: dict, model, why: str) -> tuple[bool, str, str]:
        """The step back's fit gave ``model`` (None: none): with ``per_direction`` it is
        adopted for the direction the PV moved (measured, not the fit's gain sign),
        provided its gain has the first step's sign.  Returns ``(adopted, reason,
        applies_to)``; then :meth:`regulate`."""
        rec_c = ev["record"][2]
        direction = "up" if rec_c.size and rec_c[-1] > ev["c0"] else "down"
        first = self._first
        if model is None:
            return False, why + "; the first step's model stays for both directions", "both"
        if not self.per_direction:
            return (False, f"not adopted: one model for both directions (no "
                    f"--per-direction); {why}", "both")
        if first is not None and (model.Kp > 0) != (first.Kp > 0):
            return (False, f"not adopted: its gain {model.Kp:.4g} has not the sign of the "
                    f"first step's {first.Kp:.4g}; {why}", "both")
        ctl.set_model(model, direction)
        ctl.retune_pid()
        return True, why, direction

    def regulate(self, ctl, why: str) -> list[dict]:
        """End a step-back identification: REGULATING at the pre-test PV, bumpless (the
        PID takes what the step back left).  Returns the events to publish."""
        self.phase = Phase.KNOWN
        ctl.set_auto(self._c0)
        self._say(f"{why}; regulating at the pre-test PV {self._c0:.6g}")
        return ctl.pop_events()

    # -- progress -----------------------------------------------------------------------

    def progress(self, t: float | None, pv: float | None) -> dict | None:
        """Where identification stands at plant time ``t`` (s) with PV ``pv`` (taken
        into the step's estimate): the status's ``identification`` object, or None
        when it does not run.  Times are plant s; ``expected`` and ``accept_in`` are
        None while unknown, ``accept_at_least`` is never (see the module docstring)."""
        if not self.identifying or t is None:
            return None
        if self._seen != (self.phase, self.generation):
            self._seen, self._since = (self.phase, self.generation), t
        if self.phase in (Phase.STEP, Phase.STEP_BACK):
            return self._stepping(t, pv)
        elapsed = max(0.0, t - self._since)
        if self.phase is Phase.PREROLL:
            left = max(0.0, self.preroll * self.dt - elapsed)
            out = self._report(elapsed, self.preroll * self.dt, None, left + self._step_min)
        else:                               # fitting: wall time; then the step back
            after = self._after_first if self.phase is Phase.FITTING else 0.0
            out = self._report(elapsed, None, after, 0.0)
        return out

    @property
    def _step_min(self) -> float:
        return STEP_MIN * self.dt

    @property
    def _after_first(self) -> float | None:
        """Plant s of identification after the first step's fit: the step back's
        length (as long as the first step) with step_return "step", else none."""
        if self.step_return != "step":
            return 0.0
        return self._first_len

    def _stepping(self, t: float, pv: float | None) -> dict:
        """The progress of the step (or step back) under way."""
        pts = self._points
        if pv is not None and math.isfinite(pv) and pts and t > pts[-1][0]:
            pts.append((t, pv))
        t0, c0 = pts[0]
        elapsed = max(0.0, t - t0)
        expected = self._expected(elapsed)
        after = 0.0 if self.phase is Phase.STEP_BACK else self._after_first
        left = None if expected is None or after is None else max(0.0, expected - elapsed) + after
        floor = max(0.0, self._step_min - elapsed) + (
            self._step_min if self.phase is Phase.STEP and self.step_return == "step" else 0.0)
        return self._report(elapsed, expected, left, floor)

    def _expected(self, elapsed: float) -> float | None:
        """The expected length of the step under way, s (None: not known yet); at least
        ``elapsed``, for it is not over while it goes on."""
        pts = self._points
        # Estimated again once the step has gone on by 2 % (a few hundred estimates a
        # step, however often the status goes out: lockstep sends hundreds a second).
        if self._est is None or self._est[0] is not pts[0] or elapsed >= 1.02 * self._est[1]:
            self._est = (pts[0], elapsed,
                         expected_step(pts, STEP_MIN * self.dt, STEP_MAX * self.dt))
        expected = self._est[2]
        if expected is None and self.phase is Phase.STEP_BACK:
            expected = self._first_len
        return None if expected is None else max(expected, elapsed)

    def _report(self, elapsed: float, expected: float | None, left: float | None,
                at_least: float) -> dict:
        out = {"phase": self.phase.value, "elapsed": elapsed, "expected": expected,
               "accept_in": left, "accept_at_least": at_least}
        if self.speed:
            out["speed"] = self.speed
        return out

    # -- interruptions ------------------------------------------------------------------

    def restarted(self) -> None:
        """The mode logic starts afresh (a plant restart): identification starts over
        from the pre-roll, and a fit still running is dropped."""
        self.generation += 1
        if self.phase is not Phase.KNOWN:
            self.phase = Phase.PREROLL

    def interrupted(self) -> None:
        """Samples stopped (or the plant fell back) during a step: its record is lost.
        The first step runs again from a new pre-roll; a step back ends identification
        with the first step's model."""
        if self.phase is Phase.STEP:
            self.generation += 1
            self.phase = Phase.PREROLL
            self._say("step test interrupted: it runs again after a new pre-roll at rest")
        elif self.phase is Phase.STEP_BACK:
            self.generation += 1
            self.phase = Phase.KNOWN
            self._say("step back interrupted: the first step's model stays")

    def failsafe(self) -> None:
        """The watchdog put the loop in MANUAL at its fail-safe MV: a step test cannot go
        on from there (module docstring)."""
        if not self.identifying:
            return
        self.generation += 1
        if self.phase in FIRST_KNOWN:
            self.phase = Phase.KNOWN
            self._say("identification ended by the fail-safe: the first step's model stays")
        else:
            self.phase = Phase.FAILED
            self._say("identification interrupted by the fail-safe: no model; holding "
                      "the fail-safe MV (restart the controller, or give it --model)")


#: Fewest samples of a step before its length is estimated.
MIN_POINTS = 10
#: Points of a window averaged by :func:`_mean`.
WINDOW_POINTS = 32


def _at(pts: list[tuple[float, float]], t: float) -> float:
    """The PV of ``pts`` (``(t, pv)`` in time order) at ``t``, linearly interpolated."""
    lo, hi = 0, len(pts) - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if pts[mid][0] <= t:
            lo = mid
        else:
            hi = mid
    (ta, ya), (tb, yb) = pts[lo], pts[hi]
    return ya if tb <= ta else ya + (yb - ya) * min(1.0, max(0.0, (t - ta) / (tb - ta)))


def expected_step(pts: list[tuple[float, float]], t_min: float,
                  t_max: float) -> float | None:
    """The expected length (plant s) of a step test whose PV so far is ``pts``
    (``(t, pv)`` in time order from the step, the first at rest), or None while it
    cannot be told.

    The mode logic ends a step when at least ``t_min`` s have passed and, over the last
    third of the elapsed time, the PV moved by less than 1 % of its total change (else
    at ``t_max``).  With ``a, b, c`` the mean PV change over windows of ``e / 6``
    ending at a third, two thirds and all of the elapsed time ``e``, the ratio
    ``q = (c - b) / (b - a)`` of successive increments is ``exp(-e / 3 T)`` on a
    first-order response past its dead time; the response is continued from now as
    that exponential (final change ``c + (c - b) q / (1 - q)``) and the rule scanned on
    it, on noisy samples as the chance that the rule is met at each sample (the median
    end where those chances add up to ln 2).  None
    before :data:`MIN_POINTS` samples; while the trend's time constant is over twice
    the time elapsed (an S-shaped start, guessed far ahead); while the PV has not moved between the
    first two windows by more than their noise (3 standard errors, the noise from the
    PV's successive differences); when it goes back (an overshoot, an inverse start);
    when it is still accelerating (``q >= 1``) with less than half of ``t_max``
    elapsed (``t_max`` after); or when the rule would not hold before ``t_max`` with
    less than half of it elapsed.
    """
    if len(pts) < MIN_POINTS or pts[-1][0] <= pts[0][0]:
        return None
    t0, c0 = pts[0]
    e = pts[-1][0] - t0
    fit = _exponential(pts, e)
    if fit is None or fit == "accelerating":
        return t_max if fit and e >= 0.5 * t_max else None
    final, c_e, T, sd = fit
    if T > 2.0 * e:
        return None            # an S-shaped start: the trend would be guessed far ahead
    spread = math.sqrt(2.0) * sd            # SD of the difference of two samples
    dt = e / (len(pts) - 1)

    def change(tau: float) -> float:        # the PV change tau s after the step
        # The trend, not the samples, over the fitted span: noisy samples would meet
        # the rule by chance.
        if tau < e / 3:
            return _at(pts, t0 + tau) - c0
        return final - (final - c_e) * math.exp(-(tau - e) / T)

    # The rule is met at a sample with the chance that the trend's move over the last
    # third, plus the noise of two samples, is under 1 % of the change: on noisy
    # samples it is met by chance before the trend settles.  The step ends about where
    # that chance, summed over the samples from now, reaches ln 2 (its median end).
    tau, hazard = max(e, t_min), 0.0
    while tau < t_max:
        total = abs(change(tau))
        moved = change(tau) - change(2 * tau / 3)
        hazard += _met(moved, 0.01 * total, spread) * max(1.0, 0.01 * tau / dt)
        if hazard >= math.log(2.0):
            return tau
        tau *= 1.01
    # Not settled before the longest step on this trend: so slow a trend early on is
    # more likely the start of an S-shaped response than the step's real length.
    return t_max if e >= 0.5 * t_max else None


def _met(moved: float, within: float, spread: float) -> float:
    """The chance that ``moved`` plus noise of SD ``spread`` lies within ``+-within``
    (1 or 0 without noise)."""
    if spread <= 0.0:
        return 1.0 if abs(moved) < within else 0.0
    k = 1.0 / (spread * math.sqrt(2.0))
    return 0.5 * (math.erf((within - moved) * k) - math.erf((-within - moved) * k))


def _exponential(pts, e: float):
    """The exponential the response ``pts`` (``e`` s long) is going on as:
    ``(final change, change now, time constant s, noise SD)``; ``"accelerating"`` (``q >= 1``:
    still speeding up, or integrating); None when no exponential describes it yet
    (not clearly moving between the first two windows, or going back)."""
    t0, c0 = pts[0]
    # Three windows e/4 apart over the second half, where a lag chain's slowest lag
    # already dominates (the first half of an S-shaped response would bias T up).
    w = e / 16.0                            # half a window
    a, b, c = (_mean(pts, t0 + f * e - w, w) - c0 for f in (0.5, 0.75, 1.0))
    s = math.copysign(1.0, c)
    sd = _noise(pts)
    thr = 3.0 * math.sqrt(2.0) * sd / math.sqrt(
        min(WINDOW_POINTS, max(1, len(pts) // 6)))
    d1, d2 = (b - a) * s, (c - b) * s
    if c == 0 or d1 <= thr or d2 < -thr or a * s < -thr:
        return None
    q = max(d2, 0.0) / d1
    if q >= 1.0:
        return "accelerating"
    q = max(q, 1e-9)
    T = e / 4.0 / -math.log(q)
    final = c + (c - b) * q / (1.0 - q)
    return final, final - (final - c) * math.exp(-w / T), T, sd


def _noise(pts) -> float:
    """The PV's noise SD from its third differences near the end (a smooth trend's are
    near zero, even where it bends; white noise's variance is 20 SD^2)."""
    # The second half only: the kink where the response leaves rest is no noise.
    y = [v for _, v in pts[-min(len(pts) // 2, 200):]]
    d3 = [y3 - 3 * y2 + 3 * y1 - y0 for y0, y1, y2, y3 in zip(y, y[1:], y[2:], y[3:])]
    return math.sqrt(sum(d * d for d in d3) / max(1, len(d3)) / 20.0)


def _mean(pts: list[tuple[float, float]], centre: float, w: float) -> float:
    """The PV of ``pts`` averaged over ``[centre - w, centre + w]`` (at most
    :data:`WINDOW_POINTS` points of it, interpolated: a few binary searches, whatever
    the record's length)."""
    n = WINDOW_POINTS
    return sum(_at(pts, centre - w + 2 * w * (i + 0.5) / n) for i in range(n)) / n


_PHASE_WORDS = {"preroll": "pre-roll at rest", "step": "step test",
                "fitting": "fitting the step test", "step_back": "step back",
                "fitting_back": "fitting the step back"}


def _secs(x: float) -> str:
    return f"{x:,.0f}" if x >= 10 else f"{x:.2g}"


def _wait(plant_s: float, speed: float | None) -> str:
    """A wait in plant s, and in wall s at ``speed`` when known."""
    out = f"{_secs(plant_s)} s plant time"
    return out + (f", ~{_secs(plant_s / speed)} s wall at {speed:g}x" if speed else "")


def progress_text(p: dict) -> str:
    """The status's ``identification`` object (:meth:`Identification.progress`) in
    words: "identifying: step test, 41 of ~120 s plant time; set points accepted in ~80
    s plant time, ~3 s wall at 30x"."""
    phase = _PHASE_WORDS.get(p.get("phase"), str(p.get("phase")))
    elapsed, expected, speed = p.get("elapsed") or 0.0, p.get("expected"), p.get("speed")
    if p.get("phase") in ("fitting", "fitting_back"):
        head = f"{phase} (wall time, {_secs(elapsed)} s plant time so far)"
    elif expected is not None:
        head = f"{phase}, {_secs(elapsed)} of ~{_secs(expected)} s plant time"
    else:
        head = f"{phase}, {_secs(elapsed)} s plant time, its length not known yet"
    left = p.get("accept_in")
    if left is not None and left <= 0 and p.get("phase") in ("step", "step_back"):
        tail = "settling now: set points accepted once its fit is adopted"
    elif left is not None and left <= 0:
        tail = "set points accepted once the fit is adopted"
    elif left is not None:
        tail = f"set points accepted in ~{_wait(left, speed)}"
    elif (p.get("accept_at_least") or 0.0) > 0:
        tail = f"set points accepted in at least {_wait(p['accept_at_least'], speed)}"
    else:
        tail = "set points accepted once the step has settled"
    return f"identifying: {head}; {tail}"
