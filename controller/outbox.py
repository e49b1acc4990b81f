"""The controller's outgoing messages: numbered, encoded, published, recorded.

Each kind has its own ``seq`` (1, 2, ... from start).  A message goes out as
``{"loop", "seq", **fields}``, encoded by :func:`schemas.codec.encode` (so checked
against its schema), published, then written to the transient files given, as the same
bytes.  The MV command, answered per sample on the hot path, does not come through here.
"""
from __future__ import annotations

from schemas import codec

__all__ = ["Outbox", "PUBLISHERS"]

#: The service's publisher of each message kind.
PUBLISHERS = {"controller_status": "status", "transient_event": "event",
              "fit_result": "fit", "model_update": "model"}


class Outbox:
    """Numbered messages of one loop.

    Parameters
    ----------
    loop : str
    put : callable
        ``put(publisher, data)``: publish the encoded message on the publisher named in
        :data:`PUBLISHERS`.
    """

    def __init__(self, loop: str, put) -> None:
        self.loop = loop
        self._put = put
        self.seq = dict.fromkeys(PUBLISHERS, 0)    #: the last seq sent, by kind

    def send(self, kind: str, fields: dict, files=()) -> dict:
        """Send one ``kind`` message and write it to each of ``files`` (transient logs;
        None skipped).  Returns the message as sent."""
        self.seq[kind] += 1
        msg = {"loop": self.loop, "seq": self.seq[kind], **fields}
        data = codec.encode(kind, msg)
        self._put(PUBLISHERS[kind], data)
        for lg in files:
            if lg is not None:
                lg.write(kind, data, msg.get("t"))
        return msg
