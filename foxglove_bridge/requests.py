"""What a Foxglove client may publish, and what the bridge makes of it.

A client of the bridge may publish on one topic per loop,
``ddc/<loop>/supervisor/request`` (:func:`schemas.keys.supervisor_request`), JSON
messages of the ``setpoint_request`` schema.  Each one is checked here exactly as the
supervisor's queryable checks a query (:func:`schemas.codec.decode`: JSON, the schema,
finite numbers, the loop of the topic) and only then forwarded as a query to the
supervisor, which validates it again and alone decides; a set point never goes onto the
set-point key from here.  Whatever happens, the client gets a ``setpoint_reply`` on
``ddc/<loop>/supervisor/reply`` (:func:`schemas.keys.supervisor_reply`).

Pure: no Foxglove, no Zenoh, no clock.
"""
from __future__ import annotations

import json
import uuid
from dataclasses import dataclass

from schemas import codec, keys
from schemas.codec import WireError

#: Longest ``source`` the schema takes, characters.
SOURCE_CHARS = 128

#: Why a client message was not forwarded (the bridge's counters; a reply says it too).
#: ``topic``: published on a topic that is not a bridged loop's request topic;
#: ``encoding``: a client channel not in JSON; ``rate``: a client sending faster than
#: its allowance; ``queue_full``: more requests waiting than the bridge holds; ``stale``:
#: waited too long to be sent; the rest are :data:`schemas.codec.CATEGORIES`.
CATEGORIES = ("topic", "encoding", "rate", "queue_full", "stale", *codec.CATEGORIES)


class Rejected(ValueError):
    """A client message the bridge does not forward.

    Attributes
    ----------
    category : str
        One of :data:`CATEGORIES`.
    reply : dict or None
        The ``setpoint_reply`` to log on the loop's reply topic, or None when the message
        named no bridged loop (there is no reply topic to put it on).
    """

    def __init__(self, category: str, reason: str, reply: dict | None) -> None:
        super().__init__(reason)
        self.category = category
        self.reply = reply


@dataclass(frozen=True)
class Request:
    """A checked request, ready to be sent to the loop's supervisor."""
    loop: str
    msg: dict


def request_topics(loops) -> dict[str, str]:
    """``{request topic: loop}`` for every loop of ``loops``."""
    return {keys.supervisor_request(lp): lp for lp in loops}


def invalid(loop: str, category: str, reason: str, request_id: str | None = None) -> dict:
    """The ``setpoint_reply`` of a request the bridge could not use."""
    # The reply schema's categories: the codec's and 'internal' for the bridge's own.
    cat = category if category in codec.CATEGORIES else "internal"
    rep = {"loop": loop, "status": "invalid", "category": cat, "reason": reason[:1000]}
    if request_id:
        rep["request_id"] = request_id
    return rep


def check(topics: dict[str, str], topic: str, encoding: str, data: bytes,
          client: str) -> Request:
    """The request a client published on ``topic`` (client channel ``encoding``), checked.

    Parameters
    ----------
    topics : dict
        :func:`request_topics` of the bridged loops.
    topic, encoding : str
        The client channel's topic and message encoding.
    data : bytes
        The message as published.
    client : str
        Who published it (``"foxglove client 3"``): put before the request's own
        ``source`` so the supervisor's request log says where it came from.

    Raises
    ------
    Rejected
        The message is not forwarded; its ``reply`` (if any) says why.
    """
    loop = topics.get(topic)
    if loop is None:
        raise Rejected("topic", f"{client} published on {topic!r}: a Foxglove client may "
                       "publish only set-point requests, on ddc/<loop>/supervisor/request",
                       None)
    if encoding != "json":
        raise Rejected("encoding", f"{topic}: the client channel's encoding is "
                       f"{encoding!r}; requests are JSON (setpoint_request)",
                       invalid(loop, "not_json", f"encoding {encoding!r}: requests are JSON"))
    try:
        msg = codec.decode("setpoint_request", data, loop)
    except WireError as e:
        raise Rejected(e.category, f"{topic}: {e}",
                       invalid(loop, e.category, str(e), _request_id(data))) from None
    msg = dict(msg)
    msg.setdefault("request_id", uuid.uuid4().hex[:16])
    own = msg.get("source")
    msg["source"] = (f"{client}: {own}" if own else client)[:SOURCE_CHARS]
    return Request(loop, msg)


def busy(req: Request, reason: str) -> dict:
    """The ``setpoint_reply`` of a checked request the bridge does not send (too many
    waiting, too many from one client, waited too long)."""
    return {"loop": req.loop, "status": "refused", "category": "bridge_busy",
            "reason": reason[:1000], "request_id": req.msg["request_id"], "r": req.msg["r"]}


class Allowance:
    """How many requests each client may send: a token bucket per client.

    Parameters
    ----------
    rate : float
        Requests per second a client may keep sending.
    burst : int
        Requests a client may send at once after a quiet spell.

    Time is injected (``now``, s, monotonic): pure.
    """

    def __init__(self, rate: float = 2.0, burst: int = 5) -> None:
        self.rate, self.burst = float(rate), float(burst)
        self._buckets: dict[object, tuple[float, float]] = {}

    def take(self, client, now: float) -> bool:
        """Whether ``client`` may send one more request at ``now`` (and count it)."""
        tokens, last = self._buckets.get(client, (self.burst, now))
        tokens = min(self.burst, tokens + (now - last) * self.rate)
        ok = tokens >= 1.0
        self._buckets[client] = (tokens - 1.0 if ok else tokens, now)
        return ok

    def forget(self, client) -> None:
        """Drop a client that left."""
        self._buckets.pop(client, None)


class Notices:
    """At most one message per key (a loop's status notices, a kind of log line) and
    ``period`` s, saying how many more were held back: a flood of bad requests must not
    fill the clients' control queues (the SDK disconnects a client whose queue fills)
    nor the log.  Pure: time injected."""

    def __init__(self, period: float = 1.0) -> None:
        self.period = float(period)
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def text(self, key: str, message: str, now: float) -> str | None:
        """The message to show now for ``message`` under ``key``, or None (held
        back)."""
        last = self._last.get(key)
        if last is not None and now - last < self.period:
            self._held[key] = self._held.get(key, 0) + 1
            return None
        self._last[key] = now
        held = self._held.pop(key, 0)
        return message + (f" (and {held} more since the last)" if held else "")


def _request_id(data: bytes) -> str | None:
    """The ``request_id`` of a request that failed its checks, if one can be read (so
    the client can match the reply to what it sent)."""
    if len(data) > codec.MAX_PAYLOAD:            # not parsed: it would hold the GIL
        return None
    try:
        rid = json.loads(data).get("request_id")
    except (ValueError, AttributeError, TypeError, RecursionError):
        return None
    return rid if isinstance(rid, str) and len(rid) <= 128 else None


def log_time(t: float) -> int:
    """Foxglove's log time of a message at plant time ``t`` (s): integer ns."""
    return int(round(t * 1e9))
