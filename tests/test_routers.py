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
from cli_fixtures import ddc, setpoint
from zenoh_fixtures import free_port, process_alive, wait_for

WT_MODEL = "12.09,151.8,0.5336,0.1627"      # method.md Eq 25: the water tank's linearisation
R0, R1 = 73.299, 71.0                       # the water tank's rest point, and the new set point


class Watcher:
    """The operator's view of loop ``loop1`` of a running site, over its own session to
    every router (``ddc.sitecmd.connect``): the latest controller and plant status
    (with the wall time each arrived) and every transient event."""

    def __init__(self, state, pv: bool = False) -> None:
        from ddc.sitecmd import connect

        self.info = json.loads((state / "site.json").read_text())
        self.session = connect(self.info)
        self.lock = threading.Lock()
        self.status: dict[str, tuple[float, dict]] = {}
        self.events: list[dict] = []
        self.pv: list[tuple[float, float]] = []      #: (plant t, PV) with ``pv``
        self.subs = [self.session.declare_subscriber(f"ddc/loop1/status/{w}", self._status(w))
                     for w in ("controller", "plant")]
        self.subs.append(self.session.declare_subscriber("ddc/loop1/event", self._event))
        if pv:
            self.subs.append(self.session.declare_subscriber("ddc/loop1/pv", self.on_pv))

    def on_pv(self, sample):
        msg = codec.decode("pv_sample", sample.payload.to_bytes(), "loop1")
        with self.lock:
            self.pv.append((msg["t"], msg["pv"]))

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

    def up(*flags, pv=False):
        code, out, err = ddc("up", "--state", str(state), "--plant", "water-tank",
                             "--model", WT_MODEL, "--port", str(free_port()), *flags)
        assert code == 0, out + err
        watchers.append(Watcher(state, pv))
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
    assert code == 2 and "router count 1-16" in err and "Traceback" not in err, err


# -- the one-router acceptance ----------------------------------------------------
#
# ISSUE 12 ACCEPTANCE, ONE ROUTER.  It rests on the plant's fallback MV (issue 12 item 1)
# and on the controller aborting a transient across a gap (item 2).  With the fallback
# mf alone (3e240d8, f60c0ff): aborted, back at r 775 s after the kill (limit 1099 s),
# but the PV 20.3 % of the change beyond r (limit 5 %) -- the plant itself: the
# simulated water tank from rest, 50 s of heater off (40 s of transient + the 0.5 s wall
# MV timeout at 20x) then mf, bottoms at 70.5341 degF, the value observed here.  With
# the controller's safe fallback on a bang (controller/fallback.py, in the working tree
# at 00:10): fallback MV 1.02771 held, 0.003 % beyond r, back at r 552 s after the kill,
# aborted.  So it fails without that safe fallback (on the excursion, figures in the
# message).

OBSERVER = "b5e7e0"                  # the Zenoh id of the test's observer below


def _observer_router(endpoint: str):
    """A stand-in router on the dead router's endpoint that lets the test watch the plant
    through the outage and nothing else through: the plant's PV and status reach the
    observer (Zenoh id :data:`OBSERVER`) only; no MV, set point, query or token passes,
    so the loop is cut as if no router ran (its clients link to this one and get
    nothing)."""
    from runtime.session import SessionError, Settings, open_session

    plant = ["ddc/loop1/pv", "ddc/loop1/status/plant"]
    rules = [
        {"id": "plant-in", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": plant},
        {"id": "interest-out", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber"], "key_exprs": plant},
        {"id": "to-observer", "permission": "allow", "flows": ["egress"], "messages": ["put"],
         "key_exprs": plant},
        {"id": "observer-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": plant}]
    cfg = {"enabled": True, "default_permission": "deny", "rules": rules,
           "subjects": [{"id": "anyone"}, {"id": "observer", "zids": [OBSERVER]}],
           "policies": [{"id": "anyone", "rules": ["plant-in", "interest-out"],
                         "subjects": ["anyone"]},
                        {"id": "observer", "rules": ["to-observer", "observer-in"],
                         "subjects": ["observer"]}]}
    settings = Settings("router", listen=[endpoint], extra={"access_control": cfg})

    def bound():                     # the dead router's port is free again within ~0.5 s
        try:
            return open_session(settings)
        except SessionError:
            return None
    return wait_for(bound, timeout=10, interval=0.1, what="the dead router's port")


def _open_loop_settling(mf: float) -> float:
    """2 % settling of the fallback step on its own: the simulated water tank from rest
    at R0 with the MV stepped to ``mf`` and held, plant s."""
    from plant_sim.bound import settling
    from plant_sim.catalog import make_plant

    p = make_plant("water-tank")
    t, pv = [0.0], [p.pv]
    while p.t < 5000.0:
        p.step(1.0, mf)
        t.append(p.t)
        pv.append(p.pv)
    return settling(t, pv, R0, R1)


def test_one_router_killed_for_20_s_mid_transient_the_plant_falls_back_and_the_loop_recovers(
        site):
    """Issue 12 acceptance (the scenario of the issue): water tank at 20x, ddc setpoint 71,
    kill -9 of the only router 2 s into the transient, started again with its recorded
    command line (``ddc restart router``) 20 s of wall time later.  The PV never goes
    beyond the new set point by more than 5 % of the change, the transient is reported
    aborted, and the loop is back at the set point (2 % band, for good) within 1.5x the
    open-loop 2 % settling of the fallback step, counted from the kill."""
    from plant_sim.bound import settling
    from plant_sim.catalog import make_plant
    from runtime.session import Settings, open_session

    state, w = site("--speed", "20", pv=True)
    wait_for(lambda: regulating_at(w, R0), timeout=30, what="regulation at the rest point")
    setpoint(state, R1)
    wait_for(lambda: "transient_started" in w.kinds(), timeout=15, what="transient_started")
    time.sleep(2.0)
    kill9(state, "router")
    t_kill = w.pv[-1][0]                        # plant time of the last PV before the kill
    stand_in = _observer_router(w.info["endpoint"])
    seen = Watcher.__new__(Watcher)             # the observer: PV and plant status only
    seen.lock, seen.pv, plant = threading.Lock(), [], []

    def on_plant(sample):
        msg = codec.decode("plant_status", sample.payload.to_bytes(), "loop1")
        plant.append((msg["mv_source"], msg["mv"]))
    obs = open_session(Settings("client", connect=[w.info["endpoint"]],
                                extra={"id": OBSERVER}))
    try:
        obs.declare_subscriber("ddc/loop1/pv", seen.on_pv)
        obs.declare_subscriber("ddc/loop1/status/plant", on_plant)
        time.sleep(20.0)
    finally:
        obs.close()
        stand_in.close()
    code, out, err = ddc("restart", "--state", str(state), "router", timeout=60)
    assert code == 0, out + err
    # Through the outage the plant applied the controller's fallback MV.
    assert plant and plant[-1][0] == "fallback", plant
    held = sorted({round(mv, 5) for source, mv in plant if source == "fallback"})
    # The abort falls in the outage (its event went nowhere): the controller counts it.
    wait_for(lambda: w.counters().get("transients_aborted", 0) >= 1, timeout=30,
             what="the transient reported aborted")
    mf = make_plant("water-tank").steady_mv(R1)         # the plan's final MV, exactly
    limit = 1.5 * _open_loop_settling(mf)
    band = 0.02 * (R0 - R1)

    def settled():                   # in the band for the last 100 s of plant time, or late
        with w.lock:
            t_end = w.pv[-1][0] if w.pv else 0.0
            recent = [v for t, v in w.pv if t >= t_end - 100.0]
        return t_end > t_kill + limit or (
            regulating_at(w, R1) and t_end > t_kill + 100.0
            and all(abs(v - R1) <= band for v in recent))
    wait_for(settled, timeout=limit / 20 + 60, interval=0.5, what="the loop back at r")
    with w.lock:
        pv = sorted(set(w.pv) | set(seen.pv))
    after = [(t, v) for t, v in pv if t >= t_kill]
    watched = [t for t, _ in after if t <= t_kill + 400.0]
    # The outage was watched: no hole beyond the clients' reconnection (a few samples;
    # up to 4 s of wall at 20x on a loaded host, of the outage's 20 s).
    assert max(b - a for a, b in zip(watched, watched[1:])) < 80.0, "outage not observed"
    beyond = (R1 - min(v for _, v in after)) / (R0 - R1) * 100.0
    back = settling([t - t_kill for t, _ in after], [v for _, v in after], R0, R1)
    files = [row for row in transients(state) if row.get("r") == pytest.approx(R1)]
    aborted = bool(files) and bool(files[0]["show"]["aborted"])
    figures = (f"PV beyond r by {beyond:.3g} % of the change (limit 5); back at r {back:.4g} s "
               f"after the kill (limit {limit:.4g} = 1.5 x {limit / 1.5:.4g} s open loop at "
               f"mf {mf:.5g}); fallback MV held {held}; transient file aborted: {aborted}")
    print(figures)
    assert beyond <= 5.0 and back <= limit and aborted, figures


def test_the_acl_holds_on_every_router_and_identities_reach_across_the_mesh(site):
    """``ddc up --routers 2 --users``: on the second router (the services use the first)
    a wrong password is refused, the operator's own put of a set point reaches no one,
    and the operator's request to the supervisor goes through the mesh and is applied."""
    from runtime.acl import read_auth_file
    from runtime.session import SessionError, Settings, open_session

    state, w = site("--lockstep", "--routers", "2", "--users", "deploy/zenoh/users.txt")
    second = [w.info["endpoints"][1]]
    user, password = read_auth_file(str(state / "auth" / "operator.auth"))
    with pytest.raises(SessionError):
        open_session(Settings("client", connect=second, user=user, password=password + "x"))
    op = open_session(Settings("client", connect=second, user=user, password=password))
    try:
        wait_for(lambda: w.counters().get("samples", 0) > 10, timeout=30, what="samples")
        before = w.counters()["setpoints_received"]
        op.put("ddc/loop1/setpoint", json.dumps({"loop": "loop1", "seq": 1, "r": 72.0}))
        time.sleep(1.0)
        assert w.counters()["setpoints_received"] == before        # denied at router-2
        # The operator's request, from router-2 to the supervisor on the first router.
        from ddc.setpoint import request
        rep = request(op, "loop1", R1, timeout=10.0)
        assert rep["status"] == "accepted", rep
    finally:
        op.close()
    wait_for(lambda: regulating_at(w, R1) and "transient_done" in w.kinds(), timeout=60,
             what="the operator's set point applied")
