"""Several meshed routers (``ddc up --routers N``): kill -9 of any one is invisible to a
running loop (issue 12 item 3), and the issue's router-kill acceptance runs in real time.

The loop's own reports are the truth here: the controller's status counters (samples
answered, PV timeouts, transients aborted), the plant's status, the transient events and
the transient MCAP files read back by ``ddc log``.
"""
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from schemas import codec
from zenoh_fixtures import free_port, process_alive, wait_for

DDC = [sys.executable, "-m", "ddc"]
WT_MODEL = "12.09,151.8,0.5336,0.1627"      # method.md Eq 25: the water tank's linearisation
R0, R1 = 73.299, 71.0                       # the water tank's rest point, and the new set point


def ddc(*args, timeout=120):
    p = subprocess.run([*DDC, *args], capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


class Watcher:
    """The operator's view of loop ``loop1`` of a running site, over its own session to
    every router (``ddc.sitecmd.connect``): the latest controller and plant status
    (with the wall time each arrived) and every transient event."""

    def __init__(self, state) -> None:
        from ddc.sitecmd import connect

        self.info = json.loads((state / "site.json").read_text())
        self.session = connect(self.info)
        self.lock = threading.Lock()
        self.status: dict[str, tuple[float, dict]] = {}
        self.events: list[dict] = []
        self.subs = [self.session.declare_subscriber(f"ddc/loop1/status/{w}", self._status(w))
                     for w in ("controller", "plant")]
        self.subs.append(self.session.declare_subscriber("ddc/loop1/event", self._event))

    def _status(self, who):
        kind = f"{who}_status"

        def on(sample):
            msg = codec.decode(kind, sample.payload.to_bytes(), "loop1")
            with self.lock:
                self.status[who] = (time.monotonic(), msg)
        return on

    def _event(self, sample):
        msg = codec.decode("transient_event", sample.payload.to_bytes(), "loop1")
        with self.lock:
            self.events.append(msg)

    def latest(self, who: str, since: float = 0.0) -> dict | None:
        """The latest status of ``who`` if it arrived after ``since`` (monotonic s)."""
        with self.lock:
            at, msg = self.status.get(who, (0.0, None))
        return msg if at > since else None

    def counters(self) -> dict:
        return (self.latest("controller") or {}).get("counters", {})

    def kinds(self) -> list[str]:
        with self.lock:
            return [e["kind"] for e in self.events]

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def site(tmp_path):
    """``up(*flags)`` starts a water-tank site in its own state directory and returns
    (state, Watcher); everything is brought down at the end whatever happened."""
    state = tmp_path / "state"
    watchers = []

    def up(*flags):
        code, out, err = ddc("up", "--state", str(state), "--plant", "water-tank",
                             "--model", WT_MODEL, "--port", str(free_port()), *flags)
        assert code == 0, out + err
        watchers.append(Watcher(state))
        return state, watchers[-1]
    try:
        yield up
    finally:
        for w in watchers:
            w.close()
        if state.exists():
            ddc("down", "--state", str(state))


def kill9(state, name: str) -> int:
    """kill -9 of process ``name`` of the site; its pid once it is gone."""
    pid = int((state / "pids" / f"{name}.pid").read_text().split()[0])
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: not process_alive(pid), timeout=10, what=f"{name} to die")
    return pid


def setpoint(state, r: float) -> None:
    code, out, err = ddc("setpoint", "--state", str(state), str(r), timeout=60)
    assert code == 0 and out.startswith("accepted"), out + err


def transients(state) -> list[dict]:
    """``ddc log list --json`` rows of the site's transient files, each with the figures
    of ``ddc log show --json``."""
    code, out, err = ddc("log", "list", "--runs", str(state / "runs"), "--json")
    assert code == 0, out + err
    rows = json.loads(out)["transients"]
    for row in rows:
        code, out, err = ddc("log", "show", "--json", str(state / "runs" / row["file"]))
        assert code == 0, out + err
        row["show"] = json.loads(out)
    return rows


def regulating_at(w: Watcher, r: float) -> bool:
    c = w.latest("controller") or {}
    return c.get("mode") == "REGULATING" and c.get("sp") == pytest.approx(r)


@pytest.mark.parametrize("victim", ["router", "router-2"])
def test_two_routers_kill_9_of_either_and_the_lockstep_loop_goes_on(site, victim):
    state, w = site("--lockstep", "--routers", "2")
    info = w.info
    assert len(info["endpoints"]) == 2 and {"router", "router-2"} <= set(info["commands"])
    wait_for(lambda: w.counters().get("samples", 0) > 50, timeout=30,
             what="the controller answering samples")
    before = w.counters()
    t_kill = time.monotonic()
    kill9(state, victim)
    # The loop goes on: samples keep being answered, and the plant keeps reporting.
    wait_for(lambda: w.counters().get("samples", 0) > before["samples"] + 500, timeout=30,
             what="samples answered after the kill")
    wait_for(lambda: w.latest("plant", since=t_kill + 0.5), timeout=15,
             what="a plant status after the kill")
    # Invisible to the loop: no PV timeout (2 s) at the controller, no MV timeout at
    # the plant -- a round trip lost with the router is sent again at once.
    assert w.counters()["watchdog_trips"] == before["watchdog_trips"]
    assert (w.latest("plant") or {})["condition"] == "running"
    # A set point asked for after the kill goes through the other router to the end.
    setpoint(state, R1)
    wait_for(lambda: "transient_done" in w.kinds() and regulating_at(w, R1), timeout=60,
             what="the transient to the new set point to end")
    assert "transient_aborted" not in w.kinds()
    assert w.counters()["transients_aborted"] == 0


def test_realtime_kill_9_of_a_router_mid_transient_the_transient_completes(site):
    """Issue 12 acceptance, two routers: water tank at 20x, a 2.3 degF decrease, kill -9
    of the router every service uses 2 s of wall time into it: the transient completes
    with overshoot under 2 % of the change and none is aborted."""
    state, w = site("--speed", "20", "--routers", "2")
    wait_for(lambda: regulating_at(w, R0), timeout=30, what="regulation at the rest point")
    setpoint(state, R1)
    wait_for(lambda: "transient_started" in w.kinds(), timeout=15, what="transient_started")
    time.sleep(2.0)                                  # ~40 s of plant time: heater off
    assert "transient_done" not in w.kinds()         # the kill falls inside the transient
    kill9(state, "router")
    wait_for(lambda: "transient_done" in w.kinds() and regulating_at(w, R1), timeout=60,
             what="the transient to complete")
    assert "transient_aborted" not in w.kinds() and w.counters()["transients_aborted"] == 0
    def closed():
        done = [row for row in transients(state) if row.get("r") == pytest.approx(R1)]
        return done if done and done[0]["state"] != "writing" else None
    done = wait_for(closed, timeout=30, interval=0.5, what="the transient file closed")
    assert len(done) == 1 and done[0]["state"] == "complete", done
    show = done[0]["show"]
    assert show["aborted"] is None and show["finished"]
    assert show["metrics"]["overshoot_pct"] < 2.0, show["metrics"]


# -- the routers' command lines and ACL (no Zenoh) --------------------------------------

def test_n_routers_are_a_full_mesh_with_fixed_ids_and_the_acl_on_each():
    from ddc import routers

    eps = routers.endpoints(3, 7500, None, tls=False)
    assert eps == ["tcp/127.0.0.1:7500", "tcp/127.0.0.1:7501", "tcp/127.0.0.1:7502"]
    acl_args = ["--users", "/x/users.txt", "--acl", "loop1"]
    cmds = routers.commands(eps, acl_args, "/x/router.auth", None)
    assert list(cmds) == ["router", "router-2", "router-3"]
    def options(argv):          # after "-m runtime.router", flags apart
        words = [x for x in argv[2:] if x != "--mesh"]
        return dict(zip(words[::2], words[1::2]))
    opt = {n: options(a) for n, a in cmds.items()}
    ids = [opt[n]["--id"] for n in cmds]
    assert len(set(ids)) == 3 and all("--mesh" in a for a in cmds.values())
    for k, name in enumerate(cmds):
        o = opt[name]
        assert o["--name"] == name and o["--listen"] == eps[k]
        assert o.get("--connect", "") == ",".join(eps[:k])        # dials every one before
        assert o.get("--trust-ids", "") == ",".join(ids[:k])      # and names them by id
        assert o["--users"] == "/x/users.txt" and o["--auth-file"] == "/x/router.auth"
    # Over TLS the certificate names a router: no ids to trust; one router: no mesh.
    tls = routers.commands(routers.endpoints(2, 7500, None, tls=True), acl_args, None, "/t.json")
    assert "--trust-ids" not in tls["router-2"] and tls["router"][5] == "tls/127.0.0.1:7500"
    assert routers.commands(eps[:1], [], None, None) == {
        "router": ["-m", "runtime.router", "--name", "router", "--listen", eps[0]]}
    # The site file's connect is the first router's endpoint; its protocol must fit.
    assert routers.endpoints(2, None, "tcp/10.0.0.5:7447", False) == [
        "tcp/10.0.0.5:7447", "tcp/10.0.0.5:7448"]
    with pytest.raises(routers.CliError, match="TLS"):
        routers.endpoints(2, None, "tcp/10.0.0.5:7447", True)


def test_a_meshed_routers_acl_lets_the_other_routers_relay_and_nobody_else():
    from runtime import acl
    from runtime.router import build_parser, settings_from_args

    def parse(*argv):
        return settings_from_args(build_parser().parse_args(
            ["--users", "deploy/zenoh/users.txt", "--acl", "loop1", *argv]))[0]
    alone = parse()
    assert alone.extra["access_control"] == acl.acl_config(["loop1"])   # as before
    meshed = parse("--mesh", "--connect", "tcp/127.0.0.1:7500", "--trust-ids", "a1b2",
                   "--id", "c3d4")
    cfg = meshed.extra["access_control"]
    assert meshed.extra["id"] == "c3d4" and meshed.connect == ["tcp/127.0.0.1:7500"]
    subjects = {s["id"]: s for s in cfg["subjects"]}
    assert subjects["routers-1"] == {"id": "routers-1", "usernames": ["router"]}
    assert subjects["routers-2"] == {"id": "routers-2", "zids": ["a1b2"]}
    relay = next(r for r in cfg["rules"] if r["id"] == "router/relay")
    assert "delete" not in relay["messages"] and set(relay["flows"]) == {"ingress", "egress"}
    policy = next(p for p in cfg["policies"] if p["id"] == "routers")
    assert policy == {"id": "routers", "rules": ["router/relay"],
                      "subjects": ["routers-1", "routers-2"]}
    # No role's identity is a router: the site's users keep exactly their own rights.
    assert "router" not in acl.usernames(["loop1"])
    tls = parse("--mesh", "--listen", "tls/127.0.0.1:7501").extra["access_control"]
    assert [s for s in tls["subjects"] if s["id"].startswith("routers")] == [
        {"id": "routers-1", "cert_common_names": ["router"]}]
    for argv, words in ((["--trust-ids", "a1"], "--mesh"), (["--mesh", "--trust-ids", "0a"], "hex")):
        code, out, err = _router_cli(*argv)
        assert code == 2 and words in err and "Traceback" not in err, err


def _router_cli(*argv):
    p = subprocess.run([sys.executable, "-m", "runtime.router", "--users",
                        "deploy/zenoh/users.txt", "--acl", "loop1", *argv, "--print-config"],
                       capture_output=True, text=True, timeout=60)
    return p.returncode, p.stdout, p.stderr


@pytest.mark.parametrize("text, words", [
    ("routers = 0", "routers must be a whole number"),
    ("routers = 1.5", "routers must be a whole number"),
    ("tls = 1", "tls must be true or false"),
])
def test_site_file_routers_and_tls_keys(text, words):
    from runtime import sitefile

    body = '\n[[loop]]\nname = "a"\nplant = "water-tank"\n'
    site = sitefile.parse("[site]\nrouters = 3\ntls = true\n" + body, "s.toml")
    assert (site.routers, site.tls) == (3, True)
    assert (sitefile.parse(body).routers, sitefile.parse(body).tls) == (1, False)
    with pytest.raises(sitefile.SiteError, match=words):
        sitefile.parse(f"[site]\n{text}\n" + body, "s.toml")


def test_ddc_up_refuses_a_bad_router_count_in_one_line(tmp_path):
    code, out, err = ddc("up", "--state", str(tmp_path / "s"), "--routers", "0")
    assert code == 2 and "1 to 16 routers" in err and "Traceback" not in err, err
