"""The learning half of the controller service: the step test of ``--identify``, the
refit of every finished transient from its file, adoption, and the model updates.

A mixin of :class:`controller.service.ControllerService` (it uses the service's lock,
mode logic ``ctl``, publishers and transient files): kept apart so that the wire
adapter reads on its own.  Fits run in the worker thread (:class:`controller.adapt.
Worker`); everything they change is changed under the service's lock.  What is checked
before a model is adopted is written down in :mod:`controller.adapt`.
"""
from __future__ import annotations

from . import adapt, wire
from .transient_log import TransientLog

__all__ = ["Learning", "STEP_MIN", "STEP_MAX", "IDENTIFYING", "MODEL_KNOWN"]

#: Step test duration bounds, in sample periods: at least long enough that noise alone
#: cannot look settled, at most long enough for any plant sampled at T/100 or faster.
STEP_MIN, STEP_MAX = 200, 20000
#: ``_ident`` states while identification runs (set points are refused), and those of
#: them in which the first step's model is already adopted (the step back).
IDENTIFYING = ("preroll", "step", "fitting", "step_back", "fitting_back")
MODEL_KNOWN = ("step_back", "fitting_back")


class Learning:
    """Step test, refits and model updates (see the module docstring)."""

    def _start_step_test(self, dm: float | None = None) -> None:
        """Step the MV by ``step_size`` of its span from rest: towards mid-range, or up
        or down as ``step_direction`` says (a nonlinear plant's model depends on it).
        ``dm`` (MV units) given: the step back of ``step_return = "step"``."""
        ctl = self.ctl
        back = dm is not None
        if not back:
            span = self.mv_max - self.mv_min
            mid = 0.5 * (self.mv_max + self.mv_min)
            sign = {"up": 1.0, "down": -1.0}.get(self.cfg.step_direction,
                                                 1.0 if ctl.mv <= mid else -1.0)
            dm = sign * self.cfg.step_size * span
        ctl.start_step_test(dm, STEP_MAX * self.dt, STEP_MIN * self.dt)
        self._ident = "step_back" if back else "step"
        self._open_log(ctl.pv, None)
        self._emit({"kind": "step_test_started", "t": ctl.t, "dm": dm, "m0": ctl.mv,
                    "c0": ctl.pv})

    # -- fits (worker thread) -----------------------------------------------------------

    def _submit_fit(self, ev: dict, msg: dict, lg: TransientLog) -> None:
        """Queue the fit of a finished record (``ev``, published as ``msg``) whose
        file ``lg`` has just been flushed."""
        step, back = ev["kind"] == "step_test_done", self._ident == "step_back"
        if lg.error:                             # nothing trustworthy to read back
            self._say(f"no fit: {lg.error}")
            if step and back:
                self._regulate_after_identification("the step back's file failed")
            elif step:
                self._ident = "failed"
                self.ctl.set_manual(ev["m0"])
            return
        if not step:
            tr = ev["transient"]
            self._worker.submit(lambda: self._refit_job(tr, msg["seq"], lg))
            return
        self._ident = state = "fitting_back" if back else "fitting"
        gen = self._ident_gen
        self._worker.submit(lambda: self._identify_job(ev, msg["seq"], lg, state, gen))

    def _refit_job(self, tr, event_seq: int, lg: TransientLog) -> None:
        """Refit transient ``tr`` from its file, starting from the model it used."""
        fit, rec = adapt.refit_file(lg.path, tr.model, tr.m_ref, self.loop,
                                    self.cfg.rel_rms_limit)
        with self._lock:
            self.counters["refits"] += 1
            self.counters["refits_accepted"] += fit.accepted
            adopt, why, revised = adapt.adoption(fit, tr.model, tr.r0, tr.r, tr.m_ref,
                                                 self.mv_max, self.mv_min)
            if rec["t"].size != len(tr.t) or lg.error:   # never learn from a broken file
                adopt = False
                why = (f"transient file incomplete ({rec['t'].size} of {len(tr.t)} "
                       f"samples{'; ' + lg.error if lg.error else ''}); " + why)
            direction = tr.direction if self.cfg.per_direction else None
            if adopt:
                self.ctl.set_model(fit.model, direction)
                self.ctl.retune_pid()
            self._finish_fit(fit.to_dict(), lg, "refit", adopt, why, event_seq,
                             fit.model, direction or "both", direction=tr.direction,
                             r0=tr.r0, r=tr.r, m0=tr.m_ref, model0=tr.model,
                             revised=revised)

    def _identify_job(self, ev: dict, event_seq: int, lg: TransientLog, state: str,
                      gen: int) -> None:
        """Identify the model from the step test's file; then back to the pre-test PV
        (``state``: ``fitting`` for the first step, ``fitting_back`` for the step back;
        ``gen``: the identification it belongs to)."""
        back = state == "fitting_back"
        c_back = self._ident_c0 if back else ev["c0"]   # where the loop is to end up
        model, fit, why, _ = adapt.identify_file(lg.path, c_back, self.mv_max,
                                                 self.mv_min, self.loop,
                                                 self.cfg.rel_rms_limit)
        with self._lock:
            self.counters["identifications"] += 1
            if self._ident != state or self._ident_gen != gen:   # started over meanwhile
                lg.close()
                return
            if back:
                self._step_back_done(ev, model, fit, why, event_seq, lg)
                return
            if model is not None:
                self.ctl.set_model(model)
                self.ctl.retune_pid()
                self._ident = None
                self._ident_first = model
            else:
                self._ident = "failed"
                self.ctl.set_manual(ev["m0"])
                why += f"; holding the pre-test MV {ev['m0']:.6g} in MANUAL"
            self._finish_fit(fit, lg, "identify", model is not None, why, event_seq,
                             model, "both", m0=ev["m0"], r0=ev["c0"])
            if model is None or self._closing:
                return
            if self.cfg.step_return == "step":   # back by the reverse step, open loop
                self._ident_c0 = ev["c0"]
                self._say(f"stepping the MV back to {ev['m0']:.6g} (identifies the other "
                          f"direction; the PV returns to {ev['c0']:.6g} without a "
                          f"minimum-time move on a one-direction model)")
                self._start_step_test(-ev["dm"])
                return
            res = self.ctl.request_setpoint(ev["c0"])    # back time-optimally
            self._say(f"returning to the pre-test PV {ev['c0']:.6g}: {res.status}")
            self._handle_events(self.ctl.pop_events())

    def _step_back_done(self, ev, model, fit, why, event_seq, lg) -> None:
        """The step back has been fitted (lock held): with ``per_direction`` its model is
        adopted for the direction the PV moved (measured, not the fit's gain sign),
        provided its gain has the first step's sign; then regulate at the pre-test PV."""
        rec_c = ev["record"][2]
        direction = "up" if rec_c.size and rec_c[-1] > ev["c0"] else "down"
        first = self._ident_first
        adopt = False
        if model is None:
            why += "; the first step's model stays for both directions"
        elif not self.cfg.per_direction:
            why = f"not adopted: one model for both directions (no --per-direction); {why}"
        elif first is not None and (model.Kp > 0) != (first.Kp > 0):
            why = (f"not adopted: its gain {model.Kp:.4g} has not the sign of the first "
                   f"step's {first.Kp:.4g}; {why}")
        else:
            adopt = True
            self.ctl.set_model(model, direction)
            self.ctl.retune_pid()
        self._finish_fit(fit, lg, "identify", adopt, why, event_seq, model,
                         direction if adopt else "both", m0=ev["m0"], r0=ev["c0"])
        self._regulate_after_identification("identified")

    def _regulate_after_identification(self, why: str) -> None:
        """End a step-return identification (lock held): REGULATING at the pre-test PV,
        bumpless (the PID takes what the step back left)."""
        self._ident = None
        c0 = self._ident_c0
        self.ctl.set_auto(c0)
        self._say(f"{why}; regulating at the pre-test PV {c0:.6g}")
        self._handle_events(self.ctl.pop_events())

    def _end_identification_on_failsafe(self) -> None:
        """The watchdog put the loop in MANUAL at its fail-safe MV (lock held): a step
        test cannot go on from there.  With a model already identified (the step back)
        it is kept and the loop waits for a set point like any loop after a trip.
        Without one identification fails: a new step test from the fail-safe jump would
        start from a PV still moving, and fit nonsense (a gain of the wrong sign)."""
        if self._ident not in IDENTIFYING:
            return
        self._ident_gen += 1                     # a fit still running is dropped
        if self._ident in MODEL_KNOWN:
            self._ident = None
            self._say("identification ended by the fail-safe: the first step's model stays")
        else:
            self._ident = "failed"
            self._say("identification interrupted by the fail-safe: no model; holding "
                      "the fail-safe MV (restart the controller, or give it --model)")

    def _finish_fit(self, fit: dict, lg, source, adopt, why, event_seq, model, applies_to,
                    **kw) -> None:
        """Publish the fit (and the adopted model), write them to the transient file,
        close it.  Called with the lock held."""
        t = self.ctl.t
        self._fit_seq += 1
        msg = wire.fit_message(fit, t=t, source=source, adopted=adopt, adoption=why,
                               file=lg.path, event_seq=event_seq, **kw)
        self._send("fit_result", "fit", msg, self._fit_seq, [lg])
        self.last_fit = {"seq": self._fit_seq, "source": source, "verdict": msg["verdict"],
                         "adopted": bool(adopt), "adoption": msg["adoption"]}
        if adopt:
            self._publish_model(model, applies_to, source, why, t, self._fit_seq, lg)
        lg.close()
        self._say(f"{source} {msg['verdict']}, {'ADOPTED' if adopt else 'not adopted'}: "
                  f"{why}")
        self._status_soon = True

    def _publish_model(self, model, direction, source, reason, t, fit_seq=None,
                       lg=None) -> None:
        self._model_seq += 1
        self.counters["models_adopted"] += source != "config"
        msg = wire.model_message(model, t=t, direction=direction, source=source,
                                 reason=reason, fit_seq=fit_seq,
                                 file=None if lg is None else lg.path)
        self._send("model_update", "model", msg, self._model_seq, [lg])
        self._say(f"model ({direction}, {source}): {model}")
