"""Linear plants: a continuous state space with an input dead time, simulated exactly.

    x'(t) = A x(t) + B w(t - theta),     c(t) = C x(t) + D w(t - theta) + c_off,
    w(t) = u(t) + L(t)

``u`` is the MV (MV units), ``L`` the unmeasured input load (:attr:`LinearPlant.load`, MV
units, added to the clipped MV: a disturbance entering where the MV does, so the plant
answers it exactly as it answers the same MV change), ``c`` the PV (PV units), ``theta``
the dead time (s) and ``c_off`` a constant PV offset.  The MV is held constant over each
:meth:`LinearPlant.step` (zero-order hold), so the delayed input is piecewise constant and
every step is propagated exactly with the matrix exponential, split at the instants the
delayed input changes.  The dead time therefore need not be a whole number of samples,
and ``step`` may be called with any interval.

Build the state space with the constructors here (:func:`lag_cascade`,
:func:`second_order`, :func:`sopdt`) rather than from transfer-function coefficients: a
companion form of 1/(10s+1)^10 is hopelessly ill conditioned, a bidiagonal cascade is not.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .base import Plant, Scenario
from .deadtime import DeadTime
from .zoh import ZOHCache

__all__ = ["LinearPlant", "lag_cascade", "second_order", "sopdt"]

#: Up to this many states the state is a list of Python floats propagated by unrolled
#: arithmetic: numpy's fixed cost per call (worse with cold caches between the Zenoh
#: messages of a service) exceeds a small product's work (bench.sim_bench).
_UNROLL_MAX = 4


def _unrolled(n: int):
    """``(step, output)`` in plain floats for ``n`` states: ``step(P, G, x, u)`` is
    ``Phi x + Gamma u`` with ``P`` = Phi row by row (flat), ``G`` = Gamma, and
    ``output(C, x)`` is ``C . x`` (all flat tuples; ``x`` a list)."""
    xs = ", ".join(f"x{j}" for j in range(n))
    ps = ", ".join(f"p{i}_{j}" for i in range(n) for j in range(n))
    gs = ", ".join(f"g{i}" for i in range(n))
    cs = ", ".join(f"c{j}" for j in range(n))
    rows = ", ".join(" + ".join([*(f"p{i}_{j} * x{j}" for j in range(n)), f"g{i} * u"])
                     for i in range(n))
    out = " + ".join(f"c{j} * x{j}" for j in range(n))
    src = (f"def step(P, G, x, u):\n    {ps}, = P\n    {gs}, = G\n    {xs}, = x\n"
           f"    return [{rows}]\n"
           f"def output(C, x):\n    {cs}, = C\n    {xs}, = x\n    return {out}\n")
    env: dict = {}
    exec(compile(src, f"<unrolled {n}-state plant>", "exec"), env)
    return env["step"], env["output"]


_UNROLLED = {n: _unrolled(n) for n in range(1, _UNROLL_MAX + 1)}



def lag_chain_matrices(taus, gain: float = 1.0):
    """``(A, B, C, D)`` of ``gain / prod(tau_i s + 1)`` (taus in s, all > 0) as a
    bidiagonal cascade: ``tau_i x_i' = x_{i-1} - x_i`` with ``x_0 = u``, state ``x_i``
    the output of lag ``i`` (MV units), ``y = gain x_n``; no lags: ``D = gain``."""
    taus = [float(t) for t in taus]
    n = len(taus)
    A, B, C = np.zeros((n, n)), np.zeros(n), np.zeros(n)
    for i, tau in enumerate(taus):
        A[i, i] = -1.0 / tau
        if i:
            A[i, i - 1] = 1.0 / tau
    if n:
        B[0], C[-1] = 1.0 / taus[0], gain
    return A, B, C, 0.0 if n else float(gain)

class LinearPlant(Plant):
    """Single-input single-output linear plant with dead time (see the module docstring).

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix, 1/s.
    B : array_like, shape (n,)
        Input vector, state units per MV unit per s.
    C : array_like, shape (n,)
        Output vector, PV units per state unit.
    D : float
        Direct feedthrough, PV units per MV unit.
    dead_time : float
        Input dead time ``theta`` >= 0, s; any real value (not tied to a sample period).
    pv_offset : float
        Constant ``c_off`` added to the PV, PV units.
    name, pv_name, pv_units, mv_name, mv_units : str
        Labels (see :class:`~plant_sim.base.Plant`).
    mv_min, mv_max : float
        MV limits k < K, MV units.
    scenario : Scenario, optional
        Default set-point change and run settings.
    mv0 : float, optional
        MV at rest after construction; default the MV that holds ``scenario.r0`` (or the
        middle of the MV range when that is unreachable).

    Notes
    -----
    The load (:meth:`~plant_sim.base.Plant.set_load`) is an input offset in MV units,
    added after the MV is clipped (it is not the valve's: a load can take the plant's
    input beyond the MV limits).  The PV is right-continuous: at an instant where the
    delayed input jumps, :attr:`pv` already uses the new input (this only matters when
    ``D != 0``).
    """

    def __init__(self, A, B, C, D: float = 0.0, *, dead_time: float = 0.0,
                 pv_offset: float = 0.0, name: str = "linear", pv_name: str = "c",
                 pv_units: str = "", mv_name: str = "m", mv_units: str = "",
                 mv_min: float = 0.0, mv_max: float = 1.0,
                 scenario: Scenario | None = None, mv0: float | None = None) -> None:
        super().__init__()
        A = np.atleast_2d(np.asarray(A, dtype=float))
        n = A.shape[0] if A.size else 0
        A = A.reshape(n, n)
        B = np.asarray(B, dtype=float).reshape(n)
        C = np.asarray(C, dtype=float).reshape(n)
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B)) and np.all(np.isfinite(C))
                and math.isfinite(D)):
            raise ValueError("A, B, C, D must be finite")
        if not (math.isfinite(dead_time) and dead_time >= 0):
            raise ValueError(f"dead_time must be finite and >= 0 (got {dead_time})")
        self._check_limits(mv_min, mv_max)
        self.A, self.B, self.C, self.D = A, B, C, float(D)
        self.dead_time = float(dead_time)
        self.pv_offset = float(pv_offset)
        self.name, self.pv_name, self.pv_units = name, pv_name, pv_units
        self.mv_name, self.mv_units = mv_name, mv_units
        self.load_name, self.load_units = "input load", mv_units
        self.mv_min, self.mv_max = float(mv_min), float(mv_max)
        if scenario is not None:
            self.scenario = scenario
        self._hold = ZOHCache(A, B)
        self._unrolled = _UNROLLED.get(n)
        self._C_flat = tuple(float(c) for c in C)
        # Rest state per unit MV, x = -A^-1 B u; fails loudly for an integrating plant.
        self._x_per_u = (0.0 - np.linalg.solve(A, B)) if n else np.zeros(0)
        self._dc_gain = float(C @ self._x_per_u) + self.D
        self.reset(self._rest_mv(mv0))

    # -- constructors -------------------------------------------------------------------

    @classmethod
    def lag_cascade(cls, time_constants: Sequence[float], gain: float = 1.0,
                    dead_time: float = 0.0, **kwargs) -> LinearPlant:
        """``gain * exp(-dead_time s) / prod(tau_i s + 1)`` as a bidiagonal cascade.

        State ``x_i`` is the output of lag ``i`` (MV units): ``tau_i x_i' = x_{i-1} - x_i``
        with ``x_0 = u``.  Time constants in s; zeros are dropped (a unit factor).
        Extra keyword arguments go to :class:`LinearPlant`.
        """
        taus = [float(t) for t in time_constants]
        if any(not (math.isfinite(t) and t >= 0) for t in taus):
            raise ValueError(f"time constants must be finite and >= 0 (got {taus})")
        A, B, C, D = lag_chain_matrices([t for t in taus if t > 0], gain)
        return cls(A, B, C, D, dead_time=dead_time, **kwargs)

    @classmethod
    def second_order(cls, T: float, zeta: float, gain: float = 1.0,
                     dead_time: float = 0.0, **kwargs) -> LinearPlant:
        """``gain * exp(-dead_time s) / (T^2 s^2 + 2 zeta T s + 1)``, any ``zeta > 0``.

        States ``x1 = y`` and ``x2 = T y'`` (both MV units), so both rows of A scale as 1/T:
        ``T x1' = x2``, ``T x2' = u - x1 - 2 zeta x2``.  ``T`` in s (1/natural frequency).
        """
        if not (T > 0 and zeta > 0):
            raise ValueError(f"need T > 0 and zeta > 0 (got T={T}, zeta={zeta})")
        A = np.array([[0.0, 1.0], [-1.0, -2.0 * zeta]]) / T
        return cls(A, [0.0, 1.0 / T], [gain, 0.0], 0.0, dead_time=dead_time, **kwargs)

    @classmethod
    def sopdt(cls, Kp: float, T: float, b: float = 0.0, d: float = 0.0, a: float = 0.0,
              **kwargs) -> LinearPlant:
        """``Kp (aT s + 1) exp(-dT s) / ((T s + 1)(bT s + 1))``, as ``controller.models``.

        ``Kp`` PV units per MV unit (may be negative); ``T`` s; ``b``, ``d``, ``a``
        fractions of ``T`` (dead time ``d*T`` s).  Same cascade as the controller's model:
        ``bT x1' = u - x1``, ``T x2' = x1 - x2``, ``y = Kp((1 - a) x2 + a x1)``; with
        ``b = 0`` the fast lag vanishes and ``a`` becomes direct feedthrough.  Any
        ``b >= 0`` works (the cascade is symmetric in the two lags).
        """
        for k, v in (("Kp", Kp), ("T", T), ("b", b), ("d", d), ("a", a)):
            if not math.isfinite(v):
                raise ValueError(f"{k} must be finite (got {v})")
        if not (T > 0 and b >= 0 and d >= 0):
            raise ValueError(f"need T > 0, b >= 0, d >= 0 (got T={T}, b={b}, d={d})")
        if b == 0:
            A, B, C, D = [[-1.0 / T]], [1.0 / T], [Kp * (1.0 - a)], Kp * a
        else:
            A = [[-1.0 / (b * T), 0.0], [1.0 / T, -1.0 / T]]
            B, C, D = [1.0 / (b * T), 0.0], [Kp * a, Kp * (1.0 - a)], 0.0
        plant = cls(A, B, C, D, dead_time=d * T, **kwargs)
        plant.reference_model = {"Kp": Kp, "T": T, "b": b, "d": d, "a": a}
        return plant

    # -- Plant interface ----------------------------------------------------------------

    @property
    def dc_gain(self) -> float:
        """Steady-state gain ``D - C A^-1 B``, PV units per MV unit."""
        return self._dc_gain

    @property
    def order(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    def steady_pv(self, mv: float) -> float:
        """PV at rest with the MV at ``mv`` and the load as it is now."""
        return self.pv_offset + self._dc_gain * (mv + self._load)

    def steady_mv(self, pv: float) -> float | None:
        """MV holding the PV at rest at ``pv`` against the load as it is now (None
        outside the limits)."""
        if self._dc_gain == 0:
            return None
        mv = (pv - self.pv_offset) / self._dc_gain - self._load
        return self._within_limits(mv)

    def reset(self, mv: float) -> None:
        """Rest with the MV at ``mv`` (clipped) and the load as it is now for all past
        time: the dead-time queue holds their sum too, so nothing from before the reset
        is still in transit."""
        u = self.clip(float(mv))
        self.t = 0.0
        self._mv = u
        x = self._x_per_u * (u + self._load)
        self._x = [float(v) for v in x] if self._unrolled else x
        self._queue = DeadTime(self.dead_time, u + self._load)

    @property
    def state(self) -> np.ndarray:
        return np.array(self._x, dtype=float)

    @property
    def mv(self) -> float:
        """MV applied last (after clipping), MV units."""
        return self._mv

    @property
    def pv(self) -> float:
        cx = (self._unrolled[1](self._C_flat, self._x) if self._unrolled
              else float(self.C @ self._x))
        return cx + self.D * self._queue.current + self.pv_offset

    def step(self, dt: float, mv: float) -> float:
        """Hold ``mv`` (clipped) for ``dt`` s (>= 0); return the PV at the end.

        The interval is cut where the delayed input changes, and each piece is propagated
        exactly, so the result does not depend on how time is divided into steps.
        """
        self._check_step(dt, mv)
        t0, t1 = self.t, self.t + dt
        self._mv = u = self.clip(float(mv))
        self._queue.apply(t0, u + self._load)
        self._queue.advance(t0, t1, self._propagate)
        self.t = t1
        return self.pv

    def describe(self) -> dict:
        d = super().describe()
        d.update(order=self.order, dead_time=self.dead_time, dc_gain=self._dc_gain,
                 pv_offset=self.pv_offset)
        return d

    # -- internals ----------------------------------------------------------------------

    def _apply_load(self, value: float) -> None:
        # The input from now on is the MV held plus the new load; it goes through the
        # dead time like an MV change.
        self._queue.apply(self.t, self._mv + value)

    def _propagate(self, u: float, h: float) -> None:
        """Exact state after holding delayed input ``u`` for ``h`` s."""
        if h <= 0 or self.order == 0:
            return
        hold = self._hold(h)
        if self._unrolled:
            self._x = self._unrolled[0](hold.phi_flat, hold.gamma_flat, self._x, u)
        else:
            self._x = hold.phi @ self._x + hold.gamma * u


lag_cascade = LinearPlant.lag_cascade
second_order = LinearPlant.second_order
sopdt = LinearPlant.sopdt
