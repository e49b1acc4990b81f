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

Pure logic: the mode logic it drives (:class:`controller.modes.TimeOptimalController`)
is passed in, the fits are made elsewhere (:mod:`controller.learning`), and the events
it returns are published by the service.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

__all__ = ["Phase", "Ticket", "Identification", "STEP_MIN", "STEP_MAX"]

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
    """

    def __init__(self, enabled: bool, *, dt: float, mv_min: float, mv_max: float,
                 step_size: float = 0.1, step_direction: str = "mid",
                 step_return: str = "optimal", per_direction: bool = False,
                 say=None) -> None:
        self.phase = Phase.PREROLL if enabled else Phase.KNOWN
        self.generation = 0
        self.dt, self.mv_min, self.mv_max = float(dt), float(mv_min), float(mv_max)
        self.step_size, self.step_direction = float(step_size), step_direction
        self.step_return, self.per_direction = step_return, bool(per_direction)
        self._say = say or (lambda text: None)
        self._c0: float | None = None       # the pre-test PV (step_return "step")
        self._first = None                  # the first step's model (step_return "step")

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
        return {"kind": "step_test_started", "t": ctl.t, "dm": dm, "m0": ctl.mv,
                "c0": ctl.pv}

    def _sign(self, mv: float) -> float:
        mid = 0.5 * (self.mv_max + self.mv_min)
        return {"up": 1.0, "down": -1.0}.get(self.step_direction, 1.0 if mv <= mid else -1.0)

    def fitting(self, ev: dict) -> tuple[Ticket, float]:
        """The step test ``ev`` (``step_test_done``) goes to its fit: its ticket, and
        the PV the loop is to end up at (the pre-test PV)."""
        back = self.phase is Phase.STEP_BACK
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
