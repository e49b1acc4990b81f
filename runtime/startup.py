"""Queries every service makes of another at start-up."""
from __future__ import annotations

import threading
import time

from schemas import codec, keys
from schemas.codec import WireError

__all__ = ["DescribeError", "describe_plant", "operating_limits", "start_when_described",
           "describe_once"]


class DescribeError(RuntimeError):
    """The plant did not describe itself (no answer, or an invalid description)."""


def describe_plant(session, loop: str, timeout: float, stop: threading.Event,
                   retry: float = 0.1) -> dict | None:
    """The plant's description from its queryable ``ddc/<loop>/plant/describe``, asking
    again every ``retry`` s until it answers: the plant may start after the caller.

    Returns the decoded ``plant_description``, or None when ``stop`` is set first.

    Raises
    ------
    DescribeError
        After ``timeout`` s without a valid description (with the last problem seen).
    """
    key = keys.plant_describe(loop)
    deadline = time.monotonic() + timeout
    last = "no reply"
    while not stop.is_set():
        left = deadline - time.monotonic()
        if left <= 0:
            raise DescribeError(f"no plant description: the plant of loop {loop} did not "
                                f"describe itself on {key} within {timeout:g} s ({last}); "
                                "is plant_sim running and connected?")
        for reply in session.get(key, timeout=min(1.0, left)):
            if reply.ok is None:
                last = f"error reply: {reply.err.payload.to_bytes()[:200]!r}"
                continue
            try:
                return codec.decode("plant_description", reply.ok.payload.to_bytes(), loop)
            except WireError as e:
                last = f"invalid plant description: {e.reason}"
        stop.wait(min(retry, max(0.0, deadline - time.monotonic())))
    return None


def operating_limits(desc: dict, limits, loop: str) -> tuple[float, float]:
    """The MV limits a loop works within, MV units: ``limits`` ``(lo, hi)`` when given
    (ValueError unless inside the plant's MV range of description ``desc``), else the
    plant's range."""
    lo, hi = float(desc["mv_min"]), float(desc["mv_max"])
    if limits is None:
        return lo, hi
    if not lo <= limits[0] < limits[1] <= hi:
        raise ValueError(f"loop {loop}: MV limits {limits[0]:g}:{limits[1]:g} are outside "
                         f"the plant's MV range [{lo:g}, {hi:g}]")
    return float(limits[0]), float(limits[1])


def start_when_described(session, loops, timeout: float, stop: threading.Event, start,
                         say) -> list[threading.Thread]:
    """For a process hosting several loops: in one thread per loop, ask for the loop's
    plant description until it comes (calling ``say(loop, text)`` every ``timeout`` s
    it is still missing), then call ``start(loop, description)``; an exception from
    ``start`` (a configuration that does not fit the plant) is said and that loop is
    left out.  So each loop starts as soon as its own plant answers, and one missing or
    misconfigured loop delays or stops no other.  Returns the threads (each ends once
    its loop has started, been left out, or ``stop`` is set)."""
    def one(loop: str) -> None:
        while not stop.is_set():
            try:
                desc = describe_plant(session, loop, timeout, stop)
            except DescribeError as e:
                say(loop, f"{e}; still waiting")
                continue
            if desc is None:
                return
            try:
                start(loop, desc)
            except Exception as e:
                say(loop, f"not started: {e}")
            return

    threads = [threading.Thread(target=one, args=(lp,), name=f"describe-{lp}", daemon=True)
               for lp in loops]
    for t in threads:
        t.start()
    return threads


def describe_once(prog: str, session, loop: str, timeout: float, stop: threading.Event):
    """For a single-loop service at start: the plant's description, or the exit code to
    end with -- 1 after one line on stderr when none came within ``timeout`` s, 0 when
    ``stop`` was set while waiting."""
    import sys
    try:
        desc = describe_plant(session, loop, timeout, stop)
    except DescribeError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    return 0 if desc is None else desc
