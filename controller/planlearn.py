"""Which planning model the loop plans with, learned from its records (issue 14, item 4).

The SOPDT model (:mod:`controller.refit`, :mod:`controller.evidence`) tunes the PID, runs
the estimator and sizes the records in every case.  What this module decides is whether
set-point changes are planned on a richer model class (:mod:`controller.classes`) with
the numerical planner (:mod:`controller.segments`), and on which:

1. **After the step test** the record is fitted in every class and the class chosen by
   :func:`controller.classfit.select_class` (an information criterion that keeps the
   SOPDT where it fits).  That is a candidate, not yet the planning model: the step test
   becomes the first held-out record, and a class is planned on only once a transient's
   record confirms it (2).  A step response hides what a bang-bang record shows (the
   third-order plant's three lags and the SOPDT's step responses differ by 0.16 % of the
   change), and a nonlinear plant's step can favour a class its transients refute (the
   reactor's noise-free step test chose three lags and a zero, whose first increase
   overshot 97 % against the SOPDT's 53 %).
2. **After every transient** from rest (one that started moving is no evidence: the fit
   assumes a record that starts at rest; :meth:`PlanLearner.learn`'s ``usable``; what
   the plan did, corrected or abandoned, is in the record's MV) the newest record is
   fitted the same way, and the candidate is adopted only when it predicts the records
   kept from before (held out, at most :data:`MAX_HELD` of them) no worse than the
   planning model in use, within :data:`HELD_OUT_SLACK` (relative): a fit that explains
   its own record but not the others would make the next transient worse.  A candidate
   that is the SOPDT drops the planning model (back to the closed form) on the same test
   against the SOPDT in use.  The model in use is refuted, and the candidate taken
   whatever the held-out figures, when it misses the newest record (which it did not see)
   by more than :data:`REFUTED` of the change while the candidate predicts the held-out
   records within that.
3. A record not uniformly sampled is not classified (the class fit's exact response is
   fast only on a uniform grid): the decision says so and keeps the model in use.

Evidence: every decision carries :attr:`PlanDecision.evidence`, the held-out prediction
error beyond the PV's noise (:func:`model_error`) of the planning model it leaves in
use, over records independent of that model's own fit (for a model adopted, the records
held out at its adoption; for one kept, every record kept but the one it was fitted on,
the newest included; for a model file's, the step test);
None for the closed form, or for a model no independent record has checked (adopted
with nothing held out).  The controller trusts the planning model's Kalman filter only
on that evidence (:meth:`controller.modes.TimeOptimalController.set_plan_model`): a
filter's fast load estimate takes a wrong model's dynamic error for a load.

Prediction error: the model's exact response to a record's MV from the record's rest
point (:func:`controller.classes.response`; rest PV the mean of the first
:data:`REST_SAMPLES`), relative to the record's PV change; the figure of a set of
records is the RMS over all their samples (pooled, so no one record decides alone).

One learner serves one direction of change: with per-direction models, keep one each.

Pure: no I/O; records are ``(t, m, c, m0)`` (plant time s, MV, PV, rest MV before).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import math

import numpy as np

from . import classes
from .models import SOPDT

__all__ = ["PlanLearner", "PlanDecision", "prediction_error", "model_error", "MAX_HELD",
           "HELD_OUT_SLACK"]

#: Records held out for the check (the newest before the candidate's own).
MAX_HELD = 3
#: The model in use is refuted by a newest record it misses by more than this fraction of
#: the change (RMS): a fifth of the 2 % band is a miss the plan could not have made.
REFUTED = 0.02
#: A candidate may predict the held-out records this much (relative) worse and still win:
#: two fits of one exact class differ by rounding, not by what they predict.
HELD_OUT_SLACK = 0.1
#: Samples at a record's start averaged for its rest PV (the controller's pre-roll).
REST_SAMPLES = 5
#: Two planning models whose parameters agree to this (relative) are one: a refit of an
#: exact class moves its figures in the sixth digit, which is no news to publish.
SAME_REL = 1e-3
#: Prediction errors below this (relative to the change) are equal: both models predict
#: the records to within what the arithmetic and the plant's sampling decide.
PREDICTION_FLOOR = 1e-3


def prediction_error(model, records) -> float:
    """Relative RMS prediction error of ``model`` over ``records``, pooled (module
    docstring); 0 for no records, inf for a record without a PV change."""
    return _pooled(model, records, beyond_noise=False)


def noise_sd(c) -> float:
    """The PV's measurement noise SD (PV units) from the record ``c`` alone, no model: the
    median absolute deviation of its second differences (robust to the few samples a
    change of slope bends), over sqrt(6) (white noise's second difference has variance
    ``6 sd^2``); a smooth PV sampled fast gives nearly 0."""
    d2 = np.diff(np.asarray(c, dtype=float), 2)
    if d2.size == 0:
        return 0.0
    return 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)


def model_error(model, records) -> float:
    """Relative RMS error of ``model``'s prediction over ``records`` beyond the PV's
    noise (pooled as :func:`prediction_error`): the mean square of the misses less each
    record's expected share of the noise (:func:`noise_sd`, per sample and, through the
    rest PV's mean of :data:`REST_SAMPLES` samples, once more over ``REST_SAMPLES``), at
    least 0.  Noise-free it is :func:`prediction_error`, up to a smooth PV's tiny second
    differences; under noise what is left is the model's own error, which the raw RMS
    buries (2 % noise gives 0.02 to an exact model).  0 for no records, inf for a record
    without a PV change."""
    return _pooled(model, records, beyond_noise=True)


def _pooled(model, records, beyond_noise: bool) -> float:
    sq, n = 0.0, 0
    for t, m, c, m0 in records:
        c = np.asarray(c, dtype=float)
        c0 = float(np.mean(c[:REST_SAMPLES]))
        span = float(np.max(np.abs(c - c0)))
        if not span > 0:
            return float("inf")
        y = classes.response(model, t, m, m0=m0, c0=c0)
        sq += float(np.sum(((y - c) / span) ** 2))
        if beyond_noise:
            sq -= c.size * (noise_sd(c) / span) ** 2 * (1.0 + 1.0 / REST_SAMPLES)
        n += c.size
    return math.sqrt(max(sq, 0.0) / n) if n else 0.0


def _uniform(record) -> bool:
    return classes.uniform_period(np.asarray(record[0], dtype=float)) is not None


@dataclass
class PlanDecision:
    """What :class:`PlanLearner` decided: ``model`` the planning model from now on (None:
    the closed form on the SOPDT), ``changed`` whether that is new, ``reason`` in words,
    ``candidates`` the selection's table, ``evidence`` the held-out prediction error of
    ``model`` (RMS, fraction of the change; module docstring), None when no record
    independent of its fit has checked it (and for the closed form).  ``evidence`` stays
    out of :meth:`to_dict` (the campaign's rows and the service's messages keep their
    fields)."""

    model: object | None
    changed: bool
    reason: str
    candidates: list = field(default_factory=list)
    evidence: float | None = None

    def to_dict(self) -> dict:
        return {"plan_model": None if self.model is None else classes.to_dict(self.model),
                "changed": self.changed, "reason": self.reason}


class PlanLearner:
    """The planning model of one loop (module docstring).

    Parameters
    ----------
    select : callable, optional
        ``select(records) -> selection`` with ``.model`` (any class, an SOPDT included)
        and ``.reason``; default :func:`controller.classfit.select_class`.
    model : optional
        The planning model to start from (a model file's); None: the closed form.
    """

    def __init__(self, select=None, model=None) -> None:
        if select is None:
            from .classfit import select_class as select
        self._select = select
        self.model = None if isinstance(model, SOPDT) else model
        self.records: list = []
        #: Held-out prediction error of :attr:`model` (:class:`PlanDecision`'s evidence).
        self.evidence: float | None = None
        self._fitted_on = None          # the record :attr:`model` was fitted on

    def _decision(self, changed: bool, reason: str, table=()) -> PlanDecision:
        return PlanDecision(self.model, changed, reason, list(table),
                            None if self.model is None else self.evidence)

    def identified(self, record) -> PlanDecision:
        """The step test's record: choose the class (module docstring, 1)."""
        if not _uniform(record):
            return self._decision(False, "step test not uniformly sampled: not "
                                  "classified")
        sel = self._select([record])
        self.records = [record]
        if self.model is not None:        # a model file's: the step test checks it
            self.evidence = model_error(self.model, [record])
        if sel.model is None:
            return self._decision(False, f"no class fitted ({sel.reason})")
        what = ("the SOPDT" if isinstance(sel.model, SOPDT)
                else classes.describe(sel.model))
        return self._decision(False, f"step test: {what} fits best ({sel.reason}); held "
                              "out until a transient confirms a class", _table(sel))

    def learn(self, record, sopdt: SOPDT, usable: bool = True) -> PlanDecision:
        """A finished transient's record (module docstring, 2); ``sopdt`` the SOPDT model
        in use (what the closed form would plan with); ``usable`` False for a transient
        that started moving (kept, not learnt from)."""
        if not usable:
            return self._decision(False, "kept: the transient did not start at rest (no "
                                  "evidence)")
        if not _uniform(record):
            return self._decision(False, "kept: the record is not uniformly sampled (not "
                                  "classified)")
        held = self.records[-MAX_HELD:]
        self.records = held + [record]
        sel = self._select([record])
        if sel.model is None:
            return self._decision(False, f"kept: no class fitted ({sel.reason})")
        if not held:
            return self._adopt(sel, "nothing held out", sopdt, None)
        current = self.model if self.model is not None else sopdt
        e_now = max(prediction_error(current, held), PREDICTION_FLOOR)
        e_new = max(prediction_error(sel.model, held), PREDICTION_FLOOR)
        if e_new <= e_now * (1.0 + HELD_OUT_SLACK):
            return self._adopt(sel, f"held out: {e_new:.3g} against {e_now:.3g}", sopdt,
                               model_error(sel.model, held))
        miss = prediction_error(current, [record])
        if miss > REFUTED and e_new <= REFUTED:
            return self._adopt(sel, f"the model in use missed this record by {miss:.3g} "
                               f"of the change (held out: {e_new:.3g})", sopdt,
                               model_error(sel.model, held))
        self._kept_evidence()
        return self._decision(False, f"kept: the fit ({classes.describe(sel.model)}) "
                              f"predicts the held-out records worse ({e_new:.3g} against "
                              f"{e_now:.3g})", _table(sel))

    def _kept_evidence(self) -> None:
        """The model kept, checked on every record kept but the one it was fitted on."""
        if self.model is not None:
            unseen = [r for r in self.records if r is not self._fitted_on]
            self.evidence = model_error(self.model, unseen) if unseen else None

    def _adopt(self, sel, why: str, sopdt: SOPDT, evidence: float | None) -> PlanDecision:
        # An SOPDT, or a chain of one or two lags (an SOPDT too), is the closed form's.
        chosen = None if classes.as_sopdt(sel.model) is not None else sel.model
        changed = not same_model(chosen, self.model)
        self.model, self.evidence = chosen, evidence
        self._fitted_on = self.records[-1]
        what = "the closed form on the SOPDT" if chosen is None else classes.describe(chosen)
        return self._decision(changed, f"plan with {what} ({why}; {sel.reason})",
                              _table(sel))


def same_model(a, b, rel: float = SAME_REL) -> bool:
    """Whether two planning models (or None) are one: the same class and structure, and
    every parameter within ``rel`` (relative, of the larger magnitude; absolute for the
    dead time and zero, in units of the largest time constant)."""
    if a is None or b is None:
        return a is b
    da, db = classes.to_dict(a), classes.to_dict(b)
    if da.keys() != db.keys() or da["kind"] != db["kind"]:
        return False
    va, vb = _numbers(da), _numbers(db)
    if len(va) != len(vb):
        return False
    scale = max([abs(x) for x in va + vb] + [1e-300])
    return all(abs(x - y) <= rel * max(abs(x), abs(y), 1e-3 * scale)
               for x, y in zip(va, vb))


def _numbers(d: dict) -> list:
    out = []
    for k in sorted(d):
        v = d[k]
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append(float(v))
        elif isinstance(v, (list, tuple)):
            out.extend(_numbers({str(i): x for i, x in enumerate(v)}))
    return out


def _table(sel) -> list:
    table = getattr(sel, "table", None)
    return list(table() if callable(table) else table or [])
