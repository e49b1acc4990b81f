"""The hot path: one generated check per flat message kind.

A flat message schema (``pv_sample``, ``mv_command``, ...: an object whose every required
property is a plain scalar, no additional properties; an optional property that is not,
such as ``mv_command.fallback_plan``, sends the messages that carry it to the full
path) gets one Python function, generated from
the schema, that says whether a parsed message is valid *and* already in its normalised
form (every field of its exact type and in range, no extra field), so the common message
costs one parse and one call.  It only ever says yes for messages the full path (the
compiled checks) would return unchanged; anything else goes there, which alone decides
what is wrong and how to normalise.

Private to :mod:`schemas.codec`.
"""
from __future__ import annotations

from ._common import MAXF
from ._compile import KEYWORDS, pattern, ref_target

_FAST_KEYWORDS = frozenset({"type", "enum", "minimum", "maximum", "exclusiveMinimum",
                            "exclusiveMaximum", "minLength", "maxLength", "pattern"})
_NUMBER_ONLY = frozenset({"minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"})
_STRING_ONLY = frozenset({"minLength", "maxLength", "pattern"})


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


def _condition(node, root, i: int, env: dict, v: str) -> str | None:
    """Python expression on the variable ``v``, true only if its value is valid against
    ``node`` and of its exact decoded type (float in a number field, int in an integer
    one), so decoding would leave it as it is; None when ``node`` is not a plain scalar
    this can say.  Constants go into ``env`` under names ending in ``i``."""
    if not isinstance(node, dict):
        return None
    if "$ref" in node:
        target = ref_target(node["$ref"], root)
        if len(node.keys() & KEYWORDS) != 1 or target is None:
            return None
        return _condition(target, root, i, env, v)
    if (node.keys() & KEYWORDS) - _FAST_KEYWORDS:
        return None
    t = node.get("type")
    if "enum" in node:
        return _enum_condition(node, t, i, env, v)
    if t == "boolean":
        return f"type({v}) is bool" if node.keys() & _FAST_KEYWORDS == {"type"} else None
    if t in ("number", "integer"):
        return None if node.keys() & _STRING_ONLY else _number_condition(node, t, i, env, v)
    if t == "string":
        return None if node.keys() & _NUMBER_ONLY else _string_condition(node, i, env, v)
    return None                 # null, unions, containers: the full path


def _enum_condition(node, t, i: int, env: dict, v: str) -> str | None:
    values = node["enum"]
    if (t not in (None, "string") or not all(type(x) is str for x in values)
            or node.keys() & (_FAST_KEYWORDS - {"type", "enum"})):
        return None
    env[f"_E{i}"] = frozenset(values)
    return f"type({v}) is str and {v} in _E{i}"


def _number_condition(node, t: str, i: int, env: dict, v: str) -> str:
    env[f"_LO{i}"] = max(node.get("minimum", -MAXF), -MAXF)
    env[f"_HI{i}"] = min(node.get("maximum", MAXF), MAXF)
    exact = "float" if t == "number" else "int"
    cond = f"type({v}) is {exact} and _LO{i} <= {v} <= _HI{i}"
    if "exclusiveMinimum" in node:
        env[f"_XLO{i}"] = node["exclusiveMinimum"]
        cond += f" and _XLO{i} < {v}"
    if "exclusiveMaximum" in node:
        env[f"_XHI{i}"] = node["exclusiveMaximum"]
        cond += f" and {v} < _XHI{i}"
    return cond


def _string_condition(node, i: int, env: dict, v: str) -> str:
    nmin, nmax, pat = node.get("minLength"), node.get("maxLength"), node.get("pattern")
    if nmin is None and nmax is None and pat is None:
        return f"type({v}) is str"
    env[f"_S{i}"], env[f"_s{i}"] = _fast_string(
        nmin, nmax, None if pat is None else pattern(pat))
    return f"type({v}) is str and ({v} in _S{i} or _s{i}({v}))"


def fast_check(schema: dict):
    """``fast(msg, loop) -> bool`` for a flat object schema, or None for any other.

    True means ``msg`` is a dict valid against the schema, already normalised, and (if
    ``loop`` is given) of that loop: exactly the messages the full path would return
    unchanged.  False says nothing; the full path then decides (and explains).  The
    generated source is the function's ``source`` attribute.
    """
    if (schema.get("type") != "object" or schema.get("additionalProperties") is not False
            or (schema.keys() & KEYWORDS) - {"type", "properties", "required",
                                             "additionalProperties"}):
        return None
    props = schema.get("properties", {})
    required = list(dict.fromkeys(schema.get("required", ())))
    if not set(required) <= set(props):
        return None
    env: dict = {}
    # Required fields are fetched into v0, v1, ... and tested in one expression; no
    # condition holds for None, so a missing field fails there.  Optional fields are
    # fetched only when the message has more fields, and each valid one counted: the
    # message has no other field exactly when the count comes out even (cheaper than
    # comparing its key set).
    body = ["def fast(m, loop):",
            "    if type(m) is not dict:",
            "        return False",
            "    g = m.get"]
    tests = []
    for i, k in enumerate(required):
        cond = _condition(props[k], schema, i, env, f"v{i}")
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
    if not optional:
        body.append(f"    return len(m) == {len(required)}")
    else:
        body += [f"    n = len(m) - {len(required)}",
                 "    if n == 0:",
                 "        return True"]
    for i, k in enumerate(optional, len(required)):
        cond = _condition(props[k], schema, i, env, "v")
        if cond is None:
            # An optional field with no fast test (an array): a message that carries it
            # takes the full path; the others stay here.
            body += [f"    if g({k!r}) is not None:", "        return False"]
            continue
        body += [f"    v = g({k!r})",
                 "    if v is not None:",
                 f"        if not ({cond}):",
                 "            return False",
                 "        n -= 1"]
    if optional:
        body.append("    return n == 0")
    src = "\n".join(body) + "\n"
    exec(compile(src, f"<codec fast check {schema.get('$id', '?')}>", "exec"), env)
    fast = env["fast"]
    fast.source = src
    return fast
