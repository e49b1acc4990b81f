"""Whether a refit's model replaces the model in use: the adoption checks, a held-out
validation and a bounded step, one pure decision (:class:`Learner`) shared by the
controller service (:mod:`controller.learning`) and the in-process campaign
(:func:`ddc.inprocess.run_campaign`).

A refit can be confidently wrong: an unmeasured load during the transient that the fit
does not recognise (:mod:`controller.loads`), a random-walk load, a record that is not
quite at rest.  Its own verdict (:func:`controller.refit.judge`) sees only its own
record, which it explains well.  So before a model is adopted it must also pass checks
that look beyond that record.  In order, each failure named in the reason:

1. **Adoption checks** (:func:`adoption_checks`): the fit's verdict is ``accepted``;
   ``Kp`` keeps its sign; ``Kp`` and ``T`` are within a factor :data:`PLAUSIBILITY` of
   the model in use; the model adopted can plan the change it was fitted to (its
   switching times exist).
2. **Held-out validation**: the candidate must predict the *previous* accepted record of
   the same direction (the step test's when there is none yet) no worse than the model
   in use: each model's response to that record's MV, each with its own best rest
   offset (the mean of its residual), and the candidate's RMS may exceed the model in
   use's by at most :data:`HELD_OUT_SLACK` of that record's acceptance limit
   (:meth:`controller.refit.FitLimits.rms_limit`).  A model distorted by a load predicts
   a clean record several limits worse; an honest refit within a small fraction of one.
3. **Bounded step**: one refit moves ``Kp`` and ``T`` by at most a factor ``1 + cap``
   from the model in use; the cap is :data:`FIRST_STEP` while nothing has been learned
   (the model in use is a configured guess or a step test's) and then tightens from
   :data:`STEP_MAX` to :data:`STEP_MIN` as records agree (:meth:`Learner.cap`).  A refit
   beyond the cap is *clipped* to it (:func:`bounded_step`: the model moves towards it
   just that far).  A refit whose own record is suspicious (:func:`suspicions`: a load
   was fitted or is suspected, or the residual is structure well beyond what the last
   adopted record left) may move the model by :data:`STEP_MIN` at most, and beyond
   that it is *rejected*, not clipped: such a record is evidence of a disturbance
   before it is evidence of a changed plant.

A refit refused by the held-out check whose record shows no load is remembered; when
the next refit of the same direction fails that check too but agrees with it (``Kp``
and ``T`` within a factor ``1 +`` :data:`STEP_MIN` of each other) and its record shows
no load either, two records in a row say the same: the plant has moved
(or the held-out record was not representative, as a nonlinear plant's first record
made with a poor model is not), and the bounded step towards it is adopted.

The step is also bounded by what the record says against the model in use: when the
model in use already predicts the new record within its acceptance limit and about as
well as the fit (:data:`EXPLAINED`), the record is no evidence against it and the refit
may move it by :data:`STEP_MIN` at most (clipped), whatever the cap (so a first record
spoiled by a slow load the fit did not catch cannot move a model that explains it by
more).  The other way, a first record that the model in use misses by more than
:data:`REFUTED` limits refutes it: the cap is lifted to the plausibility bound and the
held-out record (which that model was fitted to) is not consulted, unless the record
is suspicious.

Per-direction models keep their evidence per direction.  Nothing here does I/O or reads
a clock: the caller passes the fit (:class:`controller.refit.FitResult`) and its record,
and reports what it did with the :class:`Decision` (:meth:`Learner.learn`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import loads
from .models import SOPDT, response
from .refit import REL_RMS_LIMIT, FitLimits
from .switching import switching_times

__all__ = ["PLAUSIBILITY", "HELD_OUT_SLACK", "HELD_OUT_SLACK_SUSPICIOUS", "FIRST_STEP", "REFUTED", "EXPLAINED", "STEP_MAX", "STEP_MIN",
           "TIGHTEN_AFTER", "SUSPICIOUS_RMS_RATIO", "SUSPICIOUS_RMS_FRACTION",
           "SUSPICIOUS_RHO", "Record", "Decision", "Learner", "adoption_checks",
           "plan_check", "prediction_rms", "suspicions"]

#: Largest factor by which Kp or T may move in one adopted refit, whatever the evidence:
#: a jump by more than 3x in one transient is far likelier a disturbed record (a load
#: change, a sticking valve) than a plant that changed that much.
PLAUSIBILITY = 3.0

#: How much worse than the model in use the candidate may predict the held-out record:
#: this fraction of that record's acceptance limit (max of 3 x its noise and 2 % of its
#: excursion, or the plant's ``rel_rms_limit``), PV units.  The model in use was usually
#: fitted to that very record, so it has an in-sample advantage the margin must allow.
#: Measured on campaigns from a model 30-40 % off: honest refits of the linear plants
#: and the water tank predict the previous record at most 0.13 limit worse than the
#: model fitted to it; fits the load of a water-tank inlet step 60 s into the transient
#: distorted (the refit told not to fit loads) 0.8 limit worse for 0.3 degF, 2.8-3.7
#: limits for 1 degF.  The reactor's second refit of a direction can be a whole limit
#: worse on the first record (made with a poor model, a nonlinear plant answers it
#: differently); the agreement rule (module docstring) lets the third through.
HELD_OUT_SLACK = 0.5

#: The slack for a suspicious record (a load fitted or seen, a residual that is not
#: noise): at 2 % noise on the water tank a record with a +1 degF inlet step 60 s in,
#: its load fitted, gave Kp -8.5 % and predicted the previous record 0.24 limit worse,
#: within the usual slack; honest refits stay within 0.13 (above).  Such a record is
#: evidence of a disturbance before it is evidence of the plant.
HELD_OUT_SLACK_SUSPICIOUS = 0.15

#: Step cap (Kp and T may move by a factor ``1 + cap`` either way) while nothing has
#: been learned in this direction: the model in use is a configured guess or a step-test
#: estimate, often tens of percent off, and the first transient's record is the best
#: evidence there is -- but it is one record, unchecked when there is no held-out one.
#: A factor 1.5 takes a model 40 % off (the benchmarks' and tests' wrong models) in one
#: refit, and keeps a first record spoiled by a load the fit missed from doing more
#: than that.
FIRST_STEP = 0.5

#: The model in use "explains" a record (which then moves it by STEP_MIN at most) when
#: its prediction is within the record's acceptance limit and within this factor of the
#: fit's own residual RMS.  The limit alone is 3 noise SDs: at 2 % noise on the water
#: tank a step-test model 21 % off in T stays within it (0.45 limits) while leaving
#: about 1.5 times the fit's residual, and one 10 % step left the next transient 2.7x the
#: optimum.
EXPLAINED = 1.1

#: A first record that the model in use predicts more than REFUTED acceptance limits
#: off lifts the first step's cap to the plausibility bound (Learner._refuted).
#: Measured: the Eq 8 plant's first record, made with a model of half its gain and three
#: times its dead time (handed to the PID by the mismatch guard), is predicted 7.5 limits
#: off; the reactor's first records of each direction by the step test's model 1.9-2.1
#: (its T is off twofold); a first record the step-test model made at 2 % noise on the
#: water tank 0.4-0.5 (a model that explains its record is kept to STEP_MIN anyway).
REFUTED = 1.5

#: Step cap after the first adopted record, tightening linearly to STEP_MIN once
#: TIGHTEN_AFTER records in a row have been adopted without bounding: a model that
#: several records agree with moves by at most 10 % per transient (a slow drift of the
#: plant is followed at that pace, a wild refit cannot do much harm).
STEP_MAX = 0.25
STEP_MIN = 0.10
TIGHTEN_AFTER = 3

#: A record is suspicious (:func:`suspicions`) when its fit leaves a residual with a
#: lag-1 autocorrelation above SUSPICIOUS_RHO (structure, not noise) whose RMS is more
#: than SUSPICIOUS_RMS_RATIO x what the last adopted record of the direction left (in PV
#: units and relative to the excursion, so a larger change is not suspicious for a
#: proportionally larger misfit) and more than SUSPICIOUS_RMS_FRACTION of the excursion
#: (not round-off): a slow load or a random walk the load fit did not catch.  A plant
#: the SOPDT never follows exactly (the reactor, a third-order plant) leaves the same
#: kind of residual on every record, which is therefore not suspicious; its residual
#: does vary from record to record with the excitation, by up to 2.1x on the reactor's
#: decreases made with different models, while the water tank's inlet random walk
#: leaves 8 to 15 times what a clean record did.
SUSPICIOUS_RMS_RATIO = 3.0
SUSPICIOUS_RMS_FRACTION = 1e-3
SUSPICIOUS_RHO = 0.5


@dataclass(frozen=True)
class Record:
    """A record as the held-out check uses it: sample times (s), the MV the plant held
    (MV units), the PV (PV units), the rest MV before it (MV units), and its fit's noise
    and excursion (PV units; they set its acceptance limit)."""

    t: np.ndarray
    m: np.ndarray
    c: np.ndarray
    m0: float
    noise: float
    excursion: float

    @classmethod
    def of(cls, record, m0: float, fit) -> Record:
        """``record = (t, m, c)`` fitted as ``fit`` (a :class:`~controller.refit.
        FitResult`)."""
        t, m, c = (np.asarray(x, dtype=float) for x in record)
        noise = fit.noise if math.isfinite(fit.noise) else 0.0
        exc = fit.excursion if math.isfinite(fit.excursion) else float(np.ptp(c))
        return cls(t, m, c, float(m0), float(noise), float(exc))


def prediction_rms(model: SOPDT, rec: Record) -> float:
    """RMS (PV units) of ``model``'s prediction of ``rec``: its response to the recorded
    MV from rest at ``rec.m0``, with the rest PV that fits best (the residual's mean)."""
    e = rec.c - response(model, rec.t, rec.m, rec.m0, 0.0)
    e = e - e.mean()
    return float(math.sqrt(e @ e / e.size))


def adoption_checks(fit, old: SOPDT) -> list[str]:
    """The checks on the fit itself (module docstring, 1; the plan is
    :func:`plan_check`): every failure's reason, empty when all pass."""
    fails = []
    if not fit.accepted:
        fails.append(f"fit rejected: {fit.reason}")
    new = fit.model
    if new is None:
        return fails
    if new.problem() is not None:
        return fails + [f"invalid model: {new.problem()}"]
    if new.Kp * old.Kp <= 0:
        fails.append(f"gain changed sign ({old.Kp:.4g} -> {new.Kp:.4g})")
    for name in ("Kp", "T"):
        ratio = abs(getattr(new, name) / getattr(old, name))
        if not 1.0 / PLAUSIBILITY <= ratio <= PLAUSIBILITY:
            fails.append(f"implausible jump: {name} {getattr(old, name):.4g} -> "
                         f"{getattr(new, name):.4g} (more than x{PLAUSIBILITY:g})")
    return fails


def plan_check(model: SOPDT, r0: float, r: float, m0: float, K: float,
               k: float) -> tuple[str | None, dict | None]:
    """Can ``model`` plan the change ``r0 -> r`` from rest at ``m0`` within ``k..K``?
    Returns ``(failure or None, revised switching times (s after the change) or
    None)``: a model that cannot plan the change it was fitted to would refuse the next
    one."""
    res = switching_times(model, r0, r, K, k, m0=m0)
    if not res.ok:
        return f"no revised plan for {r0:.6g} -> {r:.6g}: {res.reason}", None
    return None, {"t2": res.t2, "t4": res.t4, "t5": res.t5}


def suspicions(fit, before: tuple[float, float] | None = None) -> tuple[list[str], bool]:
    """What makes ``fit``'s own record suspicious (module docstring, 3), and whether one
    of them is a load (fitted, or seen by the load scan without being selected).
    ``before`` is ``(rms, rms / excursion)`` of the last adopted record of the direction
    (PV units, fraction), None when there is none."""
    why, load = [], False
    dist = getattr(fit, "disturbance", None) or {"kind": "none"}
    if dist.get("kind", "none") != "none":
        why.append(f"a {dist['kind']} load was fitted ({dist.get('size', math.nan):.3g} MV "
                   f"units at t = {dist.get('t', math.nan):.6g} s)")
        load = True
    elif (dist.get("scan_F") or 0.0) > loads.SCAN_FRACTION * loads.LOAD_F:
        why.append(f"the load scan sees a load-like step (F {dist['scan_F']:.3g})")
        load = True
    rho = (fit.extras or {}).get("residual_rho", 0.0)
    if before is not None and rho > SUSPICIOUS_RHO:
        usual = max(before[0], before[1] * fit.excursion)
        floor = SUSPICIOUS_RMS_FRACTION * fit.excursion
        if fit.rms > max(SUSPICIOUS_RMS_RATIO * usual, floor):
            why.append(f"the residual is not noise (RMS {fit.rms:.3g}, "
                       f"{fit.rms / usual if usual > 0 else math.inf:.3g} x the last "
                       "adopted record's, lag-1 "
                       f"autocorrelation {rho:.2f})")
    return why, load


def _moves(new: SOPDT, old: SOPDT) -> dict:
    """Relative changes of Kp and T from ``old`` to ``new`` (ratios minus one)."""
    return {name: getattr(new, name) / getattr(old, name) - 1.0 for name in ("Kp", "T")}


def _within(new: SOPDT, old: SOPDT, cap: float) -> bool:
    """Kp and T of ``new`` within a factor ``1 + cap`` of ``old``'s, either way."""
    return all(abs(math.log1p(x)) <= math.log1p(cap) + 1e-12
               for x in _moves(new, old).values())


def bounded_step(new: SOPDT, old: SOPDT, cap: float) -> SOPDT:
    """``old`` moved towards ``new`` just far enough that neither Kp nor T moves by more
    than a factor ``1 + cap``: every parameter goes the same fraction ``lam`` of the way
    (``ln |Kp|``, ``ln T``, ``b``, the dead time and the lead in s), so the step keeps a
    consistent shape (the fit's T with the old b, say, would be a model neither record
    supports)."""
    steps = [abs(math.log(getattr(new, n) / getattr(old, n))) for n in ("Kp", "T")]
    lam = min(1.0, math.log1p(cap) / max(steps)) if max(steps) > 0 else 1.0

    def geo(name):
        return getattr(old, name) * (getattr(new, name) / getattr(old, name)) ** lam

    def lin(a, b):
        return a + lam * (b - a)
    T = geo("T")
    return SOPDT(geo("Kp"), T, lin(old.b, new.b), lin(old.dead_time, new.dead_time) / T,
                 lin(old.a * old.T, new.a * new.T) / T)


@dataclass
class _Evidence:
    """One direction's evidence: the record held out for the next refit, how many
    records were adopted and how many in a row without bounding, the last refit refused
    by the held-out check on a record that was not suspicious (None after an adoption),
    and the residual of the last adopted record (RMS in PV units, and over its
    excursion)."""

    held_out: Record | None = None
    adopted: int = 0
    consistent: int = 0
    pending: SOPDT | None = None
    residual: tuple[float, float] | None = None


@dataclass(frozen=True)
class Decision:
    """What :meth:`Learner.decide` decided.

    Attributes
    ----------
    adopt : bool
        The model is to be adopted.
    model : SOPDT or None
        The model to adopt (the fit's, or a bounded step towards it); None when refused.
    reason : str
        Why: every failed check (``"; "``-separated), or ``"adopted ..."`` with what was
        checked.
    revised : dict or None
        Switching times of the same change under the model adopted (refused: under the
        fit's model), s after the change; None when there are none.
    key : str
        The evidence it belongs to: ``"up"``, ``"down"`` or ``"both"``.
    step : str
        ``"free"`` (the fit within the cap), ``"bounded"`` (clipped to it),
        ``"agreed"`` (adopted against the held-out record on two agreeing refits), or
        ``"refused"``.
    figures : dict
        The checks' figures: ``cap``, the held-out RMS of both models and the allowed
        one (PV units; absent without a held-out record), the moves of Kp and T.
    candidate : SOPDT or None
        The fit's model.
    record : Record or None
        The record fitted (None when refused by the adoption checks).
    pendable : bool
        Refused by the held-out check on a record that is not suspicious: remembered
        for the next refit (:meth:`Learner.learn`).
    loaded : bool
        The record's fit found or suspects a load (:func:`suspicions`).
    residual : tuple or None
        The fit's residual RMS (PV units) and its ratio to the excursion.
    """

    adopt: bool
    model: SOPDT | None
    reason: str
    revised: dict | None
    key: str
    step: str
    figures: dict
    candidate: SOPDT | None = None
    record: Record | None = None
    pendable: bool = False
    loaded: bool = False
    residual: tuple[float, float] | None = None


class Learner:
    """The evidence of one loop and the decision on each refit (module docstring).

    Parameters
    ----------
    per_direction : bool
        Keep evidence per direction of change (``"up"``, ``"down"``), as the models are.
    rel_rms_limit : float, optional
        The refit's relative RMS limit (None: :data:`controller.refit.REL_RMS_LIMIT`); it
        sets the held-out records' acceptance limits.
    """

    def __init__(self, per_direction: bool = False,
                 rel_rms_limit: float | None = None) -> None:
        self.per_direction = bool(per_direction)
        self.limits = FitLimits(rel_rms=REL_RMS_LIMIT if rel_rms_limit is None
                                else float(rel_rms_limit))
        self._ev: dict[str, _Evidence] = {}

    def key(self, direction: str | None) -> str:
        """The evidence a transient of ``direction`` (``"up"``/``"down"``) belongs to."""
        return direction if self.per_direction and direction else "both"

    def evidence(self, direction: str | None = None) -> _Evidence:
        return self._ev.setdefault(self.key(direction), _Evidence())

    def hold_out(self, record: Record, direction: str | None = None) -> None:
        """A model identified by a step test whose record is ``record``: that record is
        held out for the next refit of ``direction``; with None (a first identification)
        everything learned is forgotten and it is every direction's."""
        if direction is not None:
            self._ev[self.key(direction)] = _Evidence(held_out=record)
            return
        self._ev.clear()
        for key in (("up", "down") if self.per_direction else ("both",)):
            self._ev[key] = _Evidence(held_out=record)

    def cap(self, direction: str | None = None) -> float:
        """The step cap now (module docstring, 3): :data:`FIRST_STEP` before the first
        adopted record, then :data:`STEP_MAX`, tightening linearly to :data:`STEP_MIN`
        over :data:`TIGHTEN_AFTER` records adopted in a row without bounding."""
        ev = self.evidence(direction)
        if ev.adopted == 0:
            return FIRST_STEP
        n = min(max(ev.consistent - 1, 0), TIGHTEN_AFTER - 1)
        return STEP_MAX - (STEP_MAX - STEP_MIN) * n / (TIGHTEN_AFTER - 1)

    def decide(self, fit, record, old: SOPDT, *, r0: float, r: float, m0: float,
               K: float, k: float, direction: str | None = None) -> Decision:
        """Decide on refit ``fit`` of ``record = (t, m, c)`` (the transient of ``r0 ->
        r`` from rest at MV ``m0``, limits ``k..K``, made with model ``old``).  Pure: the
        evidence changes only in :meth:`learn`."""
        key, change = self.key(direction), (r0, r, m0, K, k)
        fails = adoption_checks(fit, old)
        if fails:
            return _refuse(fit, key, fails, change, {})
        new, rec = fit.model, Record.of(record, m0, fit)
        cap, ev = self.cap(direction), self.evidence(direction)
        figures = {"cap": cap, **_moves(new, old)}
        cap = self._refuted(old, rec, cap, figures, first=ev.adopted == 0 and self._white(fit),
                            fit_rms=fit.rms)
        why, load = suspicions(fit, ev.residual)
        # A load (fitted or seen) disqualifies a record from the agreement rule; a
        # residual larger than the last adopted record's does not: a nonlinear plant's
        # records made with a better model are fitted worse than its first (reactor).
        agreed = ev.pending is not None and not load and _within(new, ev.pending, STEP_MIN)
        refuse = {"rec": rec, "pendable": not load, "loaded": load}
        held = self._held_out_unless_refuted(ev, new, old, figures, why)
        if held is not None and not held[0] and not agreed:
            return _refuse(fit, key, [held[1]], change, figures, **refuse)
        notes, step = _held_out_note(held, ev.pending)
        model, text = _bounded_move(new, old, cap, [] if agreed else why, figures)
        if model is None:                     # only held-out refusals are remembered
            return _refuse(fit, key, [text], change, figures, rec=rec, loaded=load)
        if text:
            notes.insert(0, text)
            step = "agreed" if step == "agreed" else "bounded"
        bad, revised = plan_check(model, *change)
        if bad:
            return _refuse(fit, key, [bad], change, figures, rec=rec, loaded=load)
        head = "adopted" if step == "free" else f"adopted ({step} step)"
        return Decision(True, model, "; ".join([f"{head}: {model}"] + notes), revised, key,
                        step, figures, new, rec, loaded=load,
                        residual=(fit.rms, fit.rms / fit.excursion
                                  if fit.excursion > 0 else math.nan))

    def learn(self, d: Decision, adopted: bool) -> None:
        """Remember what became of decision ``d``: ``adopted`` (the caller may have
        refused it for reasons of its own, e.g. an incomplete file).  An adopted record
        without a load becomes the direction's held-out record; a refit refused on a
        record that is not suspicious is remembered for the next (module docstring)."""
        ev = self._ev.setdefault(d.key, _Evidence())
        if adopted and d.adopt:
            ev.adopted += 1
            ev.consistent = ev.consistent + 1 if d.step == "free" else 0
            ev.pending = None
            if d.record is not None and not d.loaded:
                ev.held_out = d.record
            if d.residual is not None:
                ev.residual = d.residual
        elif d.pendable:
            ev.pending = d.candidate

    # -------------------------------------------------------------- the parts

    def _refuted(self, old: SOPDT, rec: Record, cap: float, figures: dict, *,
                 first: bool = False, fit_rms: float = math.inf) -> float:
        """The cap as the record judges the model in use (its prediction RMS,
        :func:`prediction_rms`, against the record's acceptance limit): at most
        :data:`STEP_MIN` for a record it already explains (within the limit and within
        :data:`EXPLAINED` of the fit's own RMS ``fit_rms``: no evidence against it); and
        before anything has been learned (``first``), lifted to the plausibility bound
        for a record it misses by more than :data:`REFUTED` limits (a first model that
        far off, a guess or a noisy step test's, is refuted by the record, and one
        bounded step would leave the next transient planned with a model still far off;
        a suspicious record stays bounded, :func:`_bounded_move`; a clean one is not
        held out against the record the model in use was fitted to).  ``figures`` gets
        both figures, and the cap if it changed."""
        rms = prediction_rms(old, rec)
        limit = self.limits.rms_limit(rec.noise, rec.excursion)
        figures.update(in_use_rms=rms, in_use_limit=limit)
        if rms <= limit and rms <= EXPLAINED * fit_rms and cap > STEP_MIN:
            figures["cap"] = STEP_MIN
            return STEP_MIN
        if first and rms > REFUTED * limit:
            figures.update(cap=PLAUSIBILITY - 1.0, refuted=True)
            return PLAUSIBILITY - 1.0
        return cap

    def _white(self, fit) -> bool:
        """Whether ``fit``'s residual may refute the model in use (:data:`REFUTED`): its
        lag-1 autocorrelation at most :data:`SUSPICIOUS_RHO`, or the plant is declared
        nonlinear (a ``rel_rms_limit`` above the default), whose fits leave structure
        anyway.  On a plant declared linear a structured residual on a first record is
        a disturbance's signature: an inlet random walk's first refit, 34 % off in Kp,
        refuted the step test's model by more than REFUTED limits."""
        rho = (fit.extras or {}).get("residual_rho", 0.0)
        return rho <= SUSPICIOUS_RHO or self.limits.rel_rms > REL_RMS_LIMIT

    def _held_out_unless_refuted(self, ev: _Evidence, new: SOPDT, old: SOPDT,
                                 figures: dict, why: list) -> tuple[bool, str] | None:
        """:meth:`_held_out`, except, on a plant declared nonlinear (a
        ``rel_rms_limit`` above the default), for a first record that refuted the model
        in use (:meth:`_refuted`) and is not suspicious (``why`` empty): there a step
        test's small step, which that model was fitted to, is not the large transient.
        On a linear plant the held-out check stays: an inlet random walk's first refit,
        34 % off in Kp and 111 % in T, also refuted the step test's model."""
        if figures.get("refuted") and not why and self.limits.rel_rms > REL_RMS_LIMIT:
            return None
        return self._held_out(ev, new, old, figures, suspicious=bool(why))

    def _held_out(self, ev: _Evidence, new: SOPDT, old: SOPDT, figures: dict,
                  suspicious: bool = False) -> tuple[bool, str] | None:
        """The held-out check (module docstring, 2): ``(passed, text)``, or None when
        there is no held-out record yet; the slack is :data:`HELD_OUT_SLACK_SUSPICIOUS`
        for a ``suspicious`` record."""
        h = ev.held_out
        if h is None:
            return None
        rms_new, rms_old = prediction_rms(new, h), prediction_rms(old, h)
        slack = HELD_OUT_SLACK_SUSPICIOUS if suspicious else HELD_OUT_SLACK
        allowed = rms_old + slack * self.limits.rms_limit(h.noise, h.excursion)
        figures.update(held_out_rms=rms_new, held_out_rms_in_use=rms_old,
                       held_out_allowed=allowed)
        text = (f"the held-out record is predicted with RMS {rms_new:.3g} (the model in use "
                f"{rms_old:.3g}, allowed {allowed:.3g})")
        if rms_new <= allowed:
            return True, "held-out check passed: " + text
        return False, "held-out check failed: " + text


def _refuse(fit, key: str, fails: list[str], change: tuple, figures: dict,
            rec: Record | None = None, pendable: bool = False,
            loaded: bool = False) -> Decision:
    """A refusal for ``fails``, with the switching times under the fit's model when it
    has them (and, when it has none, that failure too)."""
    revised, new = None, fit.model
    if new is not None and new.problem() is None:
        bad, revised = plan_check(new, *change)
        if bad and not any(f.startswith("no revised plan") for f in fails):
            fails = fails + [bad]
    return Decision(False, None, "; ".join(fails), revised, key, "refused", figures,
                    new, rec, pendable, loaded)


def _held_out_note(held: tuple[bool, str] | None,
                   pending: SOPDT | None) -> tuple[list[str], str]:
    """The notes an adoption carries from the held-out check, and its step so far:
    ``"free"``, or ``"agreed"`` when it failed and the last refused refit ``pending``
    agrees."""
    if held is None:
        return [], "free"
    if held[0]:
        return [held[1]], "free"
    return [f"{held[1]}, but the last refused refit ({pending}) agrees: the plant has "
            "moved"], "agreed"


def _bounded_move(new: SOPDT, old: SOPDT, cap: float, why: list[str],
                  figures: dict) -> tuple[SOPDT | None, str | None]:
    """The step bound (module docstring, 3): ``(model to adopt, note)`` -- ``new`` and
    no note within the cap, the bounded step and its note beyond it -- or ``(None,
    reason)`` for a record with suspicions ``why`` beyond :data:`STEP_MIN`."""
    tight = min(cap, STEP_MIN) if why else cap
    if _within(new, old, tight):
        return new, None
    if why:
        return None, _far(figures, tight, why)
    return bounded_step(new, old, cap), _bounded(figures, cap)


def _moves_text(figures: dict, cap: float) -> str:
    return (f"the refit moves Kp {100 * figures['Kp']:+.3g} %, T "
            f"{100 * figures['T']:+.3g} %, more than the factor {1 + cap:.4g} allowed now")


def _bounded(figures: dict, cap: float) -> str:
    return "bounded step: " + _moves_text(figures, cap)


def _far(figures: dict, cap: float, why: list[str]) -> str:
    return (f"outside the bounded step on a suspicious record: {_moves_text(figures, cap)},"
            f" and {'; '.join(why)}")
