"""Access control over real Zenoh on loopback: ``python -m runtime.router --acl loop1
--users deploy/zenoh/users.txt`` (user/password authentication and the site ACL of
:mod:`runtime.acl`), clients authenticated as the site's identities.

A write from the wrong identity must reach nobody (the test's own subscriber, or a real
service's rejected counters), and the right one must still arrive.  Every check that
something does *not* arrive is bracketed by a write that must arrive, sent after it on the
same router, so "nothing" is never just "not yet".
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from runtime import acl, session
from schemas import codec, keys
from runtime.session import Settings, open_session
from runtime import router as router_cli
from zenoh_fixtures import ROOT, Services, free_port, wait_for

LOOP = "loop1"
DEPLOY = os.path.join(ROOT, "deploy", "zenoh")
USERS_FILE = os.path.join(DEPLOY, "users.txt")
USERS = acl.read_users(USERS_FILE)


# -- the pure parts -----------------------------------------------------------------------

def _zenoh_json(section: dict) -> dict:
    """``section`` as Zenoh reads it back (so two spellings compare equal)."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("access_control", json.dumps(section))
    return json.loads(cfg.get_json("access_control"))


def test_example_router_config_is_the_acl_of_loop1_and_users_cover_it():
    import zenoh

    cfg = zenoh.Config.from_file(os.path.join(DEPLOY, "router-acl.json5"))
    assert json.loads(cfg.get_json("access_control")) == _zenoh_json(acl.acl_config([LOOP]))
    assert json.loads(cfg.get_json("transport/auth/usrpwd/dictionary_file")) == \
        "deploy/zenoh/users.txt"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert list(USERS) == list(acl.ROLES) and acl.missing_users(USERS, [LOOP]) == []
    assert all("EXAMPLE" in pw for pw in USERS.values())     # nobody mistakes them


def test_acl_config_writes_by_identity_and_per_loop_identities():
    cfg = acl.acl_config(["a", "b"], per_loop=True)
    assert cfg["default_permission"] == "deny" and cfg["enabled"] is True
    rules = {r["id"]: r for r in cfg["rules"]}
    assert rules["plant-a/put"]["key_exprs"] == [keys.pv("a"), keys.plant_status("a")]
    assert rules["supervisor-b/put"]["key_exprs"] == [keys.setpoint("b"),
                                                     keys.supervisor_status("b")]
    assert rules["operator/query"]["key_exprs"] == [keys.supervisor_request("a"),
                                                   keys.supervisor_request("b")]
    # Every write rule is an ingress allow, and only the supervisor may put set points.
    writers = {k for r in cfg["rules"] if "put" in r["messages"] and r["flows"] == ["ingress"]
               for k in r["key_exprs"]}
    assert keys.setpoint("a") in writers
    setters = [r["id"] for r in cfg["rules"] if r["flows"] == ["ingress"]
               and "put" in r["messages"] and keys.setpoint("a") in r["key_exprs"]]
    assert setters == ["supervisor-a/put"]
    subjects = {s["id"]: s["usernames"] for s in cfg["subjects"]}
    assert subjects["site"] == acl.usernames(["a", "b"], True)
    assert "plant-b" in subjects and "plant" not in subjects
    for bad in ([], ["a", "a"], ["a/b"], ["*"]):
        with pytest.raises(ValueError):
            acl.acl_config(bad)


def test_users_files_read_as_zenoh_reads_them():
    assert acl.parse_users("a:b\n\n c : d:e \n") == {"a": "b", "c": "d:e"}
    for bad in ("# comment\na:b\n", "a\n", "a:\n", ":b\n", "a:b\na:c\n"):
        with pytest.raises(ValueError):
            acl.parse_users(bad)
    for user, pw in (("a:b", "x"), ("", "x"), ("a", ""), (" a", "x"), ("a", "x\ny")):
        with pytest.raises(ValueError):
            acl.check_credential(user, pw)


def _args(argv):
    p = argparse.ArgumentParser()
    session.add_arguments(p, role="connect")
    return p.parse_args(argv)


def test_session_user_password_and_auth_file(tmp_path):
    s = session.settings_from_args(_args(["--zmode", "client", "--user", "plant",
                                          "--password", "pw"]))
    assert (s.user, s.password) == ("plant", "pw") and "pw" not in repr(s)
    cfg = session.make_config(s)
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "plant"
    assert json.loads(cfg.get_json("transport/auth/usrpwd/password")) == "pw"
    f = tmp_path / "auth"
    f.write_text("controller:secret\n")
    s = session.settings_from_args(_args(["--auth-file", str(f)]))
    assert (s.user, s.password, s.connect) == ("controller", "secret",
                                               [session.DEFAULT_ENDPOINT])
    # No credentials: nothing written, exactly as before.
    cfg = session.make_config(session.settings_from_args(_args([])))
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) is None
    for argv in (["--user", "plant"], ["--password", "pw"],
                 ["--auth-file", str(f), "--user", "x", "--password", "y"],
                 ["--auth-file", str(tmp_path / "missing")],
                 ["--zenoh-config", str(tmp_path / "missing.json5")]):
        with pytest.raises(ValueError):
            session.settings_from_args(_args(argv))


def test_router_options(tmp_path):
    def parse(*argv):
        return router_cli.settings_from_args(router_cli.build_parser().parse_args(argv))

    s, notes = parse("--acl", LOOP, "--users", USERS_FILE)
    assert s.mode == "router" and s.listen == [session.DEFAULT_ENDPOINT] and not s.config_file
    assert s.extra["access_control"] == acl.acl_config([LOOP])
    assert s.extra["transport/auth/usrpwd/dictionary_file"] == USERS_FILE
    _, notes = parse("--acl", "loop1,loop2", "--acl-per-loop", "--users", USERS_FILE)
    assert "no password for plant-loop1" in notes
    # The example file: its endpoints unless --listen is given; its ACL and dictionary.
    s, _ = parse("--config", os.path.join(DEPLOY, "router-acl.json5"))
    assert s.listen == ["tcp/127.0.0.1:7447"] and s.extra == {}
    assert json.loads(session.make_config(s).get_json("access_control"))["enabled"] is True
    s, _ = parse("--config", os.path.join(DEPLOY, "router-acl.json5"),
                    "--listen", "tcp/127.0.0.1:1")
    assert s.listen == ["tcp/127.0.0.1:1"]
    for argv in (["--acl", LOOP], ["--acl-per-loop"], ["--config", str(tmp_path / "no.json5")],
                 ["--users", str(tmp_path / "none")]):
        with pytest.raises(ValueError):
            parse(*argv)
    r = subprocess.run([sys.executable, "-m", "runtime.router", "--acl", LOOP],
                       cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--users" in r.stderr


# -- over real Zenoh ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    """``python -m runtime.router`` with auth and the ACL of loop1, on a free port."""
    services = Services(tmp_path_factory.mktemp("acl"))
    try:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        p = services.start("-m", "runtime.router", "--listen", endpoint, "--acl", LOOP,
                           "--users", USERS_FILE, name="router")
        wait_for(lambda: p.poll() is not None or "router: listening" in services.log(p),
                 timeout=15, what="the router")
        assert p.poll() is None, services.log(p)
        yield endpoint, services
    finally:
        services.close()


class Clients:
    """Client sessions of one test, one per identity; all closed at the end."""

    def __init__(self, endpoint):
        self.endpoint, self.open = endpoint, []

    def __call__(self, user, password=None):
        zs = open_session(Settings("client", connect=[self.endpoint], user=user,
                                   password=USERS[user] if password is None else password))
        self.open.append(zs)
        return zs

    def close(self):
        for zs in self.open:
            zs.close()


@pytest.fixture
def as_user(acl_router):
    c = Clients(acl_router[0])
    try:
        yield c
    finally:
        c.close()


class Inbox:
    """Payloads received by ``zs`` on ``key``."""

    def __init__(self, zs, key):
        self.got = []
        self.sub = zs.declare_subscriber(key, lambda s: self.got.append(s.payload.to_bytes()))

    def ready(self, writer, key):
        """Wait until ``writer``'s puts on ``key`` arrive (declarations have propagated)."""
        wait_for(lambda: writer.put(key, b"ready") or b"ready" in self.got, timeout=10,
                 what=f"a first put on {key}")
        # One writer, one subscriber: delivery is in order, so once this marker is in,
        # the rest of the ready burst is too (a fixed sleep could end before it).
        writer.put(key, b"ready-end")
        wait_for(lambda: b"ready-end" in self.got, timeout=10, what=f"the end of {key}'s burst")
        self.got.clear()


def only_the_right_writer_arrives(inbox, key, right, wrong):
    """Every ``wrong`` session puts first, then ``right``: only ``right``'s put arrives."""
    for i, zs in enumerate(wrong):
        zs.put(key, f"wrong-{i}".encode())
    right.put(key, b"right")
    wait_for(lambda: b"right" in inbox.got, timeout=5, what=f"the right put on {key}")
    time.sleep(0.2)
    assert inbox.got == [b"right"]


def test_only_the_supervisor_puts_setpoints(as_user):
    """(a) supervisor -> controller arrives; (b) operator, plant, controller: nothing."""
    sup, ctl = as_user("supervisor"), as_user("controller")
    inbox = Inbox(ctl, keys.setpoint(LOOP))
    inbox.ready(sup, keys.setpoint(LOOP))
    # Another controller session: a session's own subscribers get its own puts
    # locally, without the router (so without the ACL), which is no injection.
    only_the_right_writer_arrives(inbox, keys.setpoint(LOOP), sup,
                                  [as_user(u) for u in ("operator", "plant", "controller",
                                                        "recorder")])


def test_only_the_controller_puts_mv_and_only_the_plant_puts_pv(as_user):
    """(c) MV: a supervisor (or operator, plant) MV never reaches the plant; PV likewise."""
    plant, ctl, sup, op = (as_user(u) for u in ("plant", "controller", "supervisor", "operator"))
    mv = Inbox(plant, keys.mv(LOOP))
    mv.ready(ctl, keys.mv(LOOP))
    only_the_right_writer_arrives(mv, keys.mv(LOOP), ctl, [sup, op, as_user("plant")])
    pv = Inbox(ctl, keys.pv(LOOP))
    pv.ready(plant, keys.pv(LOOP))
    only_the_right_writer_arrives(pv, keys.pv(LOOP), plant, [sup, op, as_user("controller")])
    # Outside the ACL's loops nobody writes anything, the plant included.
    other = Inbox(ctl, keys.pv("loop2"))
    plant.put(keys.pv("loop2"), b"x")
    time.sleep(0.3)
    assert other.got == []


def test_wrong_or_missing_credentials_cannot_connect(acl_router, as_user):
    """(d) a wrong password, an unknown user, no credentials: no session at all."""
    endpoint = acl_router[0]
    for user, password in (("supervisor", "wrong"), ("intruder", "x"),
                           ("supervisor", USERS["operator"])):
        with pytest.raises(Exception, match="Unable to connect"):
            as_user(user, password)
    with pytest.raises(Exception, match="Unable to connect"):
        open_session(Settings("client", connect=[endpoint]))


def test_operator_queries_the_supervisor_and_nobody_else_answers(as_user):
    """(e) operator -> supervisor/request is answered by the supervisor only; the plant
    cannot ask; a plant queryable on the supervisor's key is never asked."""
    key = keys.supervisor_request(LOOP)
    sup, op, plant = as_user("supervisor"), as_user("operator"), as_user("plant")
    asked = []
    q_sup = sup.declare_queryable(key, lambda q: (asked.append("supervisor"),
                                                  q.reply(key, b"from-supervisor")))
    q_rogue = plant.declare_queryable(key, lambda q: (asked.append("plant"),
                                                      q.reply(key, b"from-plant")))

    def ask(zs, timeout=2.0):
        return [r.ok.payload.to_bytes() for r in zs.get(key, payload=b"{}", timeout=timeout)
                if r.ok is not None]

    assert wait_for(lambda: ask(op), timeout=10, what="the supervisor's reply") == \
        [b"from-supervisor"]
    assert "plant" not in asked
    asked.clear()
    # (Other sessions than the rogue's: a session reaches its own queryables locally.)
    assert ask(as_user("plant"), timeout=1.0) == []
    assert ask(as_user("controller"), timeout=1.0) == []
    assert asked == []
    # Anyone may ask the plant to describe itself; only the plant answers.
    dkey = keys.plant_describe(LOOP)
    q_desc = plant.declare_queryable(dkey, lambda q: q.reply(dkey, b"plant"))
    assert wait_for(lambda: [r.ok.payload.to_bytes() for r in sup.get(dkey, timeout=1.0)
                             if r.ok is not None], timeout=10, what="describe") == [b"plant"]
    for q in (q_sup, q_rogue, q_desc):
        q.undeclare()


# -- the example configurations, TLS and mTLS ---------------------------------------

def start_router(services, *argv):
    """``python -m runtime.router ARGV`` on a free port; its endpoint once listening."""
    p = services.start("-m", "runtime.router", *argv, name="router")
    wait_for(lambda: p.poll() is not None or "router: listening" in services.log(p),
             timeout=15, what="the router")
    assert p.poll() is None, services.log(p)
    return p


def setpoint_check(clients):
    """Through the router ``clients`` reach: supervisor's set point arrives, operator's not."""
    inbox = Inbox(clients("controller"), keys.setpoint(LOOP))
    sup = clients("supervisor")
    inbox.ready(sup, keys.setpoint(LOOP))
    only_the_right_writer_arrives(inbox, keys.setpoint(LOOP), sup, [clients("operator")])


def test_the_example_config_file_is_a_working_acl_router(tmp_path):
    """``--config deploy/zenoh/router-acl.json5`` (its port replaced by a free one)."""
    services, port = Services(tmp_path), free_port()
    clients = Clients(f"tcp/127.0.0.1:{port}")
    try:
        start_router(services, "--config", os.path.join(DEPLOY, "router-acl.json5"),
                     "--listen", clients.endpoint)
        setpoint_check(clients)
    finally:
        clients.close()
        services.close()


def test_print_config_is_zenohs_own_and_has_no_session_id():
    import zenoh

    r = subprocess.run([sys.executable, "-m", "runtime.router", "--acl", LOOP, "--users",
                        USERS_FILE, "--print-config"], cwd=ROOT, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert "id" not in json.loads(r.stdout)
    cfg = zenoh.Config.from_json5(r.stdout)
    assert json.loads(cfg.get_json("access_control")) == _zenoh_json(acl.acl_config([LOOP]))
    assert json.loads(cfg.get_json("mode")) == "router"


class TlsClients(Clients):
    """Clients over TLS, each with its own certificate (mTLS) and password."""

    def __init__(self, endpoint, certs, tmp_path):
        super().__init__(endpoint)
        self.certs, self.tmp = certs, tmp_path

    def config(self, user, ca=None, cert=True):
        """A client-tls.json5 for ``user``: the example's, with this test's files."""
        text = open(os.path.join(DEPLOY, "client-tls.json5")).read()
        text = text.replace("deploy/zenoh/certs/ca.pem", str(ca or self.certs / "ca.pem"))
        text = text.replace("deploy/zenoh/certs/plant", str(self.certs / user))
        if not cert:
            text = text.replace("enable_mtls: true", "enable_mtls: false")
        path = self.tmp / f"client-{user}-{len(self.open)}.json5"
        path.write_text(text)
        return str(path)

    def __call__(self, user, password=None, **kw):
        zs = open_session(Settings("client", connect=[self.endpoint], user=user,
                                   password=USERS[user] if password is None else password,
                                   config_file=self.config(user, **kw)))
        self.open.append(zs)
        return zs


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_tls_and_mtls_with_the_scripts_certificates(tmp_path):
    """make-certs.sh certificates, router-tls.json5 and client-tls.json5: the ACL holds
    over mTLS; no client certificate, or one from another CA, cannot connect."""
    certs, other = tmp_path / "certs", tmp_path / "other"
    for d, names in ((certs, []), (other, ["localhost", "plant"])):
        subprocess.run(["sh", os.path.join(DEPLOY, "make-certs.sh"), str(d), *names],
                       check=True, capture_output=True, timeout=60)
    assert oct((certs / "router-key.pem").stat().st_mode & 0o777) == "0o600"
    cfg = (tmp_path / "router-tls.json5")
    cfg.write_text(open(os.path.join(DEPLOY, "router-tls.json5")).read()
                   .replace("deploy/zenoh/certs/", f"{certs}/"))
    services, port = Services(tmp_path), free_port()
    clients = TlsClients(f"tls/localhost:{port}", certs, tmp_path)
    try:
        start_router(services, "--config", str(cfg), "--listen", f"tls/127.0.0.1:{port}",
                     "--acl", LOOP, "--users", USERS_FILE)
        setpoint_check(clients)
        for kw in ({"cert": False}, {"ca": other / "ca.pem"}):
            with pytest.raises(Exception, match="Unable to connect"):
                clients("plant", **kw)
        # A plain-TCP client cannot use the TLS endpoint.
        with pytest.raises(Exception, match="Unable to connect"):
            open_session(Settings("client", connect=[f"tcp/127.0.0.1:{port}"],
                                  user="plant", password=USERS["plant"]))
    finally:
        clients.close()
        services.close()


# -- the real services through the ACL router -----------------------------------------

def test_real_plant_controller_supervisor_run_through_the_acl_router(acl_router, as_user,
                                                                      tmp_path):
    """plant_sim, controller and supervisor, each with its own identity (--user/--password
    or --auth-file), run the lockstep loop through the ACL router; the operator's request
    starts a transient; set points, MVs and PVs from the wrong identities are never
    received (the services' rejected counters stay zero)."""
    endpoint, services = acl_router
    auth = tmp_path / "plant.auth"
    auth.write_text(f"plant:{USERS['plant']}\n")
    client = ["--zmode", "client", "--connect", endpoint]
    procs = [services.start("-m", "plant_sim", "--plant", "second-order", "--loop", LOOP,
                            "--mode", "lockstep", "--auth-file", str(auth), *client,
                            name="plant"),
             services.start("-m", "controller", "--loop", LOOP, "--runs", str(tmp_path / "runs"),
                            "--model", "1,20,0.5,0.1", "--user", "controller",
                            "--password", USERS["controller"], *client, name="controller"),
             services.start("-m", "supervisor", "--loop", LOOP, "--user", "supervisor",
                            "--password", USERS["supervisor"],
                            "--request-log", str(tmp_path / "requests.jsonl"), *client,
                            name="supervisor")]
    codes = []
    try:
        watch, op = as_user("recorder"), as_user("operator")
        seen = {k: [] for k in ("event", "status/controller", "status/plant", "pv", "mv",
                                "setpoint")}
        subs = [watch.declare_subscriber(f"ddc/{LOOP}/{k}",
                                         lambda s, k=k: seen[k].append(s.payload.to_bytes()))
                for k in seen]

        def ask(r, **kw):
            req = {"loop": LOOP, "r": r, "request_id": f"acl-{r}", "source": "test", **kw}
            for rep in op.get(keys.supervisor_request(LOOP), timeout=2.0,
                              payload=codec.encode("setpoint_request", req)):
                if rep.ok is not None:
                    return codec.decode("setpoint_reply", rep.ok.payload.to_bytes(), LOOP)
            return {"status": "no reply"}

        wait_for(lambda: any(p.poll() is not None for p in procs)
                 or ask(0.6, preview=True)["status"] == "previewed", timeout=25,
                 what="supervisor ready (plant described, controller status)")
        assert all(p.poll() is None for p in procs), [services.log(p) for p in procs]
        # Lockstep runs: PV samples only advance when the controller's MV arrives.
        n = len(seen["pv"])
        wait_for(lambda: len(seen["pv"]) > n + 5, timeout=10, what="the lockstep loop")

        # The wrong identities: valid messages and garbage, on set point, MV and PV.
        sp = codec.encode("setpoint", {"loop": LOOP, "seq": 10**6, "r": 0.9, "source": "x"})
        mv = codec.encode("mv_command", {"loop": LOOP, "seq": 0, "t": 0.0, "mv": 1.0})
        pv = codec.encode("pv_sample", {"loop": LOOP, "seq": 10**6, "t": 1e6, "pv": 9.0})
        # (Sessions of their own: the watcher would hear its own puts locally.)
        for key, payload, users in (
                (keys.setpoint(LOOP), sp, ("operator", "recorder", "plant", "controller")),
                (keys.mv(LOOP), mv, ("operator", "recorder", "supervisor", "plant")),
                (keys.pv(LOOP), pv, ("operator", "recorder", "supervisor", "controller"))):
            for user in users:
                zs = as_user(user)
                zs.put(key, payload)
                zs.put(key, b"rogue")

        # The right way: the operator asks, the supervisor validates and publishes.
        rep = ask(0.6)
        assert rep["status"] == "accepted", rep
        started = wait_for(lambda: [e for e in map(json.loads, seen["event"])
                                    if e["kind"] == "transient_started"], timeout=20,
                           what="transient_started")
        assert [e["r"] for e in started] == [0.6]
        # Each subscriber's callback runs on its own thread, so the set point can be
        # delivered to this watcher after the controller's event: wait for it too.
        setpoints = wait_for(lambda: [json.loads(s)["r"] for s in seen["setpoint"]],
                             timeout=5, what="the supervisor's set point")
        assert setpoints == [0.6]
        for kind, payload in (("pv", pv), ("mv", mv)):
            assert seen[kind] and b"rogue" not in seen[kind] and payload not in seen[kind]

        # Statuses published after all that: the controller received one set point (the
        # supervisor's) and rejected nothing; the plant rejected no MV payload.
        # (A status sent just before the set point arrived can still be queued on its
        # callback thread, so wait for one that has counted it.)
        n_plant = len(seen["status/plant"])
        ctl = wait_for(lambda: (lambda s: s if s["counters"]["setpoints_received"] else None)(
            json.loads(seen["status/controller"][-1])), timeout=10, what="a fresh status")
        wait_for(lambda: len(seen["status/plant"]) > n_plant, timeout=10, what="plant status")
        plant = json.loads(seen["status/plant"][-1])
        assert ctl["counters"]["setpoints_received"] == 1, ctl["counters"]
        assert all(v == 0 for k in ctl["rejected"].values() for v in k.values()), ctl["rejected"]
        assert all(v == 0 for v in plant["rejected"].values()), plant["rejected"]
        assert plant["mv_source"] == "controller"
        for s in subs:
            s.undeclare()
    finally:
        codes = [services.stop(p) for p in procs]
    assert codes == [0, 0, 0], [services.log(p) for p in procs]
