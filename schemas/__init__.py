"""The wire contract every service shares: message schemas, codec, key expressions.

* one JSON Schema (draft 2020-12) file per message kind, beside this module
  (``pv_sample.json``, ``mv_command.json``, ...); they are the contract;
* :mod:`schemas.codec`: ``encode(kind, msg) -> bytes`` and ``decode(kind, data) -> dict``,
  checked at the boundary by small validators compiled from those files;
* :mod:`schemas.keys`: every Zenoh key expression, all under ``ddc/<loop>/...``;
* :mod:`runtime.session`: the shared connection arguments and session opening
  (peer mode, multicast scouting off, explicit loopback endpoints by default).

docs/wire.md describes every key and message.
"""
