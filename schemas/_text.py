"""JSON text in and out with the stdlib, under the wire's limits and categories.

:func:`parse` is the decoder's full path: it alone says why a payload is not JSON
(``not_json``) or holds a ``NaN`` / ``Infinity`` literal (``non_finite``), which
Python's ``json`` would otherwise accept.  :func:`dump` writes compact UTF-8 JSON.

Private to :mod:`schemas.codec`.
"""
from __future__ import annotations

import json

from ._common import MAX_PAYLOAD, WireError


class _NonFinite(ValueError):
    pass


def _reject_constant(name: str):
    raise _NonFinite(f"{name} is not a JSON number (NaN and infinities are rejected)")


# Shared instances: json.loads / json.dumps with keyword arguments build one per call.
_DECODER = json.JSONDecoder(parse_constant=_reject_constant)
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
#: ``dumps(msg) -> str``: compact JSON text, no NaN or infinity.
dumps = _ENCODER.encode


#: Deepest nesting of arrays and objects parsed (the messages nest at most 4 deep; a
#: deeper valid value is still a schema error, not a parse error).  Near a thousand the
#: stdlib parser's recursion limit decides, and how deep it reaches depends on the
#: caller's own stack: a 954-deep array parsed in one call and failed in the next, so
#: the verdict on one payload was not one.  Well below that, whatever the caller.
MAX_DEPTH = 400


def _too_deep(text: str) -> bool:
    """Whether ``text`` nests arrays or objects more than :data:`MAX_DEPTH` deep
    (brackets inside strings not counted); only payloads with that many brackets are
    scanned."""
    if text.count("[") + text.count("{") <= MAX_DEPTH:
        return False
    depth, in_str, esc = 0, False, False
    for ch in text:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                return True
        elif ch in "]}":
            depth -= 1
    return False


def _raw_decode(text: str):
    try:
        return _DECODER.raw_decode(text)
    except json.JSONDecodeError:
        if text[:1] in (" ", "\t", "\n", "\r"):
            return _DECODER.decode(text), len(text)
        raise


def _text_of(data) -> str:
    """``data`` as text, within :data:`MAX_PAYLOAD` (``not_json`` otherwise)."""
    if type(data) is str:
        if len(data) > MAX_PAYLOAD:
            raise WireError(f"payload of {len(data)} characters exceeds {MAX_PAYLOAD}",
                            "not_json")
        return data
    if len(data) > MAX_PAYLOAD:
        raise WireError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD}", "not_json")
    try:
        return data.decode("utf-8") if type(data) is bytes else bytes(data).decode("utf-8")
    except UnicodeDecodeError as e:
        raise WireError(f"not UTF-8: {e.reason} at byte {e.start}", "not_json") from None
    except TypeError:
        raise WireError(f"payload must be bytes or str, not {type(data).__name__}",
                        "not_json") from None


def parse(data):
    """The JSON value of a payload (bytes, bytearray, memoryview or str).

    Raises
    ------
    WireError
        ``not_json``: too long, not UTF-8, not one JSON value; ``non_finite``: a ``NaN``
        or infinity literal.
    """
    text = _text_of(data)
    if _too_deep(text):
        raise WireError(f"not JSON here: nested too deeply (more than {MAX_DEPTH})", "not_json")
    try:
        # raw_decode skips json.loads' two whitespace scans; trailing text (JSON allows
        # only whitespace there) is checked by hand, leading whitespace takes the slow path.
        msg, end = _raw_decode(text)
        if end != len(text) and text[end:].strip(" \t\n\r"):
            raise ValueError(f"extra data at character {end}")
    except _NonFinite as e:
        raise WireError(str(e), "non_finite") from None
    except RecursionError:
        raise WireError("not JSON: nested too deeply", "not_json") from None
    except ValueError as e:              # JSONDecodeError, or an integer of > 4300 digits
        raise WireError(f"not JSON: {str(e)[:120]}", "not_json") from None
    return msg


def dump(msg) -> bytes:
    """Compact UTF-8 JSON of an already checked message.

    Raises
    ------
    WireError
        It cannot be written as JSON (``schema``), or exceeds :data:`MAX_PAYLOAD`
        (``not_json``).
    """
    try:
        data = dumps(msg).encode("utf-8")
    except (TypeError, ValueError) as e:
        raise WireError(f"cannot serialise: {e}") from None
    if len(data) > MAX_PAYLOAD:
        raise WireError(f"message of {len(data)} bytes exceeds {MAX_PAYLOAD}", "not_json")
    return data
