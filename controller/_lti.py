"""Exact responses of a linear model to piecewise-constant inputs: the matrix exponential
in numpy, row sequences ``v P^j`` by doubling, and the response in closed form per piece.

Private to :mod:`controller.mintime` (the model is its
:class:`~controller.mintime.LinearModel`).  Pure: numpy only.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["expm", "powers", "Response"]

#: Higham's degree-13 Pade coefficients and the 1-norm up to which it needs no scaling.
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0,
           1187353796428800.0, 129060195264000.0, 10559470521600.0, 670442572800.0,
           33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152


def expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with the degree-13 Pade approximant
    (Higham 2005, the algorithm of :func:`scipy.linalg.expm` without its lower degrees).

    In numpy's own products: scipy's expm calls its bundled BLAS, whose thread pool stalls
    on a loaded machine even for 11 x 11 matrices (measured with both cores busy: 20 us
    median at best, phases of 8 ms median per call; this one 32-60 us mean throughout),
    and a plan takes hundreds of them.  Agrees with scipy's to 1e-12 relative or better on
    matrices of norm up to a few (the planner's), a few 1e-11 at norm 300."""
    M = np.asarray(M, dtype=float)
    norm = float(np.max(np.sum(np.abs(M), axis=0))) if M.size else 0.0
    s = max(0, int(math.ceil(math.log2(norm / _THETA13)))) if norm > _THETA13 else 0
    A = M / 2.0 ** s
    b = _PADE13
    I = np.eye(A.shape[0])
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4
             + b[3] * A2 + b[1] * I)
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 \
        + b[0] * I
    E = np.linalg.solve(V - U, V + U)
    for _ in range(s):
        E = E @ E
    return E


def powers(P: np.ndarray, v: np.ndarray, count: int, rows: bool = False) -> np.ndarray:
    """``[P^j v]`` (or the rows ``[v P^j]``) for ``j < count``, shape ``(count, n)``, by
    doubling: the block for ``m <= j < 2m`` is the one for ``j < m`` times ``P^m``, so
    the cost is ``log2(count)`` products instead of ``count`` Python-level ones."""
    out = np.empty((max(count, 1), v.size))
    out[0] = v
    m, Pm = 1, P
    while m < count:
        k = min(m, count - m)
        out[m:m + k] = out[:k] @ (Pm if rows else Pm.T)
        m *= 2
        if m < count:
            Pm = Pm @ Pm
    return out[:count]


class Response:
    """The exact response to a piecewise-constant input ``pieces`` (``(s, u)`` on input
    time, the first at ``-dead`` where the delayed state is ``x0``).

    Within piece ``i`` the state is ``xs_i + exp(A (s - S_i)) (X_i - xs_i)`` (``xs_i`` the
    rest state of ``u_i``, ``X_i`` the state at its start), so the output at uniformly
    spaced times is one row sequence ``C exp(A h)^j`` (:func:`powers`) times one vector per
    piece: no Python loop over the times."""

    def __init__(self, model, x0, pieces):
        self.model = model
        self.S = np.array([p[0] for p in pieces], dtype=float)
        self.U = np.array([p[1] for p in pieces], dtype=float)
        self.rest = model.rest_per_mv
        self._exp: dict = {}
        cache: dict = {}
        x = np.asarray(x0, dtype=float)
        X = [x]
        for i in range(len(pieces) - 1):
            h = self.S[i + 1] - self.S[i]
            if h > 0:
                key = round(h, 12)
                if key not in cache:
                    cache[key] = model.hold(h)
                Phi, Gam = cache[key]
                x = Phi @ x + Gam * self.U[i]
            X.append(x)
        self.X = np.array(X)

    def expA(self, tau: float) -> np.ndarray:
        key = round(tau, 13)
        if key not in self._exp:
            self._exp[key] = expm(self.model.A * tau)
        return self._exp[key]

    def piece(self, s) -> np.ndarray:
        """Index of the piece holding input time ``s`` (right-continuous at the starts)."""
        return np.clip(np.searchsorted(self.S, s, side="right") - 1, 0, None)

    def state(self, s: float) -> tuple[np.ndarray, float]:
        """Delayed state and input at input time ``s``."""
        i = int(self.piece(s))
        xs = self.rest * self.U[i]
        return xs + self.expA(s - self.S[i]) @ (self.X[i] - xs), self.U[i]

    def y(self, t: float) -> float:
        """Output at ``t`` (s from now, >= 0)."""
        x, u = self.state(t - self.model.dead)
        m = self.model
        return float(m.C @ x + m.D * u + m.offset)

    def uniform(self, t0: float, h: float, count: int, deriv: bool = False, R=None):
        """Output at ``t0 + j h`` (``j < count``); with ``deriv`` ``(y, its time
        derivative C A (x - xs), the input times, the rows R)``.  ``R`` (the rows
        ``C exp(A h)^j``) may be passed in when several paths share the grid."""
        m = self.model
        s = (t0 - m.dead) + h * np.arange(count)
        idx = self.piece(s)
        if R is None:
            R = powers(expm(m.A * h), m.C, count, rows=True)
        y = np.empty(count)
        dy = np.empty(count) if deriv else None
        cuts = np.flatnonzero(np.diff(idx)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, count]):
            i = idx[a]
            xs = self.rest * self.U[i]
            w = self.expA(s[a] - self.S[i]) @ (self.X[i] - xs)
            y[a:b] = R[:b - a] @ w + (m.gain * self.U[i] + m.offset)
            if deriv:
                dy[a:b] = R[:b - a] @ (m.A @ w)
        return (y, dy, s, R) if deriv else y
