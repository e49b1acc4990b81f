"""Faults of a running site (issue 12, item 4): ``ddc status`` tells which process is
down (with the router down too), ``ddc restart`` brings one back, and ``ddc up
--supervise`` starts again a process that dies, with back-off.  Real processes via
``ddc up`` on a free port, each test with its own state directory and ``ddc down`` at
the end whatever happens; the back-off itself is pure and tested on a fake clock."""
import json
import os
import signal
import subprocess

import pytest

from ddc.backoff import Backoff
from cli_fixtures import DDC, ddc, setpoint
from zenoh_fixtures import free_port, wait_for

SERVICES = ("plant", "controller", "supervisor", "recorder")
#: A loop that settles in a few seconds of wall time (lockstep unless --speed is given).
LOOP = ("--plant", "second-order", "--loop", "L1", "--model", "1.3,28,0.3,0.2")


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


# --- the back-off, on a fake clock ------------------------------------------------------

def test_backoff_doubles_from_one_second_to_thirty_and_resets_after_a_minute_up():
    clock = FakeClock()
    b = Backoff(clock)
    b.started()
    delays = []
    for _ in range(8):                   # dies at once after every restart
        delays.append(b.died())
        assert not b.ready()
        clock.t += delays[-1]
        assert b.ready()
        b.started()
        clock.t += 0.5
    assert delays == [1, 2, 4, 8, 16, 30, 30, 30] and b.attempt == 8
    clock.t += 59.0                      # 59.5 s up: not yet healthy
    assert b.died() == 30
    clock.t += 30
    b.started()
    clock.t += 60.0                      # a minute up: the next death is a first one
    assert b.died() == 1 and b.attempt == 1


def test_backoff_schedules_one_death_once_and_never_overflows():
    clock = FakeClock()
    b = Backoff(clock)                   # found dead at start: never seen running
    assert b.died() == 1
    clock.t += 0.4
    assert b.died() == pytest.approx(0.6) and b.attempt == 1     # the same death
    for _ in range(2000):                # days of a process that cannot start
        clock.t = b.due
        b.started()
        b.died()
    assert b.died() == pytest.approx(30) and b.attempt == 2001
    with pytest.raises(ValueError):
        Backoff(clock, first=0.0)



def test_the_site_file_key_supervise_is_a_flag():
    from runtime import sitefile
    text = '[site]\n{}\n[[loop]]\nname = "L1"\nplant = "second-order"\nmodel = "1,2,0.3,0.1"\n'
    assert sitefile.parse(text.format("supervise = true")).supervise is True
    assert sitefile.parse(text.format("")).supervise is False
    with pytest.raises(sitefile.SiteError, match="supervise must be true or false"):
        sitefile.parse(text.format('supervise = "yes"'))


# --- real sites -------------------------------------------------------------------------

@pytest.fixture
def site(tmp_path):
    """``up(*flags)`` starts a site (lockstep unless ``--speed``) in its own state
    directory; it is brought down at the end of the test whatever happened."""
    state = tmp_path / "state"
    started = []

    def up(*flags):
        code, out, err = ddc("up", "--state", str(state), "--port", str(free_port()),
                             *LOOP, *flags, *(() if "--speed" in flags else ("--lockstep",)))
        assert code == 0, out + err
        started.append(state)
        return state
    try:
        yield up
    finally:
        for s in started:
            ddc("down", "--state", str(s))


def pid(state, name: str) -> int:
    return int((state / "pids" / f"{name}.pid").read_text())


def status(state, *extra):
    code, out, err = ddc("status", "--state", str(state), "--json", *extra)
    assert code in (0, 1) and out, (code, out, err)
    return code, json.loads(out)


def regulating_ok(state) -> bool:
    code, st = status(state)
    c = st.get("controller_status") or {}
    return code == 0 and c.get("mode") == "REGULATING" and c.get("condition") == "OK"


def change_completes(state, r: float, timeout: float = 90.0) -> None:
    """``ddc setpoint r`` is accepted and its transient runs to the end (its file is
    complete and the controller regulates at r)."""
    setpoint(state, r)

    def done():
        code, out, _ = ddc("log", "list", "--runs", str(state / "runs"), "--json")
        rows = json.loads(out)["transients"] if code == 0 else []
        c = status(state)[1].get("controller_status") or {}
        return (any(row.get("r") == pytest.approx(r) and row.get("state") == "complete"
                    for row in rows)
                and c.get("mode") == "REGULATING" and c.get("sp") == pytest.approx(r))
    wait_for(done, timeout=timeout, interval=0.5, what=f"the change to {r} to complete")


def test_router_killed_status_names_it_down_and_restart_brings_it_back(site):
    state = site()
    code, st = status(state)
    assert code == 0 and st["down"] == [] and st["liveliness"] == "ok", st
    os.kill(pid(state, "router"), signal.SIGKILL)
    wait_for(lambda: status(state)[1]["down"] == ["router"], timeout=20, interval=0.2,
             what="status to see the router down")
    code, st = status(state)
    procs = st["process_status"]
    assert code == 1 and st["down"] == ["router"], st          # the acceptance
    assert not procs["router"]["running"]
    assert all(procs[s]["alive"] and procs[s]["running"] for s in SERVICES), procs
    assert "cannot reach the site's router" in st["liveliness"], st
    code, out, err = ddc("status", "--state", str(state))      # the operator's words
    assert code == 1 and "down: router" in out and "unavailable" in out, out + err
    lines = {ln.split()[0]: ln for ln in out.splitlines() if ln.startswith("  ")}
    assert all(lines[s].endswith("alive") for s in SERVICES), out
    code, out, err = ddc("setpoint", "--state", str(state), "0.6")
    assert code == 1 and "router is not running" in err, out + err
    # Unknown names are refused in one line before anything is touched.
    code, out, err = ddc("restart", "--state", str(state), "pump")
    assert code == 2 and "no process 'pump'" in err and len(err.splitlines()) == 1, err
    old = {s: pid(state, s) for s in SERVICES}
    code, out, err = ddc("restart", "--state", str(state), "router")
    assert code == 0 and out.startswith("restart: router alive again") and \
        "was not running" in out, out + err
    # The services reconnect on their own (their Zenoh sessions retry): alive again,
    # the same processes.
    wait_for(lambda: status(state)[0] == 0, timeout=30, interval=0.3, what="status exit 0")
    assert {s: pid(state, s) for s in SERVICES} == old


def test_plant_killed_status_names_it_and_a_restarted_plant_regulates_again(site):
    state = site()
    wait_for(lambda: regulating_ok(state), timeout=30, interval=0.3, what="regulating")
    os.kill(pid(state, "plant"), signal.SIGKILL)
    wait_for(lambda: status(state)[1]["down"] == ["plant"], timeout=20, interval=0.2,
             what="status to see the plant down")
    code, st = status(state)
    assert code == 1 and st["process_status"]["plant"]["why"].endswith("not running"), st
    assert st["liveliness"] == "ok" and "plant" not in st["alive"], st
    code, out, err = ddc("restart", "--state", str(state), "plant", "--loop", "L1")
    assert code == 0 and out.startswith("restart: plant alive again"), out + err
    assert "restarts from rest at its initial state; it cannot resume" in out, out
    wait_for(lambda: regulating_ok(state), timeout=40, interval=0.3,
             what="the controller regulating the restarted plant")
    change_completes(state, 0.6)


def test_supervise_restarts_a_killed_controller_and_the_loop_still_changes_set_point(site):
    state = site("--supervise")
    code, st = status(state)
    assert code == 0 and st["process_status"]["watchdog"]["alive"], st
    old = pid(state, "controller")
    os.kill(old, signal.SIGKILL)
    wait_for(lambda: pid(state, "controller") != old and status(state)[0] == 0,
             timeout=40, interval=0.3, what="the watchdog to restart the controller")
    log = (state / "logs" / "watchdog.log").read_text()
    assert f"controller died (pid {old}, exit code unknown" in log, log
    assert "restart attempt 1 in 1 s" in log and "controller restarted (attempt 1)" in log, log
    change_completes(state, 0.6)
    code, out, err = ddc("down", "--state", str(state))
    assert code == 0 and out.startswith("down: stopped") and "watchdog" in out, out + err
    assert "stopped" in (state / "logs" / "watchdog.log").read_text().splitlines()[-1]


def test_with_two_routers_one_killed_status_names_it_and_still_shows_the_loop(site):
    state = site("--routers", "2")
    os.kill(pid(state, "router-2"), signal.SIGKILL)
    wait_for(lambda: status(state)[1]["down"] == ["router-2"], timeout=20, interval=0.2,
             what="status to see router-2 down")
    code, st = status(state)                  # the other router answers: loop status too
    assert code == 1 and st["liveliness"] == "ok" and st["process_status"]["router"]["alive"]
    assert set(SERVICES) <= set(st["alive"]) and st["controller_status"]["mode"] == "REGULATING"
    code, out, err = ddc("restart", "--state", str(state), "router-2")
    assert code == 0 and out.startswith("restart: router-2 alive again"), out + err
    wait_for(lambda: status(state)[0] == 0, timeout=30, interval=0.3, what="status exit 0")


def test_the_watchdog_logs_exit_codes_backs_off_and_leaves_exit_2_alone(tmp_path):
    """The watchdog on a site of two stand-in processes (no Zenoh): one that keeps
    crashing with exit code 3 is started again after 1 s, then 2 s, each death logged
    with its code; one that exits 2 (a configuration it cannot use) is not."""
    state = tmp_path / "state"
    state.mkdir()
    (state / "site.json").write_text(json.dumps({"loops": ["L1"], "loop": "L1", "commands": {
        "crasher": ["-c", "import sys, time; time.sleep(0.2); sys.exit(3)"],
        "badconf": ["-c", "import sys; sys.exit(2)"]}}))
    log = state / "watchdog.log"
    with open(log, "w") as out:
        dog = subprocess.Popen([*DDC[:1], "-m", "ddc.watchdog", "--state", str(state),
                                "--poll", "0.1"], stdout=out, stderr=subprocess.STDOUT,
                               start_new_session=True)
    try:
        wait_for(lambda: "restart attempt 3 in 4 s" in log.read_text(), timeout=30,
                 interval=0.1, what="the third restart's delay")
    finally:
        dog.terminate()
        dog.wait(10)
    text = log.read_text()
    assert "crasher died (no pid file, exit code unknown" in text, text   # found dead
    assert "restart attempt 1 in 1 s" in text and "crasher restarted (attempt 2)" in text
    assert "crasher died (pid " in text and "exit code 3); restart attempt 2 in 2 s" in text
    assert "badconf died (pid " in text and "exit code 2: a configuration it cannot use); " \
        "not restarted" in text, text
    assert text.count("badconf restarted") == 1 and dog.returncode == 0, text



def test_plant_killed_mid_transient_the_transient_is_aborted_and_a_restart_regulates(site):
    """The issue's acceptance: kill -9 of the plant mid-transient, the controller reports
    BAD, the transient is aborted (its file says so), and after ``ddc restart plant``
    the loop regulates again (real time at 2x: the bangs last about 7.5 s of wall, so the
    kill lands in them even on a loaded host, where each ``ddc status`` poll below takes
    1-3 s and reads a status up to a period old)."""
    state = site("--speed", "2")
    wait_for(lambda: regulating_ok(state), timeout=30, interval=0.3, what="regulating")
    setpoint(state, 0.65)

    def mode():
        return (status(state, "--wait", "0.3")[1].get("controller_status") or {}).get("mode")
    assert wait_for(lambda: mode() in ("BANG1", "BANG2"), timeout=20, interval=0.05,
                    what="the transient under way")
    os.kill(pid(state, "plant"), signal.SIGKILL)

    def bad():
        code, st = status(state)
        return code == 1 and st["down"] == ["plant"] and \
            st["controller_status"]["condition"] == "BAD"
    wait_for(bad, timeout=20, interval=0.3, what="the controller BAD, the plant down")

    def aborted():
        code, out, _ = ddc("log", "list", "--runs", str(state / "runs"), "--json")
        rows = json.loads(out)["transients"] if code == 0 else []
        return [r for r in rows if r.get("r") == pytest.approx(0.65)
                and r.get("state") == "aborted" and r.get("aborted")]
    wait_for(aborted, timeout=20, interval=0.5, what="the transient's file marked aborted")
    code, out, err = ddc("restart", "--state", str(state), "plant")
    assert code == 0 and "cannot resume the process state" in out, out + err
    wait_for(lambda: regulating_ok(state), timeout=30, interval=0.3,
             what="the controller regulating the restarted plant")
