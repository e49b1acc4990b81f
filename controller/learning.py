"""Learning from finished records: the refit of every transient and the identification
from every step test, their adoption, and the ``fit_result`` / ``model_update`` messages.

Each fit reads its record back from the transient file (:mod:`controller.adapt`), in one
worker thread (:class:`controller.adapt.Worker`) so the sample loop never waits for one.
What the fit changes is changed through ``deliver``: the service runs it under its lock
with the mode logic in force then, and publishes the events it returns.  What is
checked before a model is adopted is written down in :mod:`controller.adapt`; the step
test's own decisions are :class:`controller.identification.Identification`'s.
"""
from __future__ import annotations

from . import adapt, evidence, wire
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
    """

    def __init__(self, loop: str, *, ident, outbox, pacer, say, deliver, mv_min: float,
                 mv_max: float, per_direction: bool = False,
                 rel_rms_limit: float | None = None, worker=None) -> None:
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
                      lambda ctl, res: self._refitted(ctl, tr, seq, lg, res))
            return []
        ticket, c_back = self.ident.fitting(ev)
        self._run(lambda: adapt.identify_file(lg.path, c_back, self.mv_max, self.mv_min,
                                              self.loop, self.rel_rms_limit),
                  lambda ctl, res: self._identified(ctl, ev, seq, lg, ticket, res))
        return []

    def _run(self, fit, apply) -> None:
        """``fit()`` in the worker, then ``apply(ctl, its result)`` delivered."""
        def job():
            result = fit()
            self._deliver(lambda ctl: apply(ctl, result))
        self.worker.submit(job)

    def _refitted(self, ctl, tr, event_seq: int, lg, result) -> list[dict]:
        """Transient ``tr`` refitted from its file, starting from the model it used."""
        fit, rec = result
        self.counters["refits"] += 1
        self.counters["refits_accepted"] += fit.accepted
        adopt, why, revised, decision = adapt.refit_decision(
            self.learner, fit, tr, rec, self.mv_max, self.mv_min, lg.error)
        direction = tr.direction if self.per_direction else None
        if adopt:
            ctl.set_model(decision.model, direction)
            ctl.retune_pid()
        self._publish_fit(ctl.t, fit.to_dict(), lg, "refit", adopt, why, event_seq,
                          decision.model, direction or "both", direction=tr.direction,
                          r0=tr.r0, r=tr.r, m0=tr.m_ref, model0=tr.model, revised=revised)
        return []

    def _identified(self, ctl, ev: dict, event_seq: int, lg, ticket, result) -> list[dict]:
        """A step test identified from its file; then back to the pre-test PV."""
        model, fit, why, rec = result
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
        if adopt:
            self._hold_out_step_test(fit, rec, ev["m0"], None)
        self._publish_fit(ctl.t, fit, lg, "identify", adopt, why, event_seq, model, "both",
                          **where)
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
                     event_seq: int, model, applies_to: str, **kw) -> None:
        """Publish the fit (and the adopted model), write them to the record's file,
        close it."""
        msg = self.outbox.send("fit_result", wire.fit_message(
            fit, t=t, source=source, adopted=adopt, adoption=why, file=lg.path,
            event_seq=event_seq, **kw), [lg])
        self.last_fit = {"seq": msg["seq"], "source": source, "verdict": msg["verdict"],
                         "adopted": bool(adopt), "adoption": msg["adoption"]}
        if adopt:
            self.publish_model(model, applies_to, source, why, t, msg["seq"], lg)
        lg.close()
        self._say(f"{source} {msg['verdict']}, {'ADOPTED' if adopt else 'not adopted'}: "
                  f"{why}")
        self.pacer.soon()

    def publish_model(self, model, direction: str, source: str, reason: str, t,
                      fit_seq: int | None = None, lg=None) -> None:
        """Publish a ``model_update`` (``direction``: up, down or both; ``source``:
        config, refit or identify), also into transient file ``lg``."""
        self.counters["models_adopted"] += source != "config"
        self.outbox.send("model_update", wire.model_message(
            model, t=t, direction=direction, source=source, reason=reason,
            fit_seq=fit_seq, file=None if lg is None else lg.path), [lg])
        self._say(f"model ({direction}, {source}): {model}")

    def close(self) -> None:
        """Finish the queued fits, then stop the worker."""
        self.worker.close()
