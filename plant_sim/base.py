"""The one interface every simulated plant offers (linear models, water tank, reactor).

A plant owns simulated time.  It is advanced by :meth:`Plant.step`, which holds the MV
constant for ``dt`` seconds (zero-order hold, as a DCS output card does) and returns the
PV at the end of the step.  An MV outside the limits saturates at the limit, as a real
valve or heater would; :attr:`Plant.saturated` says whether the last step was clipped.

Every plant also takes one unmeasured *load*: an input of the process that the
controller does not see, entering the plant's own dynamics (:attr:`Plant.load`,
:meth:`Plant.set_load`; which input it is and its units are :attr:`Plant.load_name` and
:attr:`Plant.load_units`).  Plants are pure computation: no I/O, no wall clock.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

TYPE_CHECKING = False       # not typing's: importing typing slows every command's start
if TYPE_CHECKING:
    import numpy as np

__all__ = ["Plant", "Scenario"]


@dataclass(frozen=True)
class Scenario:
    """A plant's default set-point change and run settings (all overridable).

    ``r0 -> r`` in PV units; ``dt`` sample period and ``duration`` run length after the
    change, in s.
    """

    r0: float
    r: float
    dt: float
    duration: float


class Plant(ABC):
    """Abstract simulated plant.

    Attributes
    ----------
    name : str
        Catalogue name (``normalized``, ``water-tank``, ...).
    pv_name, pv_units, mv_name, mv_units : str
        Labels for displays and logs.
    mv_min, mv_max : float
        MV limits k and K (MV units).
    t : float
        Simulated time, s.
    saturated : bool
        True when the last :meth:`step` clipped the MV to a limit.
    load_name, load_units : str
        Which input the load is and its units (``load_units`` of a linear plant: its MV
        units).
    """

    name: str = "plant"
    pv_name: str = "PV"
    pv_units: str = ""
    mv_name: str = "MV"
    mv_units: str = ""
    mv_min: float = 0.0
    mv_max: float = 1.0
    load_name: str = "load"
    load_units: str = ""
    scenario: Scenario = Scenario(0.5, 0.65, 0.01, 5.0)
    #: ``{"Kp", "T", "b", "d", "a"}`` when the plant *is* exactly an SOPDT model (the
    #: controller's model structure), so the exact time-optimum can be computed for
    #: comparison; None for every other plant.
    reference_model: dict | None = None

    def __init__(self) -> None:
        self.t = 0.0
        self.saturated = False
        self._load = 0.0

    def clip(self, mv: float) -> float:
        """Saturate ``mv`` at the limits and set :attr:`saturated`."""
        c = min(max(mv, self.mv_min), self.mv_max)
        self.saturated = c != mv
        return c

    def _within_limits(self, mv: float) -> float | None:
        """``mv`` clipped to the limits when it lies within them up to round-off (so that
        ``steady_mv(steady_pv(K))`` is still K), else None."""
        tol = 1e-12 * (self.mv_max - self.mv_min)
        if not self.mv_min - tol <= mv <= self.mv_max + tol:
            return None
        return min(max(mv, self.mv_min), self.mv_max)

    def _rest_mv(self, mv0: float | None) -> float:
        """``mv0``, or by default the MV holding the scenario's ``r0`` at rest (the middle
        of the MV range when none does), MV units."""
        if mv0 is None:
            mv0 = self.steady_mv(self.scenario.r0)
            if mv0 is None:
                mv0 = 0.5 * (self.mv_min + self.mv_max)
        return mv0

    @staticmethod
    def _check_limits(mv_min: float, mv_max: float) -> None:
        """MV limits a constructor was given: ``mv_min < mv_max``."""
        if not mv_min < mv_max:
            raise ValueError(f"need mv_min < mv_max (got {mv_min}, {mv_max})")

    @staticmethod
    def _check_step(dt: float, mv: float) -> None:
        """The arguments of :meth:`step`: ``dt`` finite and >= 0 (s), ``mv`` not NaN."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be finite and >= 0 (got {dt})")
        if math.isnan(mv):
            raise ValueError("mv is NaN")

    @abstractmethod
    def steady_pv(self, mv: float) -> float:
        """PV at rest with the MV held at ``mv``."""

    @abstractmethod
    def steady_mv(self, pv: float) -> float | None:
        """MV that holds the PV at rest at ``pv``, or None when no MV within the limits
        does (for a plant with several steady states: the one on the operating branch)."""

    @abstractmethod
    def reset(self, mv: float) -> None:
        """Put the plant at rest with the MV at ``mv`` and set ``t = 0``."""

    @property
    @abstractmethod
    def state(self) -> np.ndarray:
        """Internal state vector (a copy), for status reports and tests."""

    @property
    @abstractmethod
    def pv(self) -> float:
        """The noise-free PV now."""

    @abstractmethod
    def step(self, dt: float, mv: float) -> float:
        """Hold ``mv`` (clipped to the limits) for ``dt`` s; return the PV at the end."""

    @property
    def load(self) -> float:
        """The unmeasured load now: its offset from the nominal value the plant was built
        with, :attr:`load_units` (0 at construction)."""
        return self._load

    def set_load(self, value: float) -> None:
        """Make the load ``value`` (offset from nominal, :attr:`load_units`) from now on.

        It enters the process like any input, so the PV answers it through the plant's
        dynamics (dead time included where the load enters upstream of it); the steady
        relations (:meth:`steady_pv`, :meth:`steady_mv`) and :meth:`reset` use the load
        as it is now.  ValueError when ``value`` is not finite.
        """
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"load must be finite (got {value!r})")
        self._apply_load(v)
        self._load = v

    def _apply_load(self, value: float) -> None:
        """Make ``value`` the plant's load input from now (each plant says how)."""
        raise NotImplementedError(f"{self.name} takes no load")

    def describe(self) -> dict:
        """Plain-data description (for the plant's queryable and for logs)."""
        return {"name": self.name, "pv_name": self.pv_name, "pv_units": self.pv_units,
                "mv_name": self.mv_name, "mv_units": self.mv_units,
                "mv_min": self.mv_min, "mv_max": self.mv_max, "t": self.t,
                "load_name": self.load_name, "load_units": self.load_units,
                "load": self.load}
