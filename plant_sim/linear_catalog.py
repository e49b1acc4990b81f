"""The paper's linear test plants (method.md section 4) as catalogue factories.

:mod:`plant_sim.catalog` names each of them and imports this module on first use.  Every
plant here has K = 1 (``mv_max``), k = 0 (``mv_min``), Kp = 1, PV ``c`` and MV ``m`` (no
units), and the default scenario r0 = 0.5 -> r = 0.65; it is built at rest at ``r0``
(when the MV limits cannot hold ``r0``: at rest at mid-range MV).  Overrides accepted by
all of them: ``r0``, ``r``, ``dt``, ``duration`` (the scenario) and ``mv_min``,
``mv_max``; ``sopdt`` also takes its parameters ``Kp``, ``T``, ``b``, ``d``, ``a``.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable

from .base import Scenario
from .linear import LinearPlant

__all__ = ["normalized", "second_order", "third_order", "triple_lag", "tenth_order",
           "underdamped", "sopdt"]

_SCENARIO_KEYS = ("r0", "r", "dt", "duration")


def _nice_ceil(x: float) -> float:
    """Smallest of 1, 2, 2.5, 5 x 10^k that is >= x (readable run lengths)."""
    p = 10.0 ** math.floor(math.log10(x))
    return next(m * p for m in (1, 2, 2.5, 5, 10) if m * p >= x * (1 - 1e-12))


def _linear(name: str, build: Callable[..., LinearPlant],
            timing: tuple[float, float] | Callable[[dict], tuple[float, float]],
            params: dict | None = None) -> Callable[..., LinearPlant]:
    """Factory for a linear catalogue plant.

    ``build(**params, **plant_kwargs)`` makes the state space; ``timing`` is the default
    ``(dt, duration)`` in s, or a function of the parameters giving it.
    """
    defaults = dict(params or {})

    def factory(**overrides) -> LinearPlant:
        unknown = set(overrides) - set(defaults) - {*_SCENARIO_KEYS, "mv_min", "mv_max"}
        if unknown:
            raise TypeError(f"{name}: unknown override(s) {sorted(unknown)}")
        p = {k: overrides.get(k, v) for k, v in defaults.items()}
        dt, duration = timing(p) if callable(timing) else timing
        sc = Scenario(0.5, 0.65, dt, duration)
        sc = replace(sc, **{k: overrides[k] for k in _SCENARIO_KEYS if k in overrides})
        return build(**p, name=name, scenario=sc, mv_min=overrides.get("mv_min", 0.0),
                     mv_max=overrides.get("mv_max", 1.0))

    return factory


def _sopdt_timing(p: dict) -> tuple[float, float]:
    """Sample period ``T_major/200`` and run ``6 x (lags + dead time)``, rounded up."""
    T, b, d = p["T"], p["b"], p["d"]
    return max(T, b * T) / 200.0, _nice_ceil(6.0 * (T + b * T + d * T))


def _cascade(taus, dead_time=0.0):
    return lambda **kw: LinearPlant.lag_cascade(taus, 1.0, dead_time, **kw)


# Sample periods are about 1/200-1/500 of each plant's settling scale; durations about
# 6-8 times the total lag plus dead time, so a step settles well inside 2 %.
_NORMALIZED = dict(Kp=1.0, T=1.0, b=0.5, d=0.1, a=0.0)
normalized = _linear("normalized", lambda **kw: LinearPlant.sopdt(**_NORMALIZED, **kw),
                     (0.005, 10.0))
# exp(-2s)/((20s+1)(10s+1)) is exactly the SOPDT Kp=1, T=20, b=0.5, d=0.1 (Eq 8).
second_order = _linear("second-order", lambda **kw: LinearPlant.sopdt(
    1.0, 20.0, 0.5, 0.1, **kw), (0.1, 200.0))
third_order = _linear("third-order", _cascade([20.0, 10.0, 6.0], 2.0), (0.1, 250.0))
triple_lag = _linear("triple-lag", _cascade([1.0, 1.0, 1.0]), (0.01, 20.0))
# 0.5 s puts the simple-step 10 % settling time (142.06 s) within 1e-3 s when the band
# exit is interpolated linearly between samples.
tenth_order = _linear("tenth-order", _cascade([10.0] * 10), (0.5, 600.0))
# exp(-2s)/(200 s^2 + 20 s + 1): T = sqrt(200) s, zeta = 20/(2T) = 1/sqrt(2).
underdamped = _linear("underdamped", lambda **kw: LinearPlant.second_order(
    math.sqrt(200.0), 10.0 / math.sqrt(200.0), 1.0, 2.0, **kw), (0.1, 200.0))
# Generic: the parameters are overrides; the defaults make it the normalized plant.
sopdt = _linear("sopdt", LinearPlant.sopdt, _sopdt_timing, _NORMALIZED)
