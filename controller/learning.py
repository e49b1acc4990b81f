"""Learning from finished records: the refit of every transient and the identification
from every step test, their adoption, and the ``fit_result`` / ``model_update`` messages.

Each fit reads its record back from the transient file (:mod:`controller.adapt`), in one
worker thread (:class:`controller.adapt.Worker`) so the sample loop never waits for one.
What the fit changes is changed through ``deliver``: the service runs it under its lock
with the mode logic in force then, and publishes the events it returns.  What is
checked before a model is adopted is written down in :mod:`controller.adapt`; the step
test's own decisions are :class:`controller.identification.Identification`'s.

Planning models (``plan_classes``, issue 14)
--------------------------------------------
A :class:`controller.planlearn.PlanLearner` decides whether changes are planned on a
model class beyond the SOPDT (numerically, N bang segments) and on which; the SOPDT
refit and its adoption are unchanged and still tune the PID.  Its fits run in the
worker too, outside the lock:

* the first step test's record (as read back from its file, with the step's rest MV)
  is classified in the same job as the identification: its class is a candidate only
  (:mod:`controller.planlearn`: the step test becomes the first held-out record), so
  the identification's ``model_update`` (version 2) carries the planning model in force,
  null until a transient confirms a class (a model file's, if given).  An
  identification then not adopted leaves no planning model, and the next step test's
  classification starts the learner over;
* every transient's record is classified after its refit was delivered, against the
  SOPDT then in use for its direction (what the closed form would plan with), and the
  decision delivered in turn; a ``model_update`` (version 2) says so at the first
  decision and whenever the planning model changes, into the record's file, which is
  closed only then.  A record whose file failed or is incomplete, or that started
  moving, teaches nothing.  With ``per_direction`` each direction has its own learner
  and planning model, and its ``model_update`` is that direction's.

The step back of ``step_return = "step"`` does not take part (its record is the first
step's in reverse).  While a planning model is in force every ``model_update`` carries
it, so that the newest one always says how the loop plans.  A planning model from the
model file (``plan_model``) is in force from the start and is where the learner starts.
"""
from __future__ import annotations

from . import adapt, classes, evidence, wire
from .identification import Phase

__all__ = ["Learning"]


class Learning:
    """The fits of one loop's records (see the module docstring).

    Parameters
    ----------
    loop : str
    ident : Identification
        The loop's step test state (shared with the service).
    outbox : Outbox
        Where fits and models are sent.
    pacer : runtime.reporting.StatusPacer
        Told when a fit makes a status worth sending early.
    say : callable
        ``say(text)``: one log line.
    deliver : callable
        ``deliver(apply)``: run ``apply(ctl) -> events`` under the service's lock with
        its current mode logic ``ctl``, and publish the events.
    mv_min, mv_max : float
        The controller's MV limits (a revised plan must fit inside them).
    per_direction : bool
        Refitted models are adopted for the transient's direction only.
    rel_rms_limit : float, optional
        The refit's poor-fit limit (None: :func:`controller.refit.refit`'s default).
    worker : optional
        Runs the fits: ``submit(job)``, ``close()`` (default a new
        :class:`controller.adapt.Worker` thread; tests pass one run by hand).
    plan_classes : bool
        Learn a planning model beyond the SOPDT (module docstring).
    plan_model : optional
        The planning model in force from the start (:mod:`controller.classes`; None: the
        closed form), or ``{"up": ..., "down": ...}`` (a warm restart's), the learner's
        starting point with ``plan_classes``.
    """

    def __init__(self, loop: str, *, ident, outbox, pacer, say, deliver, mv_min: float,
                 mv_max: float, per_direction: bool = False,
                 rel_rms_limit: float | None = None, worker=None,
                 plan_classes: bool = False, plan_model=None) -> None:
        self.loop, self.ident, self.outbox, self.pacer = loop, ident, outbox, pacer
        self._say, self._deliver = say, deliver
        self.mv_min, self.mv_max = mv_min, mv_max
        self.per_direction, self.rel_rms_limit = per_direction, rel_rms_limit
        #: The evidence the refits are judged against (held-out records, step caps),
        #: per direction with ``per_direction``.
        self.learner = evidence.Learner(per_direction, rel_rms_limit)
        self.worker = worker if worker is not None else adapt.Worker(say)
        #: Set (under the service's lock) when the service stops: a fit finishing then
        #: starts nothing new.
        self.closing = False
        self.last_fit: dict | None = None    #: the status's ``last_fit``
        #: The planning model in force per direction (None: the closed form on the SOPDT).
        pms = plan_model if isinstance(plan_model, dict) else {"up": plan_model,
                                                                "down": plan_model}
        self.plan_models = {"up": pms["up"], "down": pms["down"]}
        #: The planning-model learners by direction, one object for both unless
        #: ``per_direction`` (None without ``plan_classes``); only the worker thread
        #: touches them.
        self.plans = None
        if plan_classes:
            from .planlearn import PlanLearner
            one = PlanLearner(model=pms["up"])
            self.plans = {"up": one, "down": PlanLearner(model=pms["down"])
                          if per_direction else one}
        self._plan_told = False              # a decision published since the start
        self.counters = dict.fromkeys(
            ("refits", "refits_accepted", "models_adopted", "identifications"), 0)

    def finished(self, ctl, ev: dict, msg: dict, lg) -> list[dict]:
        """A record has ended (event ``ev``, published as ``msg``) and its file ``lg``
        has been flushed: queue its fit (lock held).  Returns the events to publish
        (what the loop does when there is nothing to fit)."""
        step = ev["kind"] == "step_test_done"
        if lg.error:                             # nothing trustworthy to read back
            self._say(f"no fit: {lg.error}")
            return self.ident.record_lost(ctl, ev) if step else []
        seq = msg["seq"]
        if not step:
            tr = ev["transient"]
            self._run(lambda: adapt.refit_file(lg.path, tr.model, tr.m_ref, self.loop,
                                               self.rel_rms_limit),
                      lambda ctl, res, then: self._refitted(ctl, tr, seq, lg, res, then))
            return []
        ticket, c_back = self.ident.fitting(ev)
        first = ticket.phase is Phase.FITTING

        def fit():
            res = adapt.identify_file(lg.path, c_back, self.mv_max, self.mv_min, self.loop,
                                      self.rel_rms_limit)
            plan = None
            if self.plans is not None and first and res[0] is not None:
                rec = res[3]
                plan = self._plan_fit(self._identify_plans,
                                      (rec["t"], rec["mv"], rec["pv"], float(ev["m0"])))
            return (*res, plan)
        self._run(fit, lambda ctl, res, then: self._identified(ctl, ev, seq, lg, ticket,
                                                               res))
        return []

    def _run(self, fit, apply) -> None:
        """``fit()`` in the worker, then ``apply(ctl, its result, then)`` delivered;
        then, in the worker again, each ``step()`` that ``apply`` put in ``then`` (the
        fits that need what ``apply`` decided)."""
        def job():
            result = fit()
            then: list = []
            self._deliver(lambda ctl: apply(ctl, result, then))
            for step in then:
                step()
        self.worker.submit(job)

    def _identify_plans(self, record):
        """The step test's record to every direction's plan learner (worker thread);
        the first one's decision."""
        learners = [self.plans["up"]] + ([self.plans["down"]]
                                         if self.plans["down"] is not self.plans["up"] else [])
        return [lr.identified(record) for lr in learners][0]

    def _plan_fit(self, decide, *args):
        """``decide(*args)`` (a :class:`PlanLearner` step, worker thread): its decision,
        or the text of what went wrong (a bug in a fit must not lose the SOPDT's)."""
        try:
            return decide(*args)
        except Exception as e:
            return f"plan-model fit failed: {type(e).__name__}: {e}"

    def _refitted(self, ctl, tr, event_seq: int, lg, result, then: list) -> list[dict]:
        """Transient ``tr`` refitted from its file, starting from the model it used;
        with a plan learner, its record's classification queued on ``then``."""
        fit, rec = result
        self.counters["refits"] += 1
        self.counters["refits_accepted"] += fit.accepted
        adopt, why, revised, decision = adapt.refit_decision(
            self.learner, fit, tr, rec, self.mv_max, self.mv_min, lg.error)
        direction = tr.direction if self.per_direction else None
        if adopt:
            ctl.set_model(decision.model, direction)
            ctl.retune_pid()
        learn = (self.plans is not None and not self.closing
                 and adapt.file_problem(rec, tr, lg.error) is None)
        self._publish_fit(ctl.t, fit.to_dict(), lg, "refit", adopt, why, event_seq,
                          decision.model, direction or "both", close=not learn,
                          direction=tr.direction, r0=tr.r0, r=tr.r, m0=tr.m_ref,
                          model0=tr.model, revised=revised)
        if learn:
            record = (rec["t"], rec["mv"], rec["pv"], float(tr.m_ref))
            sopdt = ctl.model_for(tr.r0, tr.r)        # what the closed form plans with
            # A record that starts moving breaks the fit's rest start: no evidence.
            usable = tr.start == "rest"
            fit_seq = self.last_fit["seq"]

            def step():
                plan = self._plan_fit(self.plans[tr.direction].learn, record, sopdt,
                                      usable)
                self._deliver(lambda ctl: self._plan_learned(ctl, plan, fit_seq, lg,
                                                             tr.direction))
            then.append(step)
        return []

    def _plan_learned(self, ctl, plan, fit_seq: int, lg, direction: str) -> list[dict]:
        """The plan learner's decision ``plan`` on a transient's record of ``direction``
        (or the text of its failure): in force from the next change (of that direction
        with ``per_direction``), published when it is the first or a change; then the
        record's file is closed."""
        try:
            if isinstance(plan, str):
                self._say(f"{plan}; planning model unchanged")
            elif not self._apply_plan(ctl, plan, direction):
                pass
            elif plan.changed or not self._plan_told:
                self._publish_plan(ctl, plan, "refit", fit_seq, lg, direction)
            else:
                self._say(f"planning model unchanged: {plan.reason}")
        finally:
            lg.close()
        return []

    def _apply_plan(self, ctl, plan, direction: str | None = None) -> bool:
        """Plan changes (of ``direction`` with ``per_direction``, else both) on
        ``plan.model`` from the next one; False (said) when the mode logic refuses it."""
        only = direction if self.per_direction else None
        try:
            ctl.set_plan_model(plan.model, only, evidence=plan.evidence)
            ctl.retune_pid()          # from the planning model's half-rule SOPDT
        except ValueError as e:
            self._say(f"planning model refused: {e}")
            return False
        for d in ("up", "down") if only is None else (only,):
            self.plan_models[d] = plan.model
        return True

    def _publish_plan(self, ctl, plan, source: str, fit_seq: int | None, lg,
                      direction: str | None = None) -> None:
        """A ``model_update`` (version 2) with the planning model of ``plan``: for the
        direction it is for with ``per_direction``, else per distinct SOPDT in use."""
        up, down = ctl.models["up"], ctl.models["down"]
        if self.per_direction and direction is not None:
            pairs = [(direction, ctl.models[direction])]
        else:
            pairs = [("both", up)] if up == down else [("up", up), ("down", down)]
        for d, m in pairs:
            self.publish_model(m, d, source, plan.reason, ctl.t, fit_seq, lg,
                               plan_model=plan.model, adopted=False)

    def _identified(self, ctl, ev: dict, event_seq: int, lg, ticket, result) -> list[dict]:
        """A step test identified from its file (and, with a plan learner, classified);
        then back to the pre-test PV."""
        model, fit, why, rec, plan = result
        self.counters["identifications"] += 1
        if not self.ident.current(ticket):       # started over meanwhile
            lg.close()
            return []
        where = {"m0": ev["m0"], "r0": ev["c0"]}
        if ticket.phase is Phase.FITTING_BACK:
            adopt, why, applies_to = self.ident.stepped_back(ctl, ev, model, why)
            if adopt:
                self._hold_out_step_test(fit, rec, ev["m0"], applies_to)
            self._publish_fit(ctl.t, fit, lg, "identify", adopt, why, event_seq, model,
                              applies_to, **where)
            return self.ident.regulate(ctl, "identified")
        adopt, why = self.ident.identified(ctl, ev, model, why)
        told = wire.NO_PLAN
        if adopt:
            self._hold_out_step_test(fit, rec, ev["m0"], None)
            if isinstance(plan, str):
                self._say(f"{plan}; planning on the closed form")
            elif plan is not None and self._apply_plan(ctl, plan):
                told, why = plan.model, f"{why}; {plan.reason}"
        self._publish_fit(ctl.t, fit, lg, "identify", adopt, why, event_seq, model, "both",
                          plan_model=told, **where)
        if not adopt or self.closing:
            return []
        return self.ident.go_back(ctl, ev)

    def _hold_out_step_test(self, fit: dict, rec: dict, m0: float,
                            direction: str | None) -> None:
        """A model adopted from a step test (record ``rec`` from rest at MV ``m0``, its
        fit ``fit``): the step test's record becomes the held-out record of
        ``direction`` (the step back's), or, for the first step (None), of every
        direction with what was learned from transients forgotten
        (:class:`controller.evidence.Learner`)."""
        c = rec["pv"]
        noise, exc = fit.get("noise"), fit.get("excursion")
        held = evidence.Record(rec["t"], rec["mv"], c, float(m0), float(noise or 0.0),
                               float(exc) if exc else float(c.max() - c.min()))
        self.learner.hold_out(held, direction)

    def _publish_fit(self, t, fit: dict, lg, source: str, adopt: bool, why: str,
                     event_seq: int, model, applies_to: str, close: bool = True,
                     plan_model=wire.NO_PLAN, **kw) -> None:
        """Publish the fit (and the adopted model, with ``plan_model`` as
        :meth:`publish_model`), write them to the record's file, close it (unless
        ``close`` is False: more is to come)."""
        msg = self.outbox.send("fit_result", wire.fit_message(
            fit, t=t, source=source, adopted=adopt, adoption=why, file=lg.path,
            event_seq=event_seq, **kw), [lg])
        self.last_fit = {"seq": msg["seq"], "source": source, "verdict": msg["verdict"],
                         "adopted": bool(adopt), "adoption": msg["adoption"]}
        if adopt:
            self.publish_model(model, applies_to, source, why, t, msg["seq"], lg,
                               plan_model=plan_model)
        if close:
            lg.close()
        self._say(f"{source} {msg['verdict']}, {'ADOPTED' if adopt else 'not adopted'}: "
                  f"{why}")
        self.pacer.soon()

    def publish_model(self, model, direction: str, source: str, reason: str, t,
                      fit_seq: int | None = None, lg=None, plan_model=wire.NO_PLAN,
                      adopted: bool = True) -> None:
        """Publish a ``model_update`` (``direction``: up, down or both; ``source``:
        config, refit or identify), also into transient file ``lg``.

        ``plan_model``: the planning model the message announces (None: the closed
        form; version 2 either way); by default the one in force, when there is one
        (version 2), else none (version 1, as before the classes).  ``adopted``: the
        SOPDT ``model`` is newly adopted (counted in ``models_adopted`` unless from
        the configuration); False for a planning model's own announcement."""
        self.counters["models_adopted"] += adopted and source != "config"
        in_force = self.plan_models["down" if direction == "down" else "up"]
        if plan_model is wire.NO_PLAN and in_force is not None:
            plan_model = in_force
        if plan_model is not wire.NO_PLAN:
            self._plan_told = True
        self.outbox.send("model_update", wire.model_message(
            model, t=t, direction=direction, source=source, reason=reason,
            fit_seq=fit_seq, file=None if lg is None else lg.path, plan_model=plan_model),
            [lg])
        plan = ("" if plan_model is wire.NO_PLAN else "; planning on the closed form"
                if plan_model is None else f"; planning on {classes.describe(plan_model)}")
        self._say(f"model ({direction}, {source}): {model}{plan}")

    def close(self) -> None:
        """Finish the queued fits, then stop the worker."""
        self.worker.close()
