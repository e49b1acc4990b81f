"""Checking a set-point request: pure functions, no I/O, no clock.

A request is checked in this order, and the first failure is the answer (so the reply
names the most basic problem first):

===========  ==============  ============================================================
status       category        when
===========  ==============  ============================================================
invalid      no_payload      the query carried no payload
invalid      not_json,       the payload is not a ``setpoint_request`` (codec categories)
             schema,
             non_finite
invalid      wrong_loop      a request for another loop
refused      out_of_range    ``r`` outside the configured PV range ``[lo, hi]``
refused      no_plant        MV limits unknown (no plant description yet)
refused      controller_     the controller cannot act on a set point now: it is
             busy            identifying its model (step test: the reason says how long
                             until set points are taken, in plant time and, realtime,
                             wall time) or reports BAD (no PV)
refused      no_model        no model known yet for either direction
refused      no_state        no controller status with PV and MV yet (no rest point)
refused      infeasible      ``switching_times`` says infeasible: the MV holding ``r`` at
                             rest is not strictly inside the MV limits
refused      plan_invalid    ``switching_times`` says invalid (bad model or numbers)
refused      lockout         a ramp lock-out is running (``lockout`` s of plant time after
                             the last change)
accepted /   -               feasible: the plan is ``switching_times`` from the rest point
previewed
===========  ==============  ============================================================

The rest point is the controller's: its last PV and MV at rest, or, while a transient is
in progress, the end of that transient (its target ``r`` and final MV ``mf``), which is
where the next change will start from once the controller re-plans.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from controller.identification import progress_text
from controller.models import SOPDT
from controller.switching import SwitchingResult, SwitchStatus, switching_times
from schemas import codec
from schemas.codec import WireError

__all__ = ["ACCEPTED", "PREVIEWED", "REFUSED", "INVALID", "RestPoint", "Context",
           "Decision", "rest_from_status", "controller_busy", "decode_request",
           "check_setpoint", "validate_request", "reply_message"]

ACCEPTED, PREVIEWED, REFUSED, INVALID = "accepted", "previewed", "refused", "invalid"
_IN_TRANSIENT = ("BANG1", "BANG2", "HOLD")


@dataclass(frozen=True)
class RestPoint:
    """Where the next change starts from.

    Attributes
    ----------
    r0 : float
        PV at rest, PV units.
    m0 : float
        MV at rest, MV units.
    note : str
        Where it came from (for the reply).
    """

    r0: float
    m0: float
    note: str = "controller status"


@dataclass
class Context:
    """What the supervisor knows when it checks a request.

    Attributes
    ----------
    loop : str
        The supervisor's loop.
    mv_min, mv_max : float or None
        MV limits k and K from the plant description, MV units; None before it.
    pv_range : (float, float) or None
        Allowed set points ``[lo, hi]``, PV units; None accepts any feasible value.
    models : dict
        Model in use per direction, ``{"up": SOPDT, "down": SOPDT}`` (either may be
        missing).
    rest : RestPoint or None
        Current rest point; None before the first controller status with PV and MV.
    t : float or None
        Plant time of the latest sample or status seen, s.
    lockout : float
        Ramp lock-out, plant s after a change during which requests are refused; 0: none.
    last_change_t : float or None
        Plant time of the last set point published, s.
    busy : str or None
        Why the controller cannot take a set point now (see :func:`controller_busy`).
    """

    loop: str
    mv_min: float | None = None
    mv_max: float | None = None
    pv_range: tuple[float, float] | None = None
    models: dict = field(default_factory=dict)
    rest: RestPoint | None = None
    t: float | None = None
    lockout: float = 0.0
    last_change_t: float | None = None
    busy: str | None = None


@dataclass
class Decision:
    """The answer to one request (see the module docstring for status and category)."""

    status: str
    reason: str
    category: str | None = None
    r: float | None = None
    request_id: str | None = None
    source: str | None = None
    preview: bool = False
    plan: SwitchingResult | None = None
    model: SOPDT | None = None
    direction: str | None = None
    rest: RestPoint | None = None

    @property
    def ok(self) -> bool:
        """True for accepted and previewed (feasible now)."""
        return self.status in (ACCEPTED, PREVIEWED)


def rest_from_status(msg: dict) -> RestPoint | None:
    """The rest point of a decoded ``controller_status``; None when PV or MV is unknown.

    During a transient the PV is moving, so the end of the plan in progress (its ``r`` at
    ``mf``) is used: a new change made now is re-planned by the controller from there.
    Regulating with the controller's ``fallback`` MV known, the set point at that MV
    (the rest the PID is bringing the process to).  Otherwise the PV is the
    estimator's filtered PV when the status carries the estimate (one sample's
    measurement noise would otherwise enter the check).
    """
    plan = msg.get("plan")
    if msg.get("mode") in _IN_TRANSIENT and plan:
        return RestPoint(float(plan["r"]), float(plan["mf"]), "end of the transient in progress")
    if msg.get("pv") is None or msg.get("mv") is None:
        return None
    if msg.get("mode") == "REGULATING" and msg.get("fallback") is not None \
            and msg.get("sp") is not None:
        # Where the PID takes the process: its MV now may be far from any rest (at a
        # bound after an aborted transient), and a change planned from it looks
        # infeasible (mf beyond the bound) when it is not.
        return RestPoint(float(msg["sp"]), float(msg["fallback"]),
                         "set point and the controller's steady MV for it")
    est = msg.get("estimate") or {}
    if est.get("pv_hat") is not None:
        # The estimator's filtered PV, not one noisy sample (controller.estimator).
        return RestPoint(float(est["pv_hat"]), float(msg["mv"]),
                         "controller status, estimated PV")
    return RestPoint(float(msg["pv"]), float(msg["mv"]), "controller status")


def controller_busy(msg: dict) -> str | None:
    """Why the controller of a decoded ``controller_status`` cannot act on a set point
    now, or None.  It would refuse one itself; refusing here tells the operator why and
    keeps the refused value off the set-point key."""
    if msg.get("identifying") or msg.get("mode") == "STEP_TEST":
        if msg.get("identification"):
            # What the controller expects (controller.identification): how long to wait.
            return f"the controller is {progress_text(msg['identification'])}"
        return "the controller is identifying its model (step test): try again after it"
    if msg.get("condition") == "BAD":
        return "the controller reports BAD (no PV samples): it cannot act on a set point"
    return None


def advance(ctx: Context, t) -> None:
    """Plant time moves forward only (a late or repeated message cannot rewind it)."""
    if t is not None and (ctx.t is None or t > ctx.t):
        ctx.t = float(t)


def observe_model(ctx: Context, direction: str, model: SOPDT, why: str) -> str | None:
    """Mirror the controller's ``model`` for ``direction`` (``up``, ``down`` or
    ``both``); the log line when it changed anything (``why``: where it came from)."""
    dirs = ("up", "down") if direction == "both" else (direction,)
    changed = [d for d in dirs if ctx.models.get(d) != model]
    for d in dirs:
        ctx.models[d] = model
    return f"model {'/'.join(changed)} from {why}: {model}" if changed else None


def observe_status(ctx: Context, msg: dict) -> list[str]:
    """Take what a decoded ``controller_status`` says into ``ctx`` (plant time, rest
    point, busy, models); the log lines of what changed."""
    advance(ctx, msg["t"])
    ctx.rest = rest_from_status(msg)
    lines = []
    busy = controller_busy(msg)
    if busy != ctx.busy:
        lines.append(f"controller {'busy: ' + busy if busy else 'ready for set points'}")
    ctx.busy = busy
    for d, m in (msg.get("models") or {}).items():
        line = observe_model(ctx, d, SOPDT.from_dict(m), "controller status")
        if line:
            lines.append(line)
    return lines


def decode_request(payload, loop: str) -> tuple[dict | None, Decision | None]:
    """Decode a query payload: ``(request, None)`` or ``(None, invalid decision)``."""
    if payload is None or len(payload) == 0:
        return None, Decision(INVALID, "the query carried no setpoint_request payload",
                              "no_payload")
    try:
        return codec.decode("setpoint_request", payload, loop), None
    except WireError as e:
        return None, Decision(INVALID, f"not a valid setpoint_request: {e.reason}",
                              e.category)


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def check_setpoint(r, ctx: Context, *, preview: bool = False,
                   apply_lockout: bool = True) -> Decision:
    """Check the set point ``r`` (PV units) against ``ctx``.

    Parameters
    ----------
    r : float
        Requested set point, PV units.
    ctx : Context
    preview : bool
        Plan only: a feasible request is ``previewed`` instead of ``accepted``.
    apply_lockout : bool
        False for the supervisor's own schedule and optimizer, which the ramp lock-out
        (a guard against operators) does not hold back.

    Returns
    -------
    Decision
        ``plan`` is the ``switching_times`` result whenever one was computed.
    """
    if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r):
        return Decision(INVALID, f"set point must be a finite number (got {r!r})",
                        "non_finite")
    r = float(r)
    d = Decision(REFUSED, "", r=r, preview=preview)
    why = _not_ready(r, ctx)
    if why is not None:
        d.category, d.reason = why
        d.rest = ctx.rest if why[0] == "controller_busy" else None
        return d
    rest = d.rest = ctx.rest
    direction = d.direction = "up" if r >= rest.r0 else "down"
    notes = [f"from r0={_fmt(rest.r0)}, m0={_fmt(rest.m0)} ({rest.note})"]
    d.model = _model_for(ctx, direction, notes)
    res = d.plan = switching_times(d.model, rest.r0, r, ctx.mv_max, ctx.mv_min, rest.m0)
    notes += res.warnings
    if res.status == SwitchStatus.INFEASIBLE:
        d.category, d.reason = "infeasible", res.reason
        return d
    if res.status == SwitchStatus.INVALID:
        d.category, d.reason = "plan_invalid", f"cannot plan: {res.reason}"
        return d
    left = _lockout_left(ctx) if apply_lockout else None
    if left is not None:
        d.category = "lockout"
        d.reason = (f"ramp lock-out: {_fmt(left)} s of {_fmt(ctx.lockout)} s "
                    f"left after the change at t={_fmt(ctx.last_change_t)} s")
        return d
    d.status = PREVIEWED if preview else ACCEPTED
    if res.status == SwitchStatus.DEGENERATE:
        head = f"r={_fmt(r)} equals the rest PV: no transient needed"
    else:
        head = f"t2={_fmt(res.t2)} s, t4={_fmt(res.t4)} s, t5={_fmt(res.t5)} s"
    d.reason = "; ".join([head, *notes])
    return d


def _not_ready(r: float, ctx: Context) -> tuple[str, str] | None:
    """``(category, reason)`` when ``ctx`` cannot take the set point ``r`` whatever the
    plan (out of range, no plant, model or rest point yet, controller busy), else None."""
    if ctx.pv_range is not None:
        lo, hi = ctx.pv_range
        if not lo <= r <= hi:
            return "out_of_range", f"r={_fmt(r)} is outside the PV range [{_fmt(lo)}, {_fmt(hi)}]"
    if ctx.mv_min is None or ctx.mv_max is None:
        return "no_plant", "MV limits unknown: no plant description yet"
    if ctx.busy is not None:            # before no_model: identifying says how long
        return "controller_busy", ctx.busy
    if not ctx.models:
        return "no_model", "no model known yet (waiting for the controller's model_update)"
    if ctx.rest is None:
        return "no_state", "no rest point yet (no controller status with PV and MV)"
    return None


def _model_for(ctx: Context, direction: str, notes: list[str]) -> SOPDT:
    """The model of ``direction``, else the other one (saying so in ``notes``): the
    controller plans with what it has too."""
    model = ctx.models.get(direction)
    if model is None:
        other = "down" if direction == "up" else "up"
        model = ctx.models[other]
        notes.append(f"no {direction} model known: planned with the {other} model")
    return model


def _lockout_left(ctx: Context) -> float | None:
    """Seconds of the ramp lock-out still to run after the last change, or None."""
    if ctx.lockout <= 0 or ctx.last_change_t is None:
        return None
    since = (ctx.t if ctx.t is not None else ctx.last_change_t) - ctx.last_change_t
    return ctx.lockout - since if since < ctx.lockout else None


def validate_request(payload, ctx: Context) -> Decision:
    """Decode and check one query payload (bytes, str or None) for ``ctx.loop``."""
    req, bad = decode_request(payload, ctx.loop)
    if bad is not None:
        return bad
    d = check_setpoint(req["r"], ctx, preview=bool(req.get("preview", False)))
    d.request_id, d.source = req.get("request_id"), req.get("source")
    d.preview = bool(req.get("preview", False))
    return d


def _num(x):
    return None if x is None else float(x)


def reply_message(d: Decision, loop: str, *, seq: int | None = None,
                  t: float | None = None) -> dict:
    """The ``setpoint_reply`` for decision ``d`` (``seq``: of the set point published)."""
    msg = {"loop": loop, "status": d.status, "reason": d.reason[:1000]}
    if d.category is not None:
        msg["category"] = d.category
    for name in ("r", "request_id", "source"):
        v = getattr(d, name)
        if v is not None:
            msg[name] = v
    if d.preview:
        msg["preview"] = True
    if seq is not None:
        msg["seq"] = seq
    if t is not None:
        msg["t"] = float(t)
    if d.direction is not None:
        msg["direction"] = d.direction
    p = d.plan
    if p is not None and p.usable and d.rest is not None:
        msg["plan"] = {"t2": _num(p.t2), "t4": _num(p.t4), "t5": _num(p.t5),
                       "first_bound": _num(p.first_bound),
                       "second_bound": _num(p.second_bound),
                       "m0": float(p.m0), "mf": float(p.mf), "r0": d.rest.r0}
    if d.model is not None:
        msg["model"] = d.model.to_dict()
    return msg
