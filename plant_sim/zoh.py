"""Exact zero-order-hold discretisation of ``x' = A x + B u``, cached by hold length.

Holding the input ``u`` constant for ``h`` s takes the state from ``x`` to
``Phi x + Gamma u`` with ``[[Phi, Gamma], [0, I]] = expm([[A, B], [0, 0]] h)``, one
augmented matrix exponential per distinct ``h``.  Every plant here that is linear between
input changes (:mod:`plant_sim.linear`, :mod:`plant_sim.water_tank`) propagates with it.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.linalg import expm

__all__ = ["Hold", "ZOHCache"]

# Hold lengths are cached at 12 significant digits: the same lengths recur every sample
# but differ in the last bits because they are differences of accumulated times.
# Rounding h by <= 5e-13 relative is far below any accuracy that matters here.
_KEY_DIGITS = 12
#: Entries kept before a cache is emptied (irregular step lengths: bound memory).
CACHE_MAX = 256


class Hold(NamedTuple):
    """The discrete map of one hold: ``x <- phi @ x + gamma @ u`` (``gamma * u`` for a
    single input), and the same matrices flattened row by row as tuples of floats, for
    plants that propagate in plain float arithmetic."""

    phi: np.ndarray
    gamma: np.ndarray
    phi_flat: tuple
    gamma_flat: tuple


class ZOHCache:
    """Discretisations of ``x' = A x + B u`` by hold length.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix, 1/s.
    B : ndarray, shape (n,) or (n, m)
        Input matrix; a vector (one input) gives a vector ``gamma``, a matrix a matrix.

    Calling the cache with a hold of ``h`` s returns its :class:`Hold`.  Entries are
    keyed by ``h`` rounded to 12 significant digits and, so that a recurring ``h`` costs
    one dictionary look-up and no formatting, by ``h`` exactly as given.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray) -> None:
        n = A.shape[0]
        self._vector = B.ndim == 1
        B2 = B.reshape(n, 1) if self._vector else B
        m = B2.shape[1]
        self._n = n
        self._M = np.zeros((n + m, n + m))
        self._M[:n, :n], self._M[:n, n:] = A, B2
        self._rounded: dict[float, Hold] = {}
        self._exact: dict[float, Hold] = {}

    def __call__(self, h: float) -> Hold:
        hit = self._exact.get(h)
        if hit is None:
            hit = self._discretise(h)
        return hit

    def _discretise(self, h: float) -> Hold:
        key = float(f"{h:.{_KEY_DIGITS}g}")
        hit = self._rounded.get(key)
        if hit is None:
            if len(self._rounded) >= CACHE_MAX:
                self._rounded.clear()
            E = expm(self._M * key)
            n = self._n
            phi = E[:n, :n].copy()
            gamma = (E[:n, n] if self._vector else E[:n, n:]).copy()
            hit = self._rounded[key] = Hold(phi, gamma, tuple(phi.ravel().tolist()),
                                            tuple(gamma.ravel().tolist()))
        if len(self._exact) >= CACHE_MAX:
            self._exact.clear()
        self._exact[h] = hit
        return hit
