"""A warm restart: what a controller keeps on disk so that, started again after a crash,
it resumes with what it had learned instead of a new step test.

One JSON file per loop, ``<runs>/<loop>/controller-state.json``, written whole and
renamed into place (a kill -9 leaves the old file or the new one, never half of one)
whenever the adopted models or the set point change:

``models``
    The SOPDT model per direction (``{"up": {...}, "down": {...}}``,
    :meth:`controller.models.SOPDT.to_dict`).
``plan_models``
    The planning model per direction (:func:`controller.classes.to_dict`, or null).
``setpoint``
    The set point, PV units.
``configured``
    The initial models the controller was configured with (null with ``--identify``):
    a changed configuration wins over what was learned from the old one.
``plant``
    The plant's identity (name, MV limits, units): models are never carried over to
    another process.
``log_file``
    The transient (or step test) file being written, or null: a controller killed
    mid-transient leaves it without its end, and the next start closes it, marked
    aborted (:func:`close_orphan`).
``run``, ``t``, ``stopped``
    The plant run (its description's ``run``), the plant time of the last write (s) and
    whether the controller stopped cleanly.
    The set point is restored only after a crash (not ``stopped``) of a controller whose
    plant ran on (its time is not earlier than ``t``): after a clean stop, or with a
    plant started afresh, the loop takes over where the PV is.

Adapter (file I/O); the decisions are :func:`resume`'s, pure.
"""
from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from . import classes
from .models import SOPDT

__all__ = ["STATE_FILE", "VERSION", "Resume", "StateWriter", "state_path", "identity",
           "load", "save", "resume", "close_orphan"]

STATE_FILE = "controller-state.json"
VERSION = 1


def state_path(runs, loop: str) -> Path:
    """Where ``loop``'s warm-restart state lives under the runs directory ``runs``."""
    return Path(runs) / loop / STATE_FILE


def identity(plant: dict) -> dict:
    """The plant's identity from its description: what must match for a model to be
    carried over."""
    return {k: plant.get(k) for k in ("name", "mv_min", "mv_max", "pv_units", "mv_units")}


def load(path) -> tuple[dict | None, str]:
    """``(state, why)``: the saved state, or None and why not (no file, unreadable)."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None, "no saved state"
    except (OSError, ValueError) as e:
        return None, f"saved state {path} unreadable ({type(e).__name__}: {e})"
    if not isinstance(doc, dict) or doc.get("version") != VERSION:
        return None, f"saved state {path} is not version {VERSION}"
    return doc, ""


def save(path, state: dict) -> None:
    """Write ``state`` to ``path`` atomically (a temporary file renamed over it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump({"version": VERSION, **state}, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class StateWriter:
    """Writes the newest state handed to it on a thread of its own: the sample loop
    never waits for a disk, and a burst of set points (a storm: 900 a second) is one
    write of the last.  A crash loses only what was handed over in the last write's
    time (milliseconds).

    Parameters
    ----------
    path : Path
    failed : callable
        ``failed(text)`` when a write fails (the next state is tried again).
    """

    def __init__(self, path, failed) -> None:
        self.path, self._failed = Path(path), failed
        self._cond = threading.Condition()
        self._next: dict | None = None
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="warmstart", daemon=True)
        self._thread.start()

    def put(self, state: dict) -> None:
        """Write ``state`` soon (replacing one handed over and not yet written)."""
        with self._cond:
            self._next = state
            self._cond.notify()

    def close(self, timeout: float = 5.0) -> None:
        """Write what is pending, then stop."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._next is None and not self._closing:
                    self._cond.wait()
                state, self._next = self._next, None
                if state is None:
                    return
            try:
                save(self.path, state)
            except OSError as e:
                self._failed(f"cannot save the warm-restart state {self.path}: {e}")


@dataclass(frozen=True)
class Resume:
    """What a starting controller takes from a saved state.

    Attributes
    ----------
    models : dict or None
        ``{"up": SOPDT, "down": SOPDT}`` to start with (no step test), or None.
    plan_models : dict or None
        ``{"up": model or None, "down": ...}``, or None.
    setpoint : float or None
        The set point to regulate at from the first sample, PV units (None: the PV).
    note : str
        One line for the log: what was resumed, or why nothing was.
    """

    models: dict | None = None
    plan_models: dict | None = None
    setpoint: float | None = None
    note: str = ""


def _models(doc: dict) -> dict | None:
    try:
        return {d: SOPDT.from_dict(doc["models"][d]) for d in ("up", "down")}
    except (KeyError, TypeError, ValueError):
        return None


def _plan_models(doc: dict) -> dict | None:
    pms = doc.get("plan_models")
    if not isinstance(pms, dict):
        return None
    try:
        return {d: None if pms.get(d) is None else classes.from_dict(pms[d])
                for d in ("up", "down")}
    except (KeyError, TypeError, ValueError):
        return None


def resume(doc: dict | None, plant: dict, configured: dict | None) -> Resume:
    """What to resume from the saved state ``doc`` for the plant described by ``plant``
    (its ``plant_description``), configured with initial models ``configured``
    (``{"up": dict, "down": dict}`` as saved, or None with identification)."""
    if doc is None:
        return Resume()
    if doc.get("plant") != identity(plant):
        return Resume(note="saved models are of another plant: not used")
    if doc.get("configured") != configured:
        return Resume(note="the configured initial model changed since the saved models "
                           "were learned: starting from the configured one")
    models = _models(doc)
    if models is None:
        return Resume(note="saved models unusable: not used")
    sp = doc.get("setpoint")
    crashed = not doc.get("stopped", True)
    # The plant run it was regulating: the same run id (a simulator's), or, from a plant
    # that names none, a plant time not earlier than the saved one.
    same_run = (doc.get("run") == plant.get("run") if plant.get("run") or doc.get("run") else
                isinstance(doc.get("t"), (int, float)) and plant.get("t", 0.0) >= doc["t"])
    keep_sp = crashed and same_run and isinstance(sp, (int, float))
    return Resume(models=models, plan_models=_plan_models(doc),
                  setpoint=float(sp) if keep_sp else None,
                  note="resuming with the saved models (no step test)"
                       + (f" and set point {sp:.6g}" if keep_sp else ""))


def close_orphan(path, loop: str, reason: str) -> tuple[float, int] | None:
    """Close the transient file ``path`` a killed controller left open: everything
    readable in it, then a ``transient_aborted`` event with ``reason``, rewritten as a
    complete file in its place (so ``ddc log list`` shows it aborted, and no refit takes
    it for a whole transient).  Returns ``(plant time of its last message, messages
    kept)``, or None when there is nothing to close (no such file, or it is complete)."""
    from schemas import codec, keys
    from schemas.mcaplog import is_complete, recover

    path = Path(path)
    if not path.is_file() or is_complete(path):
        return None
    ended: list = []

    def aborted(out, t_last: float) -> None:
        ev = {"loop": loop, "seq": 0, "t": t_last, "kind": "transient_aborted",
              "reason": reason}
        codec.encode("transient_event", ev)          # the contract, checked
        out.write(keys.event(loop), "transient_event", ev, t=t_last)
        ended.append(t_last)

    # Copied whole into a new file, then renamed over the old one.
    tmp = path.with_name(path.name + ".closed")
    n = recover(path, tmp, aborted)
    os.replace(tmp, path)
    return ended[0], n
