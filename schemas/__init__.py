"""The wire contract every service shares: message schemas, codec, key expressions, logs.

* one JSON Schema (draft 2020-12) file per message kind, beside this module
  (``pv_sample.json``, ``mv_command.json``, ...); they are the contract;
* :mod:`schemas.codec`: ``encode(kind, msg) -> bytes`` and ``decode(kind, data) -> dict``,
  checked at the boundary by small validators compiled from those files on first use
  (its private parts are the ``_*.py`` modules here; docs/codec.md says why they are
  not a library's);
* :mod:`schemas.keys`: every Zenoh key expression, all under ``ddc/<loop>/...``;
* :mod:`schemas.mcaplog`: the MCAP file format of the logs (write, read, follow, recover);
* :mod:`schemas.plain`: the one cleaner that makes any value strict JSON.

docs/wire.md describes every key and message.
"""
