"""Helpers for tests that drive a site through the ``ddc`` command line, as an operator.

``ddc(*args)`` runs ``python -m ddc ARGS`` and returns ``(exit code, stdout, stderr)``.
``setpoint(state, r, ...)`` asks for a set point the way an operator would and asserts it
was accepted: on a realtime site a loaded host can stop the plant's samples for longer
than the controller's PV timeout (0.1 s for a plant sampled every 25 ms of wall time),
the controller then reports BAD and the supervisor rightly refuses set points until the
samples come back.  An operator asks again; so does this helper, but only on that
refusal, and it says how often it had to.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time

DDC = [sys.executable, "-m", "ddc"]

#: The supervisor's words when it refuses because the controller reports BAD
#: (supervisor.validation.controller_busy).
BAD = "the controller reports BAD"


def ddc(*args, timeout: float = 120, env: dict | None = None, cwd=None,
        stdin: str | None = None) -> tuple[int, str, str]:
    """Run ``ddc ARGS``; ``(returncode, stdout, stderr)``."""
    p = subprocess.run([*DDC, *args], input=stdin, capture_output=True, text=True,
                       timeout=timeout, env=env, cwd=cwd)
    return p.returncode, p.stdout, p.stderr


def watchdog_trips(state, loop: str | None = None) -> int:
    """The controller's ``watchdog_trips`` counter (of ``loop``, or the only loop), from
    ``ddc status --json``."""
    code, out, err = ddc("status", "--state", str(state), "--json", "--wait", "2", timeout=60)
    st = json.loads(out)
    rows = st.get("loops") or [st]
    row = next(r for r in rows if loop is None or r.get("loop") == loop)
    return int(row["controller_status"]["counters"]["watchdog_trips"])


def setpoint(state, r, *args: str, tries: int = 8, pause: float = 0.3,
             timeout: float = 120) -> tuple[int, str, str]:
    """``ddc setpoint --state STATE R ARGS`` until it is not refused because the
    controller reports BAD (at most ``tries`` times, ``pause`` s apart), and only if that
    controller's watchdog did trip (a BAD without one is a defect, not load); asserts
    the last answer is ``accepted`` (``previewed`` with ``--preview``: exit 0) and
    returns it."""
    loop = args[args.index("--loop") + 1] if "--loop" in args else None
    for i in range(tries):
        code, out, err = ddc("setpoint", "--state", str(state), str(r), *args,
                             timeout=timeout)
        if BAD not in out or i == tries - 1:
            break
        assert watchdog_trips(state, loop) > 0, f"refused as BAD with no watchdog trip: {out}"
        print(f"setpoint {r}: refused while the controller reported BAD (try {i + 1}); "
              "asking again")
        time.sleep(pause)
    assert code == 0, out + err            # accepted, or previewed with --preview
    return code, out, err
