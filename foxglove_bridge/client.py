"""A minimal client of the Foxglove WebSocket protocol, for the tests, the benchmark and
smoke checks of a running bridge (it needs the ``websockets`` package of the dev extra).

The protocol is Foxglove's v1 (github.com/foxglove/ws-protocol, ``docs/spec.md``): JSON
text frames for control (``serverInfo``, ``advertise``, ``subscribe``, ``status``...),
binary frames for data: server ``0x01`` message data (uint32 subscription id, uint64 log
time ns, payload), ``0x02`` time (uint64 ns); client ``0x01`` message data (uint32 client
channel id, payload).  The maintained SDK names it ``foxglove.sdk.v1`` (the archived
servers' ``foxglove.websocket.v1`` is the same protocol, which the SDK no longer accepts
by that name); this client offers both names.
"""
from __future__ import annotations

import json
import struct
import time

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")


class Client:
    """One connection: reads the server's greeting, subscribes, publishes.

    Parameters
    ----------
    url : str
        ``ws://host:port``.
    subprotocols : sequence of str
        The names offered in the handshake.
    timeout : float
        Longest wait for the connection, s.
    """

    def __init__(self, url: str, subprotocols=SUBPROTOCOLS, timeout: float = 10.0) -> None:
        from websockets.sync.client import connect
        self._cm = connect(url, subprotocols=list(subprotocols), open_timeout=timeout,
                           max_size=None, close_timeout=1.0)
        self.ws = self._cm.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.info: dict | None = None
        self.channels: dict[int, dict] = {}      # server channel id -> advertisement
        self.by_topic: dict[str, dict] = {}
        self.statuses: list[dict] = []
        self.times: list[int] = []
        self._subs: dict[int, int] = {}          # subscription id -> channel id
        self._next = 1

    def close(self) -> None:
        self._cm.__exit__(None, None, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def recv(self, timeout: float):
        """The next frame, decoded: ``("json", dict)``, ``("message", (topic, log time
        ns, payload bytes))``, ``("time", ns)`` or ``("binary", bytes)``; None on timeout.
        Control frames also update :attr:`info`, :attr:`channels`, :attr:`statuses`."""
        try:
            frame = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return None
        if isinstance(frame, str):
            msg = json.loads(frame)
            self._control(msg)
            return "json", msg
        if frame[0] == 1 and len(frame) >= 13:
            sub, ns = struct.unpack_from("<IQ", frame, 1)
            topic = self.channels.get(self._subs.get(sub), {}).get("topic")
            return "message", (topic, ns, bytes(frame[13:]))
        if frame[0] == 2 and len(frame) >= 9:
            ns = struct.unpack_from("<Q", frame, 1)[0]
            self.times.append(ns)
            return "time", ns
        return "binary", bytes(frame)

    def _control(self, msg: dict) -> None:
        op = msg.get("op")
        if op == "serverInfo":
            self.info = msg
        elif op == "advertise":
            for ch in msg.get("channels", []):
                self.channels[ch["id"]] = ch
                self.by_topic[ch["topic"]] = ch
        elif op == "unadvertise":
            for cid in msg.get("channelIds", []):
                ch = self.channels.pop(cid, None)
                if ch:
                    self.by_topic.pop(ch["topic"], None)
        elif op == "status":
            self.statuses.append(msg)

    def wait_for(self, predicate, timeout: float = 10.0, on_message=None) -> bool:
        """Read frames until ``predicate()`` holds (True) or ``timeout`` s pass (False);
        each message frame goes to ``on_message(topic, ns, payload)``."""
        end = time.monotonic() + timeout
        while not predicate():
            left = end - time.monotonic()
            if left <= 0:
                return False
            got = self.recv(min(left, 0.5))
            if got and got[0] == "message" and on_message:
                on_message(*got[1])
        return True

    def subscribe(self, topics) -> None:
        """Subscribe to every advertised channel whose topic is in ``topics``."""
        subs = []
        for topic in topics:
            ch = self.by_topic[topic]
            self._subs[self._next] = ch["id"]
            subs.append({"id": self._next, "channelId": ch["id"]})
            self._next += 1
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def advertise(self, channel_id: int, topic: str, encoding: str = "json",
                  schema_name: str = "setpoint_request") -> None:
        """Advertise a client channel (the ``clientPublish`` capability)."""
        self.ws.send(json.dumps({"op": "advertise", "channels": [
            {"id": channel_id, "topic": topic, "encoding": encoding,
             "schemaName": schema_name}]}))

    def publish(self, channel_id: int, payload: bytes) -> None:
        """Publish ``payload`` on client channel ``channel_id``."""
        self.ws.send(b"\x01" + struct.pack("<I", channel_id) + payload)
