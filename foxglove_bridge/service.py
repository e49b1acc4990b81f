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

With ``accept_requests``, set-point requests a client publishes (``clientPublish``) are checked
(:mod:`foxglove_bridge.requests`), queued and sent one at a time by a worker thread to
the loop's supervisor queryable, with this bridge's Zenoh identity (the operator's
behind the site's ACL); every reply is logged on ``ddc/<loop>/supervisor/reply``, and a
refusal is also shown to the clients as a status message (one a second per loop at
most).  Each client may send 2 requests a second (5 at once), each loop's requests wait
for its own worker, at most 64, and one that waited longer than a reply may take is not
sent at all.  Otherwise the server is view only.

Threads: Zenoh fills the subscribers' channels (rings: a bridge falling behind loses
its oldest samples, never stalls the session); the caller's thread
(:func:`run_bridge`) drains them and logs; the SDK calls the listener on its own
thread, which only checks and queues; one worker per loop asks its supervisor.
"""
from __future__ import annotations

import json
import queue
import threading
import time
from collections import Counter

from foxglove.websocket import ServerListener

from runtime.reporting import Rejections, logger
from runtime.session import drain
from schemas import codec, keys
from schemas.codec import WireError
from supervisor.client import ask

from . import requests

#: Sleep when no message is waiting, wall s.
POLL = 0.01
#: Samples each loop's subscriber channel holds (backpressure on this session alone).
CHANNEL = 65536
#: Requests waiting for a loop's supervisor at most; one more is refused (bridge_busy).
QUEUE = 64
#: Requests per second one client may keep sending, and at once after a quiet spell.
RATE, BURST = 2.0, 5
#: Fewest wall s between two status notices of refused requests, per loop.
NOTICE_PERIOD = 1.0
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
    accept_requests : bool
        Whether clients may publish set-point requests (the ``clientPublish``
        capability); without it the server is view only.
    """

    def __init__(self, loops, session, reply_timeout: float = REPLY_TIMEOUT,
                 accept_requests: bool = False) -> None:
        import foxglove
        self.loops = [keys.check_loop(lp) for lp in loops]
        self.session = session
        self.reply_timeout = reply_timeout
        self.context = foxglove.Context()
        self.channels: dict[str, object] = {}
        topics = {**keys.TOPICS, **keys.FOXGLOVE_TOPICS}
        for lp in self.loops:
            for suffix, kind in topics.items():
                topic = f"{keys.ROOT}/{lp}/{suffix}"
                self.channels[topic] = foxglove.Channel(
                    topic, schema=_schema(kind), message_encoding="json",
                    context=self.context)
        self.request_topics = requests.request_topics(self.loops)
        self.counters = Counter(received=0, logged=0, rejected=0, ignored=0, pv_lost=0,
                                client_messages=0, forwarded=0, subscriptions=0)
        self.replies = Counter()
        self.rejections = Rejections((), (*codec.CATEGORIES, "error"), REJECT_LOG_PERIOD)
        self.client_rejections = Rejections((), requests.CATEGORIES, REJECT_LOG_PERIOD)
        self._t = dict.fromkeys(self.loops, 0.0)
        self._pv_t = dict.fromkeys(self.loops, 0.0)
        self._pv_seq: dict[str, int] = {}
        self._client_channels: dict[tuple[int, int], tuple[str, str]] = {}
        self._lock = threading.Lock()
        self._queues = {lp: queue.Queue(QUEUE) for lp in self.loops}
        self._allowance = requests.Allowance(RATE, BURST)
        self._log_pace = requests.Notices(REJECT_LOG_PERIOD)
        self._notices = requests.Notices(NOTICE_PERIOD)
        self._clock = len(self.loops) == 1
        self.accepts_requests = bool(accept_requests)
        self.server = None

    # -- the server ----------------------------------------------------------------------

    def start(self, host: str, port: int, tls: tuple[bytes, bytes] | None = None) -> int:
        """Start the WebSocket server on ``host:port`` (0: a free port); the port bound."""
        import foxglove
        from foxglove.websocket import Capability
        caps = (([Capability.ClientPublish] if self.accepts_requests else [])
                + ([Capability.Time] if self._clock else []))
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
            if kind == "pv_sample":      # the plant's own clock: other kinds lag it
                if t < self._pv_t[loop] and self.server is not None:
                    self._clock_back(loop, t)
                self._pv_t[loop] = t
                self._count_lost(loop, msg["seq"])
            self._t[loop] = t
        ns = requests.log_time(t)
        channel.log(bytes(data), log_time=ns)
        self.counters["logged"] += 1
        if self._clock and kind == "pv_sample" and self.server is not None:
            self.server.broadcast_time(ns)

    def _count_lost(self, loop: str, seq: int) -> None:
        """PV samples the bridge never saw (its subscriber is a ring: a bridge falling
        behind loses the oldest), from the gaps in the plant's numbering; said, paced."""
        last = self._pv_seq.get(loop)
        self._pv_seq[loop] = seq
        if last is not None and seq > last + 1:
            self.counters["pv_lost"] += seq - last - 1
            self._say_paced(f"lost-{loop}", f"{loop}: {self.counters['pv_lost']} PV samples "
                            "lost before Foxglove so far (the bridge fell behind)")

    def _clock_back(self, loop: str, t: float) -> None:
        """The plant's clock went back (a restarted plant starts at 0): a new session,
        so the clients drop what they hold instead of drawing back to the start."""
        say(f"{loop}: plant time went back from {self._pv_t[loop]:.6g} s to {t:.6g} s (a "
            "plant restart): clients told to start afresh")
        self.server.clear_session()

    def _reject(self, key: str, category: str, reason: str) -> None:
        self.counters["rejected"] += 1
        line = self.rejections.count(key, category, reason, time.monotonic())
        if line:
            say(line)

    def drain(self, sub, limit: int = 4096) -> int:
        """Handle the samples waiting in ``sub``, at most ``limit``; how many."""
        return drain(sub, self.handle, lambda key, why: self._reject(key, "error", why),
                     limit)

    # -- client requests -----------------------------------------------------------------

    def advertised(self, client: int, channel: int, topic: str, encoding: str) -> None:
        with self._lock:
            self._client_channels[(client, channel)] = (topic, encoding)
        self._say_paced("advertise", f"client {client} advertises {topic!r} ({encoding!r})")

    def unadvertised(self, client: int, channel: int) -> None:
        with self._lock:
            self._client_channels.pop((client, channel), None)
            if not any(c == client for c, _ in self._client_channels):
                self._allowance.forget(client)

    def client_message(self, client: int, channel: int, data: bytes) -> None:
        """A message a client published: check it and queue it for its loop's
        supervisor, or reply why not."""
        now = time.monotonic()
        with self._lock:
            self.counters["client_messages"] += 1
            topic, encoding = self._client_channels.get((client, channel), ("?", "?"))
        who = f"foxglove client {client}"
        try:
            req = requests.check(self.request_topics, topic, encoding, data, who)
        except requests.Rejected as e:
            self._refuse(e.category, str(e), e.reply)
            return
        with self._lock:
            allowed = self._allowance.take(client, now)
        if not allowed:
            self._refuse("rate", f"{who}: more than {self._allowance.rate:g} requests/s",
                         requests.busy(req, f"more than {self._allowance.rate:g} requests "
                                       "per second from this client: ask again"))
            return
        try:
            self._queues[req.loop].put_nowait((now, req))
        except queue.Full:
            self._refuse("queue_full", f"{who}: {QUEUE} requests already wait",
                         requests.busy(req, f"the bridge holds {QUEUE} requests waiting for "
                                       "the supervisor already: ask again"))

    def _refuse(self, category: str, reason: str, reply: dict | None) -> None:
        with self._lock:
            line = self.client_rejections.count("client", category, reason, time.monotonic())
        if line:
            say(line)
        if reply is not None:
            self._reply(reply)

    def _reply(self, rep: dict) -> None:
        """Log ``rep`` (a setpoint_reply) on its loop's reply topic; a refusal also as a
        status message to the clients, at most one a second per loop."""
        loop = rep["loop"]
        try:
            data = codec.encode("setpoint_reply", rep)
        except WireError as e:                 # a supervisor's reply is checked already
            rep = requests.invalid(loop, "internal", f"reply not sendable: {e}")
            data = codec.encode("setpoint_reply", rep)
        with self._lock:
            self.replies[rep["status"]] += 1
            t = self._t.get(loop, 0.0)
            note = None if rep["status"] in ("accepted", "previewed", "invalid") else \
                self._notices.text(loop, f"{loop}: set point {rep.get('r', '?')} "
                                   f"{rep['status']}: {rep['reason']}"[:500], time.monotonic())
        self.channels[keys.supervisor_reply(loop)].log(data, log_time=requests.log_time(t))
        if note and self.server is not None:
            from foxglove import StatusLevel
            # One id per loop: the app replaces the loop's notice rather than piling up.
            self.server.publish_status(note, StatusLevel.Warning, id=f"ddc-{loop}-setpoint")

    def workers(self, stop: threading.Event) -> list[threading.Thread]:
        """One started worker thread per loop (a loop's slow supervisor holds up only its
        own requests), each until ``stop``."""
        out = []
        for lp in self.loops:
            w = threading.Thread(target=self.work, args=(lp, stop), name=f"requests-{lp}",
                                 daemon=True)
            w.start()
            out.append(w)
        return out

    def work(self, loop: str, stop: threading.Event) -> None:
        """Send each request queued for ``loop`` to its supervisor until ``stop``; one
        that waited longer than a reply may take is not sent (it would be applied long
        after the click)."""
        q = self._queues[loop]
        while not stop.is_set():
            try:
                queued, req = q.get(timeout=0.1)
            except queue.Empty:
                continue
            waited = time.monotonic() - queued
            if waited > self.reply_timeout:
                self._refuse("stale", f"{loop}: a request waited {waited:.1f} s",
                             requests.busy(req, f"waited {waited:.1f} s in the bridge "
                                           "behind others: not sent, ask again"))
                continue
            self._ask(req)

    def _ask(self, req) -> None:
        try:
            rep = ask(self.session, req.msg, self.reply_timeout)
        except Exception as e:                 # the session closing under us, a bug
            rep = requests.invalid(req.loop, "internal", f"{type(e).__name__}: {e}",
                                   req.msg["request_id"])
        rep.setdefault("request_id", req.msg["request_id"])
        with self._lock:
            self.counters["forwarded"] += 1
        self._say_paced(req.loop, f"{req.loop}: {req.msg['source']!r} asked r "
                        f"{req.msg['r']:g}: {rep['status']} ({rep.get('reason', '')!r})")
        self._reply(rep)

    def _say_paced(self, kind: str, text: str) -> None:
        """Log ``text``, at most one line of ``kind`` per :data:`REJECT_LOG_PERIOD` (a
        client may send a lot), saying how many were left out.  Client strings go in
        as repr(): they cannot forge log lines."""
        with self._lock:
            line = self._log_pace.text(kind, text, time.monotonic())
        if line:
            say(line)

    def summary(self) -> str:
        c, r = self.counters, self.replies
        return (f"{c['logged']} messages logged, {c['rejected']} rejected, "
                f"{c['pv_lost']} PV samples lost, "
                f"{c['client_messages']} client messages ({c['forwarded']} requests "
                "forwarded; replies "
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
