"""*Adapter*: asking a loop's supervisor for a set point (the client side of its
queryable), for the operator's command and the Foxglove bridge alike."""
from __future__ import annotations

from schemas import codec, keys


def ask(session, req: dict, timeout: float = 5.0) -> dict:
    """Send ``req`` (a ``setpoint_request``) to its loop's supervisor and wait for the
    reply.

    Parameters
    ----------
    session : zenoh.Session
        An open session (the operator's identity where the site checks one).
    req : dict
        The request; ``req["loop"]`` names the loop.
    timeout : float
        Longest wait for the reply, wall s.

    Returns
    -------
    dict
        The decoded ``setpoint_reply``; ``invalid`` when the reply does not decode;
        ``unanswered`` when a supervisor took the request but its answer did not come
        within ``timeout`` (it may yet apply it); ``refused`` when no supervisor
        answered at all (nobody took it).
    """
    loop = req["loop"]
    for reply in session.get(keys.supervisor_request(loop),
                             payload=codec.encode("setpoint_request", req), timeout=timeout):
        if reply.ok is None:                      # Zenoh's own error reply: the timeout
            return {"loop": loop, "status": "unanswered", "reason": (
                f"the supervisor did not answer within {timeout:g} s ({_err(reply)}): it "
                "may still apply the set point; `ddc status` shows the set point in force")}
        try:
            return codec.decode("setpoint_reply", reply.ok.payload.to_bytes(), loop=loop)
        except (codec.WireError, ValueError) as e:
            return {"loop": loop, "status": "invalid", "reason": f"unreadable reply: {e}"}
    return {"loop": loop, "status": "refused",
            "reason": f"no supervisor answered for loop {loop!r} within {timeout:g} s"}


def _err(reply) -> str:
    try:
        return reply.err.payload.to_string()[:200]
    except Exception:
        return "no reply"
