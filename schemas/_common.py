"""What every part of the codec shares: the error types, the limits, value printing.

Private to :mod:`schemas.codec`, which re-exports the public names.
"""
from __future__ import annotations

import sys

#: Largest payload decoded or encoded, bytes.  The largest legitimate message (a plant
#: description with its state vector) is a few kB; the cap bounds the work one hostile
#: payload can cause.
MAX_PAYLOAD = 65536

#: Rejection reasons: not UTF-8 JSON text within the limits / JSON but not the schema /
#: a non-finite or out-of-range number / a valid message for another loop.
CATEGORIES = ("not_json", "schema", "non_finite", "wrong_loop")

#: Largest finite float64; every wire number lies in [-MAXF, MAXF].
MAXF = sys.float_info.max


class WireError(ValueError):
    """A payload that is not a valid message of its kind.

    Attributes
    ----------
    reason : str
        One line saying what is wrong (also ``str(error)``).
    category : str
        One of :data:`CATEGORIES`.
    """

    __module__ = "schemas.codec"           # where callers import it from

    def __init__(self, reason: str, category: str = "schema") -> None:
        super().__init__(reason)
        self.reason = reason
        self.category = category


class SchemaError(ValueError):
    """A schema file the compiler cannot honour exactly (a bug in the contract)."""

    __module__ = "schemas.codec"


class Fail(Exception):
    """Raised by a compiled check; the path is filled in on the way out.

    A check deep inside a message cannot know where it stands, so each enclosing object
    or array check appends its key or index while the exception passes through.
    """

    def __init__(self, msg: str, category: str = "schema") -> None:
        self.msg = msg
        self.category = category
        self.path: list = []

    def wire_error(self) -> WireError:
        where = ".".join(str(p) for p in reversed(self.path))
        return WireError(f"{where}: {self.msg}" if where else self.msg, self.category)


def type_name(x) -> str:
    """The JSON type name of a Python value (its class name if it has none)."""
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "boolean"
    if isinstance(x, (int, float)):
        return "number"
    if isinstance(x, str):
        return "string"
    if isinstance(x, (list, tuple)):
        return "array"
    if isinstance(x, dict):
        return "object"
    return type(x).__name__


def short(x, n: int = 40) -> str:
    """``repr(x)`` cut to ``n`` characters, for one-line reasons."""
    try:
        s = repr(x)
    except ValueError:                    # an int too long to print (> 4300 digits)
        return f"<integer of {x.bit_length()} bits>"
    return s if len(s) <= n else s[:n] + "..."


def load_orjson():
    """The orjson module, or None when it is not installed (stdlib json then does all)."""
    try:
        import orjson
    except ImportError:                    # pragma: no cover - an optional speed-up
        return None
    return orjson
