"""Fit the model classes of :mod:`controller.classes` to records and choose among them
(issue 14, item 1).

Records
-------
A record is ``(t, m, c, m0)``: sample times (s), MV and PV arrays, and the MV at rest
before it; it starts at rest (the controller's records do, with their pre-roll).
Several records are fitted jointly: shared dynamics and gain, each record its own rest
PV ``c0``.

The fit
-------
The PV is linear in the gain, the zero (as ``Kp * zero``) and the ``c0`` values, so
these are solved exactly inside every residual evaluation (variable projection: the
optimiser sees only the dynamics), and the dynamics are fitted by
:func:`scipy.optimize.least_squares` in well-scaled internal parameters::

    SOPDT:        ln(T + bT), q = 4 b/(1 + b)^2 in [0, 1], dead / S
    lag chains:   ln tau_i (one for Strejc's equal lags), dead / S
    underdamped:  ln wn, zeta in [ZETA_MIN, 1], dead / S

(the SOPDT as :mod:`controller.refit` has it: its response is smooth in ``q`` through
``b = 1``, where two free ``ln tau`` would leave the Gauss-Newton step blind, and the
fits of higher-order records end there).

``S`` the record's area time scale, from the moment relation (the input a step or any
record that ends at rest with the MV off its rest value)::

    integral (Kp v - (c - c0)) dt = Kp v_end (sum tau - zero + dead),   Kp = dc / v_end

A handful of starting points on that time scale (dead-time fraction, lag spread,
damping) are scored by their projected residual, and the optimiser runs from the best
:data:`RESTARTS`; a lag chain with more lags also starts from the fit with one fewer plus
a small lag, a class with a zero from the same class without one.  Strejc's n is not
searched exhaustively: the rms is unimodal in n, so the fit starts at the best-scoring n
and walks while the rms falls (:func:`_strejc_walk`); four free lags are fitted only
when three beat the SOPDT, every class fitted before and the rms floor
(:func:`_grows`).  The table of a selection lists the classes
actually fitted.

Candidates (:data:`CANDIDATES`): the SOPDT (two free lags, the paper's default), the
SOPDT with its numerator ``a``, Strejc's n equal lags for n = 1..12 (the classic model of
high-order processes: four free lags cannot stand in for the tenth-order plant's ten),
three and four free lags with and without a zero, and the underdamped second order.
The SOPDT is fitted here through :func:`controller.classes.response` rather than by
:func:`controller.refit.refit`: every candidate must be scored on the same residual (the
same records jointly, the same ``c0`` handling, the same rms floor), and refit's verdict
(its noise, conditioning and load tests) is the controller's acceptance, not this choice.

Choosing (:func:`select_class`)
-------------------------------
By the Bayesian information criterion ``BIC = N ln(max(rms, floor)^2) + k ln N``
(``N`` samples in all, ``k`` the model's parameters plus one ``c0`` per record; the floor
:data:`RMS_FLOOR` x the PV change, so two exact fits of a noise-free record tie and the
simpler wins).  The SOPDT is kept unless another class

1. lowers the BIC by more than :data:`BIC_MARGIN` (very strong evidence, Kass & Raftery),
2. responds materially differently: the rms difference of its response and the SOPDT's
   to the records' MV is at least :data:`MATERIAL` x the PV change (a class that only
   refines the fit below that changes nothing for control; with noise, the BIC alone
   would also take a statistically real but immaterial improvement), and
3. when held-out records are given, predicts them (only their ``c0`` fitted) no worse
   than the SOPDT does;

among those the lowest BIC wins.

Pure: numpy and scipy only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from . import classes
from .mintime import LinearModel
from .models import SOPDT

__all__ = ["ClassFit", "Selection", "CANDIDATES", "fit_class", "select_class", "predict",
           "RMS_FLOOR", "BIC_MARGIN", "MATERIAL", "STREJC_MAX", "ZETA_MIN", "RESTARTS"]

#: Most equal lags tried for Strejc's model.
STREJC_MAX = 12
#: Every class the fitter knows, simplest first within each family.
CANDIDATES = ("sopdt", "sopdt+zero", *(f"strejc-{n}" for n in range(1, STREJC_MAX + 1)),
              "underdamped", "lags-3", "lags-3+zero", "lags-4", "lags-4+zero")
#: rms floor in the BIC as a fraction of the PV change: below 1e-4 of the change a model's
#: misfit is far under any measurement noise and any effect on control, and a
#: noise-free record's exact fits, whose residuals are round-off, must tie.
RMS_FLOOR = 1e-4
#: BIC decrease another class needs over the SOPDT (10: "very strong" evidence).
BIC_MARGIN = 10.0
#: Least rms difference between another class's response and the SOPDT's (to the
#: records' MV, each record's mean removed), as a fraction of the PV change: a smaller
#: difference is immaterial to control (the 2 % band is forty times as wide).  Which
#: class fits is this module's question; whether the loop plans on it is decided on a
#: held-out transient (controller.planlearn).
MATERIAL = 5e-4
#: Least damping ratio fitted: below it the oscillation outlasts any record.
ZETA_MIN = 0.02
#: Optimiser runs per class from the best-scored starting points.
RESTARTS = 2
#: A time constant above this multiple of the record span is not determined by it.
_TAU_SPAN = 20.0
#: Residual evaluations allowed per optimiser run, the Jacobian's differences not
#: counted (about one per iteration).  The fits of the catalogue plants' records
#: converge in 10-30; one that needs more slides along a degenerate direction (an extra
#: lag shrinking towards dead time) and is reported as not converged, a simpler class
#: fitting as well.
_MAX_NFEV = 60


# ------------------------------------------------------------------- results

@dataclass
class ClassFit:
    """Outcome of :func:`fit_class`.

    ``model`` the fitted model (a :mod:`controller.classes` class or an
    :class:`~controller.models.SOPDT`), ``c0`` each record's rest PV (PV units), ``rms``
    the residual rms (PV units), ``rel_rms`` that over the PV change, ``n_params`` the
    model's parameters plus the ``c0`` values, ``bic`` the information criterion (module
    docstring), ``ok`` whether the fit converged to a determined model, ``reason`` why
    not (or a summary), ``nfev`` residual evaluations in all.
    """

    spec: str
    model: object | None
    c0: list = field(default_factory=list)
    rms: float = math.nan
    rel_rms: float = math.nan
    n_params: int = 0
    bic: float = math.inf
    ok: bool = False
    reason: str = ""
    nfev: int = 0
    x: object = field(default=None, repr=False)      # internal parameters (warm starts)

    def row(self) -> dict:
        """The fit as one row of a table (JSON-ready)."""
        return {"kind": self.spec, "params": None if self.model is None else
                classes.to_dict(self.model), "rms": self.rms, "rel_rms": self.rel_rms,
                "n_params": self.n_params, "bic": self.bic, "ok": self.ok,
                "reason": self.reason}


@dataclass
class Selection:
    """Outcome of :func:`select_class`: the ``chosen`` fit (its ``model``), every
    candidate's ``fits`` (by spec), their ``held_out`` rms when held-out records were
    given, and the ``reason`` in words."""

    chosen: ClassFit
    fits: dict
    reason: str
    held_out: dict = field(default_factory=dict)

    @property
    def model(self):
        return self.chosen.model

    def table(self) -> list[dict]:
        """One row per candidate (``kind``, ``params``, ``rms``, ``bic``, ...)."""
        rows = []
        for spec, f in self.fits.items():
            r = f.row()
            if spec in self.held_out:
                r["held_out_rms"] = self.held_out[spec]
            rows.append(r)
        return rows


# ------------------------------------------------------------------- the records

class _Record:
    def __init__(self, t, m, c, m0):
        self.t = np.asarray(t, dtype=float)
        self.m = np.asarray(m, dtype=float)
        self.c = np.asarray(c, dtype=float)
        self.m0 = float(m0)
        if not (self.t.shape == self.m.shape == self.c.shape and self.t.ndim == 1):
            raise ValueError("a record's t, m and c must be 1-D arrays of one length")
        if self.t.size < 10 or not np.all(np.isfinite(np.concatenate((self.t, self.m,
                                                                       self.c)))):
            raise ValueError("a record needs at least 10 finite samples")
        if np.any(np.diff(self.t) <= 0):
            raise ValueError("a record's times must increase")
        self.v = self.m - self.m0
        self.h = classes.uniform_period(self.t)
        if self.h is not None:
            n = self.t.size
            self.size = 1 << (2 * n - 1).bit_length()
            self.V = np.fft.rfft(self.v, self.size)

    def respond(self, lm: LinearModel) -> np.ndarray:
        """The response of ``lm`` (offset ignored) to this record's MV deviation."""
        n = self.t.size
        if self.h is None:
            return classes.response(lm, self.t, self.v, 0.0)
        g = classes.pulse(lm, self.h, n)
        return np.fft.irfft(np.fft.rfft(g, self.size) * self.V, self.size)[:n]


class _Data:
    """The records, centred per record (the ``c0`` values projected out)."""

    def __init__(self, records):
        if not records:
            raise ValueError("no records to fit")
        self.recs = [r if isinstance(r, _Record) else _Record(*r) for r in records]
        self.N = sum(r.t.size for r in self.recs)
        self.cc = np.concatenate([r.c - r.c.mean() for r in self.recs])
        self.span = max(r.t[-1] - r.t[0] for r in self.recs)
        self.hmin = min(float(np.min(np.diff(r.t))) for r in self.recs)
        self.S, self.change = _moments(self.recs)

    def basis(self, lms) -> np.ndarray:
        """Columns: each model's response, centred per record; rows: every sample."""
        cols = []
        for lm in lms:
            parts = []
            for r in self.recs:
                y = r.respond(lm)
                parts.append(y - y.mean())
            cols.append(np.concatenate(parts))
        return np.column_stack(cols)


def _moments(recs) -> tuple[float, float]:
    """``(S, change)``: the area time scale (module docstring; the median over the records
    that end off rest, their gain from the rest rows and the last tenth), s, and the PV
    change, the largest range of a record's PV (PV units)."""
    scales, change = [], 0.0
    for r in recs:
        n0 = max(1, int(np.argmax(r.v != 0)) if np.any(r.v != 0) else 1)
        c0 = float(np.mean(r.c[:n0]))
        tail = max(3, r.t.size // 10)
        dc, dv = float(np.mean(r.c[-tail:])) - c0, float(np.mean(r.v[-tail:]))
        # The range of a running mean (1 % of the record): noise hardly widens it.
        w = max(1, r.t.size // 100)
        smooth = np.convolve(r.c, np.ones(w) / w, mode="valid")
        change = max(change, float(np.max(smooth) - np.min(smooth)))
        if abs(dv) < 1e-12 or dc == 0.0:
            continue
        Kp = dc / dv
        dt = np.diff(r.t, append=r.t[-1])
        area = float(np.sum((Kp * r.v - (r.c - c0)) * dt)) / (Kp * dv)
        if area > 0:
            scales.append(area)
    span = max(r.t[-1] - r.t[0] for r in recs)
    S = float(np.median(scales)) if scales else span / 5.0
    hmin = min(float(np.min(np.diff(r.t))) for r in recs)
    return min(max(S, 3.0 * hmin), span), max(change, 1e-300)


# ------------------------------------------------------------------- the classes

class _Family:
    """One candidate: its internal parameters, their bounds, starts and the model."""

    def __init__(self, spec: str, data: _Data):
        self.spec, self.data = spec, data
        name, _, rest = spec.partition("-")
        self.zero = spec.endswith("+zero")
        name = name.replace("+zero", "")
        rest = rest.replace("+zero", "")
        self.kind = name
        if name == "sopdt":
            self.n, self.equal = 2, False
        elif name == "strejc":
            self.n, self.equal = int(rest), True
        elif name == "lags":
            self.n, self.equal = int(rest), False
        elif name == "underdamped":
            self.n, self.equal = 2, False
        else:
            raise ValueError(f"unknown class {spec!r}; one of {', '.join(CANDIDATES)}")
        if name in ("strejc", "lags") and not (1 <= self.n <= 24):
            raise ValueError(f"class {spec!r}: between 1 and 24 lags")
        if self.zero and name in ("strejc", "underdamped"):
            raise ValueError(f"class {spec!r}: no zero for this family")
        S, span = data.S, data.span
        self.lo_tau, self.hi_tau = math.log(data.hmin / 100.0), math.log(_TAU_SPAN * span)
        self.hi_dead = 0.5 * span / S

    # -- internal parameters <-> dynamics
    def bounds(self):
        if self.kind == "sopdt":
            return (np.array([self.lo_tau, 0.0, 0.0]),
                    np.array([self.hi_tau + math.log(2.0), 1.0, self.hi_dead]))
        if self.kind == "underdamped":
            lo = [math.log(1.0 / (_TAU_SPAN * self.data.span)), ZETA_MIN, 0.0]
            hi = [math.log(100.0 / self.data.hmin), 1.0, self.hi_dead]
        else:
            k = 1 if self.equal else self.n
            lo, hi = [self.lo_tau] * k + [0.0], [self.hi_tau] * k + [self.hi_dead]
        return np.array(lo), np.array(hi)

    def dynamics(self, x) -> tuple[list, float]:
        """``(taus or (wn, zeta), dead)`` of internal parameters ``x``."""
        dead = float(x[-1]) * self.data.S
        if self.kind == "underdamped":
            return [math.exp(x[0]), float(x[1])], dead
        if self.kind == "sopdt":
            S, root = math.exp(x[0]), math.sqrt(max(1.0 - float(x[1]), 0.0))
            return [0.5 * S * (1.0 + root), 0.5 * S * (1.0 - root)], dead
        taus = np.exp(x[:-1])
        return list(np.repeat(taus, self.n) if self.equal else taus), dead

    def lms(self, x) -> list[LinearModel]:
        """Unit-gain model and, with a zero, its rate (the ``s`` numerator's) response."""
        p, dead = self.dynamics(x)
        if self.kind == "underdamped":
            wn, zeta = p
            return [LinearModel.build([[0.0, wn], [-wn, -2 * zeta * wn]], [0.0, wn],
                                      [1.0, 0.0], dead=dead)]
        chain = LinearModel.lag_chain([t for t in p if t > 0], dead=dead)
        out = [chain]
        if self.zero:
            out.append(LinearModel.build(chain.A, chain.B, chain.A[-1], chain.B[-1],
                                         dead=dead))
        return out

    def model(self, x, beta):
        p, dead = self.dynamics(x)
        Kp = float(beta[0])
        if self.kind == "underdamped":
            return classes.Underdamped(Kp, p[0], p[1], dead)
        zero = float(beta[1]) / Kp if self.zero else 0.0
        if self.kind == "sopdt":
            T, Tb = p
            return SOPDT(Kp, T, Tb / T, dead / T, zero / T)
        return classes.Lags(Kp, tuple(p), dead, zero)

    def n_model_params(self) -> int:
        k = 2 if self.equal else self.n + 1
        return 1 + k + (1 if self.zero else 0) if self.kind != "underdamped" else 4

    # -- starting points on the area time scale
    def starts(self, warm=()) -> list[np.ndarray]:
        """``warm`` and a grid on the area time scale: dead time fractions ``f`` of it
        (the internal dead time is in its units), the rest shared by the lags (spread
        geometrically for free lags) or set by the damping (underdamped)."""
        out = [np.asarray(w, dtype=float) for w in warm]
        if self.kind == "underdamped":
            for zeta in (0.3, 0.6, 0.9):
                for f in (0.05, 0.25):
                    wn = 2 * zeta / ((1 - f) * self.data.S)
                    out.append(np.array([math.log(wn), zeta, f]))
            return out
        for f in (0.02, 0.15, 0.35):
            lag = (1 - f) * self.data.S
            if self.equal:
                out.append(np.array([math.log(lag / self.n), f]))
                continue
            if self.kind == "sopdt":
                out += [np.array([math.log(lag), q, f]) for q in (0.5, 0.95)]
                continue
            for r in (0.3, 0.7):
                w = r ** np.arange(self.n)
                # distinct taus: equal ones are a saddle of the free-lag fit (symmetry)
                out.append(np.concatenate((np.log(lag * w / w.sum()), [f])))
        return out


# ------------------------------------------------------------------- fitting

class _Problem:
    def __init__(self, fam: _Family):
        self.fam, self.data, self.nfev = fam, fam.data, 0

    def solve_linear(self, x):
        X = self.data.basis(self.fam.lms(x))
        beta, *_ = np.linalg.lstsq(X, self.data.cc, rcond=None)
        return X, beta

    def residual(self, x):
        self.nfev += 1
        try:
            X, beta = self.solve_linear(x)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            return np.full(self.data.N, 1e3 * self.data.change)
        r = self.data.cc - X @ beta
        return r if np.all(np.isfinite(r)) else np.full(self.data.N, 1e3 * self.data.change)

    def cost(self, x) -> float:
        return float(np.sum(self.residual(x) ** 2))


def _clip_into(x, lo, hi):
    span = hi - lo
    return np.clip(x, lo + 1e-9 * span, hi - 1e-9 * span)


def _run(prob: _Problem, starts):
    """least_squares from the best-scored starts (:data:`RESTARTS` of them; the later
    ones only while the best fit is above the rms floor)."""
    lo, hi = prob.fam.bounds()
    starts = [_clip_into(s, lo, hi) for s in starts]
    scored = sorted((prob.cost(x), i) for i, x in enumerate(starts))
    exact = prob.data.N * (RMS_FLOOR * prob.data.change) ** 2
    best = None
    for _, i in scored[:RESTARTS]:
        if best is not None and 2.0 * best.cost <= exact:
            break
        res = least_squares(prob.residual, starts[i], bounds=(lo, hi), method="trf",
                            diff_step=1e-7, ftol=1e-12, xtol=1e-12, gtol=1e-12,
                            max_nfev=_MAX_NFEV)
        if best is None or res.cost < best.cost:
            best = res
    return best


def fit_class(spec: str, records, *, warm=()) -> ClassFit:
    """Fit one class to the records jointly.

    Parameters
    ----------
    spec : str
        One of :data:`CANDIDATES` (``"lags-N"``/``"strejc-N"`` for other ``N`` too).
    records : list of (t, m, c, m0)
        Sample times (s), MV and PV arrays and the rest MV before the record (module
        docstring).
    warm : sequence of array_like, optional
        Extra starting points in the internal parameters (see :func:`_Family.bounds`).

    Returns
    -------
    ClassFit
        ``ok`` False with the reason when the optimiser failed or a parameter is not
        determined by the records (a time constant at its upper bound, a zero larger
        than the lags' sum ten times over, no gain).
    """
    data = records if isinstance(records, _Data) else _Data(records)
    fam = _Family(spec, data)
    prob = _Problem(fam)
    res = _run(prob, fam.starts(warm))
    fit = _finish(fam, prob, res)
    fit.x = res.x
    return fit


def _finish(fam: _Family, prob: _Problem, res) -> ClassFit:
    data = prob.data
    X, beta = prob.solve_linear(res.x)
    k = fam.n_model_params() + len(data.recs)
    fit = ClassFit(fam.spec, None, n_params=k, nfev=prob.nfev)
    if not np.all(np.isfinite(beta)) or beta[0] == 0:
        fit.reason = "no gain: the records do not excite the model"
        return fit
    model = fam.model(res.x, beta)
    fit.model = model
    fit.c0 = _c0(data, model)
    rss = float(np.sum((data.cc - X @ beta) ** 2))
    fit.rms = math.sqrt(rss / data.N)
    fit.rel_rms = fit.rms / data.change
    floor = RMS_FLOOR * data.change
    fit.bic = data.N * math.log(max(fit.rms, floor) ** 2) + k * math.log(data.N)
    why = []
    if res.status <= 0:
        why.append(f"not converged ({res.message})")
    if res.x[-1] > 0.99 * fam.hi_dead:
        why.append("the dead time is not determined (at its bound)")
    if fam.kind != "underdamped":
        p, _ = fam.dynamics(res.x)
        if max(p) > 0.9 * math.exp(fam.hi_tau):
            why.append("a time constant is not determined (at its bound)")
        if fam.zero and abs(model.zero if isinstance(model, classes.Lags)
                            else model.a * model.T) > 10 * sum(p):
            why.append("the zero is not determined")
    fit.ok = not why
    fit.reason = "; ".join(why) or f"rms {fit.rms:.3g} ({100 * fit.rel_rms:.3g} % of the change)"
    return fit


def _c0(data: _Data, model) -> list:
    out = []
    for r in data.recs:
        y = classes.response(model, r.t, r.m, r.m0, 0.0)
        out.append(float(np.mean(r.c - y)))
    return out


def predict(model, records) -> float:
    """rms of ``model``'s prediction of ``records`` (PV units), only each record's rest
    PV fitted (its mean offset): how well the model predicts data it was not fitted to."""
    sq, n = 0.0, 0
    for t, m, c, m0 in records:
        e = np.asarray(c, dtype=float) - classes.response(model, t, m, m0, 0.0)
        sq += float(np.sum((e - e.mean()) ** 2))
        n += e.size
    return math.sqrt(sq / n)


# ------------------------------------------------------------------- choosing

def select_class(records, held_out=(), candidates=CANDIDATES) -> Selection:
    """Fit the candidate classes and choose one (module docstring: the SOPDT unless
    another is materially and decisively better).

    Parameters
    ----------
    records : list of (t, m, c, m0)
        The records fitted (jointly).
    held_out : list of (t, m, c, m0), optional
        Records not fitted: a class other than the SOPDT must predict them no worse.
    candidates : sequence of str
        Classes to try (default :data:`CANDIDATES`; must include ``"sopdt"``).

    Returns
    -------
    Selection
    """
    data = _Data(records)
    fits = _fit_all(data, candidates)
    held = {s: predict(f.model, held_out) for s, f in fits.items()
            if held_out and f.model is not None}
    return _choose(fits, held, data)


def _fit_all(data: _Data, candidates) -> dict:
    """The candidates, warm-started along each family (more lags from fewer, a zero from
    the same chain without); Strejc's n by :func:`_strejc_walk`, four free lags only
    when three lead (:func:`_grows`), a chain's zero only when the chain was fitted."""
    fits: dict = {}
    strejc = [s for s in candidates if s.startswith("strejc-")]
    for spec in candidates:
        if spec in strejc:
            if spec == strejc[0]:
                fits.update(_strejc_walk(data, sorted(int(s[7:]) for s in strejc)))
            continue
        warm = ()
        if spec.endswith("+zero"):
            if fits.get(spec[:-5]) is not None:
                warm = (fits[spec[:-5]].x,)
        elif spec.startswith("lags-"):
            if not _grows(fits, int(spec[5:]), RMS_FLOOR * data.change):
                continue
            warm = _more_lags(fits, int(spec[5:]))
        if spec.startswith("lags-") and spec.endswith("+zero") and spec[:-5] not in fits:
            continue
        fits[spec] = fit_class(spec, data, warm=warm)
    return fits


def _grows(fits: dict, n: int, floor: float) -> bool:
    """Whether ``n`` free lags are worth fitting: three always; more only when the chain
    one lag shorter beat the one before it by :data:`BIC_MARGIN`, is the best class so
    far and is not already exact (rms above ``floor``): an extra lag that does not help
    degenerates into dead time, and its fit only slides towards that."""
    if n <= 3:
        return True
    shorter = fits.get(f"lags-{n - 1}")
    before = fits.get("sopdt" if n == 4 else f"lags-{n - 2}")
    if shorter is None or before is None or not shorter.ok or shorter.rms <= floor:
        return False
    best = min(f.bic for f in fits.values() if f.ok)
    return shorter.bic < before.bic - BIC_MARGIN and shorter.bic <= best


def _more_lags(fits: dict, n: int) -> tuple:
    """Start for ``n`` free lags: the fit with ``n - 1`` (the SOPDT for 3) and a fifth of
    its smallest lag added."""
    prev = fits.get("sopdt" if n == 3 else f"lags-{n - 1}")
    if prev is None or prev.model is None:
        return ()
    m = prev.model
    taus = (m.T, m.minor_tc) if isinstance(m, SOPDT) else m.taus
    taus = [t for t in taus if t > 0]
    if len(taus) != n - 1:
        return ()
    return (np.concatenate((np.log(taus), [math.log(min(taus) / 5.0)], prev.x[-1:])),)


def _strejc_walk(data: _Data, ns: list) -> dict:
    """Strejc's model for the n in ``ns``, not all of them: the rms is unimodal in n (too
    few lags cannot make the S shape, too many make it too steep), so the fit starts at
    the n whose best starting point scores lowest and walks to each side while the rms
    falls (typically 3-4 fits of the 12)."""
    score = {}
    for n in ns:
        fam = _Family(f"strejc-{n}", data)
        prob = _Problem(fam)
        lo, hi = fam.bounds()
        score[n] = min(prob.cost(_clip_into(x, lo, hi)) for x in fam.starts())
    n0 = min(ns, key=score.get)
    fits = {n0: fit_class(f"strejc-{n0}", data)}
    for step in (-1, 1):
        prev = fits[n0]
        n = n0 + step
        while n in ns:
            # the same lag sum with one lag more or fewer
            x = prev.x + np.array([math.log((n - step) / n), 0.0])
            f = fit_class(f"strejc-{n}", data, warm=(x,))
            fits[n] = f
            if not f.rms < prev.rms:
                break
            prev, n = f, n + step
    return {f"strejc-{n}": fits[n] for n in sorted(fits)}


def _choose(fits: dict, held: dict, data: _Data) -> Selection:
    base = fits.get("sopdt")
    ok = {s: f for s, f in fits.items() if f.ok}
    if not ok or base is None or not base.ok:
        return _choose_without_sopdt(fits, ok, base, held)
    better = _better_than_sopdt(ok, base, held, data)
    if not better:
        why = (f"no other class lowers the BIC by more than {BIC_MARGIN:g} with a response "
               f"{100 * MATERIAL:g} % of the change (rms) from the SOPDT's"
               + (" and predicts the held-out records as well" if held else ""))
        return Selection(base, fits, f"SOPDT kept: {why}", held)
    best = min(better, key=lambda f: f.bic)
    why = (f"{best.spec}: BIC {best.bic - base.bic:+.4g} against the SOPDT, rms "
           f"{best.rms:.3g} vs {base.rms:.3g}, responses "
           f"{100 * _difference(data, best.model, base.model) / data.change:.2g} % of the "
           "change apart")
    if held:
        why += f", held-out rms {held[best.spec]:.3g} vs {held['sopdt']:.3g}"
    return Selection(best, fits, why, held)


def _choose_without_sopdt(fits: dict, ok: dict, base, held: dict) -> Selection:
    """The choice when the SOPDT is no yardstick (not tried or not fitted): the lowest
    BIC of the classes that fitted, or, if none did, the SOPDT (or the first) anyway."""
    if not ok:
        return Selection(base or next(iter(fits.values())), fits,
                         "no class fitted the records", held)
    best = min(ok.values(), key=lambda f: f.bic)
    why = base.reason if base is not None else "not tried"
    return Selection(best, fits, f"the SOPDT did not fit ({why}); {best.spec} has the "
                     "lowest BIC", held)


def _better_than_sopdt(ok: dict, base, held: dict, data: _Data) -> list:
    """The fitted classes that beat the SOPDT ``base``: the BIC lower by more than
    ``BIC_MARGIN``, a response a material fraction of the change away, and (with
    held-out records) a held-out rms no worse."""
    material = MATERIAL * data.change
    better = [f for s, f in ok.items() if s != "sopdt" and f.bic < base.bic - BIC_MARGIN
              and _difference(data, f.model, base.model) >= material]
    if held:
        better = [f for f in better if held[f.spec] <= held["sopdt"]]
    return better


def _difference(data: _Data, a, b) -> float:
    """rms difference of two models' responses to the records' MV (PV units)."""
    sq = 0.0
    for r in data.recs:
        d = classes.response(a, r.t, r.m, r.m0) - classes.response(b, r.t, r.m, r.m0)
        sq += float(np.sum((d - d.mean()) ** 2))
    return math.sqrt(sq / data.N)
