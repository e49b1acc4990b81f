"""The schema compiler: one JSON Schema node -> a check ``f(x) -> x``.

A check raises :class:`~schemas._common.Fail` on the first thing wrong, in a fixed order
(so one message always gets the same reason), and, when compiled for decoding, turns
JSON integers in ``number`` fields into floats and integral floats in ``integer`` fields
into ints, in place.  Only the keywords in :data:`KEYWORDS` are understood; any other
makes :func:`compile_check` raise :class:`~schemas._common.SchemaError` rather than
check half of what the schema says.

Private to :mod:`schemas.codec`.
"""
from __future__ import annotations

import re

from ._common import MAXF, Fail, SchemaError, short, type_name

#: Keywords that say nothing about validity.
ANNOTATIONS = frozenset({"$schema", "$id", "title", "description", "$comment", "examples",
                         "default", "$defs"})
#: Keywords the compiler checks, exactly as JSON Schema 2020-12 defines them.
KEYWORDS = frozenset({"type", "enum", "properties", "required", "additionalProperties",
                      "minProperties", "maxProperties", "items", "minItems", "maxItems",
                      "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum",
                      "minLength", "maxLength", "pattern", "$ref"})
_TYPES = frozenset({"null", "boolean", "integer", "number", "string", "array", "object"})
_LOCAL = "#/$defs/"


def ref_target(ref: str, root: dict):
    """The node a local ``#/$defs/<name>`` reference names in ``root``; None for any
    other reference."""
    return root["$defs"][ref[len(_LOCAL):]] if ref.startswith(_LOCAL) else None


def pattern(pat: str) -> re.Pattern:
    """``pat`` compiled with ECMA-262's ``$``, the dialect of JSON Schema.

    There ``$`` matches only at the very end; Python's also matches before a final
    newline, so an anchoring ``$`` becomes ``\\Z``.
    """
    return re.compile(pat[:-1] + r"\Z" if pat.endswith("$") and not pat.endswith("\\$")
                      else pat)


def finite_tree(x):
    """Check every number in an unconstrained subtree (iteratively: no recursion limit)."""
    stack = [x]
    while stack:
        v = stack.pop()
        if v is None or isinstance(v, (str, bool)):
            continue
        if isinstance(v, (int, float)):
            if not -MAXF <= v <= MAXF:
                raise Fail(f"{short(v, 24)} is not a finite float64 number", "non_finite")
        elif isinstance(v, dict):
            stack.extend(v.values())
        elif isinstance(v, (list, tuple)):
            stack.extend(v)
        else:
            raise Fail(f"{type(v).__name__} is not a JSON value")
    return x


def _never(x):
    raise Fail("no value is allowed here")


def compile_check(node, root: dict, coerce: bool):
    """A check ``f(x) -> x`` for schema ``node`` of the schema file ``root``.

    With ``coerce`` (decoding) number types are normalised in place; without (encoding)
    nothing is modified and float/int/str/dict subclasses and tuples are accepted as
    what json writes them as.

    Raises
    ------
    SchemaError
        ``node`` uses something this compiler does not check.
    """
    if node is True or node == {}:
        return finite_tree
    if node is False:
        return _never
    if not isinstance(node, dict):
        raise SchemaError(f"schema node must be an object or boolean, not {node!r}")
    unknown = set(node) - ANNOTATIONS - KEYWORDS
    if unknown:
        raise SchemaError(f"unsupported keyword(s) {sorted(unknown)}")
    if "$ref" in node:
        if set(node) & KEYWORDS != {"$ref"}:
            raise SchemaError("$ref beside other keywords is not supported")
        target = ref_target(node["$ref"], root)
        if target is None:
            raise SchemaError(f"only local #/$defs/ references are supported: "
                              f"{node['$ref']!r}")
        return compile_check(target, root, coerce)
    types = node.get("type")
    types = None if types is None else {types} if isinstance(types, str) else set(types)
    if types is not None and not types <= _TYPES:
        raise SchemaError(f"unknown type(s) {sorted(types - _TYPES)}")
    return _front(node, types, _typed_check(node, types, root, coerce))


def _typed_check(node, types, root, coerce):
    """The full check of ``node``: one handler per Python type of a parsed value."""
    tnames = "/".join(sorted(types)) if types else "any"

    def wrong(x):
        raise Fail(f"expected {tnames}, got {type_name(x)} {short(x, 24)}")

    def want(t: str) -> bool:
        return types is None or t in types

    on_float, on_int = _number_handlers(node, types, coerce, wrong)
    string = _string_check(node)
    obj = _object_check(node, root, coerce) or finite_tree
    arr = _array_check(node, root, coerce) or finite_tree
    enum = _enum_check(node)
    handlers = {float: on_float, int: on_int,
                str: _handler(want("string"), string, wrong),
                dict: _handler(want("object"), obj, wrong),
                list: _handler(want("array"), arr, wrong),
                bool: _handler(want("boolean"), None, wrong),
                type(None): _handler(want("null"), None, wrong)}
    handler = handlers.get

    def check(x):
        h = handler(type(x))
        if h is None:
            return other(x)      # checks the plain value, its enum included
        x = h(x)
        if enum is not None:
            enum(x)
        return x

    def other(x):
        # Decoding never sees another type.  Encoding accepts what json.dumps writes as
        # the same JSON (numpy.float64, str and dict subclasses, tuples), nothing else.
        if coerce:
            wrong(x)
        for base in (bool, float, int, str, dict):
            if isinstance(x, base):
                check(base(x))
                return x
        if isinstance(x, tuple):
            check(list(x))
            return x
        wrong(x)

    return check


def _handler(allowed: bool, then, wrong):
    """A value handler: ``wrong`` if the type is not allowed, else ``then(x)`` (a check
    whose result is ignored; None for none) and the value unchanged."""
    if not allowed:
        return wrong
    if then is None:
        return _same

    def handle(x):
        then(x)
        return x
    return handle


def _same(x):
    return x


def _number_handlers(node, types, coerce: bool, wrong):
    """(float handler, int handler): range, type and bounds, then normalisation."""
    number = _number_check(node)
    any_number = types is None or "number" in types
    any_int = any_number or "integer" in types
    to_int = coerce and types is not None and "integer" in types and "number" not in types
    to_float = coerce and types is not None and "number" in types and "integer" not in types

    def on_float(x):
        # Non-finite first: such a number is wrong wherever it stands.
        if not -MAXF <= x <= MAXF:
            raise Fail(f"{x!r} is not a finite float64 number", "non_finite")
        if not any_number and not (any_int and x.is_integer()):
            wrong(x)
        if number is not None:
            number(x)
        return int(x) if to_int else x

    def on_int(x):
        if not -MAXF <= x <= MAXF:
            raise Fail(f"{short(x, 24)} is outside the float64 range", "non_finite")
        if not any_int:
            wrong(x)
        if number is not None:
            number(x)
        return float(x) if to_float else x
    return on_float, on_int


def _front(node, types, check):
    """``check`` behind a one-test fast path for the common valid value (hot path)."""
    exclusive = "exclusiveMinimum" in node or "exclusiveMaximum" in node
    if types in ({"number"}, {"integer"}) and not exclusive and "enum" not in node:
        lo = max(node.get("minimum", -MAXF), -MAXF)
        hi = min(node.get("maximum", MAXF), MAXF)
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
            raise Fail(f"{x!r} is below the minimum {lo!r}")
        if hi is not None and x > hi:
            raise Fail(f"{x!r} is above the maximum {hi!r}")
        if xlo is not None and x <= xlo:
            raise Fail(f"{x!r} is not above {xlo!r}")
        if xhi is not None and x >= xhi:
            raise Fail(f"{x!r} is not below {xhi!r}")
    return number


def _string_check(node):
    nmin, nmax, pat = node.get("minLength"), node.get("maxLength"), node.get("pattern")
    if nmin is None and nmax is None and pat is None:
        return None
    rx = None if pat is None else pattern(pat)

    def string(x):
        if nmax is not None and len(x) > nmax:
            raise Fail(f"string of {len(x)} characters is longer than {nmax}")
        if nmin is not None and len(x) < nmin:
            raise Fail(f"string of {len(x)} characters is shorter than {nmin}")
        if rx is not None and rx.search(x) is None:
            raise Fail(f"{short(x)} does not match {pat}")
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
            raise Fail(f"{short(x)} is not one of {sorted(allowed)}")
    return enum


def _object_check(node, root, coerce):
    keys_ = ("properties", "required", "additionalProperties", "minProperties",
             "maxProperties")
    if not any(k in node for k in keys_):
        return None
    props = {k: compile_check(v, root, coerce)
             for k, v in node.get("properties", {}).items()}
    required = tuple(node.get("required", ()))
    addl = node.get("additionalProperties", True)
    closed = addl is False
    extra = None if addl is True or closed else compile_check(addl, root, coerce)
    pmin, pmax = node.get("minProperties"), node.get("maxProperties")
    props_get = props.get

    def obj(x):
        if pmax is not None and len(x) > pmax:
            raise Fail(f"object has {len(x)} fields, more than {pmax}")
        if pmin is not None and len(x) < pmin:
            raise Fail(f"object has {len(x)} fields, fewer than {pmin}")
        for k in required:
            if k not in x:
                raise Fail(f"missing field {k!r}")
        for k, v in x.items():
            c = props_get(k)
            if c is None:
                if closed:
                    raise Fail(f"unexpected field {short(k)}")
                if extra is None:
                    finite_tree(v)
                    continue
                c = extra
            try:
                nv = c(v)
            except Fail as e:
                e.path.append(k)
                raise
            if coerce and nv is not v:
                x[k] = nv           # a value replaced in place: the dict does not resize
    return obj


def _array_check(node, root, coerce):
    if not any(k in node for k in ("items", "minItems", "maxItems")):
        return None
    item = compile_check(node.get("items", True), root, coerce)
    nmin, nmax = node.get("minItems"), node.get("maxItems")

    def arr(x):
        if nmax is not None and len(x) > nmax:
            raise Fail(f"array of {len(x)} items is longer than {nmax}")
        if nmin is not None and len(x) < nmin:
            raise Fail(f"array of {len(x)} items is shorter than {nmin}")
        # The per-member step of _object_check's obj(), written again: a shared helper
        # would add a call per member, a tenth of the full path's time on nested kinds.
        for i, v in enumerate(x):
            try:
                nv = item(v)
            except Fail as e:
                e.path.append(i)
                raise
            if coerce and nv is not v:
                x[i] = nv
    return arr
