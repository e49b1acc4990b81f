"""The fallback MV of a time-optimal plan: what the plant is to hold if our commands stop
mid-transient (``mv_command.fallback``).

The plan's final MV ``mf`` is where the process must end, but held from the middle of a
bang it is not safe: the bang so far is an impulse whose hump comes on top of ``mf``'s
own approach.  Water tank, 73.3 -> 71 degF: heater off for 50 s of the plan's 71 s,
then ``mf``: 20 % of the change beyond ``r``; ``mf`` from 40 s: 7.6 %.  So on a bang the
fallback is the MV nearest ``mf`` whose response from the estimated state, with the bang
running on for ``delay`` s (the plant's MV timeout) first, goes beyond ``r`` by at most
``margin`` of the change.  It may rest short of ``r``: the loop finishes the change when
the samples come back, and a plant left alone never overshoots.

The response is affine in the held MV ``u`` (SOPDT, :func:`controller.models.
response_from_state`), ``c(t) = A(t) + Kp S(t - delay) u``, so the bound is one
maximum over a time grid.  Pure: no I/O.
"""
from __future__ import annotations

import numpy as np

from .models import SOPDT, ModelState, response_from_state, step_response

__all__ = ["MARGIN", "safe_fallback"]

#: How far beyond ``r`` (fraction of the change) the fallback's response on the model
#: may go.  None: the model is not the plant.  Water tank, link lost 40 s into the first
#: bang for 400 s, MV timeout 10 s (tests/test_interruptions.py): beyond r by 1.7 % of
#: the change at 0, 2.7 % at 0.01, 3.7 % at 0.02 (the issue's limit: 5 %), back at r
#: as fast either way (556-562 s).
MARGIN = 0.0
#: Grid of the response (in major time constants after the bang's end, and points).
HORIZON, POINTS = 6.0, 240


def safe_fallback(model: SOPDT, state: ModelState, c_ref: float, m_ref: float, d: float,
                  mv_now: float, delay: float, r0: float, r: float, lo: float, hi: float,
                  margin: float = MARGIN) -> float:
    """The MV to fall back to from a bang (module docstring), MV units.

    Parameters
    ----------
    model : SOPDT
    state : ModelState
        Undelayed cascade states now, in effective-input coordinates (the model driven by
        ``u + d``: :attr:`controller.estimator.DisturbanceEstimator.state`).
    c_ref, m_ref : float
        The rest point the model is linear about (PV units, MV units).
    d : float
        The input disturbance estimate, MV units (added to the MV).
    mv_now : float
        The bang's MV, held for ``delay`` s before the fallback takes over, MV units.
    delay : float
        Plant s between our last command and the plant applying the fallback (its MV
        timeout; 0 for at once).
    r0, r : float
        The change, PV units.
    lo, hi : float
        MV limits.
    margin : float
        Largest excursion beyond ``r``, fraction of ``|r - r0|``.

    Returns
    -------
    float
        ``mf`` (the MV holding ``r``) when its response stays within the margin, else the
        MV nearest it that does (towards the MV the change started from, never past
        it), within ``[lo, hi]``.
    """
    model = model.normalized()
    dr = r - r0
    mf_eff = m_ref + (r - c_ref) / model.Kp          # effective MV at rest at r
    mf = mf_eff - d
    if dr == 0.0:
        return min(max(mf, lo), hi)
    delay = max(float(delay), 0.0)
    tau = delay + np.linspace(0.0, HORIZON * model.T * (1.0 + model.b), POINTS)
    u_eff = mv_now + d
    # A: the bang for `delay` s, then nothing (effective MV 0); S: a unit step at `delay`.
    y_a = response_from_state(model, state, tau, [0.0, delay], [u_eff, 0.0])
    undelayed = SOPDT(model.Kp, model.T, model.b, 0.0, model.a)
    g = step_response(undelayed, tau - delay)
    sgn = 1.0 if dr > 0 else -1.0
    # Beyond r by: sgn (c - r) with c = c_ref + Kp (y_a + u g - m_ref), at u = mf_eff.
    over = sgn * (c_ref + model.Kp * (y_a + mf_eff * g - m_ref) - r) - margin * abs(dr)
    # Moving u by k towards the start (direction -sgn(dr Kp)) lowers it by |Kp| g k.
    ok = g > 1e-6
    need = np.max(over[ok] / (abs(model.Kp) * g[ok])) if ok.any() else 0.0
    k = min(max(float(need), 0.0), abs(mf_eff - (m_ref + (r0 - c_ref) / model.Kp)))
    u = mf - np.sign(dr * model.Kp) * k
    return float(min(max(u, lo), hi))
