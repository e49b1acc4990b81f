"""``ddc log list|show|plot|follow|recover`` on transient MCAP files built here.

The files are written with :class:`schemas.mcaplog.McapLog` the way the controller
writes them: a ``transient_started`` event with the plan and the model used, the PV / MV
samples of an in-process simulation of the change on the second-order plant (plant time
starting at ``T0 - pre-roll``), ``transient_done``, the refit's ``fit_result`` and the
adopted ``model_update``.  Every message is checked against its schema on the way in.
"""
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from controller.metrics import summary
from controller.models import SOPDT
from controller.refit import refit
from plant_sim.catalog import make_plant
from schemas import codec
from schemas.mcaplog import McapLog, is_complete, read_messages, read_record
from ddc import main as ddc
from ddc.inprocess import run_change

LOOP = "L1"
T0 = 100.0                                 # plant time of the set-point change, s
MODEL = SOPDT(1.1, 18.0, 0.5, 0.1)         # a slightly wrong model of Kp=1, T=20, b=.5, d=.1


def put(log, suffix, kind, msg):
    log.write(f"ddc/{msg['loop']}/{suffix}", kind, msg, data=codec.encode(kind, msg))


def simulate(r0, r):
    run = run_change(make_plant("second-order"), r0, r, 0.1, 120.0, policy="auto", model=MODEL)
    started = next(e for e in run.events if e["kind"] == "transient_started")
    plan = {k: float(v) for k, v in started["plan"].items()
            if isinstance(v, (int, float, np.floating))}
    return run, plan


def write_transient(path, r0=0.5, r=0.65, close=True, flush_every=50, pace=0.0,
                    loop=LOOP):
    """A transient file as the controller writes it; returns (run, plan)."""
    run, plan = simulate(r0, r)
    log = McapLog(path, metadata={"loop": {"name": loop}})
    ev = 0
    for i, (t, pv, mv) in enumerate(zip(run.t + T0, run.pv, run.mv)):
        if abs(t - T0) < 1e-6:
            put(log, "setpoint", "setpoint", {"loop": loop, "seq": 1, "r": r, "t": t})
            put(log, "event", "transient_event", {
                "loop": loop, "seq": ev, "t": t, "kind": "transient_started", "r0": r0,
                "r": r, "m0": float(run.mv[0]), "t_start": T0, "plan": plan,
                "direction": "up" if r > r0 else "down", "model": MODEL.to_dict()})
            ev += 1
        put(log, "pv", "pv_sample", {"loop": loop, "seq": i, "t": t, "pv": float(pv)})
        put(log, "mv", "mv_command", {"loop": loop, "seq": i, "t": t, "mv": float(mv)})
        if i % flush_every == flush_every - 1:
            log.flush()
            time.sleep(pace)
    t_end = float(run.t[-1] + T0)
    put(log, "event", "transient_event", {"loop": loop, "seq": ev, "t": t_end,
                                          "kind": "transient_done", "samples": len(run.t)})
    fit = refit(run.t, run.mv, run.pv, model0=MODEL)
    put(log, "fit", "fit_result", {**fit.to_dict(), "loop": loop, "seq": 0, "t": t_end,
                                   "source": "refit", "adopted": fit.accepted,
                                   "adoption": "adopted" if fit.accepted else "kept"})
    if fit.accepted:
        put(log, "model", "model_update", {"loop": loop, "seq": 0, "t": t_end,
                                           "direction": "both", "source": "refit",
                                           "fit_seq": 0, "model": fit.model.to_dict()})
    if close:
        log.close()
    else:
        log.flush()
    return run, plan


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A runs directory: an increase, a later decrease, a crashed file, a continuous log."""
    root = tmp_path_factory.mktemp("runs")
    up = root / LOOP / f"{LOOP}-20261213-101500-0.5-to-0.65.mcap"
    down = root / LOOP / f"{LOOP}-20261213-103000-0.65-to-0.5.mcap"
    crash = root / "L2" / "L2-20261213-104500-0.5-to-0.65.mcap"
    info = {"up": (up, *write_transient(up)), "down": (down, *write_transient(down, 0.65, 0.5))}
    write_transient(crash, loop="L2")
    data = crash.read_bytes()
    crash.write_bytes(data[:len(data) // 2])         # killed mid-chunk: no summary, no footer
    os.utime(crash, (time.time() - 60, time.time() - 60))
    with McapLog(root / LOOP / "continuous" / f"{LOOP}-20261213-100000.mcap") as log:
        put(log, "pv", "pv_sample", {"loop": LOOP, "seq": 0, "t": 0.0, "pv": 0.5})
    info["crash"] = (crash,)
    info["root"] = root
    return info


def out_err(capsys):
    c = capsys.readouterr()
    return c.out, c.err


def test_show_figures_equal_metrics_summary_of_the_samples(runs, capsys):
    path, run, plan = runs["up"]
    assert ddc(["log", "show", str(path), "--json"]) == 0
    info = json.loads(out_err(capsys)[0])
    rec = read_record(path)
    want = summary(rec["t"], rec["pv"], 0.5, 0.65, t_change=T0)
    for k in ("settling_10", "settling_2", "overshoot_pct", "iae"):
        assert info["metrics"][k] == pytest.approx(want[k], rel=1e-12, abs=1e-12)
        # The same samples, simulated in process with t from the change: same figures.
        assert info["metrics"][k] == pytest.approx(summary(run.t, run.pv, 0.5, 0.65)[k], rel=1e-9)
    assert (info["r0"], info["r"], info["direction"]) == (0.5, 0.65, "up")
    assert {k: info["plan"][k] for k in ("t2", "t4", "t5")} == pytest.approx(
        {"t2": run.t2, "t4": run.t4, "t5": run.t5})
    assert info["model"] == MODEL.to_dict()
    assert info["complete"] and info["finished"] and info["samples"] == len(run.t)
    assert info["fit"]["verdict"] == "accepted"
    assert info["adopted_model"]["T"] == pytest.approx(20, rel=0.05)
    assert ddc(["log", "show", str(path)]) == 0
    text = out_err(capsys)[0]
    assert "0.5 -> 0.65 (up)" in text and f"t2 {run.t2:.4g} s" in text
    assert f"2 %: {want['settling_2']:.4g} s" in text and "INCOMPLETE" not in text
    assert "fit       accepted" in text and "adopted   Kp" in text


def test_show_and_plot_a_crashed_file_say_incomplete(runs, capsys, tmp_path):
    crash = runs["crash"][0]
    assert ddc(["log", "show", str(crash)]) == 0
    text = out_err(capsys)[0]
    assert "INCOMPLETE (crashed)" in text and "ddc log recover" in text
    assert "no transient_done" in text
    assert ddc(["log", "show", str(crash), "--json"]) == 0
    info = json.loads(out_err(capsys)[0])
    assert not info["complete"] and 0 < info["samples"] < len(runs["up"][1].t)
    png = tmp_path / "crash.png"
    assert ddc(["log", "plot", str(crash), "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_writes_a_png_next_to_the_file(runs, capsys):
    path = runs["down"][0]
    assert ddc(["log", "plot", str(path)]) == 0
    png = path.with_suffix(".png")
    assert out_err(capsys)[0].strip() == f"wrote {png}"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_list_newest_last_with_states_and_runs_default(runs, capsys, monkeypatch):
    root = runs["root"]
    assert ddc(["log", "list", "--runs", str(root), "--json"]) == 0
    rows = json.loads(out_err(capsys)[0])["transients"]
    assert [r["file"] for r in rows] == [f"{LOOP}/{runs['up'][0].name}",
                                         f"{LOOP}/{runs['down'][0].name}",
                                         f"L2/{runs['crash'][0].name}"]  # not continuous/
    assert [r["state"] for r in rows] == ["complete", "complete", "crashed"]
    assert rows[0]["samples"] == len(runs["up"][1].t) and rows[0]["fit"] == "accepted"
    assert (rows[1]["r0"], rows[1]["r"], rows[1]["loop"]) == (0.65, 0.5, LOOP)
    assert rows[2]["loop"] == "L2"
    assert rows[0]["duration"] == pytest.approx(120.0)
    monkeypatch.setenv("DDC_STATE", str(root.parent))
    os.replace(root, root.parent / "runs")
    try:
        assert ddc(["log", "list", "--loop", LOOP]) == 0    # $DDC_STATE/runs
        lines = out_err(capsys)[0].splitlines()
    finally:
        os.replace(root.parent / "runs", root)
    assert lines[0].split() == ["FILE", "LOOP", "TIME", "CHANGE", "SAMPLES", "DURATION",
                                "FIT", "STATE"]
    assert len(lines) == 3 and "2026-12-13 10:30:00" in lines[2] and "0.65 -> 0.5" in lines[2]


def test_a_step_test_file_is_listed_and_shown_as_one(tmp_path, capsys):
    path = tmp_path / LOOP / f"{LOOP}-20261213-090000-steptest-0.5.mcap"
    with McapLog(path) as log:
        put(log, "event", "transient_event", {"loop": LOOP, "seq": 0, "t": 10.0,
                                              "kind": "step_test_started", "dm": 0.1,
                                              "m0": 0.5, "c0": 0.5})
        for i in range(50):
            t = 8.0 + 0.1 * i
            put(log, "pv", "pv_sample", {"loop": LOOP, "seq": i, "t": t, "pv": 0.5})
            put(log, "mv", "mv_command", {"loop": LOOP, "seq": i, "t": t, "mv": 0.6})
        put(log, "event", "transient_event", {"loop": LOOP, "seq": 1, "t": 12.9,
                                              "kind": "step_test_done", "samples": 50})
    assert ddc(["log", "list", "--runs", str(tmp_path)]) == 0
    assert "step test at 0.5" in out_err(capsys)[0].splitlines()[1]
    assert ddc(["log", "show", str(path)]) == 0
    text = out_err(capsys)[0]
    assert "step test at PV 0.5, MV step 0.1" in text and "plan" not in text


def test_recover_writes_a_valid_copy(runs, capsys, tmp_path):
    crash = runs["crash"][0]
    out = tmp_path / "fixed.mcap"
    n = len(list(read_messages(crash)))
    assert ddc(["log", "recover", str(crash), "-o", str(out)]) == 0
    assert out_err(capsys)[0].strip() == (f"recovered {n} messages from {crash} "
                                          f"(incomplete: no footer) -> {out}")
    with open(out, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == n
    assert ddc(["log", "recover", str(crash), "-o", str(out)]) == 1     # exists
    assert "exists" in out_err(capsys)[1]
    assert ddc(["log", "recover", str(crash), "-o", str(out), "--force"]) == 0
    assert ddc(["log", "recover", str(crash), "-o", str(crash)]) == 1
    out_err(capsys)


@pytest.mark.parametrize("latest", [False, True])
def test_follow_prints_new_samples_and_exits_when_closed(tmp_path, capsys, latest):
    path = tmp_path / LOOP / f"{LOOP}-20261213-110000-0.5-to-0.65.mcap"
    McapLog(path).close()                     # an older, finished file: --latest skips it
    os.replace(path, path.with_name(f"{LOOP}-20261213-100000-0.5-to-0.65.mcap"))
    done = {}
    started = threading.Event()

    def writer():
        started.set()
        done["run"] = write_transient(path, flush_every=100, pace=0.02)[0]
    th = threading.Thread(target=writer)
    th.start()
    started.wait()
    while not path.exists():
        time.sleep(0.005)
    try:
        argv = (["log", "follow", "--latest", "--runs", str(tmp_path)] if latest
                else ["log", "follow", str(path)])
        t0 = time.monotonic()
        assert ddc(argv + ["--idle", "10", "--interval", "0.02"]) == 0
        assert time.monotonic() - t0 > 0.1   # it waited for the writer, it did not read once
    finally:
        th.join()
    lines = out_err(capsys)[0].splitlines()
    run = done["run"]
    pv_lines = [ln for ln in lines if "  pv " in ln]
    assert len(pv_lines) == len(run.t)
    assert [float(ln.split()[0]) for ln in pv_lines] == pytest.approx(run.t + T0, abs=1e-3)
    assert any("event transient_started" in ln and "0.5 -> 0.65" in ln for ln in lines)
    assert any("event transient_done" in ln for ln in lines)
    assert any(" fit accepted" in ln for ln in lines)
    assert lines[-1].startswith(f"-- {path} complete: {len(run.t)} samples")
    assert is_complete(path)


def test_follow_a_file_that_stops_growing_exits_1_with_idle(runs, capsys):
    assert ddc(["log", "follow", str(runs["crash"][0]), "--idle", "0.2"]) == 1
    out, err = out_err(capsys)
    assert "  pv " in out and "has not grown" in err.splitlines()[-1]


@pytest.mark.parametrize("argv, code, words", [
    (["log", "show", "/nonexistent/x.mcap"], 1, "no such file"),
    (["log", "plot", "README.md"], 1, "not an MCAP file"),
    (["log", "recover", "tests"], 1, "not a file"),
    (["log", "follow"], 2, "give FILE or --latest"),
    (["log", "follow", "README.md"], 1, "not an MCAP file"),
    (["log", "list", "--runs", "/nonexistent"], 1, "no runs directory"),
    (["log"], 2, "choose one of"),
    (["log", "show"], 2, "required"),
    (["log", "frobnicate"], 2, "invalid choice"),
])
def test_bad_input_one_line_error(argv, code, words, capsys):
    assert code_of(argv) == code
    err = out_err(capsys)[1].strip().splitlines()
    assert err and words in err[-1] and "Traceback" not in "\n".join(err)
    assert len([ln for ln in err if "error" in ln]) == 1


def code_of(argv):
    try:
        return ddc(argv)
    except SystemExit as e:                  # argparse: --help, unusable arguments
        return e.code


def test_help_and_an_empty_file_through_the_real_command(tmp_path, capsys):
    for sub in ("list", "show", "plot", "follow", "recover"):
        assert code_of(["log", sub, "--help"]) == 0
        assert out_err(capsys)[0].startswith("usage: ddc log " + sub)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    p = subprocess.run([sys.executable, "-m", "ddc", "log", "show", str(empty)],
                       capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 1 and p.stderr.strip() == f"ddc log: error: {empty}: not an MCAP file"
