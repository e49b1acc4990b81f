"""Plain-data wire messages of the controller service, built from the mode logic's
events and status (schemas ``transient_event``, ``controller_status``, ``fit_result``,
``model_update``).

Pure functions: no I/O, no clock.  The service adds ``loop`` and ``seq`` and encodes
with :func:`schemas.codec.encode`, which checks every message against its schema.
"""
from __future__ import annotations

from schemas.plain import plain

from . import classes
from .metrics import summary
from .models import SOPDT

__all__ = ["event_message", "event_line", "status_message", "fit_message",
           "model_message", "plan_model_text", "NO_PLAN", "MODEL_VERSION"]

#: ``model_message``'s ``plan_model`` when the message says nothing about a planning
#: model: a version-1 message, exactly as before the classes.
NO_PLAN = object()
#: The ``version`` of a ``model_update`` that carries ``plan_model``.
MODEL_VERSION = 2

_REASON_MAX = 1000


def _short(text: str, n: int = _REASON_MAX) -> str:
    text = str(text)
    return text if len(text) <= n else text[:n - 3] + "..."


def _started(ev: dict) -> dict:
    out = dict(r0=ev["r0"], r=ev["r"], m0=ev["m0"], model=ev["model"],
               plan=plain(ev["plan"]), t_start=ev["t"],
               direction="up" if ev["r"] >= ev["r0"] else "down",
               warnings=[_short(w, 500) for w in ev.get("warnings", [])][:16],
               start=ev.get("start", "rest"))
    if ev.get("plan_model") is not None:
        out["plan_model"] = plain(ev["plan_model"])
    return out


def _switched(ev: dict) -> dict:
    out = {"to": ev["to"], "planned": ev["planned"]}
    if "segment" in ev:                     # a bang of an N-segment plan
        out.update(segment=ev["segment"], mv=ev["mv"])
    return out


def _done(ev: dict) -> dict:
    tr = ev["transient"]
    t, _, pv = tr.record()
    return dict(r0=tr.r0, r=tr.r, m0=tr.m_ref, direction=tr.direction, start=tr.start,
                t_start=tr.t_start, samples=len(tr.t), plan=plain(tr.plan_dict()),
                model=tr.model.to_dict(),
                metrics=plain(summary(t, pv, tr.r0, tr.r, t_change=tr.t_start)))


def _own(ev: dict) -> dict:
    """The service's own kinds: every field, a reason shortened."""
    out = {k: v for k, v in ev.items() if k not in ("kind", "t")}
    if "reason" in out:
        out["reason"] = _short(out["reason"])
    return out


#: The fields of each mode-logic event kind (controller.modes); the fast finish's, the
#: guard's and the adaptation's are ``corrected``, ``abandoned``, ``adapted`` and
#: ``adapt_refused``.  A kind not here is the service's own (:func:`_own`).
_FIELDS = {
    "transient_started": _started,
    "corrected": lambda ev: {"miss": ev["miss"], "plan": plain(ev["plan"])},
    "abandoned": lambda ev: {"to": "REGULATING", "pv": ev["pv"],
                             "reason": _short(ev["reason"])},
    "adapted": lambda ev: {"model": ev["model"]},
    "adapt_refused": lambda ev: {"reason": _short(ev["reason"])},
    "switched": _switched,
    "handoff": lambda ev: {"to": "REGULATING", "planned": ev["planned"], "pv": ev["pv"]},
    "replanned": lambda ev: {"r": ev["r"], "plan": plain(ev["plan"])},
    "setpoint_refused": lambda ev: {"r": ev["r"], "reason": _short(ev["reason"])},
    "transient_done": _done,
    # The mode logic's own abort (controller.modes.interrupt): what is aborted is the
    # service's business (``record``), not the wire's.
    "transient_aborted": lambda ev: {**{k: ev[k] for k in ("r0", "r") if k in ev},
                                     "reason": _short(ev["reason"])},
    "step_test_done": lambda ev: {"dm": ev["dm"], "m0": ev["m0"], "c0": ev["c0"],
                                  "settled": ev["settled"],
                                  "samples": len(ev["record"][0])},
}


def event_message(ev: dict, file: str | None = None) -> dict:
    """The ``transient_event`` fields of one mode-logic event (``loop``/``seq`` not
    included).  ``file``: the MCAP file recording the transient, when there is one."""
    kind = ev["kind"]
    msg = {"kind": kind, "t": ev.get("t")}
    msg.update(_FIELDS.get(kind, _own)(ev))
    if file is not None:
        msg["file"] = str(file)
    return msg


def event_line(msg: dict) -> str:
    """One readable log line for a ``transient_event`` message."""
    parts = [msg["kind"], *_change_parts(msg), *_plan_parts(msg), *_detail_parts(msg)]
    return ": ".join(parts[:1]) + (": " + "; ".join(parts[1:]) if parts[1:] else "")


def _change_parts(msg: dict) -> list[str]:
    """The change, switch and predicted miss of an event line."""
    parts = []
    if "r0" in msg and "r" in msg:
        parts.append(f"{msg['r0']:.6g} -> {msg['r']:.6g}")
    elif "r" in msg:
        parts.append(f"r {msg['r']:.6g}")
    if "to" in msg:
        planned = msg.get("planned")          # an abandoned plan has no planned time
        parts.append(f"to {msg['to']}" + ("" if planned is None
                                          else f" (planned t {planned:.6g} s)"))
    if msg["kind"] == "transient_started" and msg.get("start") == "moving":
        parts.append("from a moving process")
    if "miss" in msg:
        parts.append(f"predicted miss {msg['miss']:+.4g}")
    return parts


def _plan_parts(msg: dict) -> list[str]:
    """The plan, segment and models of an event line."""
    parts = []
    plan = msg.get("plan")
    if plan and msg["kind"] in ("transient_started", "replanned", "corrected"):
        parts.append(f"t2 {plan['t2']:.4g} t4 {plan['t4']:.4g} t5 {plan['t5']:.4g} s after "
                     f"the change, MV {plan['first_bound']:.4g}/{plan['second_bound']:.4g}"
                     f"/{plan['mf']:.4g}" + (f", {len(plan['segments'])} segments"
                                             if plan.get("segments") else ""))
    if "segment" in msg:
        parts.append(f"segment {msg['segment']} MV {msg['mv']:.4g}")
    if "model" in msg and msg["kind"] in ("transient_started", "adapted"):
        parts.append(f"model {SOPDT.from_dict(msg['model'])}")
    if msg.get("plan_model"):
        parts.append(f"planned on {plan_model_text(msg['plan_model'])}")
    return parts


def _detail_parts(msg: dict) -> list[str]:
    """The figures, step, sample count, reason and file of an event line."""
    parts = []
    fig = msg.get("metrics")
    if fig:
        shown = ("settling_2", "settling_10", "overshoot_pct") + (
            ("noise_sd",) if fig.get("noise_sd") else ())    # the noise rule was applied
        parts.append(", ".join(f"{k} {fig[k]:.4g}" if fig.get(k) is not None else f"{k} -"
                               for k in shown))
    if "dm" in msg:
        parts.append(f"MV step {msg['dm']:+.4g}")
    if "samples" in msg:
        parts.append(f"{msg['samples']} samples")
    if "reason" in msg:
        parts.append(msg["reason"])
    if "file" in msg and msg["kind"] in ("transient_started", "step_test_started"):
        parts.append(f"recording {msg['file']}")
    return parts


def status_message(st: dict, *, condition: str, identifying: bool, models_known: bool,
                   extra: dict, progress: dict | None = None) -> dict:
    """``controller_status`` fields from :meth:`TimeOptimalController.status` ``st``
    and the service's ``extra`` fields (counters are merged); ``models`` is null unless
    ``models_known`` (the mode logic holds a placeholder until identified).
    ``progress``: :meth:`controller.identification.Identification.progress`, the
    ``identification`` field while identifying (absent otherwise)."""
    msg = {"t": st["t"], "mode": st["mode"], "condition": condition,
           "pid_mode": st["pid_mode"], "pv": st["pv"], "sp": st["sp"], "mv": st["mv"],
           "pid": plain(st["pid"]), "plan": plain(st["plan"]),
           "models": st["models"] if models_known else None,
           "identifying": identifying}
    if "time_left" in st:
        msg["time_left"] = st["time_left"]
    if st.get("switches") is not None:
        msg["switches"] = plain(st["switches"])
    if st.get("fallback") is not None:
        msg["fallback"] = st["fallback"]
    if st.get("estimate") is not None:
        msg["estimate"] = plain(st["estimate"])
    if st.get("plan_models") is not None:
        msg["plan_models"] = plain(st["plan_models"])
    if progress is not None:
        msg["identification"] = plain(progress)
    counters = dict(st["counters"])
    counters.update(extra.pop("counters", {}))
    msg["counters"] = counters
    msg.update(extra)
    return msg


def fit_message(fit: dict, *, t: float, source: str, adopted: bool, adoption: str,
                file: str, event_seq: int | None = None, direction: str | None = None,
                r0=None, r=None, m0=None, model0: SOPDT | None = None,
                revised: dict | None = None) -> dict:
    """``fit_result`` fields: ``fit`` is :meth:`FitResult.to_dict` (or a minimal
    ``{"verdict", "reason", "n"}`` when no fit could be made)."""
    msg = plain(dict(fit))
    msg["reason"] = _short(msg.get("reason", ""), 2000)
    if "message" in msg:
        msg["message"] = _short(msg["message"], 2000)
    msg.update(t=max(0.0, float(t or 0.0)), source=source, adopted=bool(adopted),
               adoption=_short(adoption, 2000), file=str(file),
               r0=plain(r0), r=plain(r), m0=plain(m0),
               model0=None if model0 is None else model0.to_dict(),
               revised=plain(revised))
    if event_seq is not None:
        msg["event_seq"] = event_seq
    if direction is not None:
        msg["direction"] = direction
    return msg


def plan_model_text(d: dict) -> str:
    """A planning model's JSON form in words (its kind and parameters)."""
    try:
        return classes.describe(classes.from_dict(d))
    except ValueError:                      # shown, not used: say what it is
        return f"{d.get('kind')} model"


def model_message(model: SOPDT, *, t: float, direction: str, source: str,
                  reason: str = "", fit_seq: int | None = None,
                  file: str | None = None, plan_model=NO_PLAN) -> dict:
    """``model_update`` fields (``direction``: ``up``, ``down`` or ``both``).

    ``plan_model``: the planning model of :mod:`controller.classes` the direction's
    changes are planned on (a version-2 message with its JSON form), None for the
    closed form on ``model`` (version 2, ``plan_model`` null), or :data:`NO_PLAN`
    (default) for a version-1 message without the key, as before the classes.
    """
    msg = {"t": max(0.0, float(t or 0.0)), "direction": direction,
           "model": model.to_dict(), "source": source, "reason": _short(reason)}
    if plan_model is not NO_PLAN:
        msg["version"] = MODEL_VERSION
        msg["plan_model"] = None if plan_model is None else plain(classes.to_dict(plan_model))
    if fit_seq is not None:
        msg["fit_seq"] = fit_seq
    if file is not None:
        msg["file"] = str(file)
    return msg
