"""Encode and decode wire messages, checked against the schema files at the boundary.

Every message is one JSON object, UTF-8, at most :data:`MAX_PAYLOAD` bytes, described by
``schemas/<kind>.json``.  A generic JSON Schema validator costs far too much per PV
sample, so each schema file is compiled, on the first use of its kind, into a few nested
Python closures that check exactly the keywords used here (``type``, ``properties``,
``required``, ``additionalProperties``, ``enum``, numeric and length bounds,
``pattern``, ``items``, local ``$ref``); a schema file using any other keyword fails at
that first use rather than being half-checked.  ``tests/test_schemas.py`` proves these
checks and the ``jsonschema`` library agree on a large fuzzed corpus; docs/codec.md
says why they are not a library's.

JSON has no NaN or infinity, and every number here is an IEEE-754 double: a ``NaN`` /
``Infinity`` literal (which Python's ``json`` would accept) or a number outside the
float64 range (``1e400``) is rejected as ``non_finite``.  Decoding also turns JSON
integers in ``number`` fields into floats and integral floats in ``integer`` fields
into ints, so a consumer sees one Python type per field.

Every failure is one :class:`WireError` whose :attr:`~WireError.category` is one of
:data:`CATEGORIES`, for the rejection counters of the services.

Hot path: a flat message schema (``pv_sample``, ``mv_command``, ...) also gets one
generated function that says whether a parsed message is valid *and* already in its
normalised form, so the common message costs a single parse (orjson when installed)
and one call.  Anything that check does not accept takes the full path (stdlib json and
the compiled checks), which alone decides what is wrong and how to normalise;
``tests/test_schemas.py`` proves both paths give the same result, error category and
reason on the fuzzed corpus.  :func:`pv_sample_encoder` and :func:`mv_command_encoder`
write the two per-sample messages without building a dict.

The parts are private modules beside this one: ``_common`` (errors, limits), ``_text``
(stdlib JSON under the limits), ``_compile`` (the compiler), ``_fast`` (the generated
checks) and ``_writers``.  Importing this module loads only the first two; the others,
orjson and each schema file load on first use.
"""
from __future__ import annotations

import json
import os

from ._common import (CATEGORIES, MAX_PAYLOAD, Fail, SchemaError, WireError, load_orjson,
                      short, type_name)
from ._text import dump, parse

__all__ = ["WireError", "SchemaError", "CATEGORIES", "KINDS", "MAX_PAYLOAD", "schema",
           "validate", "decode", "encode", "pv_sample_encoder", "mv_command_encoder"]

# kind -> check, filled by _prepare on the first use of the kind.  _FAST holds None for a
# kind without a generated check, so "not compiled yet" is a missing key.
_DECODE: dict = {}
_ENCODE: dict = {}
_FAST: dict = {}
_UNSEEN = object()

# The orjson module (or None without it), looked up by the first _prepare: until then no
# fast check exists, so the hot path never reads the placeholder.
_UNLOADED = object()
_orjson = _UNLOADED

# The schema files beside this module (package data, always on disk), each read on the
# first use of its kind.
_DIR = os.path.dirname(os.path.abspath(__file__))
_KINDS: tuple = ()
_SCHEMAS: dict[str, dict] = {}


def _kinds() -> tuple:
    """Message kinds, one per schema file, in file name order."""
    global _KINDS
    if not _KINDS:
        _KINDS = tuple(f[:-5] for f in sorted(os.listdir(_DIR)) if f.endswith(".json"))
    return _KINDS


def __getattr__(name: str):
    # KINDS lists the schema folder, so it is read when first asked for (PEP 562).
    if name == "KINDS":
        return _kinds()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _known(kind: str) -> str:
    if kind not in _kinds():
        raise KeyError(f"unknown message kind {kind!r}; known: {', '.join(_kinds())}")
    return kind


def _schema(kind: str) -> dict:
    """The schema file of ``kind``, read once (not a copy); KeyError if unknown."""
    s = _SCHEMAS.get(kind)
    if s is None:
        with open(os.path.join(_DIR, _known(kind) + ".json"), encoding="utf-8") as f:
            s = _SCHEMAS[kind] = json.load(f)
    return s


def _prepare(kind: str):
    """Compile the checks of ``kind`` (its first use); return its fast check or None.

    An unknown kind compiles nothing and returns None: the caller's next step then
    raises the KeyError, at the point where an unknown kind always failed.
    """
    global _orjson
    if kind not in _kinds():
        return None
    s = _schema(kind)
    if _orjson is _UNLOADED:
        _orjson = load_orjson()
    from ._compile import compile_check
    from ._fast import fast_check
    _DECODE[kind] = compile_check(s, s, True)
    _ENCODE[kind] = compile_check(s, s, False)
    fast = _FAST[kind] = fast_check(s)     # last: its key says the others are there
    return fast


def _check(table: dict, kind: str):
    """``table[kind]`` (a compiled check), compiled on first use; KeyError if unknown."""
    check = table.get(kind)
    if check is None:
        _prepare(_known(kind))
        check = table[kind]
    return check


def schema(kind: str) -> dict:
    """The JSON Schema of message ``kind`` (a fresh copy)."""
    return json.loads(json.dumps(_schema(kind)))


def _run(check, msg, loop):
    try:
        check(msg)
    except Fail as e:
        raise e.wire_error() from None
    if loop is not None and msg["loop"] != loop:
        raise WireError(f"message for loop {short(msg['loop'])}, expected {loop!r}",
                        "wrong_loop")


def validate(kind: str, msg: dict, loop: str | None = None) -> dict:
    """Check an already-parsed message in place (number types normalised); return it.

    Raises
    ------
    WireError
        Not a valid ``kind`` message, or (``loop`` given) one for another loop.
    """
    fast = _FAST.get(kind, _UNSEEN)
    if fast is _UNSEEN:
        fast = _prepare(kind)
    if fast is not None and fast(msg, loop):
        return msg
    if type(msg) is not dict:
        raise WireError(f"not a JSON object (got {type_name(msg)})")
    _run(_check(_DECODE, kind), msg, loop)
    return msg


def decode(kind: str, data, loop: str | None = None) -> dict:
    """Parse and check one ``kind`` message.

    Parameters
    ----------
    kind : str
        Message kind, one of :data:`KINDS`.
    data : bytes, bytearray, memoryview or str
        The payload (UTF-8 JSON text).
    loop : str, optional
        When given, a message whose ``loop`` differs is rejected (``wrong_loop``).

    Returns
    -------
    dict
        The message; ``number`` fields are floats, ``integer`` fields ints.

    Raises
    ------
    WireError
        Anything wrong with the payload; ``.category`` says what kind of wrong.
    """
    fast = _FAST.get(kind, _UNSEEN)
    if fast is _UNSEEN:
        fast = _prepare(kind)
    if fast is not None and _orjson is not None:
        t = type(data)
        if (t is bytes or t is str) and len(data) <= MAX_PAYLOAD:
            try:
                msg = _orjson.loads(data)
            except ValueError:             # orjson.JSONDecodeError: the full path says why
                pass
            else:
                if fast(msg, loop):
                    return msg
    # Everything else (and the exact reason for a rejection) comes from stdlib json and
    # the compiled checks; what orjson parsed is not reused here.
    return _decode_full(kind, data, loop, fast)


def _decode_full(kind: str, data, loop: str | None, fast) -> dict:
    """:func:`decode` without orjson (``fast``: the kind's fast check or None)."""
    check = _check(_DECODE, kind)
    msg = parse(data)
    if fast is not None and fast(msg, loop):
        return msg
    if type(msg) is not dict:
        raise WireError(f"not a JSON object (got {type_name(msg)})")
    _run(check, msg, loop)
    return msg


def encode(kind: str, msg: dict) -> bytes:
    """Check ``msg`` against the ``kind`` schema and serialise it (compact UTF-8 JSON).

    ``msg`` is not modified.  float and int subclasses (numpy scalars) are written as
    plain numbers.

    Raises
    ------
    WireError
        ``msg`` is not a valid ``kind`` message (the sender's bug).
    """
    if not isinstance(msg, dict):
        raise WireError(f"not a JSON object (got {type_name(msg)})")
    _run(_check(_ENCODE, kind), msg, None)
    return dump(msg)


def pv_sample_encoder(loop: str):
    """A fast writer of ``pv_sample`` payloads for ``loop``.

    Returns ``write(seq, t, pv, mv_applied=None, saturated=None, resent=False) -> bytes``
    (``t`` s, ``pv`` PV units, ``mv_applied`` MV units; None omits an optional field);
    the bytes are those :func:`encode` writes for the same fields in that order.

    Raises
    ------
    ValueError
        ``loop`` is not a valid loop name.
    """
    from ._writers import pv_sample_encoder as writer
    return writer(loop)


def mv_command_encoder(loop: str):
    """A fast writer of ``mv_command`` payloads for ``loop``.

    Returns ``write(seq, t, mv, mode=None, fallback=None) -> bytes`` (``t`` s, ``mv``
    and ``fallback`` MV units; None omits an optional field); the bytes are those
    :func:`encode` writes for the same fields in that order.

    Raises
    ------
    ValueError
        ``loop`` is not a valid loop name.
    """
    from ._writers import mv_command_encoder as writer
    modes = frozenset(_schema("mv_command")["properties"]["mode"]["enum"])
    return writer(loop, modes)
