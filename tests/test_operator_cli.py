"""The operator's view, end to end: ddc up, status, setpoint, watch, log, down -- real
services over real Zenoh on loopback, each test with its own state directory."""
import json
import time
from pathlib import Path

import pytest

from schemas.mcaplog import read_record
from cli_fixtures import ddc, setpoint
from zenoh_fixtures import process_alive as alive



@pytest.fixture
def site(tmp_path):
    state = tmp_path / "state"
    code, out, err = ddc("up", "--state", str(state), "--plant", "second-order", "--loop", "L1",
                         "--model", "1.3,28,0.3,0.2", "--lockstep")
    assert code == 0, out + err
    try:
        yield state
    finally:
        ddc("down", "--state", str(state))


def pids(state: Path) -> dict:
    return {f.stem: int(f.read_text()) for f in (state / "pids").glob("*.pid")}




def test_up_status_setpoint_watch_log_down(site):
    state = str(site)
    code, out, err = ddc("status", "--state", state, "--json")
    assert code == 0, out + err
    st = json.loads(out)
    assert {"plant", "controller", "supervisor", "recorder"} <= set(st["alive"])
    assert st["controller_status"]["mode"] == "REGULATING"
    code, out, err = ddc("up", "--state", state, "--plant", "second-order")
    assert code == 1 and "already up" in err                     # one site per state dir
    # An accepted change prints the plan; the controller makes the transient.
    code, out, err = setpoint(state, 0.65)
    assert out.startswith("accepted") and "t2" in out, out + err
    runs = site / "runs" / "L1"
    deadline = time.monotonic() + 60
    files = []
    while time.monotonic() < deadline:
        files = sorted(runs.glob("L1-*-to-0.65.mcap"))
        code, out, _ = ddc("log", "list", "--runs", str(site / "runs"), "--json")
        listed = json.loads(out)["transients"] if code == 0 else []
        if files and any(r.get("fit") == "accepted" for r in listed):
            break
        time.sleep(0.5)
    assert files, "no transient file"
    # The supervisor reports what it decided (its status, as ddc status shows it).
    code, out, err = ddc("status", "--state", state, "--json")
    sv = json.loads(out)["supervisor_status"]
    assert sv["counters"]["accepted"] == 1 and sv["last_setpoint"]["r"] == 0.65, sv
    assert sv["last_decision"]["status"] == "accepted" and sv["condition"] == "ready"
    code, out, err = ddc("status", "--state", state)
    assert "supervisor  ready  requests 1 (1 accepted, 0 refused" in out, out + err
    assert "bad input   plant 0, controller 0, supervisor 0 rejected" in out, out
    rec = read_record(files[0])
    assert rec["seq"].size > 100 and (rec["seq"] == rec["seq"][0] + range(rec["seq"].size)).all()
    code, out, err = ddc("watch", "--state", state, "--once")
    assert code == 0 and "PV" in out and "mode" in out, out + err
    assert "supervisor ready  last SP 0.65 from ddc" in out, out     # via the supervisor
    procs = pids(site)
    code, out, err = ddc("down", "--state", state)
    assert code == 0, out + err
    assert not list((site / "pids").glob("*.pid"))                # no stale pid files
    assert not [s for s, p in procs.items() if alive(p)]         # no orphans
    code, out, err = ddc("status", "--state", state)
    assert code == 1 and "no site" in err


def test_bad_operator_input_is_rejected_and_nothing_reaches_the_controller(site):
    import re
    state = str(site)
    for value, word in [("nan", "finite"), ("abc", "finite"), ("inf", "finite"),
                        ("5.0", "infeasible|strictly|MV")]:        # mf far above K
        code, out, err = ddc("setpoint", "--state", state, value)
        assert code == 1 and re.search(word, out), (value, out + err)
    code, out, err = ddc("setpoint", "--state", str(site), "0.6", "--loop", "nosuchloop",
                         "--timeout", "1")
    assert code == 1 and "no loop 'nosuchloop'" in err          # refused before sending
    code, out, _ = ddc("status", "--state", state, "--json")
    st = json.loads(out)
    assert st["controller_status"]["mode"] == "REGULATING"
    assert st["controller_status"]["counters"].get("setpoints_accepted", 0) == 0
    sv = st["supervisor_status"]["counters"]      # refused there, never published
    assert (sv["accepted"], sv["published"]) == (0, 0) and sv["refused"] >= 1, sv
    assert st["supervisor_status"]["last_decision"]["category"] == "infeasible"


def test_up_without_a_clock_flag_runs_in_real_time_at_the_plants_speed(tmp_path):
    """``ddc up`` with no clock flag: realtime at the water tank's documented 30x, so a
    change (its plan's t5) takes a few seconds of wall time, and site.json and the
    plant's status say so; --help says what the default is."""
    state = tmp_path / "rt"
    code, out, err = ddc("up", "--state", str(state), "--model", "12.09,151.8,0.5336,0.1627")
    assert code == 0, out + err
    try:
        assert "realtime at 30x (default: the plant's scenario run in 50 wall s" in out, out
        info = json.loads((state / "site.json").read_text())
        assert (info["clock"], info["speed"]) == ("realtime", 30.0)
        code, out, err = ddc("status", "--state", str(state), "--json")
        plant = json.loads(out)["plant_status"]
        assert (plant["mode"], plant["speed"]) == ("realtime", 30.0), plant
        t0, w0 = plant["t"], time.monotonic()
        code, out, err = setpoint(state, 71, "--preview", "--json")
        t5 = json.loads(out)["plan"]["t5"]
        assert 2.0 < t5 / 30.0 < 8.0, t5                   # a few seconds to watch
        time.sleep(1.0)
        code, out, err = ddc("status", "--state", str(state), "--json")
        rate = (json.loads(out)["plant_status"]["t"] - t0) / (time.monotonic() - w0)
        assert 0 < rate < 60, rate                           # not lockstep's thousands
    finally:
        ddc("down", "--state", str(state))
    code, out, err = ddc("up", "--help")
    assert "real time at the plant's own speed" in " ".join(out.split()), out


def test_up_fails_cleanly_and_leaves_nothing(tmp_path):
    state = tmp_path / "bad"
    code, out, err = ddc("up", "--state", str(state), "--plant", "second-order",
                         "--supervisor-args=--bogus-option", "--timeout", "20")
    assert code == 1 and "supervisor" in err and len(err.strip().splitlines()) == 1, err
    assert not list((state / "pids").glob("*.pid"))
    code, out, err = ddc("up", "--state", str(state), "--plant", "nope")
    assert code == 2 and "unknown plant" in err


def test_demo_over_services_exits_0_and_reaches_the_optimum(tmp_path):
    """``make demo``'s job: water tank, step test, four changes through the supervisor."""
    code, out, err = ddc("demo", "--runs", str(tmp_path), timeout=300)
    assert code == 0, out + err
    rows = [l for l in out.splitlines() if l[:2].strip().isdigit() and "->" in l]
    assert len(rows) == 5                                        # the return after the step test + 4
    for row in rows[1:]:
        achieved, opt = float(row.split()[5]), float(row.split("|")[1].split()[1])
        assert achieved <= 1.05 * opt, row
    assert len(list((tmp_path / "demo").glob("demo-*-to-*.mcap"))) == 5
    assert len(list((tmp_path / "demo").glob("*.png"))) == 5


def test_demo_from_a_given_model_waits_for_the_supervisor_and_exits_0(tmp_path):
    """With --model there is no step test: the first request must wait until the
    supervisor knows the rest point, not be refused ("no rest point yet")."""
    code, out, err = ddc("demo", "--runs", str(tmp_path), "--model",
                         "12.09,151.8,0.5336,0.1627", "--changes", "70.5", timeout=300)
    assert code == 0, out + err
    rows = [l for l in out.splitlines() if l[:2].strip().isdigit() and "->" in l]
    assert len(rows) == 1 and "refused" not in out


def test_demo_over_services_json_takes_the_figures_from_the_transient_files(tmp_path):
    """``ddc demo --json`` over the services: one JSON object on stdout (what ddc up and
    down say goes to stderr); the figures are those of the transient file ddc log reads,
    and no noise-free PV is published, so the true figures are null."""
    from test_cli import check_demo_json

    code, out, err = ddc("demo", "--runs", str(tmp_path), "--model",
                         "12.09,151.8,0.5336,0.1627", "--changes", "70.5", "--json",
                         timeout=300)
    assert code == 0, out + err
    rep = check_demo_json(out, true_figures=False)
    assert rep["ok"] is True and [t["index"] for t in rep["transients"]] == [1]
    assert "up: loop demo" in err
    tr = rep["transients"][0]
    code, shown, err = ddc("log", "show", "--json",
                           str(next((tmp_path / "demo").glob("demo-*-to-70.5.mcap"))))
    assert code == 0, err
    fig = json.loads(shown)["metrics"]
    for k in ("settling_2", "settling_10", "overshoot_pct", "iae", "noise_sd"):
        assert tr[k] == pytest.approx(fig[k], rel=1e-12, abs=1e-12), k
    assert tr["settling_2"] <= 1.05 * tr["optimum_settling_2"]


def test_reactor_demo_optimizer_drives_both_directions_without_quench(tmp_path):
    """``ddc demo --plant reactor``: the optimizer moves the set point up and down as prices
    change; every transient settles (2 % band) with direction-specific models."""
    code, out, err = ddc("demo", "--plant", "reactor", "--runs", str(tmp_path), timeout=400)
    assert code == 0, out + err
    rows = [l for l in out.splitlines() if l[:2].strip().isdigit() and "->" in l]
    assert len(rows) == 5 and not any("never" in r for r in rows), out
    ups = [r for r in rows if float(r.split()[1]) < float(r.split()[3])]
    downs = [r for r in rows if float(r.split()[1]) > float(r.split()[3])]
    assert len(ups) >= 2 and len(downs) >= 2
    assert all("adopted" in r for r in rows[-2:])
