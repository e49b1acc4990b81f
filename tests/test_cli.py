"""The ddc command line, run as a real process: outputs, exit codes, one-line errors."""
import json
import subprocess
import sys

import numpy as np
import pytest

from controller.switching import switching_times
from controller.models import SOPDT
from cli_fixtures import ddc


BASE = ["--Kp", "1", "--T", "1", "--b", "0.5", "--d", "0.1", "--r0", "0.5", "--r", "0.65",
        "--K", "1", "--k", "0"]


def test_times_json_reference_values():
    code, out, err = ddc("times", *BASE, "--json")
    assert code == 0, err
    res = json.loads(out)
    assert set(res) == {"status", "t2", "t4", "t5", "first_bound", "second_bound", "m0",
                        "mf", "reason", "warnings"}
    assert (res["t2"], res["t4"], res["t5"]) == pytest.approx((0.72242, 0.87509, 0.97509), rel=1e-4)


def test_times_human_output_and_degenerate():
    code, out, _ = ddc("times", *BASE)
    assert code == 0 and "t2" in out and "0.72242" in out
    code, out, _ = ddc("times", *BASE[:-6], "--r", "0.5", "--K", "1", "--k", "0", "--json")
    assert code == 0 and json.loads(out)["status"] == "degenerate"


@pytest.mark.parametrize("change,status", [
    (["--r", "1.5"], "infeasible"), (["--T", "nan"], "invalid"), (["--Kp", "inf"], "invalid"),
    (["--K", "0", "--k", "1"], "invalid"), (["--b", "-1"], "invalid")])
def test_times_refusals_print_json_and_exit_1(change, status):
    args = list(BASE)
    for flag, value in zip(change[::2], change[1::2]):
        args[args.index(flag) + 1] = value
    code, out, err = ddc("times", *args, "--json")
    assert code == 1 and json.loads(out)["status"] == status and err == ""


@pytest.mark.parametrize("args", [
    ["times", "--Kp", "abc"], ["times", "--Kp", "1"], ["times", *BASE, "--bogus"],
    ["sim", "--plant", "nope", "--step"], ["sim", "--plant", "normalized"],
    ["sim", "--plant", "normalized", "--t2", "1"], ["sim", "--plant", "normalized", "--step", "--dt", "-1"],
    ["sim", "--plant", "normalized", "--step", "--K", "0", "--k", "1"],
    ["sim", "--plant", "normalized", "--step", "--r", "nan"],
    ["sim", "--plant", "normalized", "--auto", "--model", "1,inf,0.5,0.1"],
    ["sim", "--plant", "normalized", "--t2", "2", "--t4", "1"],
    ["table", "--Kp", "1", "--T", "nan", "--b", "0.5", "--K", "1", "--k", "0", "--r0", "0.5", "--r", "0.6"],
    ["table", "--Kp", "1", "--T", "1", "--b", "0.5", "--K", "0", "--k", "1", "--r0", "0.5", "--r", "0.6"],
    ["table", "--Kp", "1", "--T", "1", "--b", "0.5", "--K", "1", "--k", "0", "--r0", "x", "--r", "0.6"],
    ["demo", "--dt", "nan"], ["demo", "--plant", "nope"], ["demo", "--changes", "5"],
    ["fit", "/nonexistent.csv"], ["table", "--Kp", "1"], ["nosuchcommand"]])
def test_bad_arguments_one_line_nonzero_no_traceback(args):
    code, out, err = ddc(*args)
    assert code != 0
    assert "Traceback" not in err + out
    assert len(err.strip().splitlines()) == 1, err


def test_help_on_every_command():
    for cmd in ("times", "table", "sim", "fit", "demo", "up", "down", "status", "setpoint", "watch",
                "foxglove"):
        code, out, _ = ddc(cmd, "--help")
        assert code == 0 and "usage" in out


def test_batch_in_order_with_bad_lines(tmp_path):
    rng = np.random.default_rng(3)
    lines, expect = [], []
    for i in range(40):
        b = float(rng.uniform(0, 1))
        r = float(rng.uniform(0.3, 0.7))
        lines.append(json.dumps(dict(Kp=1, T=2.0, b=b, d=0.1, r0=0.5, r=r, K=1, k=0)))
        expect.append(switching_times(SOPDT(1, 2.0, b, 0.1), 0.5, r, 1, 0))
    lines.insert(5, "not json")
    expect.insert(5, None)
    lines.insert(9, json.dumps(dict(Kp=1, T=2.0)))
    expect.insert(9, None)
    lines.insert(12, json.dumps(dict(Kp="x", T=2.0, b=0.5, r0=0.5, r=0.6, K=1, k=0)))
    expect.insert(12, None)
    code, out, err = ddc("times", "--batch", "-", stdin="\n".join(lines) + "\n")
    assert code == 1                                  # some lines were invalid
    got = [json.loads(x) for x in out.splitlines()]
    assert len(got) == len(expect)
    for g, e in zip(got, expect):
        if e is None:
            assert g["status"] == "invalid" and g["reason"]
        else:
            assert g["status"] == e.status and g["t2"] == pytest.approx(e.t2, rel=1e-9)


def test_table_grid_matches_library(tmp_path):
    png = tmp_path / "table.png"
    code, out, err = ddc("table", "--Kp", "1", "--T", "20", "--b", "0.5", "--d", "0.1",
                         "--K", "1", "--k", "0", "--r0", "0.5,0.6", "--r", "0.4:0.7:4",
                         "--json", "--png", str(png))
    assert code == 0, err
    grid = json.loads(out)
    assert grid["r"] == pytest.approx([0.4, 0.5, 0.6, 0.7])
    cell = grid["cells"][0][3]                         # 0.5 -> 0.7
    ref = switching_times(SOPDT(1, 20, 0.5, 0.1), 0.5, 0.7, 1, 0)
    assert cell["t2"] == pytest.approx(ref.t2) and grid["cells"][1][2]["status"] == "degenerate"
    assert png.stat().st_size > 10_000


def test_sim_tenth_order_step_settling():
    code, out, err = ddc("sim", "--plant", "tenth-order", "--step", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert abs(res["settling_10"] - 142.06) <= 0.5
    for k in ("settling_10", "settling_2", "overshoot_pct", "iae", "final_pv"):
        assert k in res


def test_sim_programmed_csv_then_fit_round_trip(tmp_path):
    """The paper's experiment through the CLI: a wrong sequence, recorded, refitted,
    gives the optimum switching times."""
    csv = tmp_path / "wrong.csv"
    png = tmp_path / "wrong.png"
    code, out, err = ddc("sim", "--plant", "second-order", "--t2", "17.6", "--t4", "21.5",
                         "--csv", str(csv), "--png", str(png), "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["t2"] == 17.6 and res["overshoot_pct"] > 5       # the wrong times overshoot
    assert png.stat().st_size > 10_000
    code, out, err = ddc("fit", str(csv), "--K", "1", "--k", "0", "--r", "0.65", "--json")
    assert code == 0, err
    fit = json.loads(out)
    assert fit["verdict"] == "accepted"
    assert set(["Kp", "T", "b", "d", "a", "rms", "stderr", "verdict", "reason", "t2", "t4", "t5"]) <= set(fit)
    assert fit["t2"] == pytest.approx(14.4484, rel=1e-3)
    assert fit["t4"] == pytest.approx(17.5018, rel=1e-3)


def test_fit_rejects_garbage_csv(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,mv,pv\n0,1,x\n")
    code, out, err = ddc("fit", str(bad))
    assert code == 1 and "line 2" in err and len(err.strip().splitlines()) == 1
    flat = tmp_path / "flat.csv"
    flat.write_text("t,mv,pv\n" + "".join(f"{i},0.5,0.5\n" for i in range(100)))
    code, out, err = ddc("fit", str(flat), "--json")
    assert code == 1 and json.loads(out)["verdict"] == "rejected"


def test_sim_auto_identifies_then_runs_time_optimum():
    code, out, err = ddc("sim", "--plant", "normalized", "--auto", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["identified"]["fit"]["verdict"] == "accepted"
    assert res["t2"] == pytest.approx(0.72242, rel=5e-3)
    assert res["overshoot_pct"] < 2.0


def test_demo_runs_and_converges(tmp_path):
    code, out, err = ddc("demo", "--in-process", "--model", "1.3,28,0.3,0.2", "--changes", "0.65,0.5,0.65",
                         "--runs", str(tmp_path))
    assert code == 0, err
    rows = [l for l in out.splitlines() if l[:2].strip().isdigit()]
    assert len(rows) == 3 and all("adopted" in r for r in rows)
    assert len(list(tmp_path.glob("*.csv"))) == 3 and len(list(tmp_path.glob("*.png"))) == 3


def test_console_script_is_installed():
    from pathlib import Path
    script = Path(sys.executable).parent / "ddc"
    p = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "times" in p.stdout


def test_fit_reads_a_transient_mcap(tmp_path):
    from plant_sim.catalog import make_plant
    from schemas.mcaplog import McapLog
    from ddc.inprocess import run_change
    run = run_change(make_plant("second-order"), 0.5, 0.65, 0.1, 150.0, policy="programmed",
                     t2=13.0, t4=14.9, handoff=False)
    path = tmp_path / "L-20261213-000000-0.5-to-0.65.mcap"
    with McapLog(path) as log:
        for i, (t, m, c) in enumerate(zip(run.t - run.t[0], run.mv, run.pv)):
            log.write("ddc/L/pv", "pv_sample", {"loop": "L", "seq": i, "t": float(t), "pv": float(c)})
            log.write("ddc/L/mv", "mv_command", {"loop": "L", "seq": i, "t": float(t), "mv": float(m)})
    code, out, err = ddc("fit", str(path), "--K", "1", "--k", "0", "--r", "0.65", "--json")
    assert code == 0, err
    fit = json.loads(out)
    assert (fit["t2"], fit["t4"]) == pytest.approx((14.4484, 17.5018), rel=1e-3)


def test_ddc_plant_is_the_plant_service():
    code, out, err = ddc("plant", "--help")
    assert code == 0 and "--mode" in out and "--mv-timeout" in out
    code, out, err = ddc("plant", "--plant", "nope", "--loop", "x")
    assert code == 2 and "unknown plant" in err and len(err.strip().splitlines()) == 1


def test_every_command_is_listed_with_its_own_help_line():
    from ddc import COMMANDS, build_parser
    full = build_parser()                   # imports every command module
    sub = next(a for a in full._actions if a.dest == "command")
    own = {a.dest: a.help for a in sub._choices_actions}
    assert own == {name: text for name, (_, text) in COMMANDS.items()}


_HEAVY = ("numpy", "scipy", "zenoh", "mcap", "zstandard", "matplotlib", "plant_sim.linear",
          "controller", "foxglove")
#: Light controller modules a command may name at start-up (ddc log: the file reader).
_LIGHT = ("controller", "controller.transient_file")


@pytest.mark.parametrize("argv", [["--help"], ["status"], ["setpoint", "--help"],
                                  ["log", "--help"], ["up", "--help"], ["down"],
                                  ["foxglove", "--help"]])
def test_a_command_loads_only_what_it_needs(argv, tmp_path):
    """Sub-commands are imported when chosen, plants are named without importing them:
    listing or refusing imports none of the heavy modules (what makes start-up slow)."""
    code = ("import sys, ddc\n"
            f"rc = ddc.main({argv!r})\n"
            f"print(sorted(m for m in sys.modules if (m.split('.')[0] in {_HEAVY!r} "
            f"or m in {_HEAVY!r}) and m not in {_LIGHT!r}))")
    env = {"DDC_STATE": str(tmp_path), "PATH": "/usr/bin:/bin"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60, env=env)
    assert p.stdout.strip().splitlines()[-1] == "[]", p.stdout + p.stderr


def test_batch_reads_nan_and_overflow_like_json_and_the_solver_says_why():
    lines = ['{"Kp":1,"T":NaN,"b":0.5,"r0":0.5,"r":0.65,"K":1,"k":0}',
             '{"Kp":1,"T":1e400,"b":0.5,"r0":0.5,"r":0.65,"K":1,"k":0}', "not json"]
    code, out, _ = ddc("times", "--batch", "-", stdin="\n".join(lines) + "\n")
    reasons = [json.loads(line)["reason"] for line in out.splitlines()]
    assert code == 1 and reasons[0] == "T must be a finite number (got nan)"
    assert reasons[1] == "T must be a finite number (got inf)" and reasons[2].startswith("not JSON")


def test_batch_lines_are_json_dumps_of_the_result_byte_for_byte():
    from controller.switching import SwitchingResult, switching_times_batch
    from ddc.times import _line
    rng = np.random.default_rng(3)
    n = 400
    res = switching_times_batch(rng.choice([-2, 1], n) * rng.uniform(0.1, 3, n),
                                rng.uniform(0.5, 50, n), rng.uniform(-0.2, 1.2, n),
                                rng.uniform(-0.5, 1.5, n), rng.uniform(-0.5, 1.5, n), 1.0, 0.0,
                                m0=np.where(rng.random(n) < 0.3, rng.uniform(-1, 2, n), np.nan))
    res += [SwitchingResult("invalid", reason='not JSON: "quoted" \u00e9'),
            SwitchingResult("ok", t2=float("nan"), t4=float("inf"), warnings=["a", "b"])]
    assert len({r.status for r in res}) >= 3
    for r in res:
        assert _line(r) == json.dumps(r.to_dict())


#: ``ddc demo --json``: every transient's keys and the types they hold (None: null allowed).
DEMO_KEYS = {"index": int, "r0": float, "r": float, "start": str, "t2": float, "t4": float,
             "t5": float, "settling_2": float, "settling_10": float, "overshoot_pct": float,
             "iae": float, "true_settling_2": float, "true_settling_10": float,
             "true_overshoot_pct": float, "true_iae": float, "pid_settling_2": float,
             "pid_iae": float, "optimum_settling_2": float, "model": dict, "refit": dict}


def check_demo_json(out: str, true_figures: bool, optimum: bool = True) -> dict:
    """stdout holds exactly one JSON object of the demo's form (``true_*`` null unless
    ``true_figures``, ``optimum_settling_2`` null unless ``optimum``); returns it."""
    assert len(out.strip().splitlines()) == 1, out
    rep = json.loads(out)
    assert set(rep) == {"plant", "ok", "transients"} and isinstance(rep["ok"], bool)
    for tr in rep["transients"]:
        assert set(DEMO_KEYS) <= set(tr), set(DEMO_KEYS) - set(tr)
        for k, typ in DEMO_KEYS.items():
            if (k.startswith("true_") and not true_figures) or (
                    k == "optimum_settling_2" and not optimum):
                assert tr[k] is None, k
                continue
            assert isinstance(tr[k], typ) or (typ is float and isinstance(tr[k], int)), (k, tr[k])
        assert tr["start"] in ("rest", "moving")
        assert set(tr["model"]) == {"Kp", "T", "b", "d", "a"}
        assert set(tr["refit"]) == {"verdict", "adopted", "reason", "model"}
        assert isinstance(tr["refit"]["adopted"], bool) and isinstance(tr["refit"]["verdict"], str)
    return rep


def test_demo_in_process_json_water_tank_with_noise(tmp_path):
    """One JSON object on stdout, every key typed; the noise SD it measured is the one
    the plant was given (0.02 degF, within the scatter of a 20-sample estimate), the
    band is at least 3 of it, and the true figures (noise-free PV) are there."""
    code, out, err = ddc("demo", "--in-process", "--plant", "water-tank", "--changes",
                         "70.139,73.299", "--noise", "0.02", "--json", "--runs", str(tmp_path))
    assert code == 0, err
    rep = check_demo_json(out, true_figures=True)
    assert rep["ok"] is True and rep["plant"] == "water-tank"
    assert [t["index"] for t in rep["transients"]] == [1, 2]
    for tr in rep["transients"]:
        assert 0.01 < tr["noise_sd"] < 0.03
        assert tr["band_2"] >= 3 * tr["noise_sd"] and tr["start"] == "rest"
        # the exact optimum of the true (linear) plant is the floor of the true figure
        assert tr["true_settling_2"] >= 0.99 * tr["optimum_settling_2"]
    assert "timeopt-ddc demo" in err                  # the table went to stderr


def test_demo_per_direction_keeps_a_model_for_each_direction(tmp_path):
    """With --per-direction the decrease is planned with the initial model although the
    increase before it adopted a refit; without, with that refit."""
    given = "1.3,28,0.3,0.2"
    used = {}
    for flag in ("--per-direction", "--no-per-direction"):
        code, out, err = ddc("demo", "--in-process", "--model", given, "--changes",
                             "0.65,0.5", "--json", flag, "--runs", str(tmp_path / flag))
        assert code == 0, err
        rep = check_demo_json(out, true_figures=True)
        first, second = rep["transients"]
        assert first["refit"]["adopted"]
        used[flag] = (second["model"], first["refit"]["model"])
    initial = dict(zip(("Kp", "T", "b", "d", "a"), (1.3, 28.0, 0.3, 0.2, 0.0)))
    assert used["--per-direction"][0] == pytest.approx(initial)
    assert used["--no-per-direction"][0] == pytest.approx(used["--no-per-direction"][1])


@pytest.mark.parametrize("args", [["--in-process", "--rel-rms-limit", "1.5"],
                                  ["--in-process", "--rel-rms-limit", "0"],
                                  ["--in-process", "--rel-rms-limit", "x"],
                                  ["--rel-rms-limit", "0.05"]])      # services: not taken
def test_demo_bad_rel_rms_limit_is_one_line_exit_2(args, tmp_path):
    code, out, err = ddc("demo", *args, "--runs", str(tmp_path))
    assert code == 2 and out == "", out
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "rel-rms-limit" in err


def test_demo_reactor_defaults_in_process_are_the_services_ones(tmp_path):
    """The reactor's demo defaults (ddc.demo.plant_defaults, read by both modes; the
    controller settings are ddc up's runtime.sitefile.PLANT_DEFAULTS): one model per
    direction -- the decrease after an adopted increase still uses the given model -- and
    refits judged at the nonlinear 5 % residual limit, which --rel-rms-limit overrides
    (0.5 %: the same refit is refused).  The nonlinear plant has no exact optimum: null."""
    from controller.refit import NONLINEAR_REL_RMS_LIMIT
    from ddc.demo import plant_defaults
    from runtime.sitefile import PLANT_DEFAULTS

    d = plant_defaults("reactor")
    assert d["per_direction"] is True and d["rel_rms_limit"] == NONLINEAR_REL_RMS_LIMIT
    assert {k: d[k] for k in PLANT_DEFAULTS["reactor"]} == PLANT_DEFAULTS["reactor"]
    given = "--model=-6.47,73.5,0.098,0.103"          # what its heating step test gives
    code, out, err = ddc("demo", "--in-process", "--plant", "reactor", given, "--changes",
                         "466,460.006", "--json", "--runs", str(tmp_path / "a"))
    assert code == 0, err
    first, second = check_demo_json(out, True, optimum=False)["transients"]
    assert first["refit"]["adopted"], first["refit"]
    assert second["model"] == pytest.approx({"Kp": -6.47, "T": 73.5, "b": 0.098, "d": 0.103, "a": 0.0})
    code, out, err = ddc("demo", "--in-process", "--plant", "reactor", given, "--changes",
                         "466", "--json", "--rel-rms-limit", "0.005", "--runs", str(tmp_path / "b"))
    tight = check_demo_json(out, True, optimum=False)["transients"][0]["refit"]
    assert code == 0 and not tight["adopted"] and "RMS" in tight["reason"], tight
