"""Model classes (controller.classes): responses against the catalogue plants' own
simulation and closed-form step responses; the JSON form and its rejections."""
import json
import math

import numpy as np
import pytest

from controller import classes as C
from controller.models import SOPDT
from controller.models import response as models_response
from plant_sim.catalog import make_plant

RNG = np.random.default_rng(7)
UD = C.Underdamped(1.0, 1 / math.sqrt(200), 1 / math.sqrt(2), 2.0)


def simulate(plant, t, m, m0):
    """The plant's PV at each sample time, each MV held until the next sample."""
    plant.reset(m0)
    pv = np.empty(t.size)
    for i in range(t.size):
        pv[i] = plant.pv
        plant.step((t[i + 1] - t[i]) if i + 1 < t.size else 0.0, m[i])
    return pv


def steps(t, m, m0, step):
    """Superposed closed-form step responses ``step(tau)`` (zero for tau < 0) of the MV's
    changes: an independent exact response to a held MV."""
    dm = np.diff(np.concatenate(([m0], m)))
    return sum(d * step(t - tj) for tj, d in zip(t, dm) if d)


def lags_step(Kp, taus, dead, zero):
    """Kp (zero s+1) e^-dead s / prod(tau s+1), distinct taus, by partial fractions."""
    def s(tau):
        x = np.maximum(tau - dead, 0.0)
        out = np.ones_like(x)
        for i, ti in enumerate(taus):
            others = [tj for j, tj in enumerate(taus) if j != i]
            r = (ti - zero) * ti ** (len(taus) - 2) / np.prod([ti - tj for tj in others])
            out -= r * np.exp(-x / ti)
        return Kp * np.where(tau >= dead, out, 0.0)
    return s


def underdamped_step(m):
    wd = m.wn * math.sqrt(1 - m.zeta ** 2)

    def s(tau):
        x = np.maximum(tau - m.dead, 0.0)
        e = np.exp(-m.zeta * m.wn * x)
        y = 1 - e * (np.cos(wd * x) + m.zeta * m.wn / wd * np.sin(wd * x))
        return m.Kp * np.where(tau >= m.dead, y, 0.0)
    return s


@pytest.mark.parametrize("name,model", [
    ("third-order", C.Lags(1.0, (6.0, 20.0, 10.0), 2.0)),
    ("tenth-order", C.Lags(1.0, (10.0,) * 10)),
    ("underdamped", UD),
    ("triple-lag", C.Lags(1.0, (1.0, 1.0, 1.0))),
    ("second-order", SOPDT(1.0, 20.0, 0.5, 0.1)),
])
def test_response_is_the_catalogue_plants_simulation(name, model):
    plant = make_plant(name)
    dt = plant.scenario.dt
    t = np.arange(3000) * dt
    m = np.repeat(RNG.uniform(0, 1, 60), 50)
    pv = simulate(plant, t, m, 0.3)
    assert np.allclose(C.response(model, t, m, 0.3, plant.steady_pv(0.3)), pv,
                       rtol=0, atol=1e-12)
    ss = C.StateSpace(plant.A, plant.B, plant.C, plant.D, plant.dead_time)
    assert np.allclose(C.response(ss, t, m, 0.3, plant.steady_pv(0.3)), pv, atol=1e-12)


def test_strejc_ten_lags_is_the_gamma_distribution():
    """A step through n equal lags is the Erlang CDF 1 - e^-x sum_{k<n} x^k/k!, x = t/tau."""
    tau, n, dead = 10.0, 10, 3.3
    t = np.arange(1500) * 0.5
    m = np.where(t >= 0.0, 1.0, 0.0)
    y = C.response(C.Lags(2.0, (tau,) * n, dead), t, m, 0.0, 1.0)
    x = np.maximum(t - dead, 0) / tau
    erlang = 1 - np.exp(-x) * sum(x ** k / math.factorial(k) for k in range(n))
    assert np.allclose(y, 1.0 + 2.0 * erlang, atol=1e-12)


@pytest.mark.parametrize("model", [
    C.Lags(2.0, (5.0,), 0.37, 3.0),              # feedthrough: a lag with a zero
    C.Lags(-1.5, (7.0, 3.0), 1.234, -2.0),       # inverse response
    C.Lags(0.8, (9.0, 4.0, 1.5), 0.05, 6.0),
])
def test_lags_with_fractional_dead_time_and_a_zero(model):
    t = np.arange(600) * 0.1                     # dead times not whole samples
    m = np.repeat(RNG.uniform(0, 1, 30), 20)
    ref = 4.0 + steps(t, m, 0.3, lags_step(model.Kp, model.taus, model.dead, model.zero))
    assert np.allclose(C.response(model, t, m, 0.3, 4.0), ref, atol=1e-11)


@pytest.mark.parametrize("model", [UD, C.Underdamped(-1.5, 0.4, 0.2, 0.55)])
def test_underdamped_is_its_closed_form(model):
    t = np.arange(1000) * 0.1
    m = np.repeat(RNG.uniform(0, 1, 20), 50)
    ref = steps(t, m, 0.5, underdamped_step(model))
    assert np.allclose(C.response(model, t, m, 0.5, 0.0), ref, atol=1e-11)


@pytest.mark.parametrize("model", [C.Lags(2.0, (5.0,), 0.37, 3.0), UD,
                                   C.Lags(1.0, (4.0,) * 6, 1.1)])
def test_irregular_sampling_takes_the_exact_path(model):
    t = np.sort(RNG.uniform(0, 60, 300))
    m = RNG.uniform(0, 1, 300)
    step = (underdamped_step(model) if isinstance(model, C.Underdamped) else None)
    if step is None and len(set(model.taus)) == len(model.taus):
        step = lags_step(model.Kp, model.taus, model.dead, model.zero)
    y = C.response(model, t, m, 0.2, 1.0)
    if step is not None:
        assert np.allclose(y, 1.0 + steps(t, m, 0.2, step), atol=1e-11)
    # the uniform path at the points of a fine grid that contains the irregular times
    grid = np.round(t, 2)
    fine = np.arange(0, 6001) * 0.01
    mf = m[np.clip(np.searchsorted(grid, fine, side="right") - 1, 0, None)]
    mf[fine < grid[0]] = 0.2
    yf = C.response(model, fine, mf, 0.2, 1.0)
    yg = C.response(model, grid, m, 0.2, 1.0)
    assert np.allclose(yg, yf[np.round(grid / 0.01).astype(int)], atol=1e-10)


def test_sopdt_and_its_two_lags_respond_alike():
    lags = C.Lags(1.3, (20.0, 10.0), 2.0, 6.0)
    sop = C.as_sopdt(lags)
    assert sop == SOPDT(1.3, 20.0, 0.5, 0.1, 0.3)
    t = np.arange(2000) * 0.1
    m = np.repeat(RNG.uniform(0, 1, 40), 50)
    ref = models_response(sop, t, m, 0.5, 2.0)             # the SOPDT's own closed form
    assert np.allclose(C.response(sop, t, m, 0.5, 2.0), ref, atol=1e-12)
    assert np.allclose(C.response(lags, t, m, 0.5, 2.0), ref, atol=1e-12)
    irregular = np.sort(RNG.uniform(0, 200, 300))
    assert np.allclose(C.response(lags, irregular, m[:300], 0.5, 2.0),
                       models_response(sop, irregular, m[:300], 0.5, 2.0), atol=1e-12)
    assert C.as_sopdt(C.Lags(1.0, (3.0, 2.0, 1.0))) is None and C.as_sopdt(UD) is None


@pytest.mark.parametrize("model", [C.Lags(-2.0, (20.0, 10.0, 6.0), 2.0, 1.0), UD,
                                   SOPDT(1.0, 20.0, 0.5, 0.1),
                                   C.StateSpace([[-1.0, 0.0], [1.0, -0.5]], [1.0, 0.0],
                                                [0.0, 0.5], 0.1, 0.3)])
def test_linear_rests_at_c0_with_m0(model):
    lm = C.linear(model, c0=3.0, m0=0.4)
    assert lm.problem() is None
    assert lm.gain == pytest.approx(C.gain(model), rel=1e-12)
    assert lm.offset + lm.gain * 0.4 == pytest.approx(3.0, rel=1e-12)
    assert lm.dead == C.dead_time(model)


def test_time_scale_sums_the_lags_and_the_dead_time():
    assert C.time_scale(C.Lags(1, (20, 10, 6), 2.0)) == pytest.approx(38.0)
    assert C.time_scale(UD) == pytest.approx(2 / (UD.zeta * UD.wn) + 2.0)
    assert C.time_scale(SOPDT(1, 20, 0.5, 0.1)) == pytest.approx(32.0)


@pytest.mark.parametrize("model,n", [(C.Lags(1, (10.0,) * 10, 1.0), 3),
                                     (C.Lags(1, (20, 10, 6), 2.0), 5),
                                     (C.Lags(1, (20, 10), 2.0, 3.0), 5), (UD, 4),
                                     (SOPDT(1, 20, 0.5, 0.1), 4)])
def test_n_params(model, n):
    assert C.n_params(model) == n


@pytest.mark.parametrize("model", [C.Lags(-2.0, (6.0, 20.0, 10.0), 2.0, 1.0), UD,
                                   C.Lags(1.0, (10.0,) * 10),
                                   SOPDT(1.0, 20.0, 0.5, 0.1, 0.2),
                                   C.StateSpace([[-1.0, 0.0], [1.0, -0.5]], [1.0, 0.0],
                                                [0.0, 0.5], 0.1, 0.3)])
def test_json_round_trip(model):
    d = json.loads(json.dumps(C.to_dict(model)))
    assert d["kind"] in C.KINDS
    back = C.from_dict(d)
    assert back == model and type(back) is type(model)
    line = C.describe(model)
    assert "\n" not in line and line.split()[0] in ("lags", "strejc", "underdamped",
                                                    "sopdt", "ss")


def test_kindless_sopdt_dicts_are_read_when_asked():
    d = SOPDT(1.0, 20.0, 0.5, 0.1).to_dict()
    assert C.from_dict(d, default_kind="sopdt") == SOPDT(1.0, 20.0, 0.5, 0.1)
    with pytest.raises(ValueError, match="unknown kind"):
        C.from_dict(d)


@pytest.mark.parametrize("d,says", [
    ([1, 2], "one JSON object"),
    ({"kind": "pid"}, "unknown kind"),
    ({"kind": "lags", "Kp": 1}, "missing key(s) taus"),
    ({"kind": "lags", "Kp": 1, "taus": [1], "tau": 1}, "unknown key(s) tau"),
    ({"kind": "lags", "Kp": 1, "taus": []}, "taus must be"),
    ({"kind": "lags", "Kp": 1, "taus": [2, -1]}, "taus must be"),
    ({"kind": "lags", "Kp": 1, "taus": [[2]]}, "taus must be"),
    ({"kind": "lags", "Kp": 0, "taus": [2]}, "Kp must be non-zero"),
    ({"kind": "lags", "Kp": 1, "taus": [2], "dead": -1}, "dead must be >= 0"),
    ({"kind": "lags", "Kp": True, "taus": [2]}, "Kp must be a finite number"),
    ({"kind": "underdamped", "Kp": 1, "wn": 0.1, "zeta": 0}, "zeta > 0"),
    ({"kind": "underdamped", "Kp": 1, "wn": float("nan"), "zeta": 0.5}, "wn must be"),
    ({"kind": "sopdt", "Kp": 1, "T": -1, "b": 0.5}, "T must be > 0"),
    ({"kind": "sopdt", "Kp": "x", "T": 1, "b": 0.5}, "Kp must be"),
    ({"kind": "ss", "A": [[1]], "B": [1], "C": [1]}, "stable"),
    ({"kind": "ss", "A": [[-1, 0], [0]], "B": [1, 0], "C": [0, 1]}, "do not fit"),
    ({"kind": "ss", "A": [[-1, 0], [0, -1]], "B": [1], "C": [0, 1]}, "need A (n, n)"),
])
def test_bad_dicts_are_rejected_with_a_reason(d, says):
    with pytest.raises(ValueError) as e:
        C.from_dict(d)
    assert says in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("M", [
    np.array([[-1.0, 0.0], [1.0, -0.5]]) * 0.1,
    np.array([[0.0, 0.07], [-0.07, -0.1]]) * 300.0,              # underdamped, long hold
    np.diag([-1e4, -1.0, -0.1]) + np.diag([1e4, 1.0], -1),       # stiff: a 1e-4 s lag
    RNG.normal(size=(6, 6)) - 3 * np.eye(6),
])
def test_expm_small_is_scipys_expm(M):
    """To ~1e-12 relative; the stiff matrix's 16 squarings lose a little more (2e-12)."""
    from scipy.linalg import expm
    ref = expm(M)
    assert np.allclose(C.expm_small(M), ref, rtol=1e-11, atol=1e-14 * np.abs(ref).max())
