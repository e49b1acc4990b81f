"""Encode and decode wire messages, checked against the schema files at the boundary.

Every message is one JSON object, UTF-8, at most :data:`MAX_PAYLOAD` bytes, described by
``schemas/<kind>.json``.  A generic JSON Schema validator costs far too much per PV
sample, so each schema file is compiled once, at import, into a few nested Python
closures that check exactly the keywords used here (``type``, ``properties``,
``required``, ``additionalProperties``, ``enum``, numeric and length bounds,
``pattern``, ``items``, local ``$ref``); a schema file using any other keyword fails at
import rather than being half-checked.  ``tests/test_schemas.py`` proves these checks
and the ``jsonschema`` library agree on a large fuzzed corpus.

JSON has no NaN or infinity, and every number here is an IEEE-754 double: a ``NaN`` /
``Infinity`` literal (which Python's ``json`` would accept) or a number outside the
float64 range (``1e400``) is rejected as ``non_finite``.  Decoding also turns JSON
integers in ``number`` fields into floats and integral floats in ``integer`` fields
into ints, so a consumer sees one Python type per field.

Every failure is one :class:`WireError` whose :attr:`~WireError.category` is one of
:data:`CATEGORIES`, for the rejection counters of the services.

Hot path: a flat message schema (``pv_sample``, ``mv_command``, ...) also gets one
generated function that says whether a parsed message is valid *and* already in its
normalised form (every field of its exact type and in range, no extra field), so the
common message costs a single parse (orjson when installed) and one call.  Anything that
check does not accept takes the full path (stdlib json and the compiled checks), which
alone decides what is wrong and how to normalise; ``tests/test_schemas.py`` proves both
paths give the same result, error category and reason on the fuzzed corpus.
"""
from __future__ import annotations

import json
import re
import sys
from importlib import resources

from . import keys

try:                                       # the fast parser of the hot path (optional)
    import orjson as _orjson
except ImportError:                        # pragma: no cover - stdlib json does it all
    _orjson = None

__all__ = ["WireError", "CATEGORIES", "KINDS", "MAX_PAYLOAD", "schema", "validate",
           "decode", "encode", "pv_sample_encoder", "mv_command_encoder"]

#: Largest payload decoded or encoded, bytes.  The largest legitimate message (a plant
#: description with its state vector) is a few kB; the cap bounds the work one hostile
#: payload can cause.
MAX_PAYLOAD = 65536

#: Rejection reasons: not UTF-8 JSON text within the limits / JSON but not the schema /
#: a non-finite or out-of-range number / a valid message for another loop.
CATEGORIES = ("not_json", "schema", "non_finite", "wrong_loop")

_MAXF = sys.float_info.max


class WireError(ValueError):
    """A payload that is not a valid message of its kind.

    Attributes
    ----------
    reason : str
        One line saying what is wrong (also ``str(error)``).
    category : str
        One of :data:`CATEGORIES`.
    """

    def __init__(self, reason: str, category: str = "schema") -> None:
        super().__init__(reason)
        self.reason = reason
        self.category = category


class _Fail(Exception):
    """Internal: raised by a compiled check; the path is filled in on the way out."""

    def __init__(self, msg: str, category: str = "schema") -> None:
        self.msg = msg
        self.category = category
        self.path: list = []

    def wire_error(self) -> WireError:
        where = ".".join(str(p) for p in reversed(self.path))
        return WireError(f"{where}: {self.msg}" if where else self.msg, self.category)


class _NonFinite(ValueError):
    pass


def _reject_constant(name: str):
    raise _NonFinite(f"{name} is not a JSON number (NaN and infinities are rejected)")


# A shared decoder: json.loads with keyword arguments would build a new one per call.
_DECODER = json.JSONDecoder(parse_constant=_reject_constant)
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def _raw_decode(text: str):
    try:
        return _DECODER.raw_decode(text)
    except json.JSONDecodeError:
        if text[:1] in (" ", "\t", "\n", "\r"):
            return _DECODER.decode(text), len(text)
        raise


def _type_name(x) -> str:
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


def _short(x, n: int = 40) -> str:
    try:
        s = repr(x)
    except ValueError:                    # an int too long to print (> 4300 digits)
        return f"<integer of {x.bit_length()} bits>"
    return s if len(s) <= n else s[:n] + "..."


# -- the compiler -------------------------------------------------------------------------

_ANNOTATIONS = {"$schema", "$id", "title", "description", "$comment", "examples",
                "default", "$defs"}
_KEYWORDS = {"type", "enum", "properties", "required", "additionalProperties",
             "minProperties", "maxProperties", "items", "minItems", "maxItems", "minimum",
             "maximum", "exclusiveMinimum", "exclusiveMaximum", "minLength", "maxLength",
             "pattern", "$ref"}
_TYPES = {"null", "boolean", "integer", "number", "string", "array", "object"}


class SchemaError(ValueError):
    """A schema file the compiler cannot honour exactly (a bug in the contract)."""


def _finite_tree(x):
    """Check every number in an unconstrained subtree (iteratively: no recursion limit)."""
    stack = [x]
    while stack:
        v = stack.pop()
        if v is None or isinstance(v, (str, bool)):
            continue
        if isinstance(v, (int, float)):
            if not -_MAXF <= v <= _MAXF:
                raise _Fail(f"{_short(v, 24)} is not a finite float64 number", "non_finite")
        elif isinstance(v, dict):
            stack.extend(v.values())
        elif isinstance(v, (list, tuple)):
            stack.extend(v)
        else:
            raise _Fail(f"{type(v).__name__} is not a JSON value")
    return x


def _compile(node, root: dict, coerce: bool):
    """A check ``f(x) -> x`` for schema ``node``.

    With ``coerce`` (decoding) number types are normalised in place; without (encoding)
    nothing is modified and float/int/str/dict subclasses and tuples are accepted as
    what json writes them as.
    """
    if node is True or node == {}:
        return _finite_tree
    if node is False:
        def never(x):
            raise _Fail("no value is allowed here")
        return never
    if not isinstance(node, dict):
        raise SchemaError(f"schema node must be an object or boolean, not {node!r}")
    unknown = set(node) - _ANNOTATIONS - _KEYWORDS
    if unknown:
        raise SchemaError(f"unsupported keyword(s) {sorted(unknown)}")
    if "$ref" in node:
        if set(node) & _KEYWORDS != {"$ref"}:
            raise SchemaError("$ref beside other keywords is not supported")
        ref = node["$ref"]
        if not ref.startswith("#/$defs/"):
            raise SchemaError(f"only local #/$defs/ references are supported: {ref!r}")
        return _compile(root["$defs"][ref[len("#/$defs/"):]], root, coerce)

    types = node.get("type")
    types = None if types is None else {types} if isinstance(types, str) else set(types)
    if types is not None and not types <= _TYPES:
        raise SchemaError(f"unknown type(s) {sorted(types - _TYPES)}")
    number = _number_check(node)
    string = _string_check(node)
    obj = _object_check(node, root, coerce)
    arr = _array_check(node, root, coerce)
    enum = _enum_check(node)

    def want(t):
        return types is None or t in types
    any_number = want("number")
    any_int = any_number or want("integer")
    to_int = coerce and types is not None and "integer" in types and "number" not in types
    to_float = coerce and types is not None and "number" in types and "integer" not in types
    want_str, want_obj, want_arr = want("string"), want("object"), want("array")
    want_bool, want_null = want("boolean"), want("null")
    tnames = "/".join(sorted(types)) if types else "any"

    def wrong(x):
        raise _Fail(f"expected {tnames}, got {_type_name(x)} {_short(x, 24)}")

    def check(x):
        t = type(x)
        if t is float:
            # Non-finite first: such a number is wrong wherever it stands.
            if not -_MAXF <= x <= _MAXF:
                raise _Fail(f"{x!r} is not a finite float64 number", "non_finite")
            if not any_number and not (any_int and x.is_integer()):
                wrong(x)
            if number is not None:
                number(x)
            if to_int:
                x = int(x)
        elif t is int:
            if not -_MAXF <= x <= _MAXF:
                raise _Fail(f"{_short(x, 24)} is outside the float64 range", "non_finite")
            if not any_int:
                wrong(x)
            if number is not None:
                number(x)
            if to_float:
                x = float(x)
        elif t is str:
            if not want_str:
                wrong(x)
            if string is not None:
                string(x)
        elif t is dict:
            if not want_obj:
                wrong(x)
            if obj is not None:
                obj(x)
            else:
                _finite_tree(x)
        elif t is list:
            if not want_arr:
                wrong(x)
            if arr is not None:
                arr(x)
            else:
                _finite_tree(x)
        elif t is bool:
            if not want_bool:
                wrong(x)
        elif x is None:
            if not want_null:
                wrong(x)
        elif not coerce:
            subclass(x)
        else:
            wrong(x)
        if enum is not None:
            enum(x)
        return x

    def subclass(x):
        # Encoding only: accept what json.dumps writes as the same JSON (numpy.float64,
        # str and dict subclasses, tuples), and nothing else.
        for base in (bool, float, int, str, dict):
            if isinstance(x, base):
                check(base(x))
                return
        if isinstance(x, tuple):
            check(list(x))
            return
        wrong(x)

    return _front(node, types, check)


def _front(node, types, check):
    """``check`` behind a one-test fast path for the common valid value (hot path)."""
    exclusive = "exclusiveMinimum" in node or "exclusiveMaximum" in node
    if types in ({"number"}, {"integer"}) and not exclusive and "enum" not in node:
        lo = max(node.get("minimum", -_MAXF), -_MAXF)
        hi = min(node.get("maximum", _MAXF), _MAXF)
        exact = float if types == {"number"} else int

        def fast_number(x):
            if type(x) is exact and lo <= x <= hi:
                return x
            return check(x)
        return fast_number
    if types == {"boolean"} and "enum" not in node:
        def fast_bool(x):
            return x if type(x) is bool else check(x)
        return fast_bool
    if types == {"string"} or (types is None and "enum" in node):
        # A string that passed once always passes: remember a few (loop names, modes).
        seen: set = set()

        def fast_string(x):
            if type(x) is str and x in seen:
                return x
            x = check(x)
            if type(x) is str and len(seen) < 256:
                seen.add(x)
            return x
        return fast_string
    return check


def _number_check(node):
    lo, hi = node.get("minimum"), node.get("maximum")
    xlo, xhi = node.get("exclusiveMinimum"), node.get("exclusiveMaximum")
    if lo is None and hi is None and xlo is None and xhi is None:
        return None

    def number(x):
        if lo is not None and x < lo:
            raise _Fail(f"{x!r} is below the minimum {lo!r}")
        if hi is not None and x > hi:
            raise _Fail(f"{x!r} is above the maximum {hi!r}")
        if xlo is not None and x <= xlo:
            raise _Fail(f"{x!r} is not above {xlo!r}")
        if xhi is not None and x >= xhi:
            raise _Fail(f"{x!r} is not below {xhi!r}")
    return number


def _pattern(pat: str):
    # ECMA-262 '$' (the dialect of JSON Schema) matches only at the very end; Python's
    # also matches before a final newline, so translate an anchoring '$'.
    return re.compile(pat[:-1] + r"\Z" if pat.endswith("$") and not pat.endswith("\\$")
                      else pat)


def _string_check(node):
    nmin, nmax, pat = node.get("minLength"), node.get("maxLength"), node.get("pattern")
    if nmin is None and nmax is None and pat is None:
        return None
    rx = None if pat is None else _pattern(pat)

    def string(x):
        if nmax is not None and len(x) > nmax:
            raise _Fail(f"string of {len(x)} characters is longer than {nmax}")
        if nmin is not None and len(x) < nmin:
            raise _Fail(f"string of {len(x)} characters is shorter than {nmin}")
        if rx is not None and rx.search(x) is None:
            raise _Fail(f"{_short(x)} does not match {pat}")
    return string


def _enum_check(node):
    if "enum" not in node:
        return None
    values = node["enum"]
    if not all(isinstance(v, str) for v in values):
        raise SchemaError("only string enums are supported")
    allowed = frozenset(values)

    def enum(x):
        if type(x) is not str or x not in allowed:
            raise _Fail(f"{_short(x)} is not one of {sorted(allowed)}")
    return enum


def _object_check(node, root, coerce):
    keys_ = ("properties", "required", "additionalProperties", "minProperties",
             "maxProperties")
    if not any(k in node for k in keys_):
        return None
    props = {k: _compile(v, root, coerce) for k, v in node.get("properties", {}).items()}
    required = tuple(node.get("required", ()))
    addl = node.get("additionalProperties", True)
    closed = addl is False
    extra = None if addl is True or closed else _compile(addl, root, coerce)
    pmin, pmax = node.get("minProperties"), node.get("maxProperties")
    props_get = props.get

    def obj(x):
        if pmax is not None and len(x) > pmax:
            raise _Fail(f"object has {len(x)} fields, more than {pmax}")
        if pmin is not None and len(x) < pmin:
            raise _Fail(f"object has {len(x)} fields, fewer than {pmin}")
        for k in required:
            if k not in x:
                raise _Fail(f"missing field {k!r}")
        for k, v in x.items():
            c = props_get(k)
            if c is None:
                if closed:
                    raise _Fail(f"unexpected field {_short(k)}")
                if extra is None:
                    _finite_tree(v)
                    continue
                c = extra
            try:
                nv = c(v)
            except _Fail as e:
                e.path.append(k)
                raise
            if coerce and nv is not v:
                x[k] = nv           # a value replaced in place: the dict does not resize
    return obj


def _array_check(node, root, coerce):
    if not any(k in node for k in ("items", "minItems", "maxItems")):
        return None
    item = _compile(node.get("items", True), root, coerce)
    nmin, nmax = node.get("minItems"), node.get("maxItems")

    def arr(x):
        if nmax is not None and len(x) > nmax:
            raise _Fail(f"array of {len(x)} items is longer than {nmax}")
        if nmin is not None and len(x) < nmin:
            raise _Fail(f"array of {len(x)} items is shorter than {nmin}")
        for i, v in enumerate(x):
            try:
                nv = item(v)
            except _Fail as e:
                e.path.append(i)
                raise
            if coerce and nv is not v:
                x[i] = nv
    return arr


# -- the schema files ---------------------------------------------------------------------

def _load_schemas() -> dict[str, dict]:
    out = {}
    for f in sorted(resources.files(__package__).iterdir(), key=lambda p: p.name):
        if f.name.endswith(".json"):
            out[f.name[:-5]] = json.loads(f.read_text(encoding="utf-8"))
    return out


_SCHEMAS = _load_schemas()
#: Message kinds, one per schema file (``pv_sample``, ``mv_command``, ...).
KINDS = tuple(_SCHEMAS)
_DECODE = {k: _compile(s, s, True) for k, s in _SCHEMAS.items()}
_ENCODE = {k: _compile(s, s, False) for k, s in _SCHEMAS.items()}


# -- the hot path: one generated check per flat message kind ------------------------------

_FAST_KEYWORDS = {"type", "enum", "minimum", "maximum", "exclusiveMinimum",
                  "exclusiveMaximum", "minLength", "maxLength", "pattern"}


def _fast_string(nmin, nmax, rx):
    """(cache, check) for a constrained string field: valid strings are remembered."""
    seen: set = set()

    def ok(v: str) -> bool:
        if ((nmin is None or len(v) >= nmin) and (nmax is None or len(v) <= nmax)
                and (rx is None or rx.search(v) is not None)):
            if len(seen) < 256:
                seen.add(v)
            return True
        return False
    return seen, ok


def _fast_condition(node, root, i: int, env: dict, v: str) -> str | None:
    """Python expression on the variable ``v``, true only if its value is valid against
    ``node`` and of its exact decoded type (float in a number field, int in an integer
    one), so decoding would leave it as it is; None when ``node`` is not a plain scalar
    this can say.  Constants go into ``env`` under names ending in ``i``."""
    if not isinstance(node, dict):
        return None
    if "$ref" in node:
        ref = node["$ref"]
        if len(node.keys() & _KEYWORDS) != 1 or not ref.startswith("#/$defs/"):
            return None
        return _fast_condition(root["$defs"][ref[len("#/$defs/"):]], root, i, env, v)
    if (node.keys() & _KEYWORDS) - _FAST_KEYWORDS:
        return None
    t = node.get("type")
    if "enum" in node:
        values = node["enum"]
        if (t not in (None, "string") or not all(type(x) is str for x in values)
                or node.keys() & (_FAST_KEYWORDS - {"type", "enum"})):
            return None
        env[f"_E{i}"] = frozenset(values)
        return f"type({v}) is str and {v} in _E{i}"
    if t == "boolean":
        return f"type({v}) is bool" if node.keys() & _FAST_KEYWORDS == {"type"} else None
    if t in ("number", "integer"):
        if node.keys() & {"minLength", "maxLength", "pattern"}:
            return None
        env[f"_LO{i}"] = max(node.get("minimum", -_MAXF), -_MAXF)
        env[f"_HI{i}"] = min(node.get("maximum", _MAXF), _MAXF)
        exact = "float" if t == "number" else "int"
        cond = f"type({v}) is {exact} and _LO{i} <= {v} <= _HI{i}"
        if "exclusiveMinimum" in node:
            env[f"_XLO{i}"] = node["exclusiveMinimum"]
            cond += f" and _XLO{i} < {v}"
        if "exclusiveMaximum" in node:
            env[f"_XHI{i}"] = node["exclusiveMaximum"]
            cond += f" and {v} < _XHI{i}"
        return cond
    if t == "string":
        if node.keys() & {"minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"}:
            return None
        nmin, nmax, pat = node.get("minLength"), node.get("maxLength"), node.get("pattern")
        if nmin is None and nmax is None and pat is None:
            return f"type({v}) is str"
        env[f"_S{i}"], env[f"_s{i}"] = _fast_string(
            nmin, nmax, None if pat is None else _pattern(pat))
        return f"type({v}) is str and ({v} in _S{i} or _s{i}({v}))"
    return None                 # null, unions, containers: the full path


def _fast_check(schema_: dict):
    """``fast(msg, loop) -> bool`` for a flat object schema (every property a plain
    scalar, no additional properties), or None.

    True means ``msg`` is a dict valid against the schema, already normalised, and (if
    ``loop`` is given) of that loop: exactly the messages the full path would return
    unchanged.  False says nothing; the full path then decides (and explains).
    """
    if (schema_.get("type") != "object" or schema_.get("additionalProperties") is not False
            or (schema_.keys() & _KEYWORDS) - {"type", "properties", "required",
                                              "additionalProperties"}):
        return None
    props = schema_.get("properties", {})
    required = list(dict.fromkeys(schema_.get("required", ())))
    if not set(required) <= set(props):
        return None
    env: dict = {"_KEYS": frozenset(props)}
    # Required fields are fetched into v0, v1, ... and tested in one expression (none
    # allows null, so a missing one fails as None); optional ones only when present.
    body = ["def fast(m, loop):",
            "    if type(m) is not dict or not m.keys() <= _KEYS:",
            "        return False",
            "    g = m.get"]
    tests = []
    for i, k in enumerate(required):
        cond = _fast_condition(props[k], schema_, i, env, f"v{i}")
        if cond is None:
            return None
        body.append(f"    v{i} = g({k!r})")
        tests.append(f"({cond})")
        if k == "loop":
            tests.append(f"(loop is None or v{i} == loop)")
    if "loop" not in required:
        tests.append("loop is None")
    body += ["    if not (" + "\n            and ".join(tests) + "):",
             "        return False"]
    optional = [k for k in props if k not in required]
    if optional:
        body.append(f"    if len(m) > {len(required)}:")
    for i, k in enumerate(optional, len(required)):
        cond = _fast_condition(props[k], schema_, i, env, "v")
        if cond is None:
            return None
        body += [f"        if {k!r} in m:",
                 f"            v = m[{k!r}]",
                 f"            if not ({cond}):",
                 "                return False"]
    body.append("    return True")
    src = "\n".join(body) + "\n"
    exec(compile(src, f"<codec fast check {schema_.get('$id', '?')}>", "exec"), env)
    fast = env["fast"]
    fast.source = src
    return fast


#: kind -> generated fast check, for the kinds whose schema allows one.
_FAST = {k: f for k, f in ((k, _fast_check(s)) for k, s in _SCHEMAS.items()) if f}


def schema(kind: str) -> dict:
    """The JSON Schema of message ``kind`` (a fresh copy)."""
    return json.loads(json.dumps(_SCHEMAS[_known(kind)]))


def _known(kind: str) -> str:
    if kind not in _SCHEMAS:
        raise KeyError(f"unknown message kind {kind!r}; known: {', '.join(KINDS)}")
    return kind


def _run(check, msg, loop):
    try:
        check(msg)
    except _Fail as e:
        raise e.wire_error() from None
    if loop is not None and msg["loop"] != loop:
        raise WireError(f"message for loop {_short(msg['loop'])}, expected {loop!r}",
                        "wrong_loop")


def validate(kind: str, msg: dict, loop: str | None = None) -> dict:
    """Check an already-parsed message in place (number types normalised); return it.

    Raises
    ------
    WireError
        Not a valid ``kind`` message, or (``loop`` given) one for another loop.
    """
    fast = _FAST.get(kind)
    if fast is not None and fast(msg, loop):
        return msg
    if type(msg) is not dict:
        raise WireError(f"not a JSON object (got {_type_name(msg)})")
    _run(_DECODE[_known(kind)], msg, loop)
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
    fast = _FAST.get(kind)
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
    check = _DECODE.get(kind) or _DECODE[_known(kind)]
    if type(data) is not str:
        if len(data) > MAX_PAYLOAD:
            raise WireError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD}", "not_json")
        try:
            text = data.decode("utf-8") if type(data) is bytes else bytes(data).decode("utf-8")
        except UnicodeDecodeError as e:
            raise WireError(f"not UTF-8: {e.reason} at byte {e.start}", "not_json") from None
        except TypeError:
            raise WireError(f"payload must be bytes or str, not {type(data).__name__}",
                            "not_json") from None
    else:
        text = data
        if len(text) > MAX_PAYLOAD:
            raise WireError(f"payload of {len(text)} characters exceeds {MAX_PAYLOAD}",
                            "not_json")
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
    if fast is not None and fast(msg, loop):
        return msg
    if type(msg) is not dict:
        raise WireError(f"not a JSON object (got {_type_name(msg)})")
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
        raise WireError(f"not a JSON object (got {_type_name(msg)})")
    _run(_ENCODE[_known(kind)], msg, None)
    try:
        data = _ENCODER.encode(msg).encode("utf-8")
    except (TypeError, ValueError) as e:
        raise WireError(f"cannot serialise: {e}") from None
    if len(data) > MAX_PAYLOAD:
        raise WireError(f"message of {len(data)} bytes exceeds {MAX_PAYLOAD}", "not_json")
    return data


# -- hot-path writers ---------------------------------------------------------------------
#
# The two per-sample messages are written by string formatting rather than through a
# dict and json: a fraction of the cost, and tests prove the bytes equal encode()'s.
# float.__repr__ is what json writes for a float, so the text is identical.  With orjson,
# a message whose floats are all 0 or of magnitude >= 1e-4 is written by orjson.dumps
# instead (formatting three floats is most of the cost otherwise): there orjson's
# shortest round-trip text is repr's to the byte, below it orjson writes 0.00001 where
# repr writes 1e-05, so those take the formatting path.

_MAX_SEQ = 2**53 - 1


def _orjson_writes_like_json() -> bool:
    """orjson writes these messages byte for byte as json does (else it is not used)."""
    if _orjson is None:
        return False
    probes = [0.0, -0.0, 1e-4, -1e-4, 0.00012, 0.1, 0.5123456789012345, 1 / 3, 2 / 3, 100.0,
              123456.789, 1e15, 9999999999999998.0, 1e16, 1.2345678901234567e17, 1e22,
              1.5e300, _MAXF, -_MAXF, 0, 1, _MAX_SEQ, True, False, "a-Z_09"]
    msg = {"loop": "x", "seq": 1, "t": 0.5, "pv": -2.5, "saturated": False}
    try:
        return (all(_orjson.dumps(x) == json.dumps(x).encode() for x in probes)
                and _orjson.dumps(msg) == _ENCODER.encode(msg).encode())
    except Exception:                      # pragma: no cover - an incompatible orjson
        return False


_DUMPS = _orjson.dumps if _orjson_writes_like_json() else None


def _finite(name: str, x) -> str:
    x = float(x)
    if not -_MAXF <= x <= _MAXF:
        raise WireError(f"{name}: {x!r} is not a finite float64 number", "non_finite")
    return x.__repr__()


def _seq(seq) -> int:
    if type(seq) is not int or not 0 <= seq <= _MAX_SEQ:
        raise WireError(f"seq: {_short(seq)} is not an integer in [0, 2**53 - 1]")
    return seq


def _time(t) -> str:
    s = _finite("t", t)
    if t < 0:
        raise WireError(f"t: {t!r} is below the minimum 0")
    return s


def pv_sample_encoder(loop: str):
    """A fast writer of ``pv_sample`` payloads for ``loop``.

    Returns ``write(seq, t, pv, mv_applied=None, saturated=None, resent=False) -> bytes``
    (``t`` s, ``pv`` PV units, ``mv_applied`` MV units; None omits an optional field);
    the bytes are those :func:`encode` writes for the same fields in that order.
    """
    loop = str(keys.check_loop(loop))
    head = '{"loop":' + json.dumps(loop) + ',"seq":'
    dumps = _DUMPS

    def checked(seq, t, pv, mv_applied, saturated, resent) -> bytes:
        s = f'{head}{_seq(seq)},"t":{_time(t)},"pv":{_finite("pv", pv)}'
        if mv_applied is not None:
            s += ',"mv_applied":' + _finite("mv_applied", mv_applied)
        if saturated is not None:
            s += ',"saturated":true' if saturated else ',"saturated":false'
        if resent:
            s += ',"resent":true'
        return (s + "}").encode()

    def write(seq, t, pv, mv_applied=None, saturated=None, resent=False) -> bytes:
        # Exact types in range (what the services pass) in one test; anything else, and
        # every refusal, through the checked writer above.
        if (type(seq) is int and 0 <= seq <= _MAX_SEQ and type(t) is float
                and 0.0 <= t <= _MAXF and type(pv) is float and -_MAXF <= pv <= _MAXF
                and resent is False):
            if (type(mv_applied) is float and -_MAXF <= mv_applied <= _MAXF
                    and (saturated is False or saturated is True)):
                if (dumps is not None and (t >= 1e-4 or t == 0.0)
                        and (pv >= 1e-4 or pv <= -1e-4 or pv == 0.0)
                        and (mv_applied >= 1e-4 or mv_applied <= -1e-4 or mv_applied == 0.0)):
                    return dumps({"loop": loop, "seq": seq, "t": t, "pv": pv,
                                  "mv_applied": mv_applied, "saturated": saturated})
                return (f'{head}{seq},"t":{t!r},"pv":{pv!r},"mv_applied":{mv_applied!r}'
                        + (',"saturated":true}' if saturated else ',"saturated":false}')
                        ).encode()
            if mv_applied is None and saturated is None:
                return f'{head}{seq},"t":{t!r},"pv":{pv!r}}}'.encode()
        return checked(seq, t, pv, mv_applied, saturated, resent)
    return write


_MODES = frozenset(_SCHEMAS["mv_command"]["properties"]["mode"]["enum"])


def mv_command_encoder(loop: str):
    """A fast writer of ``mv_command`` payloads for ``loop``.

    Returns ``write(seq, t, mv, mode=None) -> bytes`` (``t`` s, ``mv`` MV units); the
    bytes are those :func:`encode` writes for the same fields in that order.
    """
    loop = str(keys.check_loop(loop))
    head = '{"loop":' + json.dumps(loop) + ',"seq":'
    dumps = _DUMPS

    def checked(seq, t, mv, mode) -> bytes:
        s = f'{head}{_seq(seq)},"t":{_time(t)},"mv":{_finite("mv", mv)}'
        if mode is not None:
            if mode not in _MODES:
                raise WireError(f"mode: {_short(mode)} is not one of {sorted(_MODES)}")
            s += ',"mode":"' + mode + '"'
        return (s + "}").encode()

    def write(seq, t, mv, mode=None) -> bytes:
        if (type(seq) is int and 0 <= seq <= _MAX_SEQ and type(t) is float
                and 0.0 <= t <= _MAXF and type(mv) is float and -_MAXF <= mv <= _MAXF):
            if (dumps is not None and (t >= 1e-4 or t == 0.0)
                    and (mv >= 1e-4 or mv <= -1e-4 or mv == 0.0)):
                if mode is None:
                    return dumps({"loop": loop, "seq": seq, "t": t, "mv": mv})
                if type(mode) is str and mode in _MODES:
                    return dumps({"loop": loop, "seq": seq, "t": t, "mv": mv, "mode": mode})
            elif mode is None:
                return f'{head}{seq},"t":{t!r},"mv":{mv!r}}}'.encode()
            elif type(mode) is str and mode in _MODES:
                return f'{head}{seq},"t":{t!r},"mv":{mv!r},"mode":"{mode}"}}'.encode()
        return checked(seq, t, mv, mode)
    return write
