"""The live Foxglove bridge through real processes: ``ddc up`` (behind the ACL), ``ddc
foxglove``, and a client speaking Foxglove's WebSocket protocol (foxglove_bridge.client):
channels with the schemas of schemas/, PV samples that validate, set-point requests that
go through the supervisor, bad ones that never reach the controller."""
import json
import signal
import subprocess
import time
from pathlib import Path

import jsonschema
import pytest

from foxglove_bridge.client import Client
from schemas import codec, keys
from cli_fixtures import DDC, ddc
from zenoh_fixtures import free_port

ROOT = Path(__file__).resolve().parents[1]
USERS = str(ROOT / "deploy" / "zenoh" / "users.txt")
LOOP = "L1"


def schema_file(kind: str) -> dict:
    """The contract as written in schemas/, read independently of the codec."""
    return json.loads((ROOT / "schemas" / f"{kind}.json").read_text())


@pytest.fixture(scope="module")
def bridge(tmp_path_factory):
    """A lockstep loop behind the ACL and ``ddc foxglove`` serving it: ``(url, state)``."""
    state = tmp_path_factory.mktemp("fox") / "state"
    code, out, err = ddc("up", "--state", str(state), "--lockstep", "--plant", "second-order",
                         "--loop", LOOP, "--model", "1.3,28,0.3,0.2", "--users", USERS)
    assert code == 0, out + err
    port = free_port()
    log = open(state / "foxglove-test.log", "w")
    proc = subprocess.Popen([*DDC, "foxglove", "--state", str(state), "--port", str(port),
                             "--requests"], stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while "serving" not in (state / "foxglove-test.log").read_text():
            assert proc.poll() is None and time.monotonic() < deadline, \
                (state / "foxglove-test.log").read_text()
            time.sleep(0.1)
        yield f"ws://127.0.0.1:{port}", state
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        finally:
            if proc.poll() is None:
                proc.kill()
            ddc("down", "--state", str(state))
    assert proc.returncode == 0, (state / "foxglove-test.log").read_text()


def topic(suffix: str) -> str:
    return f"{keys.ROOT}/{LOOP}/{suffix}"


def test_channels_are_the_keys_with_their_schemas(bridge):
    url, _ = bridge
    with Client(url) as c:
        assert c.wait_for(lambda: c.info and len(c.channels) >= len(keys.TOPICS) + 1)
        assert c.subprotocol == "foxglove.sdk.v1"
        assert {"clientPublish", "time"} <= set(c.info["capabilities"])
        expected = {topic(s): k for s, k in {**keys.TOPICS, **keys.FOXGLOVE_TOPICS}.items()}
        assert set(c.by_topic) == set(expected)
        for t, kind in expected.items():
            ch = c.by_topic[t]
            assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == \
                ("json", kind, "jsonschema")
            assert json.loads(ch["schema"]) == schema_file(kind)


def test_only_the_protocol_s_names_are_accepted(bridge):
    from websockets.exceptions import InvalidStatus
    url, _ = bridge
    # The archived servers' name alone: the SDK refuses the handshake (HTTP 400).
    with pytest.raises(InvalidStatus):
        Client(url, subprotocols=["foxglove.websocket.v1"])


def test_pv_samples_arrive_in_order_and_validate_with_plant_time(bridge):
    url, _ = bridge
    pv = []
    with Client(url) as c:
        assert c.wait_for(lambda: topic("pv") in c.by_topic)
        c.subscribe([topic("pv"), topic("status/controller")])
        check = jsonschema.Draft202012Validator(schema_file("pv_sample"))

        def got(t, ns, payload):
            if t == topic("pv"):
                msg = json.loads(payload)
                check.validate(msg)
                pv.append((ns, msg))
        assert c.wait_for(lambda: len(pv) >= 200, timeout=20, on_message=got)
    for ns, msg in pv:
        assert ns == round(msg["t"] * 1e9) and msg["loop"] == LOOP
    # The server's clock is the plant's: each time frame is a PV sample's log time.
    stamps = {ns for ns, _ in pv}
    within = [t for t in c.times if pv[0][0] <= t <= pv[-1][0]]
    assert len(within) >= 100 and set(within) <= stamps
    # In order, each sample once, but for the plant's re-sends (lockstep: a sample whose
    # answer is late goes again, marked resent), each a repeat of the latest one.
    seqs = [m["seq"] for _, m in pv if not m.get("resent")]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    for i, (_, m) in enumerate(pv):
        if m.get("resent") and i:
            assert m["seq"] == pv[i - 1][1]["seq"], (pv[i - 1][1], m)


class Seen:
    """Every reply and controller status a client receives, kept across waits."""

    def __init__(self, c: Client) -> None:
        self.c, self.replies, self.counters = c, [], []

    def __call__(self, t, ns, payload) -> None:
        if t == topic("supervisor/reply"):
            self.replies.append(codec.decode("setpoint_reply", payload, LOOP))
        elif t == topic("status/controller"):
            self.counters.append(json.loads(payload)["counters"])

    def reply(self, match, timeout: float = 15.0) -> dict:
        found = lambda: [r for r in self.replies if match(r)]        # noqa: E731
        assert self.c.wait_for(found, timeout=timeout, on_message=self), self.replies
        return found()[0]

    def received(self, timeout: float = 15.0) -> int:
        """setpoints_received of the next controller status."""
        n = len(self.counters)
        assert self.c.wait_for(lambda: len(self.counters) > n, timeout, on_message=self)
        return self.counters[-1].get("setpoints_received", 0)

    def count_reaches(self, n: int, timeout: float = 15.0) -> int:
        """The largest setpoints_received once it reaches ``n`` and 2 s more of statuses
        came (a slow client reads the server's backlog: what it reads may be seconds
        old, so it waits for the count rather than for time)."""
        value = lambda: max([c.get("setpoints_received", 0) for c in self.counters] or [0])  # noqa: E731
        self.c.wait_for(lambda: value() >= n, timeout, on_message=self)
        self.c.wait_for(lambda: False, 2.0, on_message=self)
        return value()


def test_requests_go_through_the_supervisor_and_bad_ones_never_reach_the_controller(bridge):
    url, state = bridge
    with Client(url) as c:
        assert c.wait_for(lambda: topic("supervisor/reply") in c.by_topic)
        c.subscribe([topic("supervisor/reply"), topic("status/controller"), topic("setpoint")])
        seen = Seen(c)
        before = seen.received()
        c.advertise(1, topic("supervisor/request"))
        c.advertise(2, topic("setpoint"))                 # straight onto the key: never
        c.advertise(3, topic("supervisor/request"), encoding="cbor")
        time.sleep(0.3)
        bad = [(b'{"loop": "L1", "r": 0.6, "request_id": "x1", "extra": 1}', "schema"),
               (b'{"loop": "other", "r": 0.6, "request_id": "x2"}', "wrong_loop"),
               (b'not json', "not_json")]
        for payload, _ in bad:
            c.publish(1, payload)
        c.publish(2, codec.encode("setpoint", {"loop": LOOP, "r": 0.6, "seq": 10**9}))
        c.publish(3, b'{"loop": "L1", "r": 0.6, "request_id": "x3"}')
        c.publish(1, b'{"loop": "L1", "r": 1e6, "request_id": "far"}')
        far = seen.reply(lambda r: r.get("request_id") == "far")
        assert (far["status"], far["category"]) == ("refused", "infeasible"), far
        c.publish(1, b'{"loop": "L1", "r": 0.6, "request_id": "ok", "source": "test"}')
        ok = seen.reply(lambda r: r.get("request_id") == "ok")
        assert ok["status"] == "accepted" and ok["plan"]["t2"] > 0, ok
        for rid, category in [("x1", "schema"), ("x2", "wrong_loop")]:
            rep = seen.reply(lambda r: r.get("request_id") == rid or category in r["reason"])
            assert (rep["status"], rep["category"]) == ("invalid", category), rep
        cbor = seen.reply(lambda r: "cbor" in r["reason"])
        assert (cbor["status"], cbor["category"]) == ("invalid", "not_json")
        assert len(seen.replies) == 6, seen.replies      # 3 bad, cbor, far, ok: not the key
        assert any("refused" in s["message"] for s in c.statuses)
        after = seen.count_reaches(before + 1)
    # Exactly the accepted request reached the controller; the supervisor saw no bad one.
    assert after - before == 1, (before, after, seen.counters[-3:])
    log = [json.loads(x) for x in (state / "requests" / f"{LOOP}.jsonl").read_text().splitlines()]
    ids = [e.get("request_id") or (e.get("request") or {}).get("request_id") for e in log]
    assert "ok" in ids and "far" in ids and not {"x1", "x2", "x3"} & set(ids), log
    sources = [json.dumps(e) for e in log if "ok" in json.dumps(e)]
    assert any("foxglove client" in s and "test" in s for s in sources), sources


def test_a_flood_of_requests_is_paced_and_disconnects_nobody(bridge):
    """Bad and refused requests as fast as a client can send: the other client keeps
    reading PV, status notices stay few, the supervisor sees at most the allowance."""
    url, state = bridge
    log = state / "requests" / f"{LOOP}.jsonl"
    before = len(log.read_text().splitlines())
    with Client(url) as flood, Client(url) as viewer:
        assert viewer.wait_for(lambda: topic("pv") in viewer.by_topic)
        assert flood.wait_for(lambda: topic("pv") in flood.by_topic)
        viewer.subscribe([topic("pv")])
        flood.advertise(5, topic("supervisor/request"))
        time.sleep(0.3)
        start = time.monotonic()
        for i in range(1500):
            flood.publish(5, b"not json" if i % 2 else
                          b'{"loop": "L1", "r": 1e6, "request_id": "f%d"}' % i)
        sent_s = time.monotonic() - start
        got = []
        assert viewer.wait_for(lambda: len(got) >= 50, timeout=10,
                               on_message=lambda t, ns, p: got.append(p))
        flood.wait_for(lambda: False, 2.0)
    forwarded = len(log.read_text().splitlines()) - before
    # The allowance: a burst of 5, then 2 a second.
    assert 1 <= forwarded <= 5 + 2 * (sent_s + 3), forwarded
    assert len(flood.statuses) <= 3 + sent_s + 3, flood.statuses


def test_behind_the_acl_ddc_foxglove_is_view_only_unless_told(bridge):
    _, state = bridge
    port = free_port()
    out = state / "foxglove-view.log"
    proc = subprocess.Popen([*DDC, "foxglove", "--state", str(state), "--port", str(port)],
                            stdout=open(out, "w"), stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while "serving" not in out.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, out.read_text()
            time.sleep(0.1)
        assert "view only" in out.read_text()
        with Client(f"ws://127.0.0.1:{port}") as c:
            assert c.wait_for(lambda: c.info)
            assert "clientPublish" not in c.info["capabilities"]
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=15)


# -- the checks alone (foxglove_bridge.requests, pure) -----------------------------------

from foxglove_bridge import requests  # noqa: E402

TOPICS = requests.request_topics([LOOP, "L2"])


def test_a_request_is_checked_and_signed_with_its_client():
    req = requests.check(TOPICS, topic("supervisor/request"), "json",
                         b'{"loop": "L1", "r": 0.7, "source": "' + b"s" * 128 + b'"}',
                         "foxglove client 4")
    assert req.loop == LOOP and req.msg["r"] == 0.7 and len(req.msg["request_id"]) == 16
    assert req.msg["source"].startswith("foxglove client 4: sss")
    assert len(req.msg["source"]) == requests.SOURCE_CHARS
    codec.encode("setpoint_request", req.msg)                 # still a valid request


@pytest.mark.parametrize("where, encoding, data, category, reply", [
    ("ddc/L1/setpoint", "json", b'{"loop": "L1", "r": 1}', "topic", None),
    ("ddc/L3/supervisor/request", "json", b'{"loop": "L3", "r": 1}', "topic", None),
    ("ddc/L2/supervisor/request", "protobuf", b'\x08\x01', "encoding", "not_json"),
    ("ddc/L2/supervisor/request", "json", b'{"loop": "L1", "r": 1}', "wrong_loop", "wrong_loop"),
    ("ddc/L2/supervisor/request", "json", b'{"loop": "L2", "r": NaN}', "non_finite", "non_finite"),
    ("ddc/L2/supervisor/request", "json", b'{"loop": "L2", "r": "1"}', "schema", "schema"),
    ("ddc/L2/supervisor/request", "json", b'', "not_json", "not_json"),
])
def test_what_is_not_a_usable_request_is_rejected_with_a_reply(where, encoding, data,
                                                               category, reply):
    with pytest.raises(requests.Rejected) as e:
        requests.check(TOPICS, where, encoding, data, "foxglove client 1")
    assert e.value.category == category
    if reply is None:
        assert e.value.reply is None
    else:
        rep = e.value.reply
        assert (rep["loop"], rep["status"], rep["category"]) == ("L2", "invalid", reply)
        codec.encode("setpoint_reply", rep)


def test_a_rejected_request_keeps_its_id_for_the_reply():
    with pytest.raises(requests.Rejected) as e:
        requests.check(TOPICS, topic("supervisor/request"), "json",
                       b'{"loop": "L1", "r": 1, "request_id": "abc", "x": 0}', "c")
    assert e.value.reply["request_id"] == "abc"


# -- ddc up --foxglove and the site-file key ---------------------------------------------

def test_ddc_up_foxglove_serves_the_site_and_status_restart_down_know_it(tmp_path):
    state, port = tmp_path / "state", free_port()
    code, out, err = ddc("up", "--state", str(state), "--lockstep", "--plant",
                         "second-order", "--loop", LOOP, "--model", "1.3,28,0.3,0.2",
                         "--foxglove", str(port))
    try:
        assert code == 0 and f"ws://127.0.0.1:{port}" in out, out + err
        with Client(f"ws://127.0.0.1:{port}") as c:
            assert c.wait_for(lambda: topic("pv") in c.by_topic)
            c.subscribe([topic("pv")])
            got = []
            assert c.wait_for(lambda: got, on_message=lambda t, ns, p: got.append(p))
        code, out, err = ddc("status", "--state", str(state), "--json")
        assert code == 0 and json.loads(out)["process_status"]["foxglove"]["alive"], out + err
        pid = int((state / "pids" / "foxglove.pid").read_text())
        code, out, err = ddc("restart", "foxglove", "--state", str(state))
        assert code == 0, out + err
        with Client(f"ws://127.0.0.1:{port}") as c:     # served again, by a new process
            assert c.wait_for(lambda: topic("pv") in c.by_topic)
        assert int((state / "pids" / "foxglove.pid").read_text()) != pid
    finally:
        code, out, err = ddc("down", "--state", str(state))
    assert code == 0 and "foxglove" in out, out + err
    assert not list((state / "pids").glob("*.pid"))


def test_ddc_up_with_the_foxglove_port_taken_fails_in_one_line_and_leaves_nothing(tmp_path):
    import socket
    state = tmp_path / "state"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code, out, err = ddc("up", "--state", str(state), "--lockstep", "--plant",
                             "second-order", "--model", "1.3,28,0.3,0.2",
                             "--foxglove", str(port))
    assert code == 1 and len(err.strip().splitlines()) == 1, out + err
    assert "foxglove" in err and "Address already in use" in err, err
    assert not list((state / "pids").glob("*.pid"))


@pytest.mark.parametrize("value, port", [("true", 8765), ("9000", 9000), ("false", None)])
def test_the_site_file_key_foxglove(value, port):
    from runtime import sitefile
    site = sitefile.parse(f'[site]\nfoxglove = {value}\n[[loop]]\nname = "a"\nplant = "water-tank"\n', "s.toml")
    assert site.foxglove == port


@pytest.mark.parametrize("value", ['"8765"', "0", "70000", "1.5"])
def test_a_bad_site_file_key_foxglove_names_it(value):
    from runtime import sitefile
    with pytest.raises(sitefile.SiteError, match="foxglove must be a port"):
        sitefile.parse(f'[site]\nfoxglove = {value}\n[[loop]]\nname = "a"\nplant = "water-tank"\n', "s.toml")


@pytest.mark.parametrize("args", [["--foxglove", "0"], ["--foxglove", "x"]])
def test_a_bad_foxglove_port_is_one_line(args, tmp_path):
    code, out, err = ddc("up", "--state", str(tmp_path / "s"), "--lockstep", *args)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "port" in err, err


def test_the_allowance_of_a_client():
    a = requests.Allowance(rate=2.0, burst=5)
    assert [a.take("c", 0.0) for _ in range(6)] == [True] * 5 + [False]
    assert a.take("other", 0.0)                          # each client its own
    assert not a.take("c", 0.4) and a.take("c", 0.5)     # 2 a second
    a.forget("c")
    assert all(a.take("c", 0.6) for _ in range(5))


def test_notices_are_paced_per_loop_and_say_what_was_held_back():
    n = requests.Notices(period=1.0)
    assert n.text("a", "x", 0.0) == "x" and n.text("b", "y", 0.1) == "y"
    assert n.text("a", "x2", 0.5) is None and n.text("a", "x3", 0.9) is None
    assert n.text("a", "x4", 1.0) == "x4 (and 2 more since the last)"


class _Reply:
    def __init__(self, ok=None, err=None):
        self.ok, self.err = ok, err


class _Payload:
    def __init__(self, data: bytes):
        self.data = data

    def to_bytes(self):
        return self.data

    def to_string(self):
        return self.data.decode()


class _Sample:
    def __init__(self, data: bytes):
        self.payload = _Payload(data)


class _Session:
    def __init__(self, replies):
        self.replies = replies

    def get(self, key, payload, timeout):
        assert key == keys.supervisor_request(LOOP)
        codec.decode("setpoint_request", payload.encode() if isinstance(payload, str)
                     else payload, LOOP)
        return iter(self.replies)


def test_ask_tells_a_late_answer_from_a_refusal():
    from supervisor.client import ask
    req = {"loop": LOOP, "r": 0.6, "request_id": "q"}
    late = ask(_Session([_Reply(err=_Sample(b"Timeout"))]), req, 0.5)
    assert late["status"] == "unanswered" and "may still apply" in late["reason"]
    codec.encode("setpoint_reply", late)
    nobody = ask(_Session([]), req, 0.5)
    assert nobody["status"] == "refused" and "no supervisor answered" in nobody["reason"]
    ok = ask(_Session([_Reply(ok=_Sample(codec.encode("setpoint_reply", {
        "loop": LOOP, "status": "accepted", "reason": "r", "seq": 3})))]), req, 0.5)
    assert ok["status"] == "accepted" and ok["seq"] == 3
    bad = ask(_Session([_Reply(ok=_Sample(b"{}"))]), req, 0.5)
    assert bad["status"] == "invalid"


@pytest.mark.parametrize("value, expected", [("true", True), ("false", False), (None, None)])
def test_the_site_file_key_foxglove_requests(value, expected):
    from runtime import sitefile
    line = "" if value is None else f"foxglove_requests = {value}\n"
    site = sitefile.parse(f'[site]\nfoxglove = true\n{line}[[loop]]\nname = "a"\n'
                          'plant = "water-tank"\n', "s.toml")
    assert site.foxglove_requests is expected
    with pytest.raises(sitefile.SiteError, match="foxglove_requests must be true or false"):
        sitefile.parse('[site]\nfoxglove_requests = 1\n[[loop]]\nname = "a"\n'
                       'plant = "water-tank"\n', "s.toml")


@pytest.mark.parametrize("auth, host, asked, takes", [
    (None, "127.0.0.1", None, True),         # no ACL, loopback: nobody gains a thing
    ("op.auth", "127.0.0.1", None, False),   # behind the ACL: the operator's identity
    (None, "0.0.0.0", None, False),          # beyond this machine
    ("op.auth", "127.0.0.1", True, True),    # told to
    (None, "127.0.0.1", False, False),
])
def test_when_the_bridge_takes_requests(auth, host, asked, takes):
    from ddc.foxglove import bridge_argv
    info = {"endpoint": "tcp/127.0.0.1:1", "auth_file": auth}
    argv = bridge_argv(info, [LOOP], 8765, host, asked)
    assert ("--requests" in argv) is takes
    assert (("--auth-file" in argv) is bool(auth)) and argv[argv.index("--host") + 1] == host


def test_the_bridge_counts_pv_samples_it_never_saw_and_logs_only_valid_messages():
    from foxglove_bridge.service import Bridge
    b = Bridge([LOOP], session=None)
    for seq in (1, 2, 2, 5, 6, 3):        # a re-sent sample, a gap of two, a restart
        b.handle(topic("pv"), codec.encode("pv_sample", {
            "loop": LOOP, "seq": seq, "t": float(seq), "pv": 0.5}))
    b.handle(topic("pv"), b'{"loop": "L1", "seq": 7}')          # no t, no pv: rejected
    b.handle(topic("alive/plant"), b"")                          # not a topic: ignored
    assert b.counters["pv_lost"] == 2 and b.counters["logged"] == 6
    assert (b.counters["rejected"], b.counters["ignored"]) == (1, 1)


def test_ddc_foxglove_writes_the_layout_for_a_loop_of_another_name(tmp_path):
    from test_foxglove_layout import layout_problems, message_paths
    out = tmp_path / "tic.json"
    code, stdout, err = ddc("foxglove", "--state", str(tmp_path / "none"), "--loop",
                            "TIC101", "--layout", str(out))
    assert code == 0 and "TIC101" in stdout, stdout + err
    layout = json.loads(out.read_text())
    paths = message_paths(layout)
    assert paths and all(p.startswith("ddc/TIC101/") for _, _, p in paths)
    assert layout_problems(layout, "TIC101") == []
    assert "loop1" not in out.read_text()
    code, _, err = ddc("foxglove", "--state", str(tmp_path / "none"), "--loop", "a/b",
                       "--layout", str(out))
    assert code == 2 and len(err.strip().splitlines()) == 1, err
