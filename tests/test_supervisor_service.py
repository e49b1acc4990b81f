"""The supervisor service (python -m supervisor) over real Zenoh on loopback.

The plant and the controller are played by the test's own client session: a describe
queryable answering a valid plant_description, and publishers of controller_status,
model_update and pv_sample.  The supervisor's set points are collected from
ddc/<loop>/setpoint.
"""
import json
import signal
import time

import pytest

from controller.models import SOPDT
from controller.switching import switching_times
from schemas import codec, keys
from zenoh_fixtures import client, router, services, wait_for  # noqa: F401

MODEL = SOPDT(1.0, 20.0, 0.5, 0.1)


def _zeros(node):
    """Zero counters for an object schema of integer counters (the status's
    ``rejected``), built from the schema so the fake follows the controller's contract."""
    return {k: _zeros(v) if v.get("type") == "object" else 0
            for k, v in node.get("properties", {}).items()}


REJECTED = _zeros(codec.schema("controller_status")["properties"]["rejected"])


class Operator:
    """Sends setpoint_requests to the supervisor of ``loop`` and counts them."""

    def __init__(self, session, loop):
        self.session, self.loop, self.requests = session, loop, 0

    def request(self, payload=None, loop=None, count=True, timeout=5.0):
        """Replies (decoded dicts) to one query; ``payload`` dict, bytes or None."""
        if isinstance(payload, dict):
            payload = json.dumps({"loop": self.loop, **payload})
        self.requests += count
        key = keys.supervisor_request(loop or self.loop)
        kw = {} if payload is None else {"payload": payload}
        return [codec.decode("setpoint_reply", r.ok.payload.to_bytes(), self.loop)
                for r in self.session.get(key, timeout=timeout, **kw) if r.ok is not None]

    def ask(self, r, **fields):
        replies = self.request({"r": r, **fields})
        assert len(replies) == 1, replies
        return replies[0]

    def sync(self, t):
        """Wait until the supervisor has seen plant time ``t`` (preview requests)."""
        wait_for(lambda: self.ask(0.5, preview=True).get("t") == t, timeout=10,
                 what=f"supervisor at plant time {t}")


class FakeLoop(Operator):
    """Plant describe queryable + controller publishers + set-point recorder."""

    def __init__(self, session, loop, **desc):
        super().__init__(session, loop)
        self.desc = {"loop": loop, "name": "second-order", "pv_name": "c", "pv_units": "",
                     "mv_name": "m", "mv_units": "", "mv_min": 0.0, "mv_max": 1.0, "dt": 0.1,
                     "mode": "lockstep", "speed": None, "mv_timeout": 2.0, "failsafe": None,
                     "t": 0.0, "seq": 0, "condition": "waiting", "state": [0.5, 0.5],
                     "pv": 0.5, "mv": 0.5, **desc}
        self._q = session.declare_queryable(keys.plant_describe(loop), self._describe)
        self._status = session.declare_publisher(keys.controller_status(loop))
        self._model = session.declare_publisher(keys.model(loop))
        self._pv = session.declare_publisher(keys.pv(loop))
        self.setpoints, self.statuses = [], []
        self._sub = session.declare_subscriber(
            keys.setpoint(loop),
            lambda s: self.setpoints.append(codec.decode("setpoint", s.payload.to_bytes())))
        # Decoded by the codec: a status that breaks its schema fails the test here.
        self._sub_status = session.declare_subscriber(
            keys.supervisor_status(loop),
            lambda s: self.statuses.append(codec.decode("supervisor_status",
                                                        s.payload.to_bytes(), loop)))
        self._seq = 0

    def _describe(self, query):
        query.reply(keys.plant_describe(self.loop), codec.encode("plant_description", self.desc))

    def status(self, t, pv=0.5, mv=0.5, mode="REGULATING", sp=None, **kw):
        self._seq += 1
        msg = {"loop": self.loop, "seq": self._seq, "t": t, "mode": mode, "condition": "OK",
               "pv": pv, "sp": pv if sp is None else sp, "mv": mv, "counters": {},
               "rejected": REJECTED, **kw}
        self._status.put(codec.encode("controller_status", msg))

    def model(self, model, direction="both", t=0.0):
        self._seq += 1
        self._model.put(codec.encode("model_update", {
            "loop": self.loop, "seq": self._seq, "t": t, "direction": direction,
            "model": model.to_dict(), "source": "identify"}))

    def pv(self, t, pv=0.5):
        self._seq += 1
        self._pv.put(codec.encode("pv_sample", {"loop": self.loop, "seq": self._seq,
                                                "t": t, "pv": pv}))

    def raw(self, key, payload):
        self.session.put(key, payload)

    def close(self):
        for e in (self._q, self._status, self._model, self._pv, self._sub, self._sub_status):
            e.undeclare()

    def status_where(self, pred, what):
        """The first supervisor status (newest first) for which ``pred`` holds."""
        def hit():
            return next((x for x in reversed(self.statuses) if pred(x)), None)
        wait_for(lambda: hit() is not None, timeout=10, what=what)
        return hit()


def start(services, router, client, loop, *args, tmp_path=None):
    argv = ["-m", "supervisor", "--loop", loop, *router.client_args, *args]
    log = None
    if tmp_path is not None:
        log = tmp_path / f"{loop}-requests.jsonl"
        argv += ["--request-log", str(log)]
    p = services.start(*argv, name="supervisor")
    token = keys.alive(loop, "supervisor")
    wait_for(lambda: p.poll() is not None or any(
        r.ok is not None for r in client.liveliness().get(token, timeout=0.5)),
        timeout=20, what="supervisor liveliness")
    assert p.poll() is None, services.log(p)
    return p, log


def log_lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_requests_accepted_and_rejected(router, services, client, tmp_path):
    fake = FakeLoop(client, "sv1")
    p, rlog = start(services, router, client, "sv1", "--pv-range", "0:1.6", tmp_path=tmp_path)

    rep = fake.ask(0.6)                               # nothing known yet
    assert rep["status"] == "refused" and rep["category"] == "no_model", rep
    fake.status(10.0)
    fake.sync(10.0)
    assert fake.ask(0.6)["category"] == "no_model"
    fake.model(MODEL)
    wait_for(lambda: fake.ask(0.6, preview=True)["status"] == "previewed", what="model")

    rep = fake.ask(0.65, request_id="op-1", source="alice")
    ref = switching_times(MODEL, 0.5, 0.65, 1.0, 0.0, 0.5)
    assert rep["status"] == "accepted", rep
    assert (rep["plan"]["t2"], rep["plan"]["t4"], rep["plan"]["t5"]) == (ref.t2, ref.t4, ref.t5)
    assert rep["request_id"] == "op-1" and rep["direction"] == "up" and rep["t"] == 10.0
    wait_for(lambda: fake.setpoints, what="the set point")
    (sp,) = fake.setpoints
    assert sp["r"] == 0.65 and sp["seq"] == rep["seq"] and sp["request_id"] == "op-1"
    assert sp["source"] == "alice" and sp["t"] == 10.0

    bad = [  # payload, status, category
        (b'{"loop": "sv1", "r": NaN}', "invalid", "non_finite"),
        (b'{"loop": "sv1", "r": "abc"}', "invalid", "schema"),
        (b"please set 0.7", "invalid", "not_json"),
        (b'{"loop": "sv1", "r": 0.7', "invalid", "not_json"),
        (b'{"loop": "sv2", "r": 0.7}', "invalid", "wrong_loop"),
        (None, "invalid", "no_payload"),
        ({"r": 5.0}, "refused", "out_of_range"),
        ({"r": 1.5}, "refused", "infeasible"),       # mf = 1.5 > K = 1
        ({"r": -0.2}, "refused", "out_of_range"),
    ]
    for payload, status, category in bad:
        (rep,) = fake.request(payload)
        assert (rep["status"], rep.get("category")) == (status, category), (payload, rep)
        assert rep["reason"] and rep["loop"] == "sv1"
    assert "MV limits" in fake.ask(1.5)["reason"]
    # No supervisor serves an unknown loop: no reply at all (the CLI says so).
    assert fake.request({"r": 0.6}, loop="nosuch", count=False, timeout=1.0) == []

    time.sleep(0.3)
    assert len(fake.setpoints) == 1, fake.setpoints     # nothing rejected was published
    assert services.stop(p) == 0
    out = services.log(p)
    assert "Traceback" not in out and "stopped:" in out
    lines = log_lines(rlog)
    assert len(lines) == fake.requests
    assert [x["status"] for x in lines].count("accepted") == 1
    assert all(x["reason"] and x["origin"] == "operator" for x in lines)
    assert sum(1 for x in lines if x["category"] == "non_finite" and x["r"] is None) == 1
    fake.close()


def test_lockout_refuses_inside_the_window_then_accepts(router, services, client, tmp_path):
    fake = FakeLoop(client, "sv2")
    p, rlog = start(services, router, client, "sv2", "--lockout", "30", tmp_path=tmp_path)
    fake.model(MODEL)
    fake.status(10.0)
    wait_for(lambda: fake.ask(0.6, preview=True)["status"] == "previewed", what="ready")
    assert fake.ask(0.6)["status"] == "accepted"
    fake.status(20.0, pv=0.6, mv=0.6)
    fake.sync(20.0)
    rep = fake.ask(0.55)
    assert rep["status"] == "refused" and rep["category"] == "lockout", rep
    assert "20 s of 30 s left" in rep["reason"]
    fake.status(41.0, pv=0.6, mv=0.6)
    fake.sync(41.0)
    rep = fake.ask(0.55)
    assert rep["status"] == "accepted", rep
    wait_for(lambda: len(fake.setpoints) == 2, what="two set points")
    assert [s["r"] for s in fake.setpoints] == [0.6, 0.55]
    assert fake.setpoints[1]["seq"] == fake.setpoints[0]["seq"] + 1
    assert services.stop(p) == 0
    assert len(log_lines(rlog)) == fake.requests
    fake.close()


def test_status_reports_condition_decisions_and_bad_input(router, services, client):
    fake = FakeLoop(client, "sv7")
    # A status period far longer than the test: every status below is one sent at once,
    # after bad input, a change of condition or a decision.
    p, _ = start(services, router, client, "sv7", "--lockout", "30", "--status-period", "600")
    first = fake.status_where(lambda x: True, "a first status")
    assert first["condition"] == "waiting" and first["sources"] == []
    assert set(first["counters"].values()) == {0} and first["last_setpoint"] is None
    assert all(set(v.values()) == {0} for v in first["rejected"].values())

    fake.raw(keys.controller_status("sv7"), b"garbage")         # counted, reported
    fake.raw(keys.pv("sv7"), b'{"loop": "sv7", "seq": 1, "t": 1e400, "pv": 0.5}')
    bad = fake.status_where(lambda x: x["rejected"]["pv_sample"]["non_finite"] == 1
                            and x["rejected"]["controller_status"]["not_json"] == 1,
                            "the rejected payloads counted")
    assert bad["last_reject"].startswith(("pv_sample", "controller_status"))
    assert bad["rejected"]["model_update"] == dict.fromkeys(codec.CATEGORIES, 0)

    fake.model(MODEL)
    fake.status(10.0)
    fake.status_where(lambda x: x["condition"] == "ready" and x["t"] == 10.0, "ready")
    rep = fake.ask(0.6, source="alice")
    assert rep["status"] == "accepted", rep
    after = fake.status_where(lambda x: x["counters"]["accepted"] == 1, "the decision")
    assert after["last_setpoint"] == {"seq": rep["seq"], "r": 0.6, "source": "alice",
                                      "t": 10.0}
    assert after["last_decision"]["status"] == "accepted"
    assert after["last_decision"]["origin"] == "operator"
    assert after["lockout_until"] == 40.0
    assert (after["counters"]["requests"], after["counters"]["published"]) == (1, 1)

    assert fake.ask(0.55)["category"] == "lockout"
    refused = fake.status_where(lambda x: x["counters"]["refused"] == 1, "the refusal")
    assert refused["last_decision"]["category"] == "lockout"
    fake.status(12.0, mode="STEP_TEST")
    busy = fake.status_where(lambda x: x["condition"] == "busy", "busy")
    assert "step test" in busy["busy"]
    seqs = [x["seq"] for x in fake.statuses]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)

    assert services.stop(p) == 0
    last = fake.status_where(lambda x: x["condition"] == "stopped", "the last status")
    assert last["counters"]["accepted"] == 1
    fake.close()


def test_schedule_publishes_each_set_point_once(router, services, client, tmp_path):
    fake = FakeLoop(client, "sv3")
    p, rlog = start(services, router, client, "sv3", "--schedule", "20:0.6,40:0.55",
                    "--model", "1,20,0.5,0.1", tmp_path=tmp_path)
    fake.status(5.0)
    fake.sync(5.0)
    fake.raw(keys.controller_status("sv3"), b"garbage")        # counted, not applied
    fake.raw(keys.pv("sv3"), b'{"loop": "sv3", "seq": 1, "t": 1e400, "pv": 0.5}')
    time.sleep(0.2)
    assert fake.setpoints == []
    fake.status(25.0)
    wait_for(lambda: fake.setpoints, what="first scheduled set point")
    fake.status(30.0, pv=0.6, mv=0.6)
    fake.sync(30.0)
    fake.pv(41.0, pv=0.6)                                        # PV samples advance time too
    wait_for(lambda: len(fake.setpoints) == 2, what="second scheduled set point")
    fake.status(60.0, pv=0.55, mv=0.55)
    fake.sync(60.0)
    time.sleep(0.2)
    assert [(s["r"], s["source"], s["t"]) for s in fake.setpoints] == [
        (0.6, "schedule", 25.0), (0.55, "schedule", 41.0)]
    assert services.stop(p) == 0
    out = services.log(p)
    assert "rejected controller_status message (not_json" in out
    assert "rejected pv_sample message (non_finite" in out
    lines = log_lines(rlog)
    assert [x["r"] for x in lines if x["origin"] == "schedule"] == [0.6, 0.55]
    assert len(lines) == fake.requests + 2
    fake.close()


def test_reactor_optimizer_follows_the_price_schedule(router, services, client, tmp_path):
    fake = FakeLoop(client, "sv4", name="reactor", pv_name="reactor temperature",
                    pv_units="K", mv_name="coolant flow", mv_units="cc/s", mv_min=0.0,
                    mv_max=20.0, dt=1.0, pv=460.006, mv=5.13)
    p, _ = start(services, router, client, "sv4", "--optimizer", "reactor",
                 "--price-schedule", "0:2:1e-3,3600:2:3e-3", "--model", "-2.5,60,0.3,0.1")
    fake.status(100.0, pv=460.006, mv=5.13)
    fake.sync(100.0)
    time.sleep(0.3)
    assert fake.setpoints == []           # base optimum 459.98 K is inside the dead band
    fake.status(3700.0, pv=460.006, mv=5.13)
    wait_for(lambda: fake.setpoints, what="optimizer set point")
    (sp,) = fake.setpoints
    assert sp["source"] == "optimizer" and sp["r"] == pytest.approx(465.78, abs=0.05)
    assert services.stop(p) == 0
    fake.close()


@pytest.mark.parametrize("args,words", [
    (["--loop", "a/b"], "invalid loop name"),
    (["--loop", "x", "--schedule", "10:0.5,5:0.6"], "increasing"),
    (["--loop", "x", "--lockout", "nan"], "finite"),
    (["--loop", "x", "--price-schedule", "0:2:1e-3"], "needs --optimizer"),
    (["--loop", "x", "--model", "1,20"], "KP,T,B,D"),
])
def test_bad_arguments_exit_2_with_one_line(services, args, words):
    p = services.start("-m", "supervisor", *args, name="supervisor")
    assert p.wait(20) == 2
    out = services.log(p)
    assert words in out and len(out.strip().splitlines()) == 1 and "Traceback" not in out


def test_no_plant_exits_1_and_optimizer_needs_the_reactor(router, services, client):
    p = services.start("-m", "supervisor", "--loop", "sv5", *router.client_args,
                       "--describe-timeout", "1", name="supervisor")
    assert p.wait(20) == 1
    assert "no plant description" in services.log(p)
    fake = FakeLoop(client, "sv6")
    p = services.start("-m", "supervisor", "--loop", "sv6", *router.client_args,
                       "--optimizer", "reactor", name="supervisor")
    assert p.wait(20) == 2
    assert "needs the reactor plant" in services.log(p)
    fake.close()


def test_sigterm_while_waiting_for_the_plant_exits_0(router, services, client):
    asked = []                      # a plant that hears the description query, never answers
    q = client.declare_queryable(keys.plant_describe("sv7"), lambda query: asked.append(1))
    p = services.start("-m", "supervisor", "--loop", "sv7", *router.client_args,
                       name="supervisor")
    # The supervisor asks only once its session is open, after its SIGTERM handler is in
    # (a fixed sleep could signal a slow start before the handler exists).
    wait_for(lambda: asked or p.poll() is not None, 20, what="the plant description query")
    assert p.poll() is None
    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0
    q.undeclare()


def test_real_services_an_accepted_request_starts_a_transient(router, services, client,
                                                               tmp_path):
    """plant_sim + controller + supervisor: an accepted operator request reaches the
    controller (transient_started on ddc/<loop>/event) and a rejected one does not."""
    loop = "sv8"
    events = []
    sub = client.declare_subscriber(keys.event(loop), lambda s: events.append(
        codec.decode("transient_event", s.payload.to_bytes(), loop)))
    services.start("-m", "plant_sim", "--plant", "second-order", "--loop", loop, "--mode",
                   "lockstep", *router.client_args, name="plant")
    services.start("-m", "controller", "--loop", loop, "--runs", str(tmp_path / "runs"),
                   "--model", "1,20,0.5,0.1", *router.client_args, name="controller")
    p, rlog = start(services, router, client, loop, tmp_path=tmp_path)
    asker = Operator(client, loop)
    wait_for(lambda: asker.ask(0.6, preview=True)["status"] == "previewed", timeout=20,
             what="supervisor ready (model and controller status)")
    assert asker.ask(1.5)["category"] == "infeasible"
    rep = asker.ask(0.6, request_id="e2e")
    assert rep["status"] == "accepted", rep
    started = wait_for(lambda: [e for e in events if e["kind"] == "transient_started"],
                       timeout=20, what="transient_started")
    assert len(started) == 1 and started[0]["r"] == 0.6
    # Planned from (nearly) the same rest point: the same switching times, near enough.
    assert started[0]["plan"]["t2"] == pytest.approx(rep["plan"]["t2"], rel=0.05)
    assert not [e for e in events if e["kind"] == "setpoint_refused"]
    assert services.stop(p) == 0
    assert len(log_lines(rlog)) == asker.requests
    sub.undeclare()
