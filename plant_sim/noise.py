"""Measurement noise and the unmeasured-load schedule around any plant.

:class:`Disturbed` is itself a :class:`~plant_sim.base.Plant`: the controller cannot tell
it from the plant it wraps.  It owns

* the load schedule (:class:`plant_sim.loads.LoadSchedule`: steps timed from transient
  starts, a seeded Gaussian random walk), applied through the wrapped plant's
  :meth:`~plant_sim.base.Plant.set_load`, so a load goes through the process dynamics
  and shows in :attr:`Disturbed.pv` (unmeasured, but part of the process);
* Gaussian measurement noise, drawn afresh for each PV returned by :meth:`Disturbed.step`
  (not in :attr:`Disturbed.pv`, which is noise-free by the interface's definition).

Everything is deterministic for a given seed; :meth:`Disturbed.reset` restarts the random
streams and the schedule, so a run repeated from reset sees the same noise and load.  The
noise and the walk draw from independent streams, and a step draws nothing, so the noise
sequence of a seed is the same whatever the loads.
"""
from __future__ import annotations

import numpy as np

from .base import Plant
from .loads import LoadSchedule

__all__ = ["Disturbed"]


class _Forward:
    """Attribute read from and written to the wrapped plant."""

    def __set_name__(self, owner, name):
        self.attr = name

    def __get__(self, obj, owner=None):
        return self if obj is None else getattr(obj.plant, self.attr)

    def __set__(self, obj, value):
        setattr(obj.plant, self.attr, value)


class Disturbed(Plant):
    """Wrap ``plant`` with measurement noise and a load schedule.

    Parameters
    ----------
    plant : Plant
        The undisturbed plant (owned by the wrapper from now on).
    noise_sd : float
        Standard deviation of the additive measurement noise, PV units.
    seed : int, optional
        Seed for all random streams; None draws fresh entropy at each reset.
    loads : iterable of str, LoadStep or LoadWalk
        Load specs (:mod:`plant_sim.loads`), in the plant's load units.  Steps are
        timed from transient starts given to :meth:`change_at`; the walk
        (``walk:SD``, load units per sqrt(s)) starts at 0 on reset and moves by
        N(0, SD^2 dt) over each step of ``dt`` s, held over the next step.

    Notes
    -----
    The load applied is :attr:`base_load` (see :meth:`set_load`, default 0) plus the
    scheduled steps plus the walk.  A :meth:`step` is cut at every scheduled step time
    inside it, so a step lands at its own time, not at the next sample.
    """

    name = _Forward()
    pv_name = _Forward()
    pv_units = _Forward()
    mv_name = _Forward()
    mv_units = _Forward()
    mv_min = _Forward()
    mv_max = _Forward()
    load_name = _Forward()
    load_units = _Forward()
    scenario = _Forward()
    t = _Forward()
    saturated = _Forward()
    reference_model = _Forward()

    def __init__(self, plant: Plant, noise_sd: float = 0.0, seed: int | None = None,
                 loads=()) -> None:
        # No super().__init__(): time, saturation and the load live in the wrapped plant.
        if not noise_sd >= 0:
            raise ValueError(f"noise_sd must be >= 0 (got {noise_sd})")
        self.plant = plant
        self.noise_sd = float(noise_sd)
        self.seed = seed
        self.schedule = LoadSchedule(loads)
        self.base_load = 0.0
        self._restart_streams()

    def __getattr__(self, attr):
        # Only reached for attributes not found normally: plant-specific extras.
        if attr == "plant":
            raise AttributeError(attr)
        return getattr(self.plant, attr)

    def _restart_streams(self) -> None:
        # Independent streams, so enabling the walk does not change the noise sequence.
        noise_ss, walk_ss = np.random.SeedSequence(self.seed).spawn(2)
        self._noise_rng = np.random.default_rng(noise_ss)
        self._walk_rng = np.random.default_rng(walk_ss)
        self._walk = 0.0
        self.schedule.restart()

    # -- the load -------------------------------------------------------------------------

    @property
    def load(self) -> float:
        """The load in the process now (base + steps + walk), load units."""
        return self.plant.load

    @property
    def walk(self) -> float:
        """The random walk's part of the load now, load units."""
        return self._walk

    def set_load(self, value: float) -> None:
        """Make the load's constant part :attr:`base_load` ``value`` (load units): the
        scheduled steps and the walk add to it.  It survives :meth:`reset`."""
        self.base_load = float(value)
        self._push(self.plant.t)

    def change_at(self, n: int, t: float) -> list[float]:
        """Transient ``n`` starts at ``t`` s (simulated time since reset): schedule its
        load steps (:meth:`plant_sim.loads.LoadSchedule.change_at`; one already past is
        applied now).  Returns the times scheduled."""
        times = self.schedule.change_at(n, t, now=self.plant.t)
        self._push(self.plant.t)
        return times

    def _push(self, t: float) -> None:
        """Give the wrapped plant the load due at ``t`` s, when it differs."""
        value = self.base_load + self.schedule.step_load(t) + self._walk
        if value != self.plant.load:
            self.plant.set_load(value)

    # -- the Plant interface --------------------------------------------------------------

    def _at_base(self, fn, x):
        """``fn(x)`` with the wrapped plant's load at :attr:`base_load`, the load a run
        starts from (restored afterwards)."""
        now = self.plant.load
        if now == self.base_load:
            return fn(x)
        self.plant.set_load(self.base_load)
        try:
            return fn(x)
        finally:
            self.plant.set_load(now)

    def steady_pv(self, mv: float) -> float:
        """Noise-free PV at rest at ``mv`` under :attr:`base_load` alone: a scheduled load
        is unmeasured, so what a run from reset is set up with."""
        return self._at_base(self.plant.steady_pv, mv)

    def steady_mv(self, pv: float) -> float | None:
        """MV holding the noise-free PV at ``pv`` under :attr:`base_load` alone (see
        :meth:`steady_pv`)."""
        return self._at_base(self.plant.steady_mv, pv)

    def reset(self, mv: float) -> None:
        """Restart the random streams and the schedule (no transient known, walk 0) and
        put the plant at rest at ``mv`` under :attr:`base_load`."""
        self._restart_streams()
        if self.plant.load != self.base_load:
            self.plant.set_load(self.base_load)
        self.plant.reset(mv)

    @property
    def state(self) -> np.ndarray:
        """The wrapped plant's state (the load is :attr:`load`)."""
        return self.plant.state

    @property
    def pv(self) -> float:
        """Noise-free PV now (the load included: it is in the process)."""
        return self.plant.pv

    def clip(self, mv: float) -> float:
        return self.plant.clip(mv)

    def step(self, dt: float, mv: float) -> float:
        """Advance the wrapped plant under the load schedule; return its PV plus
        measurement noise."""
        if self.schedule:
            self._step_loaded(dt, mv)
        else:                           # no loads: the plant alone (the service's hot path)
            self.plant.step(dt, mv)
        noise = self.noise_sd * self._noise_rng.standard_normal() if self.noise_sd else 0.0
        return self.plant.pv + noise

    def _step_loaded(self, dt: float, mv: float) -> None:
        """:meth:`step`'s plant under the schedule: cut at each step time inside it (a
        step lands at its own time, not at the next sample), the walk moved at the end."""
        plant = self.plant
        t0 = plant.t
        self._push(t0)
        edges = self.schedule.edges(t0, t0 + dt) if self.schedule.steps else ()
        if edges:
            self._check_step(dt, mv)
            t1 = t0 + dt
            for te in edges:
                plant.step(te - plant.t, mv)
                self._push(te)
            plant.step(t1 - plant.t, mv)
            plant.t = t1                         # the caller's time grid, not the pieces'
        else:
            plant.step(dt, mv)
        if self.schedule.walk_sd > 0 and dt > 0:
            self._walk += (self.schedule.walk_sd * np.sqrt(dt)
                           * self._walk_rng.standard_normal())
        self._push(plant.t)                      # the load from now, for the next step

    def describe(self) -> dict:
        d = self.plant.describe()
        d.update(noise_sd=self.noise_sd, loads=[str(s) for s in self.schedule.specs],
                 load=self.load, base_load=self.base_load)
        return d
