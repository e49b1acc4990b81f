"""Learning from transients: refit from the MCAP file, adoption checks, identification.

Every record is read back from its transient file (:func:`schemas.mcaplog.read_record`),
so what the controller learns from is exactly what an engineer can fit offline from the
same file (``controller.refit.refit`` on ``read_record(path)`` with the ``model`` and
``m0`` of the file's ``transient_started`` event gives the same model, bit for bit).

Adoption checks
---------------
A refitted model replaces the model used for the transient only when all of these pass
(each failure is named in ``fit_result.adoption``):

1. **Verdict**: :func:`controller.refit.refit` accepted the fit: it converged, the
   problem is well conditioned, ``Kp`` and ``T`` are determined within 20 % (one
   sigma), the transient stands clear of the noise and the residual explains the data.
2. **Plan**: the revised switching times for the *same* change (``r0 -> r`` from rest
   at ``m0``) exist under the new model (:func:`controller.switching.switching_times`
   is ``ok``).  A model that cannot even plan the change it was fitted to (its
   steady-state MV for ``r`` outside the limits) would refuse the next one.
3. **Plausible**: ``Kp`` keeps its sign and ``Kp`` and ``T`` are each within a factor
   :data:`PLAUSIBILITY` (3) of the model used.  A refit normally moves a usable model by
   tens of percent; a jump by more than 3x in one transient is far likelier a disturbed
   record (a load change, a sticking valve) than a plant that changed that much, and one
   wild model costs a badly wrong transient.
4. **Evidence** (:class:`controller.evidence.Learner`, the decision the in-process
   campaign makes too): the candidate predicts the previous record of its direction
   (or the step test's) no worse than the model in use, and moves ``Kp`` and ``T`` by
   at most a bounded step that tightens as records agree; beyond it the step is
   clipped, or refused when the record itself is suspicious.

With ``--per-direction`` the model is adopted for the direction of the transient only,
and the evidence is kept per direction.

Identification (``--identify``)
-------------------------------
The step test's record is read back from its file; :func:`controller.identify.
step_estimate` gives a first model and a refit from it refines it.  The refit's model is
taken when accepted, else the step estimate (as :func:`ddc.inprocess.
identify_by_step_test`); it is adopted when it is a valid model and the change back to
the pre-test PV can be planned with it.

Planning models beyond the SOPDT (``--plan-classes``) are chosen from the same records
by :class:`controller.planlearn.PlanLearner` after these checks (see
:mod:`controller.learning`); a record :func:`file_problem` finds fault with teaches
it nothing either.

Fits run in one worker thread (:class:`Worker`): the sample loop never waits for one.
"""
from __future__ import annotations

import queue
import threading

from schemas.mcaplog import read_record

from . import evidence
from .evidence import PLAUSIBILITY     # the adoption checks' bound, defined with them
from .identify import step_estimate
from .models import SOPDT
from .refit import refit
from .switching import switching_times

__all__ = ["PLAUSIBILITY", "refit_file", "adoption", "file_problem", "refit_adoption",
           "refit_decision", "identify_file", "Worker"]


def refit_file(path, model0: SOPDT, m0: float, loop: str | None = None,
               rel_rms_limit: float | None = None):
    """Refit ``model0`` to the transient recorded in ``path`` (rest MV ``m0``;
    ``rel_rms_limit``: see :func:`controller.refit.refit`).  Returns ``(FitResult, record)``."""
    rec = read_record(path, loop)
    return refit(rec["t"], rec["mv"], rec["pv"], model0=model0, m0=m0,
                 **_limit(rel_rms_limit)), rec


def _limit(rel_rms_limit):
    return {} if rel_rms_limit is None else {"rel_rms_limit": rel_rms_limit}


def adoption(fit, old: SOPDT, r0: float, r: float, m0: float, K: float, k: float):
    """The adoption checks 1-3 (module docstring) of refit ``fit`` of a transient made
    with model ``old``, without the evidence.  Returns ``(adopt, reason, revised)``:
    ``revised`` holds the revised switching times (s after the change) or None."""
    fails = evidence.adoption_checks(fit, old)
    revised = None
    new = fit.model
    if new is not None and new.problem() is None:
        bad, revised = evidence.plan_check(new, r0, r, m0, K, k)
        if bad:
            fails.insert(1 if not fit.accepted else 0, bad)
    if fails:
        return False, "; ".join(fails), revised
    return True, f"adopted: {new}", revised


def file_problem(rec: dict, tr, file_error: str | None) -> str | None:
    """Why the transient file cannot be trusted (None when it can): it failed
    (``file_error``) or holds fewer samples than the transient recorded."""
    if rec["t"].size != len(tr.t) or file_error:
        return (f"transient file incomplete ({rec['t'].size} of {len(tr.t)} samples"
                f"{'; ' + file_error if file_error else ''})")
    return None


def refit_adoption(fit, tr, rec: dict, K: float, k: float, file_error: str | None = None):
    """:func:`adoption` of refit ``fit`` of transient ``tr``
    (:class:`controller.modes.Transient`) read back from its file as record ``rec``:
    never adopted from a file that failed (``file_error``) or holds fewer samples than
    the transient recorded.  Returns ``(adopt, reason, revised)``."""
    adopt, why, revised = adoption(fit, tr.model, tr.r0, tr.r, tr.m_ref, K, k)
    bad = file_problem(rec, tr, file_error)
    if bad:
        adopt, why = False, f"{bad}; " + why
    return adopt, why, revised


def refit_decision(learner: evidence.Learner, fit, tr, rec: dict, K: float, k: float,
                   file_error: str | None = None):
    """The whole decision on refit ``fit`` of transient ``tr`` read back as record
    ``rec``: the learner's (checks 1-4, module docstring), never adopting from a file
    that failed or is incomplete, and the learner told the outcome.  Returns
    ``(adopt, reason, revised, decision)``; the model to adopt is ``decision.model``."""
    d = learner.decide(fit, (rec["t"], rec["mv"], rec["pv"]), tr.model, r0=tr.r0, r=tr.r,
                       m0=tr.m_ref, K=K, k=k, direction=tr.direction)
    adopt, why = d.adopt, d.reason
    bad = file_problem(rec, tr, file_error)
    if bad:
        adopt, why = False, f"{bad}; " + why
    learner.learn(d, adopt)
    return adopt, why, d.revised, d


def identify_file(path, c_back: float, K: float, k: float, loop: str | None = None,
                  rel_rms_limit: float | None = None):
    """Identify a model from the step test in ``path``.

    ``c_back`` is the PV the loop is to return to (the pre-test PV).  Returns
    ``(model or None, fit_dict, adoption_reason, record)``.
    """
    rec = read_record(path, loop)
    t, m, c = rec["t"], rec["mv"], rec["pv"]
    n = int(t.size)
    try:
        first = step_estimate(t, m, c)
    except ValueError as e:
        why = f"step estimate failed: {e}"
        return None, {"verdict": "rejected", "reason": why, "n": n}, why, rec
    fit = refit(t, m, c, model0=first, **_limit(rel_rms_limit))
    model = fit.model if fit.accepted else first
    how = "refit of the step estimate" if fit.accepted else \
        f"step estimate {first} (refit rejected: {fit.reason})"
    fit_dict = fit.to_dict()
    bad = model.problem()
    if bad:
        return None, fit_dict, f"invalid model: {bad}", rec
    res = switching_times(model, float(c[-1]), c_back, K, k, m0=float(m[-1]))
    if not res.ok:
        return None, fit_dict, f"{how} cannot plan the return to {c_back:.6g}: " \
                               f"{res.reason}", rec
    return model, fit_dict, f"adopted the {how}: {model}", rec


class Worker:
    """One background thread running jobs (callables) in order.

    ``warn(text)`` is told about a job that raised; the thread carries on.
    """

    def __init__(self, warn) -> None:
        self._q: queue.Queue = queue.Queue()
        self._warn = warn
        self._thread = threading.Thread(target=self._run, name="controller-fit",
                                        daemon=True)
        self._thread.start()

    def submit(self, job) -> None:
        self._q.put(job)

    def _run(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            try:
                job()
            except Exception as e:          # a bug in a fit must not end the service
                self._warn(f"fit job failed: {type(e).__name__}: {e}")

    def close(self, timeout: float = 10.0) -> None:
        """Finish the queued jobs (each well under a second), then stop."""
        self._q.put(None)
        self._thread.join(timeout)
