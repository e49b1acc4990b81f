"""Process-model classes beyond the SOPDT: lag chains, an underdamped second order and a
general state space, each with dead time (issue 14, item 1).

The classes and their transfer functions (times in s, ``Kp`` in PV units per MV unit,
any sign)::

    SOPDT(Kp, T, b, d, a)            Kp (aT s+1) e^(-dT s) / ((T s+1)(bT s+1))  (controller.models)
    Lags(Kp, taus, dead, zero)       Kp (zero s+1) e^(-dead s) / prod(tau_i s+1)
    Underdamped(Kp, wn, zeta, dead)  Kp wn^2 e^(-dead s) / (s^2 + 2 zeta wn s + wn^2)
    StateSpace(A, B, C, D, dead)     x' = A x + B u(t-dead),  y = C x + D u(t-dead)

``Lags`` with every tau equal is Strejc's model (n equal lags plus dead time).  Every
model is linear about a rest point: at rest at PV ``c0`` with MV ``m0``,
``c(t) - c0 = G * (m(t) - m0)``.

The JSON form (model files, ``ddc plan --model``) is :meth:`to_dict` with a ``"kind"``
key, ``"sopdt"``, ``"lags"``, ``"underdamped"`` or ``"ss"``; :func:`from_dict` reads it
back, checking every value (ValueError with a one-line reason otherwise).

Responses
---------
:func:`response` is the model's exact PV for a recorded MV held between samples
(zero-order hold), from rest.  On a uniform grid of period ``h`` the dead time
``theta = N h + eps`` (``0 <= eps < h``) makes each sample interval see two delayed MV
values, ``v[k-N-1]`` for ``eps`` s and then ``v[k-N]``, so the exact discretisation is

    x[k+1] = Phi x[k] + Gamma1 v[k-N-1] + Gamma2 v[k-N]

(``Phi = e^(A h)``; ``Gamma2`` the hold over the last ``h - eps`` s, ``Gamma1`` that over
the first ``eps`` s carried on through the rest).  Its pulse response (:func:`pulse`) is
computed for the whole record at once by doubling (``C Phi^k`` for ``k < 2m`` from those
for ``k < m`` in one product) and convolved with the MV by FFT.  This, not a transfer
function's polynomial coefficients, is what keeps Strejc's ten equal lags exact: the
polynomial ``(z - p)^10`` rounded to doubles has roots scattered 0.05 around ``p``, some
outside the unit circle.  A non-uniform record takes the exact piecewise propagation
(slower, one matrix exponential per distinct interval).

Pure: numpy and scipy only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._lti import powers
from .mintime import LinearModel
from .models import SOPDT
from .models import response as _sopdt_response

__all__ = ["Lags", "Underdamped", "StateSpace", "KINDS", "from_dict", "to_dict", "linear",
           "gain", "dead_time", "time_scale", "response", "pulse", "convolve",
           "uniform_period", "n_params", "describe", "as_sopdt", "expm_small"]

#: Each kind's required and optional keys in the JSON form.
KINDS = {
    "sopdt": (("Kp", "T", "b"), ("d", "a")),
    "lags": (("Kp", "taus"), ("dead", "zero")),
    "underdamped": (("Kp", "wn", "zeta"), ("dead",)),
    "ss": (("A", "B", "C"), ("D", "dead")),
}


@dataclass(frozen=True)
class Lags:
    """``Kp (zero s + 1) e^(-dead s) / prod(tau_i s + 1)``.

    Parameters
    ----------
    Kp : float
        Gain, PV units per MV unit (non-zero, any sign).
    taus : tuple of float
        Time constants, s (> 0); stored sorted, largest first.  All equal: Strejc's model.
    dead : float
        Dead time, s (>= 0).
    zero : float
        Numerator time constant, s (any sign; negative is an inverse response).
    """

    Kp: float
    taus: tuple
    dead: float = 0.0
    zero: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "taus", tuple(sorted((float(t) for t in self.taus),
                                                      reverse=True)))

    @property
    def strejc(self) -> bool:
        """Every time constant equal (to a relative 1e-12)."""
        return self.taus[0] - self.taus[-1] <= 1e-12 * self.taus[0]

    def problem(self) -> str | None:
        """Why the parameters are unusable, or None."""
        bad = _finite(Kp=self.Kp, dead=self.dead, zero=self.zero)
        if bad:
            return bad
        if not self.taus or not all(math.isfinite(t) and t > 0 for t in self.taus):
            return f"taus must be time constants > 0 s (got {list(self.taus)!r})"
        return _gain_dead(self.Kp, self.dead)

    def to_dict(self) -> dict:
        return {"kind": "lags", "Kp": self.Kp, "taus": list(self.taus), "dead": self.dead,
                "zero": self.zero}

    def __str__(self) -> str:
        if self.strejc and len(self.taus) > 1:
            core = f"strejc n={len(self.taus)} tau={self.taus[0]:.5g}s"
        else:
            core = "lags taus=(" + ", ".join(f"{t:.5g}" for t in self.taus) + ")s"
        z = f" zero={self.zero:.4g}s" if self.zero else ""
        return f"{core} Kp={self.Kp:.5g} dead={self.dead:.4g}s{z}"


@dataclass(frozen=True)
class Underdamped:
    """``Kp wn^2 e^(-dead s) / (s^2 + 2 zeta wn s + wn^2)``.

    Parameters
    ----------
    Kp : float
        Gain, PV units per MV unit (non-zero, any sign).
    wn : float
        Natural frequency, rad/s (> 0).
    zeta : float
        Damping ratio (> 0; below 1 for an oscillatory response, though any is valid).
    dead : float
        Dead time, s (>= 0).
    """

    Kp: float
    wn: float
    zeta: float
    dead: float = 0.0

    def problem(self) -> str | None:
        bad = _finite(Kp=self.Kp, wn=self.wn, zeta=self.zeta, dead=self.dead)
        if bad:
            return bad
        if not (self.wn > 0 and self.zeta > 0):
            return f"need wn > 0 and zeta > 0 (got wn={self.wn}, zeta={self.zeta})"
        return _gain_dead(self.Kp, self.dead)

    def to_dict(self) -> dict:
        return {"kind": "underdamped", "Kp": self.Kp, "wn": self.wn, "zeta": self.zeta,
                "dead": self.dead}

    def __str__(self) -> str:
        return (f"underdamped Kp={self.Kp:.5g} wn={self.wn:.5g}rad/s zeta={self.zeta:.4g} "
                f"dead={self.dead:.4g}s")


@dataclass(frozen=True)
class StateSpace:
    """``x' = A x + B u(t - dead)``, ``y = C x + D u(t - dead)``; deviation variables (the
    rest point is added by :func:`linear` and :func:`response`).

    Parameters
    ----------
    A : tuple of tuples, shape (n, n)
        State matrix, 1/s; stable (every eigenvalue with a negative real part).
    B, C : tuple, shape (n,)
        Input vector (state units per MV unit per s), output vector (PV units per state
        unit).
    D : float
        Feedthrough, PV units per MV unit.
    dead : float
        Dead time, s (>= 0).

    Array-likes are accepted and stored as tuples (so the model is hashable and frozen).
    """

    A: tuple
    B: tuple
    C: tuple
    D: float = 0.0
    dead: float = 0.0

    def __post_init__(self):
        A = np.atleast_2d(np.asarray(self.A, dtype=float))
        object.__setattr__(self, "A", tuple(tuple(float(v) for v in row) for row in A))
        for k in ("B", "C"):
            object.__setattr__(self, k, tuple(float(v) for v in
                                              np.asarray(getattr(self, k), dtype=float).ravel()))
        object.__setattr__(self, "D", float(self.D))
        object.__setattr__(self, "dead", float(self.dead))

    def problem(self) -> str | None:
        return LinearModel.build(self.A, self.B, self.C, self.D, dead=self.dead).problem()

    def to_dict(self) -> dict:
        return {"kind": "ss", "A": [list(r) for r in self.A], "B": list(self.B),
                "C": list(self.C), "D": self.D, "dead": self.dead}

    def __str__(self) -> str:
        return (f"ss n={len(self.B)} gain={gain(self):.5g} dead={self.dead:.4g}s "
                f"scale={time_scale(self):.4g}s")


def _finite(**values) -> str | None:
    for k, v in values.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return f"{k} must be a finite number (got {v!r})"
    return None


def _gain_dead(Kp: float, dead: float) -> str | None:
    if Kp == 0:
        return "Kp must be non-zero"
    if dead < 0:
        return f"dead must be >= 0 s (got {dead})"
    return None


# ------------------------------------------------------------------- the JSON form

def _num(d: dict, key: str, default: float | None = None) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"model: {key} must be a finite number (got {v!r})")
    return float(v)


def _nums(v, key: str, shape: str):
    """A list (of lists) of finite numbers, else ValueError naming ``key`` and ``shape``."""
    flat = v if isinstance(v, list) else None
    if flat is not None and flat and all(isinstance(r, list) for r in flat):
        flat = [x for r in flat for x in r]
    if (not flat or any(isinstance(x, bool) or not isinstance(x, (int, float))
                        or not math.isfinite(x) for x in flat)):
        raise ValueError(f"model: {key} must be {shape} of finite numbers (got {v!r})")
    return v


def from_dict(d, *, extra=(), default_kind: str | None = None):
    """The model of a JSON-form dict (see the module docstring).

    Parameters
    ----------
    d : dict
        ``{"kind": ..., parameters}``; kind ``"sopdt"`` gives a
        :class:`controller.models.SOPDT` (``b``, ``d``, ``a`` fractions of ``T``).
    extra : iterable of str
        Keys allowed besides the kind's own and ignored here (a caller's, e.g.
        ``ddc plan``'s ``"offset"``).
    default_kind : str, optional
        The kind of a dict without ``"kind"`` (``"sopdt"`` reads the SOPDT dicts of files
        and messages older than the classes); without it ``"kind"`` is required.

    Raises
    ------
    ValueError
        With a one-line reason: not a dict, unknown kind, missing or unknown keys, a
        value not a finite number, or an unusable model (``problem()``).
    """
    if not isinstance(d, dict):
        raise ValueError("model must be one JSON object")
    kind = d.get("kind", default_kind)
    if kind not in KINDS:
        raise ValueError(f"model: unknown kind {kind!r}; one of {', '.join(KINDS)}")
    required, optional = KINDS[kind]
    missing = [k for k in required if k not in d]
    if missing:
        raise ValueError(f"model {kind}: missing key(s) {', '.join(missing)}")
    unknown = sorted(set(d) - {"kind", *extra, *required, *optional})
    if unknown:
        raise ValueError(f"model {kind}: unknown key(s) {', '.join(unknown)}")
    model = _FROM[kind](d)
    bad = model.problem()
    if bad:
        raise ValueError(f"model {kind}: {bad}")
    return model


def _sopdt(d):
    return SOPDT(*(_num(d, k, 0.0 if k in ("d", "a") else None)
                   for k in ("Kp", "T", "b", "d", "a")))


def _lags(d):
    taus = _nums(d["taus"], "taus", "a list")
    if any(isinstance(t, list) or t <= 0 for t in taus):
        raise ValueError(f"model lags: taus must be time constants > 0 s (got {taus!r})")
    return Lags(_num(d, "Kp"), tuple(taus), _num(d, "dead", 0.0), _num(d, "zero", 0.0))


def _underdamped(d):
    return Underdamped(_num(d, "Kp"), _num(d, "wn"), _num(d, "zeta"), _num(d, "dead", 0.0))


def _ss(d):
    A, B, C = (_nums(d[k], k, s) for k, s in (("A", "a list of rows"), ("B", "a list"),
                                             ("C", "a list")))
    try:
        return StateSpace(A, B, C, _num(d, "D", 0.0), _num(d, "dead", 0.0))
    except ValueError as e:                     # a ragged A
        raise ValueError(f"model ss: A, B, C do not fit together: {e}") from None


_FROM = {"sopdt": _sopdt, "lags": _lags, "underdamped": _underdamped, "ss": _ss}


def to_dict(model) -> dict:
    """The JSON form of any model, with ``"kind"`` (an SOPDT's parameters as
    :meth:`controller.models.SOPDT.to_dict`)."""
    if isinstance(model, SOPDT):
        return {"kind": "sopdt", **model.to_dict()}
    return model.to_dict()


# ------------------------------------------------------------------- as a state space

def linear(model, c0: float = 0.0, m0: float = 0.0) -> LinearModel:
    """The model as a :class:`controller.mintime.LinearModel` whose PV is ``c0`` at rest
    with the MV at ``m0`` (``offset = c0 - gain m0``).

    SOPDT: :meth:`LinearModel.from_sopdt`.  Lags: the bidiagonal cascade, the zero as
    ``Kp (x_n + zero x_n')`` on the last lag's state (its rate from A's last row, so
    ``D = zero Kp / tau_n`` for a single lag).  Underdamped: states ``x1 = y/Kp``,
    ``x2 = x1'/wn`` (MV units), so A scales as ``wn`` and stays well conditioned.
    """
    if isinstance(model, SOPDT):
        return LinearModel.from_sopdt(model, c0=c0, m0=m0)
    if isinstance(model, Lags):
        chain = LinearModel.lag_chain(model.taus, Kp=model.Kp)
        z = model.zero * model.Kp
        A, B, C, D = chain.A, chain.B, chain.C + z * chain.A[-1], z * chain.B[-1]
    elif isinstance(model, Underdamped):
        wn, zeta = model.wn, model.zeta
        A, B, C, D = [[0.0, wn], [-wn, -2.0 * zeta * wn]], [0.0, wn], [model.Kp, 0.0], 0.0
    elif isinstance(model, StateSpace):
        A, B, C, D = model.A, model.B, model.C, model.D
    else:
        raise TypeError(f"not a model class: {type(model).__name__}")
    lm = LinearModel.build(A, B, C, D, dead=model.dead)
    return LinearModel.build(A, B, C, D, dead=model.dead, offset=c0 - lm.gain * m0)


def gain(model) -> float:
    """Steady-state gain, PV units per MV unit."""
    if isinstance(model, (SOPDT, Lags, Underdamped)):
        return float(model.Kp)
    return linear(model).gain


def dead_time(model) -> float:
    """Dead time, s."""
    return float(model.dead_time if isinstance(model, SOPDT) else model.dead)


def time_scale(model) -> float:
    """Sum of the ``1/|Re lambda|`` of the poles plus the dead time, s: the lags' sum plus
    the dead time for a lag chain, ``2/(zeta wn)`` plus the dead time for the underdamped.
    A :class:`LinearModel` is accepted too."""
    lm = model if isinstance(model, LinearModel) else linear(model)
    return float(np.sum(1.0 / np.abs(np.linalg.eigvals(lm.A).real))) + lm.dead


def n_params(model) -> int:
    """Free parameters of the model as the class fitter counts them: the gain, the time
    constants (one for Strejc's equal lags), the dead time (always), the zero or SOPDT
    numerator when non-zero; a state space as its transfer function, ``2n`` (``+1`` with
    feedthrough) plus the dead time."""
    if isinstance(model, SOPDT):
        return 4 + (model.a != 0)
    if isinstance(model, Lags):
        return 2 + (1 if model.strejc else len(model.taus)) + (model.zero != 0)
    if isinstance(model, Underdamped):
        return 4
    return 2 * len(model.B) + (model.D != 0) + 1


def describe(model) -> str:
    """One line: the kind and its parameters with units."""
    if isinstance(model, SOPDT):
        return f"sopdt {model}"
    return str(model)


def as_sopdt(model) -> SOPDT | None:
    """The same transfer function as an :class:`SOPDT` (the closed form's fast path), or
    None: an SOPDT itself, or a chain of one or two lags (its zero the numerator)."""
    if isinstance(model, SOPDT):
        return model
    if isinstance(model, Lags) and len(model.taus) <= 2:
        T = model.taus[0]
        b = model.taus[1] / T if len(model.taus) == 2 else 0.0
        return SOPDT(model.Kp, T, b, model.dead / T, model.zero / T)
    return None


#: The planning-model classes beyond the SOPDT (what the mode logic plans N segments on).
PLAN_CLASSES = (Lags, Underdamped, StateSpace)


def half_rule(model) -> SOPDT | None:
    """Skogestad's half rule (SIMC, 2003): the SOPDT a lag chain is tuned from.  Lags
    ``tau_1 >= tau_2 >= ...`` and dead time ``theta``: ``T = tau_1``, minor lag
    ``tau_2 + tau_3 / 2``, dead time ``theta + tau_3 / 2 + sum(tau_4, ...)`` (what the
    lags after the second add to a PID's view of the process is delay).  A positive
    zero shortens the dead time by its own time constant (the rule's treatment of a
    lead, as far as the dead time lasts); a negative one (an inverse response) adds its
    magnitude to it, as SIMC does.  An SOPDT is itself; other classes: None."""
    if isinstance(model, SOPDT):
        return model
    if not isinstance(model, Lags):
        return None
    taus = list(model.taus) + [0.0, 0.0]
    T, minor = taus[0], taus[1] + taus[2] / 2.0
    dead = model.dead + taus[2] / 2.0 + sum(taus[3:])
    dead = max(0.0, dead - model.zero) if model.zero > 0 else dead - model.zero
    return SOPDT(model.Kp, T, minor / T, dead / T)


# ------------------------------------------------------------------- responses

def response(model, t, m, m0: float | None = None, c0: float = 0.0) -> np.ndarray:
    """The model's exact PV at the sample times of a record, from rest.

    Parameters
    ----------
    model : SOPDT, Lags, Underdamped, StateSpace or LinearModel
        (a :class:`LinearModel`'s offset is not used: the rest PV is ``c0``)
    t : array_like, shape (n,)
        Increasing sample times, s.
    m : array_like, shape (n,)
        MV, each value held from its sample time to the next (zero-order hold).
    m0 : float, optional
        MV at rest before ``t[0]`` (default ``m[0]``).
    c0 : float
        PV at rest before ``t[0]``, PV units.

    Returns
    -------
    numpy.ndarray, shape (n,)
        ``c0 + (G (m - m0))(t)``, exact for this input whatever the dead time (not tied
        to the sample period); right-continuous where the delayed MV jumps (matters only
        with feedthrough).  Uniform sampling: the pulse response by FFT convolution
        (module docstring), O(n log n); otherwise the piecewise exact propagation.
    """
    t = np.asarray(t, dtype=float)
    m = np.asarray(m, dtype=float)
    if m0 is None:
        m0 = float(m[0])
    h = uniform_period(t)
    if h is None and isinstance(model, SOPDT):     # its superposed closed form: exact, fast
        return _sopdt_response(model, t, m, m0, c0)
    lm = model if isinstance(model, LinearModel) else linear(model)
    v = m - m0
    if h is None:
        return c0 + _response_exact(lm, t - t[0], v)
    return c0 + convolve(pulse(lm, h, t.size), v)


def convolve(g: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``y[k] = sum_j g[k-j] v[j]`` for ``k < len(v)`` (FFT for long records)."""
    n = v.size
    if n < 64:
        return np.convolve(g[:n], v)[:n]
    size = 1 << (2 * n - 1).bit_length()
    return np.fft.irfft(np.fft.rfft(g[:n], size) * np.fft.rfft(v, size), size)[:n]


def uniform_period(t: np.ndarray) -> float | None:
    """The sample period of uniformly spaced times ``t`` (s, to a relative 1e-9), else
    None."""
    if t.size < 2:
        return None if t.size == 0 else 1.0
    h = (t[-1] - t[0]) / (t.size - 1)
    if h > 0 and np.max(np.abs(np.diff(t) - h)) <= 1e-9 * max(h, abs(t[-1])):
        return h
    return None


def _hold(A: np.ndarray, B: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """``(e^(A tau), int_0^tau e^(A s) ds B)``."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A * tau, B * tau
    E = expm_small(M)
    return E[:n, :n], E[:n, n]


#: Taylor degree of :func:`expm_small` once the matrix is scaled to 1-norm <= 1/2: the
#: remainder is below 0.5^19/19! ~ 2e-23.
_TAYLOR = 18


def expm_small(M: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix by scaling and squaring of its Taylor series.

    Not the planner's :func:`controller._lti.expm` (Pade): the two agree to ~1e-12, but
    the fitter's ties between exact fits of a noise-free record (Strejc's three lags
    against three free ones on the triple-lag plant) fall on that round-off.

    Only matrix products: for the few-state models here it agrees with
    :func:`scipy.linalg.expm` to ~1e-12 relative (tested; a stiff matrix whose norm
    needs 16 squarings loses a little more) and, needing no LAPACK call, it
    does not pay the BLAS thread pool's wake-up on a loaded machine (there scipy's Pade
    solve took 0.5 ms for a 5 x 5 matrix against 12 us unloaded; this takes ~30 us
    either way), which the fitter's thousands of evaluations would multiply.
    """
    norm = float(np.max(np.sum(np.abs(M), axis=0))) if M.size else 0.0
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    X = M / (2.0 ** s)
    eye = np.eye(M.shape[0])
    E = eye
    for k in range(_TAYLOR, 0, -1):          # Horner: I + X (I + X/2 (I + X/3 (...)))
        E = eye + (X @ E) / k
    for _ in range(s):
        E = E @ E
    return E


def pulse(model, h: float, n: int) -> np.ndarray:
    """Pulse response: the PV deviation at samples ``k = 0 .. n-1`` (period ``h`` s) for a
    unit MV held over the first sample period only, dead time included (PV units per MV
    unit).  The convolution of it with an MV record (deviation from rest) is the exact
    response (module docstring).  ``model`` may be a :class:`LinearModel` (its offset is
    ignored)."""
    lm = model if isinstance(model, LinearModel) else linear(model)
    theta = lm.dead
    N = int(math.floor(theta / h + 1e-9))
    eps = theta - N * h
    if eps < 1e-9 * h:
        eps = 0.0
    E2, G2 = _hold(lm.A, lm.B, h - eps)
    E1, G1 = _hold(lm.A, lm.B, eps) if eps else (np.eye(lm.order), np.zeros(lm.order))
    Phi, Gam1 = E2 @ E1, E2 @ G1
    rows = powers(Phi, lm.C, max(n - N - 1, 0), rows=True)   # C Phi^k, k < n - N - 1
    g = np.zeros(n)
    a, b = rows @ G2, rows @ Gam1                   # through Gamma2 one step on, Gamma1 two
    g[N + 1:N + 1 + a.size] += a[: max(n - N - 1, 0)]
    if N + 2 < n:
        g[N + 2:] += b[: n - N - 2]
    k_d = N if eps == 0.0 else N + 1               # the sample where the delayed MV is v[0]
    if k_d < n:
        g[k_d] += lm.D
    return g


def _response_exact(lm: LinearModel, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Any sampling: the state carried exactly from breakpoint to breakpoint (the sample
    times and the instants the delayed MV changes), one hold per distinct interval."""
    arrive = s + lm.dead                            # delayed MV v[j] from arrive[j]
    br = np.union1d(s, arrive[arrive < s[-1]])
    y = np.empty(s.size)
    x = np.zeros(lm.order)
    cache: dict = {}
    k = 0

    def vdel(tau):
        j = int(np.searchsorted(arrive, tau * (1 + 1e-15) + 1e-15, side="right")) - 1
        return v[j] if j >= 0 else 0.0

    for i, tau in enumerate(br):
        while k < s.size and s[k] <= tau:
            y[k] = lm.C @ x + lm.D * vdel(s[k])
            k += 1
        if i + 1 < br.size:
            dt = br[i + 1] - tau
            key = round(dt, 12)
            if key not in cache:
                cache[key] = _hold(lm.A, lm.B, dt)
            Phi, Gam = cache[key]
            x = Phi @ x + Gam * vdel(tau)
    return y
