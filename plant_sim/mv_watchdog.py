"""The MV in force and what happens when MVs stop: the plant's MV-timeout policy.

When no valid MV arrives for ``mv_timeout`` s of wall time the plant is in condition
``mv_timeout`` until the next valid MV, and its policy (``on_timeout``) says which MV it
goes to:

``fallback`` (the default)
    The plan under way when the last command carried one (``fallback_plan``: the
    remaining switches of a time-optimal plan, in plant time, its final MV last): the
    plant finishes it on its own clock, as the controller would have, then holds its
    final MV.  Otherwise the latest ``fallback`` the controller sent with its commands
    (on a bang an MV whose response does not go beyond the new set point, in
    regulation the PID's steady output).  Bang-bang makes the last MV the worst choice
    (it is an extreme).  Before any fallback has been received the plant holds the
    last MV (source ``hold``).
``hold``
    The last MV.
``failsafe``
    A configured fixed MV.

Every MV is clipped at the plant's limits.  In lockstep nothing is applied while MVs
stop: simulated time stands still (a stall) until an MV answers the pending sample;
the policy's MV is reported only.  No clock of its own: every time is passed in
(monotonic wall s).
"""
from __future__ import annotations

from enum import StrEnum

__all__ = ["Condition", "MvSource", "OnTimeout", "MvWatchdog", "timeout_policy"]


class Condition(StrEnum):
    """The plant's condition (the wire value of ``condition``)."""

    WAITING = "waiting"          #: no valid MV received yet
    RUNNING = "running"
    MV_TIMEOUT = "mv_timeout"    #: no valid MV for mv_timeout s
    STOPPED = "stopped"          #: finished, failed or shutting down


class MvSource(StrEnum):
    """Where the MV in force came from (the wire value of ``mv_source``)."""

    INITIAL = "initial"          #: the rest MV at start
    CONTROLLER = "controller"
    HOLD = "hold"                #: the last MV, held after a timeout
    FAILSAFE = "failsafe"        #: the configured fail-safe MV, after a timeout
    FALLBACK = "fallback"        #: the controller's latest fallback MV, after a timeout


class OnTimeout(StrEnum):
    """The MV-timeout policy (the wire value of ``on_timeout``)."""

    FALLBACK = "fallback"        #: the latest fallback received (none yet: hold)
    HOLD = "hold"                #: the last MV
    FAILSAFE = "failsafe"        #: the configured fail-safe MV


def timeout_policy(on_timeout: str | None, failsafe: float | None) -> OnTimeout:
    """The policy of ``on_timeout`` (None: ``failsafe`` when a fail-safe MV is given,
    as before the policy existed, else ``fallback``).

    Raises ValueError for an unknown policy, ``failsafe`` without a fail-safe MV, or a
    fail-safe MV with another policy (it would never be used).
    """
    if on_timeout is None:
        return OnTimeout.FALLBACK if failsafe is None else OnTimeout.FAILSAFE
    if on_timeout not in tuple(OnTimeout):
        raise ValueError(f"on_timeout must be one of {', '.join(OnTimeout)} "
                         f"(got {on_timeout!r})")
    p = OnTimeout(on_timeout)
    if p == OnTimeout.FAILSAFE and failsafe is None:
        raise ValueError("on_timeout failsafe needs a fail-safe MV (--failsafe MV)")
    if p != OnTimeout.FAILSAFE and failsafe is not None:
        raise ValueError(f"a fail-safe MV is used only by on_timeout failsafe "
                         f"(got on_timeout {p})")
    return p


#: What the fallback is, by the controller mode that sent it (the log line's words).
_FALLBACK_IS = {m: "the controller's fallback for its plan" for m in ("BANG1", "BANG2")}
_FALLBACK_IS["HOLD"] = "the controller's planned final MV"
_FALLBACK_IS["REGULATING"] = "the PID's steady output"


class MvWatchdog:
    """The MV in force, where it came from, and the MV-timeout policy.

    Parameters
    ----------
    mv0 : float
        The MV the plant rests at (MV units), in force until the first valid command.
    mv_min, mv_max : float
        The plant's MV limits; the MV in force is always within them.
    timeout : float
        Wall time without a valid MV that is a timeout, s.
    failsafe : float or None
        The fail-safe MV of policy ``failsafe`` (MV units, clipped).
    lockstep : bool
        Whether a timeout stalls simulated time (counted in :attr:`stalls` too).
    on_timeout : str or None
        The policy (an :class:`OnTimeout` value); None: :func:`timeout_policy`'s default.

    Attributes
    ----------
    condition : Condition
    mv : float
        The MV in force (after clipping), MV units.
    source : MvSource
    command : float
        The MV a realtime step applies next: the latest valid command, or the policy's
        MV after a timeout, MV units (clipped by the plant).
    on_timeout : OnTimeout
    fallback : float or None
        The latest fallback MV received, as received (MV units); None before one.
    last_valid : float or None
        Wall time of the last valid MV, monotonic s; None before the first.
    timeouts, stalls : int
        Timeout episodes since start; those of them that stalled simulated time.
    """

    def __init__(self, mv0: float, mv_min: float, mv_max: float, timeout: float,
                 failsafe: float | None, lockstep: bool,
                 on_timeout: str | None = None) -> None:
        self._lo, self._hi = mv_min, mv_max
        self._timeout, self._failsafe, self._lockstep = timeout, failsafe, lockstep
        self.on_timeout = timeout_policy(on_timeout, failsafe)
        self.mv = self.clip(float(mv0))
        self.command = self.mv
        self.source = MvSource.INITIAL
        self.condition = Condition.WAITING
        self.fallback: float | None = None
        self._fallback_mode: str | None = None
        #: The plan of the last command, ``[(t, mv), ...]`` (plant s, MV units), or None.
        self.plan: list | None = None
        self._following = False                # a timeout is following :attr:`plan`
        self.last_valid: float | None = None
        self.timeouts = self.stalls = 0

    @property
    def timeout(self) -> float:
        """Wall time without a valid MV that is a timeout, s."""
        return self._timeout

    @property
    def waiting_for_mv(self) -> bool:
        """Lockstep in a timeout: simulated time stands still until an MV answers the
        pending sample."""
        return self._lockstep and self.condition == Condition.MV_TIMEOUT

    def clip(self, mv: float) -> float:
        """``mv`` saturated at the MV limits."""
        return min(max(mv, self._lo), self._hi)

    def valid(self, mv: float, now: float, fallback: float | None = None,
              mode: str | None = None, plan: list | None = None) -> bool:
        """A valid MV command ``mv`` arrived at ``now`` (with ``fallback``, the MV to go
        to if commands stop, None: the latest one received stays; ``mode``, the
        controller mode that sent it, names the fallback in the log; ``plan``, the
        plan under way, ``[[t, mv], ...]`` in plant s, None: none, so a command without
        one ends the last); whether the condition changed (back to running: worth a
        status at once)."""
        self.last_valid = now
        self.command = mv
        if fallback is not None:
            self.fallback, self._fallback_mode = fallback, mode
        self.plan = None if not plan else [(float(t), float(u)) for t, u in plan]
        if self.plan and any(b[0] <= a[0] for a, b in zip(self.plan, self.plan[1:])):
            self.plan = None                   # not in time order: not a plan to follow
        self._following = False
        self.source = MvSource.CONTROLLER
        if self.condition == Condition.RUNNING:
            return False
        self.condition = Condition.RUNNING
        return True

    def command_at(self, t: float, late: bool = False) -> float:
        """The MV a realtime step starting at plant time ``t`` (s) applies: the plan's
        MV at ``t`` while a timeout follows one, or while the answer to the latest
        sample is ``late`` (the plan says what it would be: a bang must not overrun its
        switch by the timeout), else :attr:`command`."""
        if not (self._following or (late and self.plan)):
            return self.command
        u = self.plan[0][1]
        for ts, ui in self.plan:
            if ts > t + 1e-9 * max(1.0, abs(t)):
                break
            u = ui
        return self.clip(u)

    def held(self, mv: float) -> float:
        """The plant held ``mv`` over a step: the clipped MV, now in force."""
        self.mv = mv = min(max(mv, self._lo), self._hi)     # clip(), inline: every step
        return mv

    def check(self, now: float) -> bool:
        """Apply the timeout policy at ``now``; whether it fired (a status is due)."""
        last = self.last_valid
        if (self.condition != Condition.RUNNING or last is None
                or not now - last > self._timeout):
            return False
        self.condition = Condition.MV_TIMEOUT
        self.timeouts += 1
        if self._lockstep:
            self.stalls += 1
        if self.on_timeout == OnTimeout.FALLBACK and self.plan:
            self.source, self._following = MvSource.FALLBACK, True
            return True
        target = self._target()
        if target is None:
            self.source = MvSource.HOLD
        else:
            self.source, mv = target
            self.mv = self.command = self.clip(mv)
        return True

    def _target(self) -> tuple[MvSource, float] | None:
        """(source, MV) the policy goes to; None holds the last MV."""
        if self.on_timeout == OnTimeout.FAILSAFE:
            return MvSource.FAILSAFE, self._failsafe
        if self.on_timeout == OnTimeout.FALLBACK and self.fallback is not None:
            return MvSource.FALLBACK, self.fallback
        return None

    def describe_timeout(self) -> str:
        """What the latest timeout did, in words (the service's log line)."""
        head = f"MV timeout after {self._timeout:g} s"
        if self._lockstep:
            return (f"{head}: lockstep, simulated time stands still, waiting for an MV "
                    f"(policy {self.on_timeout}: MV {self.mv:.6g} reported, nothing "
                    "applied until an MV answers the pending sample)")
        if self._following:
            steps = ", then ".join(f"{u:.6g} from t {t:.6g} s" for t, u in self.plan)
            return (f"{head}: following the controller's plan on the plant's clock "
                    f"(MV {steps})")
        if self.source == MvSource.FALLBACK:
            what = _FALLBACK_IS.get(self._fallback_mode, "the controller's latest fallback")
            return f"{head}: fallback MV {self.mv:.6g} ({what})"
        if self.source == MvSource.FAILSAFE:
            return f"{head}: fail-safe MV {self.mv:.6g} (policy failsafe)"
        why = ("policy fallback, but no fallback received yet"
               if self.on_timeout == OnTimeout.FALLBACK else "policy hold")
        return f"{head}: holding the last MV {self.mv:.6g} ({why})"

    def stop(self) -> None:
        """The plant stopped (finished, failed or closing): no MV is taken any more."""
        self.condition = Condition.STOPPED
