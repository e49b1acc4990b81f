"""Site files: parsing and validation (pure), and whole sites brought up with
``ddc up --config``: every loop makes a transient, everything stops cleanly."""
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runtime import sitefile
from cli_fixtures import ddc, setpoint
from zenoh_fixtures import client, router, services  # noqa: F401
from zenoh_fixtures import process_alive as _alive

ROOT = Path(__file__).resolve().parent.parent
WT_MODEL = "12.09,151.8,0.5336,0.1627"     # method.md Eq 25: the water tank's linearisation


# -- parsing --------------------------------------------------------------------------------

EXAMPLE = ROOT / "deploy" / "site.example.toml"


def test_the_example_site_file_parses_and_every_loop_is_valid_for_its_services():
    from ddc.up import check_site

    site = sitefile.load(EXAMPLE)
    assert len(site.loops) >= 3 and site.processes in sitefile.PROCESSES
    check_site(site)                    # every plant exists, every option parses
    bad = sitefile.parse(EXAMPLE.read_text().replace('tuning = "robust"', 'tuning = "fast"'))
    with pytest.raises(Exception, match="tuning"):
        check_site(bad)


def test_defaults_apply_and_loop_values_win_and_reach_the_right_service():
    site = sitefile.parse("""
        [site]
        clock = "realtime"
        speed = 5
        [defaults]
        plant = "water-tank"
        tuning = "tight"
        [[loop]]
        name = "A"
        model = {Kp = -2.5, T = 60.0, b = 0.3, d = 0.1}
        mv_limits = [-1.0, 1.5]
        [[loop]]
        name = "B"
        tuning = 40
        identify = true
        switch_timing = "average"
        schedule = [[600, 72.0], [1800, 70.5]]
        group = "east"
    """, "t.toml")
    a, b = site.loops
    assert a.args["controller"] == ["--loop", "A", "--tuning=tight",
                                    "--model=-2.5,60.0,0.3,0.1,0.0", "--mv-limits=-1.0:1.5"]
    assert "--mv-limits=-1.0:1.5" in a.args["supervisor"]          # both plan with them
    assert a.args["plant"] == ["--loop", "A", "--plant=water-tank"]
    assert "--tuning=40" in b.args["controller"] and "--identify" in b.args["controller"]
    assert "--switch-timing=average" in b.args["controller"]
    assert "--schedule=600:72.0,1800:70.5" in b.args["supervisor"]
    assert (a.group, b.group) == ("main", "east") and site.groups() == ["east", "main"]
    assert site.clock_args() == ["--mode", "realtime", "--speed", "5.0"]
    assert [lp.name for lp in site.select(group="east")] == ["B"]


def test_a_loop_without_a_model_identifies_it_and_the_reactor_gets_its_step_test():
    site = sitefile.parse('[[loop]]\nname = "R"\nplant = "reactor"\n')
    ctl = site.loops[0].args["controller"]
    assert "--identify" in ctl and "--step-direction=down" in ctl and "--rel-rms-limit=0.05" in ctl


@pytest.mark.parametrize("text, words", [
    ("", "no loops"),
    ("[[loop]]\nplant = 'water-tank'\n", "needs a name"),
    ("[[loop]]\nname = 'a b'\nplant = 'water-tank'\n", "invalid loop name"),
    ("[[loop]]\nname = 'A'\n", "no plant"),
    ("[[loop]]\nname = 'A'\nplant = 'x'\n[[loop]]\nname = 'A'\nplant = 'x'\n", "used twice"),
    ("[[loop]]\nname = 'A'\nplant = 'x'\nkp = 3\n", "unknown key(s) kp"),
    ("[[loop]]\nname = 'A'\nplant = 'x'\nmv_limits = [1]\n", "[LO, HI]"),
    ("[[loop]]\nname = 'A'\nplant = 'x'\nidentify = 'yes'\n", "true or false"),
    ("[site]\nclock = 'fast'\n[[loop]]\nname = 'A'\nplant = 'x'\n", "clock must be"),
    ("[site]\nspeed = -1\n[[loop]]\nname = 'A'\nplant = 'x'\n", "speed must be"),
    ("[site]\nconnect = 'nowhere'\n[[loop]]\nname = 'A'\nplant = 'x'\n", "invalid endpoint"),
    ("[sites]\n", "unknown section"),
    ("[[loop]\n", "not TOML"),
])
def test_bad_site_files_are_refused_with_the_place_named(text, words):
    with pytest.raises(sitefile.SiteError) as e:
        sitefile.parse(text, "bad.toml")
    assert words in str(e.value) and "bad.toml" in str(e.value)


def test_ddc_up_refuses_a_bad_site_in_one_line_and_starts_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[loop]]\nname = "A"\nplant = "water-tank"\nmv_limits = [1.5, 0.5]\n')
    state = tmp_path / "state"
    code, out, err = ddc("up", "--config", str(bad), "--state", str(state))
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "loop A" in err and "LO < HI" in err
    assert not (state / "pids").exists() or not list((state / "pids").glob("*.pid"))
    bad.write_text('[[loop]]\nname = "A"\nplant = "nope"\n')
    code, out, err = ddc("up", "--config", str(bad), "--state", str(state))
    assert code == 2 and "unknown plant 'nope'" in err
    code, out, err = ddc("up", "--config", str(bad), "--plant", "water-tank")
    assert code == 2 and "remove --plant" in err


def test_a_hosted_service_refuses_loop_options_beside_site(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('[[loop]]\nname = "A"\nplant = "water-tank"\n')
    p = subprocess.run([sys.executable, "-m", "controller", "--site", str(f), "--model",
                        "1,2,0.5,0.1"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2 and "remove --model" in p.stderr


# -- whole sites ---------------------------------------------------------------------------

def _site_text(n_tank: int, n_second: int, processes: str = "shared", groups=("main",),
               speed: float = 50):
    lines = ['[site]', 'name = "test-site"', 'clock = "realtime"', f'speed = {speed:g}',
             f'processes = "{processes}"', '', '[defaults]', 'plant = "water-tank"',
             f'model = "{WT_MODEL}"']
    names = [f"TIC{i + 1:02d}" for i in range(n_tank)] + [f"FIC{i + 1:02d}" for i in range(n_second)]
    for i, name in enumerate(names):
        lines += ["", "[[loop]]", f'name = "{name}"', f'group = "{groups[i % len(groups)]}"']
        if name.startswith("FIC"):
            lines += ['plant = "second-order"', 'dt = 0.5', 'model = "1.3,28,0.3,0.2"']
    return "\n".join(lines) + "\n", names




def _run_site(tmp_path, text: str, names: list[str], changes: dict) -> dict:
    """Bring the site up, make one change per loop, wait for every refit, bring it down;
    returns what was seen."""
    cfg = tmp_path / "site.toml"
    cfg.write_text(text)
    state = tmp_path / "state"
    code, out, err = ddc("up", "--config", str(cfg), "--state", str(state), timeout=180)
    assert code == 0, out + err
    seen = {"up": out}
    try:
        pids = {f.stem: int(f.read_text()) for f in (state / "pids").glob("*.pid")}
        seen["pids"] = pids
        code, out, err = ddc("status", "--state", str(state), "--json")
        assert code == 0, out + err
        st = json.loads(out)
        assert [r["loop"] for r in st["loops"]] == names
        for r in st["loops"]:
            assert set(r["alive"]) == {"plant", "controller", "supervisor", "recorder"}, r
            assert r["controller_status"]["mode"] == "REGULATING"
            assert r["supervisor_status"]["condition"] in ("waiting", "ready"), r
        seen["status"] = st
        for name in names:
            setpoint(state, changes[name], "--loop", name)
        runs = state / "runs"
        deadline = time.monotonic() + 120
        listed = []
        while time.monotonic() < deadline:
            code, out, _ = ddc("log", "list", "--runs", str(runs), "--json")
            listed = json.loads(out)["transients"] if code == 0 else []
            if {r["loop"] for r in listed if r.get("fit") == "accepted"} == set(names):
                break
            time.sleep(1.0)
        seen["listed"] = listed
        code, out, err = ddc("status", "--state", str(state))
        seen["table"] = out
        seen["requests"] = {n: [json.loads(line) for line in
                                (state / "requests" / f"{n}.jsonl").read_text().splitlines()]
                            for n in names}
    finally:
        code, out, err = ddc("down", "--state", str(state))
        seen["down"] = (code, out + err)
    return seen


def test_a_site_of_ten_loops_comes_up_every_loop_makes_a_transient_and_all_stops(tmp_path):
    # 20x: 280 samples/s in all. At 50x (700/s) a loaded 2-core CI host let the answers
    # reach the plants 18 samples late and, once, past the plants' 0.5 s MV timeout
    # mid-transient: that change aborted, and the refit this test waits for never came.
    text, names = _site_text(6, 4, groups=("east", "west"), speed=20)
    changes = {n: 71.5 if n.startswith("TIC") else 0.62 for n in names}
    seen = _run_site(tmp_path, text, names, changes)
    # Two groups: one process per service kind and group (plus the router).
    assert set(seen["pids"]) == {"router"} | {f"{s}-{g}" for s in sitefile.SERVICES
                                              for g in ("east", "west")}
    refitted = {r["loop"] for r in seen["listed"] if r.get("fit") == "accepted"}
    assert refitted == set(names), [r for r in seen["listed"] if r["loop"] not in refitted]
    per_loop = {n: [r for r in seen["listed"] if r["loop"] == n] for n in names}
    assert all(len(v) == 1 and v[0]["state"] == "complete" for v in per_loop.values()), per_loop
    for n in names:                                          # the table shows every loop
        assert any(line.startswith(n) for line in seen["table"].splitlines()), seen["table"]
        # Logged per loop: accepted, after any refusals while that controller reported
        # BAD (cli_fixtures.setpoint asks again then).
        logged = [(r["status"], r["category"], r["reason"]) for r in seen["requests"][n]]
        assert logged[-1][0] == "accepted" and all(
            c == "controller_busy" and "BAD" in why for _, c, why in logged[:-1]), logged
    code, text_down = seen["down"]
    assert code == 0 and "killed" not in text_down, text_down   # stopped by SIGTERM
    assert not [s for s, p in seen["pids"].items() if _alive(p)]     # no orphans
    assert not list((tmp_path / "state" / "pids").glob("*.pid"))     # no stale pid files


def test_a_per_loop_site_runs_one_process_per_service_and_loop(tmp_path):
    text, names = _site_text(1, 1, processes="per-loop")
    seen = _run_site(tmp_path, text, names, {"TIC01": 72.0, "FIC01": 0.6})
    assert set(seen["pids"]) == {"router"} | {f"{s}-{n}" for s in sitefile.SERVICES
                                              for n in names}
    assert {r["loop"] for r in seen["listed"] if r.get("fit") == "accepted"} == set(names)
    assert seen["down"][0] == 0
    assert not [s for s, p in seen["pids"].items() if _alive(p)]


def test_a_site_behind_the_acl_router_works_for_the_right_identities_only(tmp_path):
    """``ddc up --users``: the router authenticates every client and applies the site ACL;
    the services and the operator commands use their roles; the operator's own identity
    cannot put a set point past the supervisor."""
    from schemas import codec, keys
    from runtime.acl import read_auth_file
    from runtime.session import Settings, open_session

    text, names = _site_text(1, 1)
    cfg = tmp_path / "site.toml"
    cfg.write_text(text.replace("speed = 50", "speed = 20"))
    state = tmp_path / "state"
    users = ROOT / "deploy" / "zenoh" / "users.txt"
    code, out, err = ddc("up", "--config", str(cfg), "--state", str(state), "--users", str(users))
    assert code == 0, out + err
    try:
        info = json.loads((state / "site.json").read_text())
        with pytest.raises(Exception):              # no credentials: no connection at all
            open_session(Settings("client", connect=[info["endpoint"]])).close()
        setpoint(state, 0.6, "--loop", "FIC01")
        user, password = read_auth_file(info["auth_file"])
        zs = open_session(Settings("client", connect=[info["endpoint"]], user=user,
                                   password=password))
        try:                                         # straight to the controller: denied
            zs.put(keys.setpoint("FIC01"), codec.encode("setpoint", {
                "loop": "FIC01", "seq": 2**52, "r": 0.7, "source": "intruder"}))
            time.sleep(2.0)
        finally:
            zs.close()
        code, out, err = ddc("status", "--state", str(state), "--json")
        assert code == 0, out + err
        st = {r["loop"]: r for r in json.loads(out)["loops"]}
        c = st["FIC01"]["controller_status"]
        assert c["counters"]["setpoints_received"] == 1 and c["sp"] == pytest.approx(0.6)
        # The ACL lets the supervisor publish its status, and it saw one set point only.
        assert st["FIC01"]["supervisor_status"]["counters"]["published"] == 1
    finally:
        ddc("down", "--state", str(state))


def test_per_loop_identities_keep_one_loops_plant_off_another_loops_keys(tmp_path):
    """``ddc up --users --acl-per-loop`` on a per-loop site: every loop process runs as
    ``role-LOOP``; the site works, and TIC01's plant identity cannot publish a PV sample
    on FIC01 (the router drops it: a reader of FIC01's PV never sees it)."""
    from schemas import codec, keys
    from runtime.acl import read_auth_file, usernames
    from runtime.session import Settings, open_session

    text, names = _site_text(1, 1, processes="per-loop")
    cfg = tmp_path / "site.toml"
    cfg.write_text(text.replace("speed = 50", "speed = 20"))
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:pw-{u}-TEST\n" for u in usernames(names, per_loop=True)))
    state = tmp_path / "state"
    code, out, err = ddc("up", "--config", str(cfg), "--state", str(state), "--users",
                         str(users), "--acl-per-loop", timeout=180)
    assert code == 0, out + err
    try:
        info = json.loads((state / "site.json").read_text())
        assert "--acl-per-loop" in info["commands"]["router"]
        assert any(str(state / "auth" / "plant-FIC01.auth") in a
                   for a in info["commands"]["plant-FIC01"])
        setpoint(state, 0.6, "--loop", "FIC01")

        def session_of(name):
            user, password = read_auth_file(str(state / "auth" / f"{name}.auth"))
            return open_session(Settings("client", connect=[info["endpoint"]], user=user,
                                         password=password))
        seen = []
        reader = session_of("operator")
        sub = reader.declare_subscriber(keys.pv("FIC01"), lambda s: seen.append(
            codec.decode("pv_sample", s.payload.to_bytes())))
        intruder = session_of("plant-TIC01")
        try:
            time.sleep(1.0)
            for _ in range(5):
                intruder.put(keys.pv("FIC01"), codec.encode("pv_sample", {
                    "loop": "FIC01", "seq": 2**52, "t": 1e6, "pv": 99.0}))
                time.sleep(0.2)
            time.sleep(1.0)
        finally:
            intruder.close()
            sub.undeclare()
            reader.close()
        assert seen, "the operator reads FIC01's samples"
        assert not [m for m in seen if m["seq"] == 2**52], "another loop's plant got through"
    finally:
        ddc("down", "--state", str(state))


def test_acl_per_loop_is_refused_where_it_cannot_hold(tmp_path):
    text, _ = _site_text(1, 1)                       # shared: one process, many loops
    cfg = tmp_path / "site.toml"
    cfg.write_text(text)
    users = ROOT / "deploy" / "zenoh" / "users.txt"
    code, out, err = ddc("up", "--config", str(cfg), "--state", str(tmp_path / "s"),
                         "--users", str(users), "--acl-per-loop")
    assert code != 0 and "per-loop" in err and len(err.strip().splitlines()) == 1, err
    code, out, err = ddc("up", "--config", str(cfg), "--state", str(tmp_path / "s"),
                         "--acl-per-loop")
    assert code != 0 and "--users" in err, err
    cfg.write_text(_site_text(1, 1, processes="per-loop")[0])
    code, out, err = ddc("up", "--config", str(cfg), "--state", str(tmp_path / "s"),
                         "--users", str(users), "--acl-per-loop")       # no plant-TIC01
    assert code != 0 and "plant-TIC01" in err, err
    assert not list((tmp_path / "s" / "pids").glob("*.pid"))


def test_a_hosting_process_starts_each_loop_when_its_plant_answers_and_waits_for_the_rest(
        router, services, client, tmp_path):
    """A controller (and supervisor) host of two loops whose second plant is missing:
    the first loop runs at once, the host keeps waiting (no exit after the describe
    timeout), and the second loop starts when its plant appears; SIGTERM ends it all."""
    from zenoh_fixtures import wait_for
    from ddc.sitecmd import alive_by_loop

    f = tmp_path / "site.toml"
    f.write_text('[site]\nclock = "realtime"\nspeed = 20\n[defaults]\nplant = "second-order"\n'
                 'dt = 0.5\nmodel = "1.3,28,0.3,0.2"\n[[loop]]\nname = "A"\n[[loop]]\nname = "B"\n')
    z = router.client_args
    plant_a = services.start("-m", "plant_sim", "--site", str(f), "--loops", "A", *z, name="plantA")
    ctl = services.start("-m", "controller", "--site", str(f), "--describe-timeout", "1",
                         "--runs", str(tmp_path / "runs"), *z, name="controller")
    sup = services.start("-m", "supervisor", "--site", str(f), "--describe-timeout", "1", *z,
                         name="supervisor")
    alive = lambda: alive_by_loop(client, ["A", "B"], timeout=0.5)   # noqa: E731
    wait_for(lambda: {"controller", "supervisor"} <= alive()["A"], 30, what="loop A up")
    time.sleep(2.5)                                   # > the describe timeout
    assert ctl.poll() is None and sup.poll() is None, services.log(ctl)
    assert not alive()["B"] & {"controller", "supervisor"}
    assert "still waiting" in services.log(ctl)
    plant_b = services.start("-m", "plant_sim", "--site", str(f), "--loops", "B", *z, name="plantB")
    wait_for(lambda: {"plant", "controller", "supervisor"} <= alive()["B"], 30, what="loop B up")
    for p in (sup, ctl, plant_a, plant_b):
        assert services.stop(p) == 0, services.log(p)


@pytest.mark.parametrize("extra, words", [
    ('prices = [[0, 0.8, 0.0003]]', "needs --optimizer"),
    ('schedule = [[10, 72.0]]\noptimizer = "reactor"', "not both"),
    ('overrides = {bogus = 1}', "bogus"),
    ('mv_limits = [0.5, 2.5]', "outside the plant's MV range"),
    ('failsafe = 3.0', "outside the MV limits"),
    ('identify = false', "needs a model"),
    ('switch_timing = "late"', "switch-timing"),
])
def test_check_site_catches_what_only_a_running_service_would(extra, words):
    from ddc.common import CliError
    from ddc.up import check_site

    text = f'[[loop]]\nname = "A"\nplant = "water-tank"\n{extra}\n'
    with pytest.raises((CliError, sitefile.SiteError), match=words):
        check_site(sitefile.parse(text, "s.toml"))


def test_a_loop_named_twice_or_group_with_loops_is_a_usage_error(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('[[loop]]\nname = "A"\nplant = "water-tank"\n')
    for extra, words in ((["--loops", "A,A"], "named twice"),
                         (["--loops", "A", "--group", "main"], "not allowed with")):
        p = subprocess.run([sys.executable, "-m", "plant_sim", "--site", str(f), *extra],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert p.returncode == 2 and words in p.stderr, p.stderr
