"""*Adapter*: the live Foxglove bridge of one or more loops.

Subscribes to ``ddc/<loop>/**`` and logs every message that decodes (the codec, against
the schema of its key's kind) on a Foxglove channel named like the key, so the topics
are those of the MCAP files (:mod:`schemas.mcaplog`) and one layout serves both.  Every
channel carries its kind's JSON Schema from ``schemas/`` and is advertised from the start,
before its first message.  The log time is the plant time ``t`` of the message (a
message without one gets the loop's latest ``t``), in ns.  Bridging one loop, the server
also has the ``time`` capability and broadcasts the plant time with each PV sample, so
Foxglove's clock is the plant's; several loops each run their own clock, so then it
does not.

Set-point requests a client publishes (``clientPublish``) are checked
(:mod:`foxglove_bridge.requests`), queued and sent one at a time by a worker thread to
the loop's supervisor queryable, with this bridge's Zenoh identity (the operator's
behind the site's ACL); every reply is logged on ``ddc/<loop>/supervisor/reply``, and a
refusal is also shown to the clients as a status message.

Threads: Zenoh fills the subscribers' channels; the caller's thread
(:meth:`Bridge.run`) drains them and logs; the SDK calls the listener on its own
thread, which only checks and queues; the worker asks the supervisor.
"""
from __future__ import annotations

import json
import queue
import threading
import time
from collections import Counter

from foxglove.websocket import ServerListener

from runtime.reporting import Rejections, logger
from schemas import codec, keys
from schemas.codec import WireError
from supervisor.client import ask

from . import requests

#: Sleep when no message is waiting, wall s.
POLL = 0.01
#: Samples each loop's subscriber channel holds (backpressure on this session alone).
CHANNEL = 65536
#: Requests waiting for the supervisor at most; one more is refused (bridge_busy).
QUEUE = 64
#: Longest wait for a supervisor's reply, wall s (the operator command's default).
REPLY_TIMEOUT = 5.0
#: Fewest wall s between two log lines about the same kind of rejection.
REJECT_LOG_PERIOD = 1.0

say = logger("foxglove")


def _schema(kind: str):
    import foxglove
    return foxglove.Schema(name=kind, encoding="jsonschema",
                           data=json.dumps(codec.schema(kind)).encode())


class Bridge:
    """The channels, the listener and the request worker of one Foxglove server.

    Parameters
    ----------
    loops : list of str
        The loops bridged.
    session : zenoh.Session
        Open session: the subscriptions and the supervisor queries use it.
    reply_timeout : float
        Longest wait for a supervisor's reply, wall s.
    """

    def __init__(self, loops, session, reply_timeout: float = REPLY_TIMEOUT) -> None:
        import foxglove
        self.loops = [keys.check_loop(lp) for lp in loops]
        self.session = session
        self.reply_timeout = reply_timeout
        self.context = foxglove.Context()
        self.channels: dict[str, object] = {}
        for lp in self.loops:
            topics = {**keys.TOPICS, **keys.FOXGLOVE_TOPICS}
            for suffix, kind in topics.items():
                topic = f"{keys.ROOT}/{lp}/{suffix}"
                self.channels[topic] = foxglove.Channel(
                    topic, schema=_schema(kind), message_encoding="json",
                    context=self.context)
        self.request_topics = requests.request_topics(self.loops)
        self.counters = Counter(received=0, logged=0, rejected=0, ignored=0, requests=0,
                                forwarded=0, subscriptions=0)
        self.replies = Counter()
        self.rejections = Rejections((), (*codec.CATEGORIES, "error"), REJECT_LOG_PERIOD)
        self.client_rejections = Rejections((), requests.CATEGORIES, REJECT_LOG_PERIOD)
        self._t = dict.fromkeys(self.loops, 0.0)
        self._client_channels: dict[tuple[int, int], tuple[str, str]] = {}
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(QUEUE)
        self._clock = len(self.loops) == 1
        self.server = None

    # -- the server ----------------------------------------------------------------------

    def start(self, host: str, port: int, tls: tuple[bytes, bytes] | None = None) -> int:
        """Start the WebSocket server on ``host:port`` (0: a free port); the port bound."""
        import foxglove
        from foxglove.websocket import Capability
        caps = [Capability.ClientPublish] + ([Capability.Time] if self._clock else [])
        cert, key = tls or (None, None)
        self.server = foxglove.start_server(
            name=f"timeopt-ddc {', '.join(self.loops)}", host=host, port=port,
            capabilities=caps, server_listener=_Listener(self),
            supported_encodings=["json"], context=self.context, tls_cert=cert, tls_key=key)
        return self.server.port

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()

    # -- loop messages -------------------------------------------------------------------

    def handle(self, key: str, data: bytes) -> None:
        """Log one payload received on ``key``, or count why not."""
        self.counters["received"] += 1
        channel = self.channels.get(key)
        topic = keys.topic_of(key)
        if channel is None or topic is None:
            self.counters["ignored"] += 1        # liveliness, queryables, other loops
            return
        loop, kind = topic
        try:
            msg = codec.decode(kind, data, loop)
        except WireError as e:
            self._reject(key, e.category, str(e))
            return
        t = msg.get("t")
        if t is None:
            t = self._t[loop]
        else:
            self._t[loop] = t
        ns = requests.log_time(t)
        channel.log(bytes(data), log_time=ns)
        self.counters["logged"] += 1
        if self._clock and kind == "pv_sample" and self.server is not None:
            self.server.broadcast_time(ns)

    def _reject(self, key: str, category: str, reason: str) -> None:
        self.counters["rejected"] += 1
        line = self.rejections.count(key, category, reason, time.monotonic())
        if line:
            say(line)

    def drain(self, sub, limit: int = 4096) -> int:
        """Handle the samples waiting in ``sub``, at most ``limit``; how many."""
        n = 0
        while n < limit and (sample := sub.try_recv()) is not None:
            n += 1
            key = str(sample.key_expr)
            try:
                self.handle(key, sample.payload.to_bytes())
            except Exception as e:            # a bug on one odd message: count it, go on
                self._reject(key, "error", f"{type(e).__name__}: {e}")
        return n

    # -- client requests -----------------------------------------------------------------

    def advertised(self, client: int, channel: int, topic: str, encoding: str) -> None:
        with self._lock:
            self._client_channels[(client, channel)] = (topic, encoding)
        say(f"client {client} advertises {topic} ({encoding})")

    def unadvertised(self, client: int, channel: int) -> None:
        with self._lock:
            self._client_channels.pop((client, channel), None)

    def client_message(self, client: int, channel: int, data: bytes) -> None:
        """A message a client published: check it and queue it for the supervisor, or
        reply why not."""
        with self._lock:
            self.counters["requests"] += 1
            topic, encoding = self._client_channels.get((client, channel), ("?", "?"))
        who = f"foxglove client {client}"
        try:
            req = requests.check(self.request_topics, topic, encoding, data, who)
            self._queue.put_nowait(req)
        except requests.Rejected as e:
            self._refuse(e.category, str(e), e.reply)
        except queue.Full:
            self._refuse("queue_full", f"{who}: {QUEUE} requests already wait",
                         {"loop": req.loop, "status": "refused", "category": "bridge_busy",
                          "reason": f"the bridge holds {QUEUE} requests waiting for the "
                                    "supervisor already: ask again",
                          "request_id": req.msg["request_id"], "r": req.msg["r"]})

    def _refuse(self, category: str, reason: str, reply: dict | None) -> None:
        with self._lock:
            line = self.client_rejections.count("client", category, reason, time.monotonic())
        if line:
            say(line)
        if reply is not None:
            self._reply(reply)

    def _reply(self, rep: dict) -> None:
        """Log ``rep`` (a setpoint_reply) on its loop's reply topic; a rejection also as a
        status message to the clients."""
        loop = rep["loop"]
        try:
            data = codec.encode("setpoint_reply", rep)
        except WireError as e:                 # a supervisor's reply is checked already
            rep = requests.invalid(loop, "internal", f"reply not sendable: {e}")
            data = codec.encode("setpoint_reply", rep)
        with self._lock:
            self.replies[rep["status"]] += 1
            t = self._t.get(loop, 0.0)
        self.channels[keys.supervisor_reply(loop)].log(data, log_time=requests.log_time(t))
        if rep["status"] not in ("accepted", "previewed") and self.server is not None:
            from foxglove import StatusLevel
            self.server.publish_status(f"{loop}: set point {rep.get('r', '?')} "
                                       f"{rep['status']}: {rep['reason']}"[:500],
                                       StatusLevel.Warning)

    def work(self, stop: threading.Event) -> None:
        """The worker thread: send each queued request to its supervisor until ``stop``."""
        while not stop.is_set():
            try:
                req = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                rep = ask(self.session, req.msg, self.reply_timeout)
            except Exception as e:             # the session closing under us, a bug
                rep = requests.invalid(req.loop, "internal", f"{type(e).__name__}: {e}",
                                       req.msg["request_id"])
            rep.setdefault("request_id", req.msg["request_id"])
            with self._lock:
                self.counters["forwarded"] += 1
            say(f"{req.loop}: {req.msg['source']} asked r {req.msg['r']:g}: "
                f"{rep['status']}" + (f" ({rep.get('reason')})" if rep.get("reason") else ""))
            self._reply(rep)

    def summary(self) -> str:
        c, r = self.counters, self.replies
        return (f"{c['logged']} messages logged, {c['rejected']} rejected, "
                f"{c['requests']} client requests ({c['forwarded']} forwarded; replies "
                + (", ".join(f"{k} {v}" for k, v in sorted(r.items())) or "none") + ")")


class _Listener(ServerListener):
    """The SDK's callbacks (its thread): hand each to the bridge, never raise."""

    def __init__(self, bridge: Bridge) -> None:
        self.bridge = bridge

    def on_subscribe(self, client, channel) -> None:
        self.bridge.counters["subscriptions"] += 1

    def on_unsubscribe(self, client, channel) -> None:
        return None

    def on_client_advertise(self, client, channel) -> None:
        self._guard(self.bridge.advertised, client.id, channel.id, channel.topic,
                    channel.encoding)

    def on_client_unadvertise(self, client, client_channel_id: int) -> None:
        self._guard(self.bridge.unadvertised, client.id, client_channel_id)

    def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:
        self._guard(self.bridge.client_message, client.id, client_channel_id, bytes(data))

    @staticmethod
    def _guard(fn, *args) -> None:
        try:
            fn(*args)
        except Exception as e:                 # a bug: said, and the server goes on
            say(f"client callback {fn.__name__} failed: {type(e).__name__}: {e}")


def run_bridge(bridge: Bridge, subs, stop: threading.Event) -> None:
    """Drain every subscriber of ``subs`` into ``bridge`` from this thread until ``stop``."""
    while not stop.is_set():
        busy = sum(bridge.drain(sub) for sub in subs)
        if not busy:
            time.sleep(POLL)        # not stop.wait(): the signal handler sets ``stop``
