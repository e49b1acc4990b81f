"""Switching times against method.md's reference table and an independent integration."""
import json
import math

import numpy as np
import pytest

from controller.models import SOPDT
from controller.switching import switching_times, switching_times_batch
from conftest import SEED, integrate_sopdt

NORMALIZED = SOPDT(Kp=1, T=1, b=0.5, d=0.1)

# method.md section 5: (model, r0, r, t2, t4, t5, first bound)
REFERENCE = [
    (NORMALIZED, 0.5, 0.65, 0.72242, 0.87509, 0.97509, 1.0),
    (NORMALIZED, 0.5, 0.35, 0.72242, 0.87509, 0.97509, 0.0),
    (NORMALIZED, 0.65, 0.5, 0.55480, 0.78078, 0.88078, 0.0),
    (SOPDT(1, 20, 0.5, 0.1), 0.5, 0.65, 14.4484, 17.5018, 19.5018, 1.0),
    (SOPDT(-2, 1, 0.5, 0.1), -1.0, -1.3, 0.72242, 0.87509, 0.97509, 1.0),
]


@pytest.mark.parametrize("model,r0,r,t2,t4,t5,u1", REFERENCE)
def test_reference_table(model, r0, r, t2, t4, t5, u1):
    res = switching_times(model, r0, r, K=1.0, k=0.0)
    assert res.status == "ok"
    for got, want in ((res.t2, t2), (res.t4, t4), (res.t5, t5)):
        assert got == pytest.approx(want, rel=1e-4)
    assert res.first_bound == u1 and res.second_bound == 1.0 - u1


def test_batch_agrees_with_reference():
    rows = REFERENCE
    res = switching_times_batch([m.Kp for m, *_ in rows], [m.T for m, *_ in rows],
                                [m.b for m, *_ in rows], [r[1] for r in rows],
                                [r[2] for r in rows], 1.0, 0.0,
                                d=[m.d for m, *_ in rows])
    for out, (_, _, _, t2, t4, t5, _) in zip(res, rows):
        assert out.status == "ok"
        assert (out.t2, out.t4, out.t5) == pytest.approx((t2, t4, t5), rel=1e-4)


def test_repeated_pole_is_eq3_and_continuous():
    r1 = switching_times(SOPDT(1, 1, 1.0, 0.1), 0.5, 0.65, 1, 0)
    # Eq 3 solved independently by brute-force bisection on its own form.
    w0, wf = 0.5, 0.35
    f = lambda x: math.log((1 - w0 * math.exp(-x)) / (1 - wf)) - w0 * x * math.exp(-x) / (1 - w0 * math.exp(-x))
    lo, hi = 0.1, 5.0
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    assert r1.t2 == pytest.approx(lo, rel=1e-10)
    prev = None
    for eps in (1e-2, 1e-3, 1.0001e-4, 0.9999e-4, 1e-6, 1e-9, 1e-12, 0.0):
        t2 = switching_times(SOPDT(1, 1, 1 - eps, 0.1), 0.5, 0.65, 1, 0).t2
        assert abs(t2 - r1.t2) <= 0.6 * eps + 1e-12  # |dt2/db| < 0.6 here: no jump
        if prev is not None:
            assert t2 >= prev - 1e-12                # monotone in b: no wiggle at the switch-over
        prev = t2


def test_first_order_and_tiny_b():
    r = switching_times(SOPDT(1, 1, 0.0, 0.1), 0.5, 0.65, 1, 0)
    assert r.t2 == r.t4 == pytest.approx(math.log(0.5 / 0.35), rel=1e-12)
    tiny = switching_times(SOPDT(1, 1, 1e-9, 0.1), 0.5, 0.65, 1, 0)
    assert tiny.t2 == pytest.approx(r.t2, abs=1e-8)
    # The paper's rule of thumb (first-order formula at b = 0.1) is ~19 % low in t2.
    b01 = switching_times(SOPDT(1, 1, 0.1, 0.1), 0.5, 0.65, 1, 0)
    assert 0.15 < 1 - r.t2 / b01.t2 < 0.23


def test_swap_when_b_above_one():
    a = switching_times(SOPDT(1, 10, 2.0, 0.1), 0.5, 0.65, 1, 0)      # T=10, bT=20, dT=1
    b = switching_times(SOPDT(1, 20, 0.5, 0.05), 0.5, 0.65, 1, 0)     # same process
    assert (a.t2, a.t4, a.t5) == pytest.approx((b.t2, b.t4, b.t5), rel=1e-12)


def test_m0_default_and_offset_process():
    base = switching_times(NORMALIZED, 0.5, 0.65, 1, 0)
    off = switching_times(NORMALIZED, 80.5, 80.65, 1, 0, m0=0.5)       # PV offset 80
    assert (off.t2, off.t4) == pytest.approx((base.t2, base.t4), rel=1e-12)
    assert off.mf == pytest.approx(0.65)


@pytest.mark.parametrize("kwargs,status,word", [
    (dict(r=0.5), "degenerate", "nothing"),
    (dict(r=1.2), "infeasible", "mf"),
    (dict(r=1.0), "infeasible", "strictly"),                 # on the bound: asymptotic only
    (dict(K=0.0), "invalid", "K > k"),
    (dict(K=float("nan")), "invalid", "finite"),
    (dict(r=float("inf")), "invalid", "finite"),
])
def test_refusals(kwargs, status, word):
    args = dict(r0=0.5, r=0.65, K=1.0, k=0.0) | kwargs
    res = switching_times(NORMALIZED, **args)
    assert res.status == status and word in res.reason


@pytest.mark.parametrize("model,word", [
    (SOPDT(0, 1, 0.5), "Kp"), (SOPDT(1, 0, 0.5), "T"), (SOPDT(1, 1, -0.1), "b"),
    (SOPDT(1, 1, 0.5, -1), "d"), (SOPDT(1, float("nan"), 0.5), "T")])
def test_invalid_models(model, word):
    res = switching_times(model, 0.5, 0.65, 1, 0)
    assert res.status == "invalid" and word in res.reason


def test_warns_when_m0_outside_limits():
    res = switching_times(NORMALIZED, 0.5, 0.65, 1, 0, m0=-0.1)
    assert res.status == "ok" and "outside" in res.warnings[0]


def random_request(rng):
    """A random valid plant and change: both directions, either gain sign, edge b values."""
    b = rng.choice([0.0, 1.0, 1 - 1e-9, 1e-3, rng.uniform(0.01, 0.99), rng.uniform(0, 1)])
    Kp = rng.choice([-1, 1]) * rng.uniform(0.2, 5.0)
    model = SOPDT(float(Kp), float(rng.uniform(0.5, 50)), float(b), float(rng.uniform(0, 0.5)))
    k = float(rng.uniform(-2, 1))
    K = k + float(rng.uniform(0.5, 3))
    m0, mf = (k + (K - k) * rng.uniform(0.05, 0.95, 2)).tolist()
    c0 = float(rng.uniform(-10, 10))
    return model, c0, c0 + Kp * (mf - m0), K, k, m0


def test_random_plants_end_at_rest_at_t5(rng):
    """>= 20 random plants: the sequence, integrated independently, is at rest at r at t5
    with no overshoot."""
    for i in range(24):
        model, r0, r, K, k, m0 = random_request(rng)
        res = switching_times(model, r0, r, K, k, m0=m0)
        assert res.status == "ok", (SEED, i, model, res.reason)
        # Right after t5 (for b = 0 dc/dt jumps at t5, the hold instant, in exact arithmetic).
        t = np.concatenate([np.linspace(0, res.t5, 400),
                            [res.t5 + 1e-9 * model.T, 1.5 * res.t5 + model.T]])
        segs = [(0.0, res.first_bound), (res.t2, res.second_bound), (res.t4, res.mf)]
        c, dc = integrate_sopdt(model, segs, t, m0, c0=r0)
        scale = abs(r - r0)
        ctx = (f"seed {SEED} plant {i}: {model} r0={r0:.4g} r={r:.4g} K={K:.3g} k={k:.3g}")
        assert abs(c[-2] - r) < 1e-6 * scale, ctx
        assert abs(dc[-2]) * model.T < 1e-6 * scale, ctx
        assert abs(c[-1] - r) < 1e-6 * scale, ctx          # and stays there
        past = (c - r) * np.sign(r - r0)
        assert past.max() < 1e-6 * scale, ctx               # no overshoot


def test_batch_matches_scalar(rng):
    reqs = [random_request(rng) for _ in range(200)]
    cols = list(zip(*[(m.Kp, m.T, m.b, m.d, r0, r, K, k, m0) for m, r0, r, K, k, m0 in reqs]))
    res = switching_times_batch(cols[0], cols[1], cols[2], cols[4], cols[5], cols[6],
                                cols[7], d=cols[3], m0=cols[8])
    for out, (m, r0, r, K, k, m0) in zip(res, reqs):
        one = switching_times(m, r0, r, K, k, m0=m0)
        assert out.status == one.status
        assert (out.t2, out.t4, out.t5) == pytest.approx((one.t2, one.t4, one.t5), rel=1e-9)
    json.dumps([o.to_dict() for o in res])                  # plain floats only


def test_batch_passes_bad_rows_to_scalar_reasons():
    res = switching_times_batch([1, 0, 1], 1, 0.5, 0.5, [0.65, 0.65, 2.0], 1, 0)
    assert [r.status for r in res] == ["ok", "invalid", "infeasible"]
    assert "Kp" in res[1].reason


def test_status_is_a_str_enum_and_usable_is_ok_or_degenerate():
    from controller.switching import USABLE, SwitchStatus
    args = dict(r0=0.5, K=1.0, k=0.0)
    by_status = {res.status: res for res in (switching_times(NORMALIZED, r=r, **args)
                                             for r in (0.65, 0.5, 1.2))}
    by_status[SwitchStatus.INVALID] = switching_times(NORMALIZED, 0.5, 0.65, 0.0, 0.0)
    assert set(by_status) == set(SwitchStatus) and USABLE == {"ok", "degenerate"}
    for status, res in by_status.items():
        assert isinstance(res.status, SwitchStatus) and res.status == status.value
        assert res.usable == (status in ("ok", "degenerate"))
        d = res.to_dict()
        assert type(d["status"]) is str and json.loads(json.dumps(d))["status"] == status
