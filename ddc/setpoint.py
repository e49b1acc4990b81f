"""``ddc setpoint VALUE``: ask the supervisor for a new set point; prints the plan or the
reason it was refused (exit 0 accepted, 1 refused)."""
from __future__ import annotations

import math
import uuid

from .common import fmt, print_json
from .sitecmd import add_state_arg, connect, pick_loop, site_info, site_of


def add_parser(sub) -> None:
    p = sub.add_parser("setpoint", help="request a new set point through the supervisor",
                       description="Sends the request to the supervisor, which validates it "
                       "(finite, in the PV range, reachable with the MV limits under the current "
                       "model, not in a ramp lock-out) and publishes it only when accepted.")
    add_state_arg(p)
    p.add_argument("value", metavar="VALUE", help="new set point, PV units")
    p.add_argument("--loop", help="loop name (default: the site's only loop)")
    p.add_argument("--preview", action="store_true", help="plan only: publish nothing")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the reply")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    p.set_defaults(run=run)


def request(session, loop: str, r: float, preview: bool = False, timeout: float = 5.0,
            source: str = "ddc setpoint") -> dict:
    """Send one setpoint_request; the decoded setpoint_reply (or a local ``refused``)."""
    from supervisor.client import ask
    req = {"loop": loop, "r": r, "request_id": uuid.uuid4().hex[:16], "source": source}
    if preview:
        req["preview"] = True
    return ask(session, req, timeout)


def run(args) -> int:
    site = site_of(args)
    info = site_info(site)
    loop = pick_loop(info, args.loop)
    try:
        r = float(args.value)
    except ValueError:
        r = math.nan
    if not math.isfinite(r):
        rep = {"loop": loop, "status": "invalid", "reason": f"not a finite number: {args.value!r}"}
    else:
        session = connect(info)
        try:
            rep = request(session, loop, r, args.preview, args.timeout)
        finally:
            session.close()
    ok = rep["status"] in ("accepted", "previewed")
    if args.json:
        print_json(rep)
    elif ok:
        plan = rep.get("plan") or {}
        times = ", ".join(f"{k} {fmt(plan.get(k), 's')}" for k in ("t2", "t4", "t5") if plan.get(k) is not None)
        print(f"{rep['status']}: {loop} set point {r:g}" + (f"; plan {times}" if times else "")
              + (f" ({rep['reason']})" if rep.get("reason") else ""))
    else:
        print(f"{rep['status']}: {rep['reason']}")
    return 0 if ok else 1
