"""A transient file read back: what one transient (or step test) was, from its content.

The files are written by :class:`controller.transient_log.TransientLog` for the
controller service (:mod:`controller.recording`): the pre-roll at rest, the set point,
every message of the loop until the record ends, then the fit.  What a transient was
is read from the content, not the name:

* the ``transient_started`` event gives r0, r, the time zero ``t_start``, the plan (t2,
  t4, t5 relative to ``t_start``; a ``replanned`` event's plan replaces it) and the
  model used; ``transient_done`` the controller's own figures;
* a step test file opens with ``step_test_started`` (PV ``c0``, MV step ``dm``) instead,
  and has neither plan nor figures;
* the figures are :func:`controller.metrics.summary` of the recorded samples from
  ``t_start``, under its noise rule (the noise SD measured on the pre-roll before
  ``t_start``; ``noise_sd`` and the bands used are among the figures);
* the refit's ``fit_result`` (an identification's only when it is the file's one fit)
  and, when adopted, its ``model_update``.

A file cut short by a crash is read up to its last flush: a file without a footer is
being written, or was left by a crash when unchanged for :data:`STALE_S`.
"""
from __future__ import annotations

import time
from pathlib import Path

# numpy, mcap (through schemas.mcaplog) and the metrics load on first read, so that
# `ddc log --help` and listing commands start without them.

__all__ = ["read_summary", "file_time", "STALE_S"]

#: A file without a footer not modified for this long is taken as left by a crash, s.
STALE_S = 10.0


def file_time(path: Path) -> str:
    """``YYYY-mm-dd HH:MM:SS`` from the file name, else its modification time."""
    from .transient_log import parse_name
    return _time(path, parse_name(path.name))


def _time(path: Path, name) -> str:
    if name:
        ts = name[1]
        return f"{ts[:4]}-{ts[4:6]}-{ts[6:8]} {ts[9:11]}:{ts[11:13]}:{ts[13:15]}"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(path.stat().st_mtime))


def _state(path: Path, complete: bool) -> str:
    """``complete``, ``writing`` (no footer yet) or ``crashed`` (no footer, and
    unchanged for :data:`STALE_S`)."""
    if complete:
        return "complete"
    return "writing" if time.time() - path.stat().st_mtime < STALE_S else "crashed"


def read_summary(path) -> tuple[dict, dict]:
    """``(info, record)`` of one transient file: ``info`` its summary (plain data, JSON
    ready; times in plant s), ``record`` :func:`schemas.mcaplog.read_record`."""
    from schemas.mcaplog import is_complete, read_record

    from .transient_log import parse_name

    path = Path(path)
    rec = read_record(path)
    msgs = rec["messages"]
    events = msgs.get("transient_event", [])
    step, started, done = _opening(events)
    plan, replans = _plan(started, events)
    r0, r, t_start = _change(started, plan, rec, msgs.get("setpoint", []), step)
    fit, adopted, adopted_direction = _learnt(msgs)
    name = parse_name(path.name)
    complete = is_complete(path)
    t = rec["t"]
    info = {
        "file": str(path), "kind": "step test" if step else "transient",
        "loop": started.get("loop") or (name[0] if name else None),
        "time": _time(path, name), "dm": started.get("dm") if step else None,
        "r0": _num(r0), "r": _num(r), "direction": started.get("direction"),
        "t_start": float(t_start), "samples": int(t.size),
        "duration": float(t[-1] - t_start) if t.size else 0.0,
        "plan": plan or None, "replans": replans, "model": started.get("model"),
        "metrics": _figures(rec, r0, r, t_start),
        "controller_metrics": (done or {}).get("metrics"),
        "fit": fit, "adopted_model": adopted, "adopted_direction": adopted_direction,
        "started": bool(started), "finished": done is not None,
        "aborted": next((e.get("reason", "") for e in events
                         if e["kind"] == "transient_aborted"), None),
        "complete": complete, "state": _state(path, complete),
    }
    return info, rec


def _num(x):
    return None if x is None else float(x)


def _first(events: list, kind: str) -> dict | None:
    return next((e for e in events if e["kind"] == kind), None)


def _opening(events: list) -> tuple[bool, dict, dict | None]:
    """``(step test?, the opening event or {}, the closing event or None)``."""
    started = _first(events, "transient_started")
    if started is None:
        step = _first(events, "step_test_started")
        if step is not None:
            return True, step, _first(events, "step_test_done")
    return False, started or {}, _first(events, "transient_done")


def _plan(started: dict, events: list) -> tuple[dict, int]:
    """The change's plan at the end (the last replan's; a fast-finish correction's
    ``corrected`` event carries its own) and how many replans."""
    plan = dict(started.get("plan") or {})
    replans = [e for e in events if e["kind"] == "replanned"]
    for e in replans:
        plan = dict(e.get("plan") or plan)
    return plan, len(replans)


def _change(started: dict, plan: dict, rec: dict, setpoints: list, step: bool):
    """``(r0, r, t_start)``: from the opening event, else guessed from the plan, the
    first set point and the first sample (r0 or r None when nothing tells)."""
    t, pv = rec["t"], rec["pv"]
    r0 = started.get("c0") if step else started.get("r0", plan.get("r0"))
    if r0 is None and pv.size:
        r0 = float(pv[0])
    r = started.get("r", plan.get("r"))
    if r is None and setpoints and not step:
        r = setpoints[0]["r"]
    t_start = started.get("t_start", started.get("t"))
    if t_start is None:
        t_start = float(t[0]) if t.size else 0.0
    return r0, r, t_start


def _figures(rec: dict, r0, r, t_start: float) -> dict | None:
    """:func:`controller.metrics.summary` of the change, when there is one and at least
    two samples from ``t_start``."""
    from .metrics import summary

    t = rec["t"]
    if int((t >= t_start).sum()) < 2 or r0 is None or r is None or r == r0:
        return None
    return summary(t, rec["pv"], r0, r, t_change=t_start)


def _learnt(msgs: dict) -> tuple[dict | None, dict | None, str | None]:
    """``(fit, adopted model, its direction)``: the file's refit (an identification's
    fit only when there is no refit), the model it adopted (its ``model_update``, else
    the fit's own parameters) unless the fit says not adopted."""
    fits = msgs.get("fit_result", [])
    fit = ([f for f in fits if f.get("source", "refit") == "refit"] or fits or [None])[-1]
    update = _update(msgs.get("model_update", []), fit)
    adopted = update["model"] if update else _fit_model(fit)
    if fit is not None and fit.get("adopted") is False:     # the fit's own word wins
        adopted = None
    return fit, adopted, (update or fit or {}).get("direction") if adopted else None


def _update(updates: list, fit: dict | None) -> dict | None:
    """The last refit ``model_update`` of ``fit`` (or of no fit in particular)."""
    mine = [m for m in updates if m.get("source") == "refit"
            and (fit is None or m.get("fit_seq") in (None, fit["seq"]))]
    return mine[-1] if mine else None


def _fit_model(fit: dict | None) -> dict | None:
    """An adopted fit's own model parameters (a file without its model_update)."""
    from .models import PARAMS

    if fit and fit.get("adopted") and fit.get("Kp") is not None:
        return {k: fit[k] for k in PARAMS if fit.get(k) is not None}
    return None
