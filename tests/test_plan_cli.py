"""``ddc plan``: the numerical minimum-time plan against the closed form (``ddc times``) and
the simulated catalogue plant; exit codes and one-line errors."""
import json
import subprocess
import sys

import numpy as np
import pytest

from controller.models import SOPDT
from controller.switching import switching_times
from ddc import main
from plant_sim.catalog import make_plant

DDC = [sys.executable, "-m", "ddc"]
CHANGE = ["--r0", "0.5", "--r", "0.65", "--K", "1", "--k", "0"]
EQ8 = {"kind": "sopdt", "Kp": 1, "T": 20, "b": 0.5, "d": 0.1}


def plan(*args, capsys):
    """``ddc plan ... --json`` in process: (exit code, the JSON object)."""
    code = main(["plan", *args, "--json"])
    return code, json.loads(capsys.readouterr().out)


def times(res):
    return [s["t"] for s in res["switches"]], [s["mv"] for s in res["switches"]]


@pytest.mark.parametrize("params,m0", [
    ((1, 20, 0.5, 0.1, 0.0), None), ((-2.0, 5.0, 0.2, 0.4, 0.0), None),
    ((1, 20, 0.5, 0.1, 0.0), 0.2), ((2.0, 3.0, 0.3, 0.0, 0.0), None)])
def test_sopdt_plan_is_the_closed_form(params, m0, capsys):
    Kp, T, b, d, a = params
    model = {"kind": "sopdt", "Kp": Kp, "T": T, "b": b, "d": d, "a": a}
    r0, r = (0.5, 0.65) if Kp > 0 else (-0.5, -0.65)
    extra = [] if m0 is None else ["--m0", str(m0)]
    code, res = plan("--model", json.dumps(model), "--r0", str(r0), "--r", str(r), "--K", "1",
                     "--k", "0", *extra, capsys=capsys)
    ref = switching_times(SOPDT(*params), r0, r, 1.0, 0.0, m0)
    assert code == 0 and res["status"] == "ok" and ref.ok
    t, mv = times(res)
    assert t[0] == 0.0 and len(t) == 3
    assert t[1:] == pytest.approx([ref.t2, ref.t4], rel=1e-3)
    assert res["t_rest"] == pytest.approx(ref.t5, rel=1e-3)
    assert mv == pytest.approx([ref.first_bound, ref.second_bound, ref.mf])
    assert res["r0"] == pytest.approx(r0) and res["model"] == model


def test_lags_with_a_zero_plan_as_the_sopdt_with_its_numerator(capsys):
    """(6s+1) e^-2s/((20s+1)(10s+1)) is the SOPDT T=20, b=0.5, d=0.1, a=0.3, whose
    switching times the numerator does not change (method.md)."""
    lags = {"kind": "lags", "Kp": 1, "taus": [20, 10], "dead": 2, "zero": 6}
    code, res = plan("--model", json.dumps(lags), *CHANGE, capsys=capsys)
    ref = switching_times(SOPDT(1, 20, 0.5, 0.1, 0.3), 0.5, 0.65, 1.0, 0.0)
    assert code == 0 and times(res)[0][1:] == pytest.approx([ref.t2, ref.t4], rel=1e-3)
    assert res["r0"] == pytest.approx(0.5) and res["t_rest"] == pytest.approx(ref.t5, rel=1e-3)


def simulate(name, switches, t_end):
    """The catalogue plant driven by ``switches`` to ``t_end``: (PV, state) there."""
    plant = make_plant(name)
    edges = [s["t"] for s in switches[1:]] + [t_end]
    for s, t1 in zip(switches, edges):
        plant.step(t1 - plant.t, s["mv"])
    return plant


@pytest.mark.parametrize("name", ["third-order", "underdamped"])
def test_plant_plan_brings_the_simulated_plant_to_rest_at_t_rest(name, capsys):
    code, res = plan("--plant", name, capsys=capsys)
    assert code == 0 and res["status"] == "ok" and res["model"]["plant"] == name
    t, mv = times(res)
    if name == "third-order":             # real poles: n = 3 bang segments (Feldbaum)
        assert mv[:3] == [1.0, 0.0, 1.0] and len(mv) == 4
    assert mv[-1] == pytest.approx(0.65)
    plant = simulate(name, res["switches"], res["t_rest"])
    assert plant.pv == pytest.approx(0.65, abs=1e-7)
    assert plant.state == pytest.approx(plant._x_per_u * 0.65, abs=1e-7)     # at rest
    before = simulate(name, res["switches"], res["t_rest"] - 1.0)
    assert before.state != pytest.approx(plant.state, abs=1e-4)             # not earlier


def test_lags_model_plans_as_the_catalogue_plant(capsys):
    _, own = plan("--plant", "third-order", capsys=capsys)
    lags = {"kind": "lags", "Kp": 1, "taus": [20, 10, 6], "dead": 2}
    code, res = plan("--model", json.dumps(lags), *CHANGE, capsys=capsys)
    assert code == 0
    assert times(res)[0] == pytest.approx(times(own)[0], rel=1e-6)
    assert times(res)[1] == times(own)[1] and res["t_rest"] == pytest.approx(own["t_rest"])


def test_underdamped_kind_plans_as_the_catalogue_plant(capsys):
    _, own = plan("--plant", "underdamped", capsys=capsys)
    model = {"kind": "underdamped", "Kp": 1, "wn": 1 / np.sqrt(200), "zeta": 1 / np.sqrt(2),
             "dead": 2}
    code, res = plan("--model", json.dumps(model), *CHANGE, capsys=capsys)
    assert code == 0 and times(res)[0] == pytest.approx(times(own)[0], rel=1e-6)


def test_a_state_at_rest_plans_as_the_rest_start(capsys):
    _, rest = plan("--model", json.dumps(EQ8), *CHANGE, capsys=capsys)
    code, res = plan("--model", json.dumps(EQ8), "--state", '{"x": [0.5, 0.5], "u_hist": 0.5}',
                     "--r", "0.65", "--K", "1", "--k", "0", capsys=capsys)
    assert code == 0 and times(res)[0] == pytest.approx(times(rest)[0], rel=1e-9)


def test_infeasible_set_point_exits_1_with_the_reason(capsys):
    code, res = plan("--model", json.dumps(EQ8), *CHANGE[:2], "--r", "1.5", *CHANGE[4:],
                     capsys=capsys)
    assert code == 1 and res["status"] == "infeasible" and "limits" in res["reason"]
    assert res["t_rest"] is None and res["switches"] == []
    p = subprocess.run([*DDC, "plan", "--model", json.dumps(EQ8), "--r0", "0.5", "--r", "1.5",
                        "--K", "1", "--k", "0"], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in p.stdout.splitlines() if "infeasible" in ln]
    assert p.returncode == 1 and len(lines) == 1 and "mf=1.5" in lines[0]


@pytest.mark.parametrize("args,says", [
    (["--model", "{bad"], "not JSON"),
    (["--model", '{"kind": "pid"}'], "unknown kind"),
    (["--model", '{"kind": "sopdt", "Kp": 1}'], "missing key"),
    (["--model", '{"kind": "sopdt", "Kp": 1, "T": 1, "b": 0.5, "tau": 1}'], "unknown key"),
    (["--model", '{"kind": "sopdt", "Kp": "x", "T": 1, "b": 0.5}'], "Kp must be"),
    (["--model", '{"kind": "ss", "A": [[1]], "B": [1], "C": [1]}'], "stable"),
    (["--model", '{"kind": "lags", "Kp": 1, "taus": [-1]}'], "taus"),
    (["--plant", "reactor"], "no linear model"),
    (["--plant", "nope"], "unknown plant"),
    (["--model", json.dumps(EQ8), "--state", '{"x": [1]}'], "x must be"),
])
def test_bad_arguments_exit_2_with_one_line(args, says):
    change = CHANGE[2:] if "--state" in args else CHANGE
    p = subprocess.run([*DDC, "plan", *args, *change], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and says in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr


def test_help_imports_neither_numpy_nor_scipy():
    code = ("import sys, ddc\nrc = ddc.main(['plan', '--help'])\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('numpy', 'scipy', 'controller', 'zenoh')))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60)
    assert "--objective" in p.stdout and p.stdout.strip().splitlines()[-1] == "[]", p.stdout


def test_tenth_order_time_to_rest_agrees_with_the_plants_own_bound(capsys):
    """Issue 14: ``ddc plan --plant tenth-order`` against plant_sim.bound, an independent
    LP on the plant's own matrices (its t_rest is a grid figure, a slight over-estimate
    by construction, within 0.2 % of its finer grids)."""
    from plant_sim.bound import bound

    code, res = plan("--plant", "tenth-order", capsys=capsys)
    ref = bound(make_plant("tenth-order"), 0.5, 0.65)
    assert code == 0 and len(res["switches"]) == 11        # ten bangs, then mf
    assert res["t_rest"] == pytest.approx(ref.t_rest, rel=0.01)
    assert res["t_rest"] <= ref.t_rest * (1 + 1e-6)         # the continuous plan is no slower


def test_twenty_random_sopdt_models_plan_as_ddc_times(capsys):
    """Issue 14: ``ddc plan`` and ``ddc times`` (the closed form) on 20 random SOPDT
    models and changes agree to 1e-3 in t2, t4 and t5."""
    rng = np.random.default_rng(14)
    for _ in range(20):
        Kp = float(rng.choice([-1, 1]) * rng.uniform(0.3, 3.0))
        T, b = float(rng.uniform(1.0, 100.0)), float(rng.uniform(0.05, 1.0))
        d, a = float(rng.uniform(0.0, 0.5)), 0.0
        m0, mf = rng.uniform(0.15, 0.85, size=2)
        m0, mf = float(m0), float(mf)
        r0, r = 10.0 + Kp * m0, 10.0 + Kp * mf
        change = ["--r0", repr(r0), "--r", repr(r), "--K", "1", "--k", "0",
                  "--m0", repr(float(m0))]
        model = {"kind": "sopdt", "Kp": Kp, "T": T, "b": b, "d": d, "a": a}
        code, res = plan("--model", json.dumps(model), *change, capsys=capsys)
        assert main(["times", "--Kp", repr(Kp), "--T", repr(T), "--b", repr(b), "--d",
                     repr(d), *change, "--json"]) == 0
        ref = json.loads(capsys.readouterr().out)
        assert code == 0 and ref["status"] == "ok", (model, r0, r)
        t, _ = times(res)
        assert t[1:] == pytest.approx([ref["t2"], ref["t4"]], rel=1e-3), (model, r0, r)
        assert res["t_rest"] == pytest.approx(ref["t5"], rel=1e-3)


def test_a_rate_limit_is_respected_and_still_ends_at_rest(capsys):
    """``--rate``: no MV move faster than the limit (from the MV at rest, into mf), and
    the plant simulated under the sequence is at rest at r at t_rest; slower than the
    bang-bang plan."""
    code, free = plan("--plant", "third-order", capsys=capsys)
    code, res = plan("--plant", "third-order", "--rate", "0.2", capsys=capsys)
    assert code == 0 and res["status"] == "ok" and not res["polished"]
    t, mv = times(res)
    # Each entry is the MV from one sample on: a move of at most rate x dt per sample.
    assert np.all(np.abs(np.diff([0.5] + mv)) <= 0.2 * res["dt"] * (1 + 1e-6))
    plant = simulate("third-order", res["switches"], res["t_rest"])
    assert plant.pv == pytest.approx(0.65, abs=1e-5)
    assert res["t_rest"] > free["t_rest"]
