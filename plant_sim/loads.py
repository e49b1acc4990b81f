"""Unmeasured loads: the ``--load`` spec and the schedule of a run.

A load is a plant input the controller does not measure (``Plant.load``, in the plant's
load units: an input offset in MV units on a linear plant, the inlet temperature's offset
in degF on the water tank, the feed temperature's offset in K on the reactor).  One spec
text serves every command (``ddc sim``, ``ddc demo``, ``ddc up``, the plant service),
repeatable:

``step:N:OFFSET:SIZE``
    the load steps by ``SIZE`` (load units) ``OFFSET`` s after transient ``N`` starts
    (a negative ``OFFSET``: before it).  Transients are numbered by whoever runs them:
    ``ddc sim``'s one change is transient 0 (at t = 0), a campaign's first change is
    transient 1, and in the plant service transient N is the N-th set point it sees.
``walk:SD``
    a seeded Gaussian random walk, ``SD`` load units per sqrt(s): over ``h`` s it moves
    by N(0, SD^2 h), so its statistics do not depend on the sample period.  At most one.

:class:`LoadSchedule` turns the steps into a load as a function of simulated time.  It is
told when each transient starts (:meth:`LoadSchedule.change_at`), which may be before the
start happens (that is what makes a negative ``OFFSET`` possible); a step whose time is
already past when it becomes known is applied at once (at the ``now`` it was told).  The
random walk is drawn by the owner of the random streams (:class:`plant_sim.noise.Disturbed`).

Pure and light: no numpy, so parsers can validate a spec without slowing start-up.
"""
from __future__ import annotations

import bisect
import math

__all__ = ["LoadStep", "LoadWalk", "LoadSchedule", "parse_load", "parse_loads"]

_FORMS = "expected step:N:OFFSET:SIZE or walk:SD"


def _tol(t: float) -> float:
    # A step planned on a sample instant lands at that sample even when the plant's
    # accumulated time is a few ulps away (as the switch times of controller.modes).
    return 1e-9 * max(1.0, abs(t))


def _text(v: float) -> str:
    return repr(float(v))            # round-trips exactly


class LoadStep:
    """A step of ``size`` load units, ``offset`` s after transient ``transient`` starts.

    Attributes
    ----------
    transient : int
        The transient it belongs to (>= 0).
    offset : float
        Time from the transient's start, s; negative: before the start.
    size : float
        Change of the load, load units (positive: up).
    """

    __slots__ = ("transient", "offset", "size")

    def __init__(self, transient: int, offset: float, size: float) -> None:
        self.transient, self.offset, self.size = int(transient), float(offset), float(size)

    def __eq__(self, other) -> bool:
        return isinstance(other, LoadStep) and (
            (self.transient, self.offset, self.size) == (other.transient, other.offset,
                                                         other.size))

    def __hash__(self) -> int:
        return hash((self.transient, self.offset, self.size))

    def __str__(self) -> str:
        return f"step:{self.transient}:{_text(self.offset)}:{_text(self.size)}"

    __repr__ = __str__


class LoadWalk:
    """A Gaussian random walk of ``sd`` load units per sqrt(s) (>= 0)."""

    __slots__ = ("sd",)

    def __init__(self, sd: float) -> None:
        self.sd = float(sd)

    def __eq__(self, other) -> bool:
        return isinstance(other, LoadWalk) and self.sd == other.sd

    def __hash__(self) -> int:
        return hash(self.sd)

    def __str__(self) -> str:
        return f"walk:{_text(self.sd)}"

    __repr__ = __str__


def _number(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"load {spec!r}: {what} is not a number: {text!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"load {spec!r}: {what} must be finite: {text!r}")
    return v


def parse_load(text: str) -> LoadStep | LoadWalk:
    """One load spec (module docstring) as a :class:`LoadStep` or :class:`LoadWalk`;
    ValueError with a one-line reason when it is not one."""
    spec = str(text).strip()
    kind, _, rest = spec.partition(":")
    parts = rest.split(":") if rest else []
    if kind == "step" and len(parts) == 3:
        n = parts[0].strip()
        if not n.isdigit():
            raise ValueError(f"load {spec!r}: transient N must be an integer >= 0: {n!r}")
        return LoadStep(int(n), _number(parts[1], "OFFSET", spec),
                        _number(parts[2], "SIZE", spec))
    if kind == "walk" and len(parts) == 1:
        sd = _number(parts[0], "SD", spec)
        if sd < 0:
            raise ValueError(f"load {spec!r}: SD must be >= 0")
        return LoadWalk(sd)
    raise ValueError(f"bad load {spec!r}: {_FORMS}")


def parse_loads(specs) -> tuple:
    """Every spec of ``specs`` (texts, or already parsed) parsed, in order; ValueError for
    a bad one or for more than one walk."""
    out = tuple(s if isinstance(s, (LoadStep, LoadWalk)) else parse_load(s) for s in specs)
    if sum(isinstance(s, LoadWalk) for s in out) > 1:
        raise ValueError("at most one walk:SD load")
    return out


class LoadSchedule:
    """The step loads of a run as a function of simulated time (module docstring).

    Parameters
    ----------
    specs : iterable of str, LoadStep or LoadWalk
        The loads (:func:`parse_loads`).

    Attributes
    ----------
    specs : tuple
        The parsed specs, in order.
    steps : tuple of LoadStep
    walk_sd : float
        The walk's intensity, load units per sqrt(s) (0: no walk).

    Times are the plant's simulated time, s.  Until :meth:`change_at` names a
    transient's start none of its steps is scheduled; :meth:`restart` forgets every start
    (a plant reset starts a new run).
    """

    def __init__(self, specs=()) -> None:
        self.specs = parse_loads(specs)
        self.steps = tuple(s for s in self.specs if isinstance(s, LoadStep))
        walks = [s.sd for s in self.specs if isinstance(s, LoadWalk)]
        self.walk_sd = walks[0] if walks else 0.0
        self.restart()

    def restart(self) -> None:
        """Forget every transient's start: no step is scheduled."""
        self._starts: dict[int, float] = {}
        self._times: list[float] = []        # scheduled step times, sorted
        self._sizes: list[float] = []        # their sizes, in the same order

    def __bool__(self) -> bool:
        return bool(self.specs)

    @property
    def starts(self) -> dict[int, float]:
        """Transient -> the start time it was told, s (a copy)."""
        return dict(self._starts)

    def lead(self, n: int) -> float:
        """How long before transient ``n`` starts its earliest step comes, s (>= 0; 0 when
        none comes before the start)."""
        return max([0.0] + [-s.offset for s in self.steps if s.transient == n])

    def change_at(self, n: int, t: float, now: float = -math.inf) -> list[float]:
        """Transient ``n`` starts at ``t`` s: schedule its steps at ``t + OFFSET``, or at
        ``now`` (the time this becomes known) for those already past.  Returns the
        times scheduled; ValueError when ``n`` was already told."""
        n, t = int(n), float(t)
        if not math.isfinite(t):
            raise ValueError(f"transient {n}: start time must be finite (got {t})")
        if n in self._starts:
            raise ValueError(f"transient {n}: its start was already told")
        self._starts[n] = t
        out = []
        for s in self.steps:
            if s.transient == n:
                when = max(t + s.offset, now)
                i = bisect.bisect_right(self._times, when)
                self._times.insert(i, when)
                self._sizes.insert(i, s.size)
                out.append(when)
        return out

    def step_load(self, t: float) -> float:
        """Sum of the steps scheduled at or before ``t`` s, load units (a step at a
        sample instant counts at that instant, to within float round-off)."""
        i = bisect.bisect_right(self._times, t + _tol(t))
        return math.fsum(self._sizes[:i])

    def edges(self, t0: float, t1: float) -> list[float]:
        """The distinct step times strictly inside ``(t0, t1)`` s (beyond round-off of
        either end), in order: where a plant's step must be cut."""
        lo = bisect.bisect_right(self._times, t0 + _tol(t0))
        hi = bisect.bisect_left(self._times, t1 - _tol(t1))
        out: list[float] = []
        for te in self._times[lo:hi]:
            if not out or te > out[-1]:
                out.append(te)
        return out
