"""The wire contract: schema files, codec, keys and session settings.

The codec's hand-written validators are checked against the ``jsonschema`` library on a
corpus of generated messages and fuzzed mutations of them: both must accept and reject
exactly the same payloads.  The reference is strict JSON (no NaN/Infinity literals, every
number a finite float64, at most MAX_PAYLOAD bytes, UTF-8) validated by jsonschema's
Draft 2020-12 validator.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import re
import string
import subprocess
import sys
import textwrap
import time
from importlib import resources
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from runtime import session
from schemas import _writers, codec, keys
from schemas._common import type_name
from schemas._compile import compile_check
from schemas.codec import KINDS, MAX_PAYLOAD, WireError

EXPECTED_KINDS = {"pv_sample", "mv_command", "setpoint", "controller_status", "plant_status",
                  "plant_description", "model_update", "transient_event", "fit_result",
                  "setpoint_request", "setpoint_reply"}
MAXF = 1.7976931348623157e308


def _files():
    return sorted(f for f in resources.files("schemas").iterdir() if f.name.endswith(".json"))


# -- the schema files -------------------------------------------------------------------

def test_one_schema_file_per_kind():
    # The list grows as services need new messages; these are the original contract.
    assert EXPECTED_KINDS <= set(KINDS)
    assert {f.name[:-5] for f in _files()} == set(KINDS)


@pytest.mark.parametrize("kind", KINDS)
def test_schema_file_is_valid_draft_2020_12(kind):
    s = codec.schema(kind)
    jsonschema.Draft202012Validator.check_schema(s)
    assert s["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert s["$id"] == f"urn:timeopt-ddc:wire:{kind}"
    assert s["title"] and len(s["description"]) > 40
    assert s["type"] == "object" and s["additionalProperties"] is False
    assert "loop" in s["required"]
    assert s["properties"]["loop"]["pattern"] == "^[A-Za-z0-9_-]+$"
    for name, prop in s["properties"].items():
        assert prop.get("description"), f"{kind}.{name} has no description"
    # Plant time and a sequence number wherever a message belongs to a stream.
    if kind not in ("setpoint_request", "setpoint_reply", "plant_description"):
        assert {"t", "seq"} <= set(s["properties"]), kind
        assert "seq" in s["required"], kind


def test_time_fields_say_seconds():
    for kind in KINDS:
        t = codec.schema(kind)["properties"].get("t")
        if t is not None:
            assert ", s" in t["description"] or "s." in t["description"], kind


def test_compiler_refuses_keywords_it_does_not_check():
    for bad in ({"type": "string", "format": "email"}, {"oneOf": [{"type": "string"}]},
                {"$ref": "http://elsewhere/x.json"}, {"enum": [1, 2]},
                {"type": "strnig"}):
        with pytest.raises(codec.SchemaError):
            compile_check(bad, bad, True)


# -- the reference validator (test only) ------------------------------------------------

def _ecma_pattern(validator, patrn, instance, schema):
    # JSON Schema patterns are ECMA-262, where '$' matches only at the very end; Python's
    # re (which jsonschema uses) also lets it match before a final newline.
    if validator.is_type(instance, "string"):
        rx = patrn[:-1] + r"\Z" if patrn.endswith("$") else patrn
        if not re.search(rx, instance):
            yield jsonschema.ValidationError(f"{instance!r} does not match {patrn!r}")


_Ref = jsonschema.validators.extend(jsonschema.Draft202012Validator,
                                    {"pattern": _ecma_pattern})
_REF = {k: _Ref(codec.schema(k)) for k in KINDS}


def _reject_constant(name):
    raise ValueError(name)


def _numbers_ok(x) -> bool:
    stack = [x]
    while stack:
        v = stack.pop()
        if isinstance(v, bool) or v is None or isinstance(v, str):
            continue
        if isinstance(v, (int, float)):
            if not -MAXF <= v <= MAXF:
                return False
        elif isinstance(v, dict):
            stack.extend(v.values())
        else:
            stack.extend(v)
    return True


def reference_accepts(kind: str, data: bytes) -> bool:
    if len(data) > MAX_PAYLOAD:
        return False
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError):
        return False
    return _numbers_ok(obj) and _REF[kind].is_valid(obj)


def codec_accepts(kind: str, data: bytes) -> bool:
    try:
        codec.decode(kind, data)
        return True
    except WireError:
        return False


# -- generating messages from the schemas -----------------------------------------------

_NAME_CHARS = string.ascii_letters + string.digits + "_-"
_TEXT_CHARS = string.printable + "é€😀\u0000\u001f\"\\/\u2028"


def _free_value(rng, depth=0):
    r = rng.integers(0, 8 if depth < 2 else 5)
    if r == 0:
        return None
    if r == 1:
        return bool(rng.integers(0, 2))
    if r == 2:
        return int(rng.integers(-10**6, 10**6))
    if r == 3:
        return float(rng.normal() * 10.0 ** rng.integers(-5, 6))
    if r == 4:
        return "".join(rng.choice(list(_TEXT_CHARS), rng.integers(0, 8)))
    if r == 5:
        return [_free_value(rng, depth + 1) for _ in range(rng.integers(0, 4))]
    return {f"k{i}": _free_value(rng, depth + 1) for i in range(rng.integers(0, 4))}


def generate(node, root, rng):
    """A random instance valid against ``node``."""
    if node is True or node == {}:
        return _free_value(rng)
    if "$ref" in node:
        return generate(root["$defs"][node["$ref"].split("/")[-1]], root, rng)
    if "enum" in node:
        return str(rng.choice(node["enum"]))
    types = node["type"] if isinstance(node.get("type"), list) else [node.get("type")]
    t = str(rng.choice(types))
    if t == "null":
        return None
    if t == "boolean":
        return bool(rng.integers(0, 2))
    if t not in _GENERATORS:
        raise AssertionError(node)
    return _GENERATORS[t](node, root, rng)


def _gen_integer(node, root, rng):
    lo = node.get("minimum", -1000)
    hi = min(node.get("maximum", lo + 10**6), 2**53 - 1)
    return int(rng.choice([lo, hi, rng.integers(lo, min(hi, lo + 10**6) + 1)]))


def _gen_number(node, root, rng):
    lo = node.get("minimum", node.get("exclusiveMinimum", -1e6))
    x = float(lo + abs(rng.normal()) * 10.0 ** rng.integers(-3, 7))
    if x == node.get("exclusiveMinimum"):
        x = math.nextafter(x, math.inf)
    if rng.random() < 0.1 and x == int(x) and abs(x) < 2**53:
        return int(x)                       # an integer is a valid number
    return x


def _gen_string(node, root, rng):
    if "pattern" in node:
        n = rng.integers(max(1, node.get("minLength", 1)), 12)
        return "".join(rng.choice(list(_NAME_CHARS), n))
    n = rng.integers(node.get("minLength", 0), min(node.get("maxLength", 30), 30) + 1)
    return "".join(rng.choice(list(_TEXT_CHARS), n))


def _gen_array(node, root, rng):
    lo = node.get("minItems", 0)
    n = rng.integers(lo, min(node.get("maxItems", 5), max(lo, 5)) + 1)
    return [generate(node.get("items", True), root, rng) for _ in range(n)]


def _gen_object(node, root, rng):
    props = node.get("properties", {})
    out = {}
    for k, sub in props.items():
        if k in node.get("required", ()) or rng.random() < 0.6:
            out[k] = generate(sub, root, rng)
    addl = node.get("additionalProperties", True)
    if addl is not False and not props:
        for i in range(rng.integers(0, 4)):
            out[f"x{i}"] = generate(addl, root, rng)
    return out


_GENERATORS = {"integer": _gen_integer, "number": _gen_number, "string": _gen_string,
               "array": _gen_array, "object": _gen_object}


def valid_message(kind, rng):
    s = codec.schema(kind)
    return generate(s, s, rng)


# -- mutations ---------------------------------------------------------------------------

def _paths(x, path=()):
    """Every (path, value) inside a message."""
    yield path, x
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, path + (k,))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _paths(v, path + (i,))


def _set(msg, path, value):
    if not path:
        return value
    out = copy.deepcopy(msg)
    cur = out
    for p in path[:-1]:
        cur = cur[p]
    cur[path[-1]] = value
    return out


_ODD_VALUES = [None, True, False, 0, -1, 1.5, -0.0, 2**53, 2**64, 1e300, -1e300, "", "x",
               "t1\n", "é", "REGULATING", [], [1], {}, {"a": 1}, 1e-320, "1", "NaN",
               "x" * 200, [[[[[]]]]], 4.0, -5]


def mutate_value(msg, rng):
    """Replace one value somewhere by an odd one (often invalid, sometimes not)."""
    paths = list(_paths(msg))
    path, _ = paths[rng.integers(0, len(paths))]
    return _set(msg, path, copy.deepcopy(_ODD_VALUES[rng.integers(0, len(_ODD_VALUES))]))


def mutate_structure(msg, rng):
    paths = [p for p, v in _paths(msg) if isinstance(v, dict)]
    path = paths[rng.integers(0, len(paths))]
    target = copy.deepcopy(msg)
    cur = target
    for p in path:
        cur = cur[p]
    if cur and rng.random() < 0.5:
        del cur[list(cur)[rng.integers(0, len(cur))]]
    else:
        cur[str(rng.choice(["extra", "x0", "P", "up", "loop", "Kp", "samples"]))] = 1.0
    return target


_TEXT_EDITS = ["NaN", "Infinity", "-Infinity", "1e400", "-1e999", "9" * 400, "9" * 5000,
               '"', "\\", "{", "}", "[", "]", ",", ":", "null", "0", "-", ".", "e", " ",
               "\n", "\u0000", "'", "tru", "1.0", "\ud800", "é"]


def mutate_text(data: bytes, rng) -> bytes:
    """Edit the serialised text: replace / insert / delete a few characters."""
    text = data.decode("utf-8")
    for _ in range(rng.integers(1, 3)):
        i = int(rng.integers(0, len(text) + 1))
        j = min(len(text), i + int(rng.integers(0, 4)))
        op = rng.integers(0, 3)
        edit = _TEXT_EDITS[rng.integers(0, len(_TEXT_EDITS))]
        if op == 0:
            text = text[:i] + edit + text[j:]
        elif op == 1:
            text = text[:i] + edit + text[i:]
        else:
            text = text[:i] + text[j:]
    return text.encode("utf-8", "surrogatepass")


def _number_paths(msg):
    return [p for p, v in _paths(msg) if isinstance(v, float) and p]


def hostile(kind, msg, rng) -> bytes:
    r = rng.integers(0, 8)
    text = json.dumps(msg)
    if r == 0:
        return bytes(rng.integers(0, 256, rng.integers(0, 64), dtype=np.uint8))
    if r == 1:
        return text.encode()[: rng.integers(0, len(text))]
    if r == 2:
        d = int(rng.integers(10, 3000))
        return ("[" * d + "]" * d).encode()
    if r == 3:
        return text.encode("utf-16")
    if r == 4:
        return json.dumps({**msg, "pad": "x" * MAX_PAYLOAD}).encode()
    if r == 5:
        paths = _number_paths(msg)
        if paths:
            lit = ["NaN", "Infinity", "-Infinity", "1e309", "-2e308"][rng.integers(0, 5)]
            marker = 1234.5678125
            return json.dumps(_set(msg, paths[rng.integers(0, len(paths))], marker)
                              ).replace("1234.5678125", lit).encode()
        return b"NaN"
    if r == 6:
        return json.dumps([msg]).encode()
    return (text + " " * int(rng.integers(0, 3)) + ["", "x", "{}", "\n"][rng.integers(0, 4)]
            ).encode()


def corpus(rng, per_kind=300):
    """(kind, payload) pairs: valid messages, value / structure mutations, text edits and
    hostile payloads."""
    out = []
    for kind in KINDS:
        for _ in range(per_kind):
            msg = valid_message(kind, rng)
            data = json.dumps(msg).encode()
            out.append((kind, data))
            out.append((kind, json.dumps(mutate_value(msg, rng)).encode()))
            out.append((kind, json.dumps(mutate_structure(msg, rng)).encode()))
            out.append((kind, mutate_text(data, rng)))
            out.append((kind, hostile(kind, msg, rng)))
    return out


# -- agreement with jsonschema -----------------------------------------------------------

def test_codec_and_jsonschema_agree_on_a_fuzzed_corpus(rng):
    items = corpus(rng)
    verdicts = [(codec_accepts(k, d), reference_accepts(k, d)) for k, d in items]
    disagree = [(k, d[:200], c, r) for (k, d), (c, r) in zip(items, verdicts) if c != r]
    assert not disagree, f"{len(disagree)} disagreements, e.g. {disagree[:5]}"
    accepted = sum(c for c, _ in verdicts)
    # The corpus must exercise both outcomes broadly, or the agreement proves little.
    assert len(items) >= 16000
    assert 0.25 * len(items) < accepted < 0.6 * len(items), accepted


def test_generated_messages_are_valid_for_both(rng):
    for kind in KINDS:
        for _ in range(50):
            data = json.dumps(valid_message(kind, rng)).encode()
            assert reference_accepts(kind, data), (kind, data)
            assert codec_accepts(kind, data), (kind, data)


def test_decoded_messages_still_validate(rng):
    # Number normalisation (int -> float in number fields, integral float -> int in
    # integer fields) must not make a message invalid.
    for kind in KINDS:
        for _ in range(50):
            m = codec.decode(kind, json.dumps(valid_message(kind, rng)).encode())
            _REF[kind].validate(m)


# -- the hot path: generated fast checks and orjson ---------------------------------------

HOT = ("pv_sample", "mv_command")


def _same(a, b) -> bool:
    """Equal values of identical types all the way down (-0.0 is not 0.0)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return repr(a) == repr(b)
    return a == b


def _outcome(fn, *args):
    try:
        return "ok", fn(*args)
    except WireError as e:
        return "error", (e.category, str(e))
    except KeyError as e:
        return "KeyError", str(e)


def _agree(kind, data, loop):
    """decode() (fast check, orjson) against the full path alone (stdlib json and the
    compiled checks): the same message of the same types, or the same category and
    reason."""
    fast = _outcome(codec.decode, kind, data, loop)
    full = _outcome(codec._decode_full, kind, data, loop, None)
    if fast[0] != full[0]:
        return False
    return _same(fast[1], full[1]) if fast[0] == "ok" else fast[1] == full[1]


def _fast(kind):
    """The generated fast check of ``kind`` (compiled on first use), or None."""
    return codec._prepare(kind) if kind not in codec._FAST else codec._FAST[kind]


def test_hot_kinds_have_a_fast_check():
    assert all(_fast(k) is not None for k in HOT)
    # Only flat schemas get one; the others always take the full path.
    assert _fast("plant_status") is None and _fast("plant_description") is None


_HOT_EDGES = [
    # Numbers where orjson and stdlib json parse differently (both must end up alike).
    b'{"loop":"t1","seq":18446744073709551617,"t":0.5,"mv":0.5}',
    b'{"loop":"t1","seq":18446744073709551615,"t":0.5,"mv":0.5}',
    b'{"loop":"t1","seq":9007199254740991,"t":0.5,"mv":0.5}',
    b'{"loop":"t1","seq":9007199254740992,"t":0.5,"mv":0.5}',
    b'{"loop":"t1","seq":-0,"t":-0.0,"mv":-0.0}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":123456789012345678901234567890}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":-9223372036854775809}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":1e400}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":1.7976931348623157e308}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":1.7976931348623159e308}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":2.4703282292062328e-324}',
    b'{"loop":"t1","seq":1,"t":1e-400,"mv":0.1000000000000000055511151231257827}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":NaN}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":-Infinity}',
    b'{"loop":"t1","seq":1.0,"t":0,"mv":1}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":0.5,"mode":null}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":0.5,"mode":"HOLD","mode":"TURBO"}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":0.5,"mv":"x"}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":"x","mv":0.5}',
    # Strings: escapes, surrogates, a BOM, a newline before the end.
    b'{"loop":"\\u0074\\u0031","seq":1,"t":0.5,"mv":0.5}',
    b'{"loop":"t1\\ud800","seq":1,"t":0.5,"mv":0.5}',
    b'{"loop":"t1\\n","seq":1,"t":0.5,"mv":0.5}',
    '\ufeff{"loop":"t1","seq":1,"t":0.5,"mv":0.5}'.encode(),
    b'{"loop":"t1","seq":1,"t":0.5,"mv":0.5,"mode":"HOLD\\u0000"}',
    # Whitespace JSON allows, and some it does not.
    b' \t\r\n{"loop":"t1", "seq" :1,"t":0.5,"mv":0.5}\n\r\t ',
    b'\x0c{"loop":"t1","seq":1,"t":0.5,"mv":0.5}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":0.5}\x0b',
    '{"loop":"t1","seq":1,"t":0.5,"mv":0.5}\u00a0'.encode(),
    b'{"loop":"t1","seq":1,"t":0.5,"mv":0.5}\x00',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":0.5}{}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":.5}',
    b'{"loop":"t1","seq":01,"t":0.5,"mv":0.5}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":1.}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":+1}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":0.5,}',
    b'{"loop":"t1","seq":1,"t":0.5,"mv":0.5,"saturated":true}',
    b'{"loop":"t1","seq":1,"t":0.5,"pv":0.5,"saturated":1}',
    b'{"loop":"t1","seq":1,"t":0.5,"pv":0.5,"resent":false,"mv_applied":7}',
    b'{"loop":"t1","seq":1,"t":0.5,"pv":0.5,"mv_applied":null}',
    b'{"seq":1,"t":0.5,"pv":0.5,"mv_applied":0.5,"saturated":true}',
    b'[' * 2000 + b']' * 2000,
]


def _hot_corpus(rng, n=1500):
    """Hot-kind payloads as the services write them, and text edits of those."""
    wpv, wmv = codec.pv_sample_encoder("t1"), codec.mv_command_encoder("t1")
    out = [(kind, d) for d in _HOT_EDGES for kind in HOT]
    for _ in range(n):
        seq = int(rng.choice([0, 1, 2**53 - 1, rng.integers(0, 2**53)]))
        t = float(abs(rng.normal()) * 10.0 ** rng.integers(-5, 9))
        x = float(rng.normal() * 10.0 ** rng.integers(-300, 300))
        u = float(rng.normal())
        for kind, data in (("pv_sample", wpv(seq, t, x)),
                           ("pv_sample", wpv(seq, t, x, u, bool(rng.integers(0, 2)))),
                           ("pv_sample", wpv(seq, t, x, u, True, True)),
                           ("mv_command", wmv(seq, t, u)),
                           ("mv_command", wmv(seq, t, u, "BANG1")),
                           ("mv_command", wmv(seq, t, u, "BANG2", x)),
                           ("mv_command", wmv(seq, t, u, None, u * 1e-4))):
            out.append((kind, data))
            out.append((kind, mutate_text(data, rng)))
            if rng.random() < 0.3:
                out.append((HOT[1 - HOT.index(kind)], data))
    return out


def test_fast_path_agrees_with_the_full_path(rng):
    items = corpus(rng, per_kind=200) + _hot_corpus(rng)
    loops = [None, "t1", "t2"]
    bad, taken = [], 0
    for i, (kind, data) in enumerate(items):
        loop = loops[i % 3]
        for d in (data, data.decode("utf-8", "replace")) if i % 7 == 0 else (data,):
            if not _agree(kind, d, loop):
                bad.append((kind, loop, d[:200], _outcome(codec.decode, kind, d, loop),
                            _outcome(codec._decode_full, kind, d, loop, None)))
        if _fast(kind) is not None:
            try:
                taken += _fast(kind)(json.loads(data.decode("utf-8")), loop)
            except (ValueError, RecursionError):
                pass
    assert not bad, f"{len(bad)} differences, e.g. {bad[:3]}"
    # The fast path must have been taken often, or the agreement proves little.
    assert taken > 2000, taken


def test_fast_check_accepts_only_what_jsonschema_accepts(rng):
    for kind, data in corpus(rng, per_kind=200) + _hot_corpus(rng, 500):
        fast = _fast(kind)
        if fast is None:
            continue
        try:
            msg = json.loads(data.decode("utf-8"))
        except (ValueError, RecursionError):
            continue
        if fast(msg, None):
            assert reference_accepts(kind, data), (kind, data)
            assert _same(codec._decode_full(kind, data, None, None), msg), (kind, data)


def _validate_full(kind, msg, loop):
    if type(msg) is not dict:
        raise WireError(f"not a JSON object (got {type_name(msg)})")
    codec._run(codec._check(codec._DECODE, kind), msg, loop)
    return msg


def test_validate_fast_and_full_agree(rng):
    for kind, data in corpus(rng, per_kind=100):
        try:
            text = data.decode("utf-8")
            a = _outcome(codec.validate, kind, json.loads(text), "t1")
            b = _outcome(_validate_full, kind, json.loads(text), "t1")
        except (ValueError, RecursionError):
            continue
        assert a[0] == b[0] and (_same(a[1], b[1]) if a[0] == "ok" else a[1] == b[1]), data


def test_fast_path_without_orjson(monkeypatch, rng):
    with_orjson = codec.pv_sample_encoder("t1"), codec.mv_command_encoder("t1")
    for kind in HOT:                    # compiled (and orjson looked up) before the patch
        _fast(kind)
    monkeypatch.setattr(codec, "_orjson", None)
    monkeypatch.setattr(_writers, "_DUMPS", None)
    for i, (kind, data) in enumerate(_hot_corpus(rng, 300)):
        assert _agree(kind, data, [None, "t1", "t2"][i % 3]), (kind, data)
    wpv, wmv = codec.pv_sample_encoder("t1"), codec.mv_command_encoder("t1")
    xs = _doubles(rng, 500)
    for i, x in enumerate(xs):
        t = abs(xs[i - 1])
        for args in ((i, t, x), (i, t, x, xs[i - 2], bool(i % 2))):
            assert wpv(*args) == with_orjson[0](*args)
        assert wmv(i, t, x) == with_orjson[1](i, t, x)
        assert wmv(i, t, x, "BANG2") == with_orjson[1](i, t, x, "BANG2")
        for args in ((i, t, x, None, xs[i - 2]), (i, t, x, "BANG2", xs[i - 2])):
            assert wmv(*args) == with_orjson[1](*args)


# -- round trips -------------------------------------------------------------------------

def test_round_trip_encode_decode(rng):
    for kind in KINDS:
        for _ in range(100):
            msg = codec.decode(kind, json.dumps(valid_message(kind, rng)).encode())
            data = codec.encode(kind, msg)
            assert codec.decode(kind, data) == msg
            assert codec.encode(kind, codec.decode(kind, data)) == data


def test_decode_normalises_number_types():
    m = codec.decode("mv_command", b'{"loop":"a","seq":3.0,"t":0,"mv":1}')
    assert type(m["seq"]) is int and m["seq"] == 3
    assert type(m["t"]) is float and type(m["mv"]) is float and m["mv"] == 1.0


def test_fast_writers_match_encode(rng):
    wpv = codec.pv_sample_encoder("loop_1")
    wmv = codec.mv_command_encoder("loop_1")
    for _ in range(500):
        seq = int(rng.integers(0, 2**53))
        t = float(abs(rng.normal()) * 10.0 ** rng.integers(-3, 9))
        x = float(rng.normal() * 10.0 ** rng.integers(-300, 300))
        u = float(np.float64(rng.normal()))
        sat = bool(rng.integers(0, 2))
        assert wpv(seq, t, x) == codec.encode("pv_sample", dict(loop="loop_1", seq=seq, t=t, pv=x))
        full = dict(loop="loop_1", seq=seq, t=t, pv=x, mv_applied=u, saturated=sat,
                    resent=True)
        assert wpv(seq, t, x, u, sat, True) == codec.encode("pv_sample", full)
        assert codec.decode("pv_sample", wpv(seq, t, x, u, sat, True)) == full
        # What the plant writes (no resent): the writer's fast branch.
        del full["resent"]
        assert wpv(seq, t, x, u, sat) == codec.encode("pv_sample", full)
        assert wpv(seq, t, x, u, sat, False) == codec.encode("pv_sample", full)
        assert _same(codec.decode("pv_sample", wpv(seq, t, x, u, sat)), full)
        # numpy scalars, and a saturated flag that is only truthy, take the checked writer
        assert wpv(seq, np.float64(t), np.float64(x), np.float64(u), np.bool_(sat)) == \
            codec.encode("pv_sample", full)
        assert wpv(seq, t, x, u, int(sat)) == codec.encode("pv_sample", full)
        assert wpv(seq, t, x, None, sat) == codec.encode(
            "pv_sample", dict(loop="loop_1", seq=seq, t=t, pv=x, saturated=sat))
        assert wmv(seq, t, u) == codec.encode("mv_command", dict(loop="loop_1", seq=seq, t=t, mv=u))
        mode = str(rng.choice(["REGULATING", "BANG1", "BANG2", "HOLD", "MANUAL"]))
        assert wmv(seq, t, u, mode) == codec.encode(
            "mv_command", dict(loop="loop_1", seq=seq, t=t, mv=u, mode=mode))
        fb = float(rng.normal() * 10.0 ** rng.integers(-6, 3))
        with_fb = dict(loop="loop_1", seq=seq, t=t, mv=u, mode=mode, fallback=fb)
        assert wmv(seq, t, u, mode, fb) == codec.encode("mv_command", with_fb)
        assert codec.decode("mv_command", wmv(seq, t, u, mode, fb)) == with_fb
        del with_fb["mode"]
        assert wmv(seq, t, u, fallback=fb) == codec.encode("mv_command", with_fb)
        # numpy scalars take the checked writer, to the same bytes
        assert wmv(seq, t, u, mode, np.float64(fb)) == wmv(seq, t, u, mode, fb)
    # numpy scalars are written as plain numbers
    assert wmv(1, np.float64(0.5), np.float64(0.25)) == b'{"loop":"loop_1","seq":1,"t":0.5,"mv":0.25}'


def _doubles(rng, n):
    """Finite doubles of every magnitude: random bit patterns, and the values around the
    bound below which orjson and repr write floats differently (1e-4)."""
    bits = rng.integers(0, 2**63, n, dtype=np.uint64) | (
        rng.integers(0, 2, n, dtype=np.uint64) << np.uint64(63))
    out = [float(x) for x in bits.view(np.float64) if math.isfinite(x)]
    edge = [1e-4, 1e-5, 9.5e-5, 1e16, 1e15, 1e-300, 5e-324, MAXF, 0.0, -0.0]
    for x in edge:
        out += [x, -x, math.nextafter(x, 0.0), math.nextafter(x, math.inf),
                math.nextafter(-x, -math.inf)]
    return [x for x in out if math.isfinite(x)]


def test_fast_writers_match_encode_at_every_magnitude(rng):
    wpv = codec.pv_sample_encoder("L-2")
    wmv = codec.mv_command_encoder("L-2")
    xs = _doubles(rng, 6000)
    for i, x in enumerate(xs):
        y, z = xs[i - 1], xs[i - 2]
        t = abs(z)
        sat = bool(i % 2)
        assert wpv(i, t, x, y, sat) == codec.encode(
            "pv_sample", dict(loop="L-2", seq=i, t=t, pv=x, mv_applied=y, saturated=sat))
        assert wpv(i, t, x) == codec.encode("pv_sample", dict(loop="L-2", seq=i, t=t, pv=x))
        assert wmv(i, t, x) == codec.encode("mv_command", dict(loop="L-2", seq=i, t=t, mv=x))
        assert wmv(i, t, y, "HOLD") == codec.encode(
            "mv_command", dict(loop="L-2", seq=i, t=t, mv=y, mode="HOLD"))
        assert wmv(i, t, y, "BANG1", x) == codec.encode(
            "mv_command", dict(loop="L-2", seq=i, t=t, mv=y, mode="BANG1", fallback=x))
        assert wmv(i, t, y, None, z) == codec.encode(
            "mv_command", dict(loop="L-2", seq=i, t=t, mv=y, fallback=z))
        m = codec.decode("pv_sample", wpv(i, t, x, y, sat), "L-2")
        assert _same(m, dict(loop="L-2", seq=i, t=t, pv=x, mv_applied=y, saturated=sat))


@pytest.mark.parametrize("call", [
    lambda w: w(1, 0.0, math.nan), lambda w: w(1, math.inf, 0.5), lambda w: w(-1, 0.0, 0.5),
    lambda w: w(1.0, 0.0, 0.5), lambda w: w(2**53, 0.0, 0.5), lambda w: w(1, -1.0, 0.5),
    lambda w: w(1, 0.0, 0.5, math.inf), lambda w: w(1, 0.0, 0.5, math.nan, False),
    lambda w: w(1, 0.0, 0.5, -math.inf, True), lambda w: w(True, 0.0, 0.5, 0.5, False),
    lambda w: w(1, math.nan, 0.5, 0.5, False), lambda w: w(1, 0.0, -math.inf, 0.5, True),
    lambda w: w(1, -5e-324, 0.5, 0.5, True)])
def test_fast_writer_refuses_what_encode_refuses(call):
    with pytest.raises(WireError):
        call(codec.pv_sample_encoder("a"))
    for mode in ("TURBO", "hold", 1, ""):
        with pytest.raises(WireError):
            codec.mv_command_encoder("a")(1, 0.0, 0.5, mode)


@pytest.mark.parametrize("args", [
    (1, 0.0, math.nan), (1, math.inf, 0.5), (-1, 0.0, 0.5), (1.0, 0.0, 0.5), (True, 0.0, 0.5),
    (2**53, 0.0, 0.5), (1, -1.0, 0.5), (1, -5e-324, 0.5), (1, 0.0, -math.inf, "HOLD"),
    (1, math.nan, 0.5, "HOLD"), (1, 0.0, 0.5, None, math.nan), (1, 0.0, 0.5, "HOLD", math.inf),
    (1, 0.0, 0.5, None, "0.5"), (1, 0.0, 0.5, "HOLD", True), (1, 0.0, 0.5, "TURBO", 0.5),
    (1, 0.0, 1e-5, "BANG1", -math.inf)])
def test_fast_mv_writer_refuses_what_encode_refuses(args):
    with pytest.raises(WireError):
        codec.mv_command_encoder("a")(*args)
    with pytest.raises(ValueError):
        codec.pv_sample_encoder("bad loop")


def test_encode_checks_and_does_not_modify():
    msg = {"loop": "a", "seq": 1, "t": 0, "mv": 1}
    before = copy.deepcopy(msg)
    assert codec.encode("mv_command", msg) == b'{"loop":"a","seq":1,"t":0,"mv":1}'
    assert msg == before and type(msg["mv"]) is int
    for bad, category in (({**msg, "mv": math.nan}, "non_finite"),
                          ({**msg, "mv": math.inf}, "non_finite"),
                          ({**msg, "extra": 1}, "schema"),
                          ({k: v for k, v in msg.items() if k != "mv"}, "schema"),
                          ({**msg, "mv": object()}, "schema"),
                          ({**msg, "mv": True}, "schema"),
                          ({**msg, "loop": "a/b"}, "schema")):
        with pytest.raises(WireError) as e:
            codec.encode("mv_command", bad)
        assert e.value.category == category, (bad, e.value)
    # numpy scalars and tuples are what json writes them as
    d = {"loop": "a", "name": "n", "pv_name": "c", "pv_units": "", "mv_name": "m",
         "mv_units": "", "mv_min": np.float64(0), "mv_max": 1.0, "dt": 0.1,
         "mode": "lockstep", "speed": None, "mv_timeout": 2.0, "failsafe": None, "t": 0.0,
         "seq": 0, "condition": "waiting", "state": (0.5, 0.5), "pv": 0.5, "mv": 0.5}
    assert codec.decode("plant_description", codec.encode("plant_description", d))["state"] == [0.5, 0.5]
    with pytest.raises(WireError):
        codec.encode("plant_description", {**d, "extra": {"x": math.nan}})


# -- categories and messages -------------------------------------------------------------

GOOD_MV = {"loop": "t1", "seq": 7, "t": 0.035, "mv": 0.5}


def _mv(**kw):
    return json.dumps({**GOOD_MV, **kw}).encode()


@pytest.mark.parametrize("payload,category,words", [
    (b"\xff\xfe", "not_json", "UTF-8"),
    (b"", "not_json", "not JSON"),
    (b"{'mv': 1}", "not_json", "not JSON"),
    (_mv()[:-1], "not_json", "not JSON"),
    (_mv() + b"x", "not_json", "extra data"),
    (b"[" * 30000 + b"]" * 30000, "not_json", "deeply"),
    (b"[" * 70000, "not_json", "exceeds"),
    (json.dumps(GOOD_MV).encode("utf-16"), "not_json", "UTF-8"),
    (_mv(mv=None).replace(b"null", b"NaN"), "non_finite", "NaN"),
    (_mv(mv=None).replace(b"null", b"-Infinity"), "non_finite", "Infinity"),
    (_mv(mv=None).replace(b"null", b"1e400"), "non_finite", "mv"),
    (_mv(mv=None).replace(b"null", b"9" * 400), "non_finite", "mv"),
    (_mv(x=None).replace(b"null", b"NaN"), "non_finite", "NaN"),
    (b"[1]", "schema", "not a JSON object"),
    (b'"mv"', "schema", "not a JSON object"),
    (_mv(mv="0.5"), "schema", "mv: expected number"),
    (_mv(mv=True), "schema", "mv: expected number"),
    (_mv(mv=[0.5]), "schema", "mv: expected number"),
    (_mv(seq=-1), "schema", "seq"),
    (_mv(seq=1.5), "schema", "seq"),
    (_mv(seq=2**53), "schema", "seq"),
    (_mv(t=-0.001), "schema", "t"),
    (_mv(loop="t 1"), "schema", "loop"),
    (_mv(loop="t1\n"), "schema", "loop"),
    (_mv(loop="x" * 65), "schema", "loop"),
    (_mv(mode="TURBO"), "schema", "mode"),
    (_mv(extra=1), "schema", "unexpected field 'extra'"),
    (json.dumps({k: v for k, v in GOOD_MV.items() if k != "mv"}).encode(), "schema",
     "missing field 'mv'"),
    (_mv(loop="t2"), "wrong_loop", "t2"),
])
def test_rejections_have_a_category_and_a_reason(payload, category, words):
    with pytest.raises(WireError) as e:
        codec.decode("mv_command", payload, loop="t1")
    assert e.value.category == category, e.value
    assert isinstance(e.value, ValueError)
    assert words in str(e.value) and "\n" not in str(e.value)
    assert len(str(e.value)) < 300


def test_nested_paths_in_reasons(rng):
    st = valid_message("plant_status", rng)
    st["counters"]["samples"] = -1
    with pytest.raises(WireError, match=r"^counters\.samples: -1 is below the minimum 0$"):
        codec.decode("plant_status", json.dumps(st))
    d = valid_message("plant_description", rng)
    d["state"] = [0.5, "x"]
    with pytest.raises(WireError, match=r"^state\.1: expected null/number, got string"):
        codec.decode("plant_description", json.dumps(d))


def test_decode_accepts_str_bytearray_memoryview():
    data = _mv()
    for x in (data, bytearray(data), memoryview(data), data.decode()):
        assert codec.decode("mv_command", x, loop="t1") == {**GOOD_MV}
    with pytest.raises(KeyError):
        codec.decode("no_such_kind", data)


def test_decode_cost_per_pv_sample_is_small():
    # The hot-path budget: well under 20 us per PV sample (python -m bench.codec_bench
    # gives the figure beside json.loads + jsonschema).
    data = codec.pv_sample_encoder("t1")(123456, 617.25, 0.5123456789012345,
                                         0.6123456789, False)
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(2000):
            codec.decode("pv_sample", data, "t1")
        best = min(best, (time.perf_counter() - t0) / 2000)
    assert best < 20e-6, f"{best * 1e6:.1f} us per PV sample"


def test_import_compiles_nothing_and_first_use_compiles_one_kind():
    # A fresh interpreter: importing the codec reads no schema file and loads neither the
    # compiler nor orjson; the first decode of a kind compiles that kind alone.
    code = textwrap.dedent("""
        import sys
        from schemas import codec
        heavy = {"schemas._compile", "schemas._fast", "schemas._writers", "orjson"}
        assert not heavy & set(sys.modules), heavy & set(sys.modules)
        assert not codec._SCHEMAS and not codec._FAST
        codec.decode("mv_command", b'{"loop":"a","seq":1,"t":0.5,"mv":0.5}')
        assert set(codec._FAST) == set(codec._SCHEMAS) == {"mv_command"}
        assert "pv_sample" in codec.KINDS and len(codec._SCHEMAS) == 1
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr


def test_a_bad_schema_fails_at_the_first_use_of_its_kind(monkeypatch):
    monkeypatch.setitem(codec._SCHEMAS, "mv_command",
                        {**codec.schema("mv_command"), "oneOf": [{"type": "object"}]})
    for table in (codec._FAST, codec._DECODE, codec._ENCODE):
        monkeypatch.delitem(table, "mv_command", raising=False)
    with pytest.raises(codec.SchemaError):
        codec.decode("mv_command", _mv())
    with pytest.raises(codec.SchemaError):
        codec.encode("mv_command", GOOD_MV)


# -- keys --------------------------------------------------------------------------------

def test_keys():
    assert keys.pv("t1") == "ddc/t1/pv"
    assert keys.mv("t1") == "ddc/t1/mv"
    assert keys.setpoint("t1") == "ddc/t1/setpoint"
    assert keys.controller_status("t1") == "ddc/t1/status/controller"
    assert keys.plant_status("t1") == "ddc/t1/status/plant"
    assert keys.plant_describe("t1") == "ddc/t1/plant/describe"
    assert keys.supervisor_request("t1") == "ddc/t1/supervisor/request"
    assert keys.model("t1") == "ddc/t1/model"
    assert keys.event("t1") == "ddc/t1/event"
    assert keys.fit("t1") == "ddc/t1/fit"
    assert keys.alive("t1", "plant") == "ddc/t1/alive/plant"
    assert keys.alive_all("t1") == "ddc/t1/alive/*"
    assert keys.loop_all("Tank_2-b") == "ddc/Tank_2-b/**"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a b", "t1\n", "x" * 65, "é", None, 5,
                                 "$*", "a?b", "a#b"])
def test_bad_loop_names(bad):
    with pytest.raises(ValueError):
        keys.pv(bad)
    with pytest.raises(ValueError):
        keys.alive("t1", bad)


def test_every_topic_has_a_schema_and_topic_of_inverts_keys():
    for suffix, kind in keys.TOPICS.items():
        assert kind in KINDS
        assert keys.topic_of(f"ddc/t1/{suffix}") == ("t1", kind)
    for q, r in keys.QUERYABLES.values():
        assert r in KINDS and (q is None or q in KINDS)
    assert keys.topic_of(keys.pv("x")) == ("x", "pv_sample")
    assert keys.topic_of("ddc/t1/alive/plant") is None
    assert keys.topic_of("other/t1/pv") is None
    assert keys.topic_of("ddc/a b/pv") is None


# -- session settings --------------------------------------------------------------------

def _args(role, argv):
    p = argparse.ArgumentParser()
    session.add_arguments(p, role=role)
    return p.parse_args(argv)


def test_session_defaults_are_loopback_and_role_dependent():
    s = session.settings_from_args(_args("listen", []))
    assert (s.mode, s.listen, s.connect) == ("peer", [session.DEFAULT_ENDPOINT], [])
    s = session.settings_from_args(_args("connect", []))
    assert (s.mode, s.listen, s.connect) == ("peer", [], [session.DEFAULT_ENDPOINT])
    s = session.settings_from_args(_args("listen", ["--connect", "tcp/127.0.0.1:9"]))
    assert (s.listen, s.connect) == ([], ["tcp/127.0.0.1:9"])
    s = session.settings_from_args(_args("listen", ["--zmode", "client"]))
    assert (s.mode, s.listen, s.connect) == ("client", [], [session.DEFAULT_ENDPOINT])
    s = session.settings_from_args(_args("connect", ["--listen", "tcp/127.0.0.1:1,tcp/[::1]:2"]))
    assert s.listen == ["tcp/127.0.0.1:1", "tcp/[::1]:2"] and s.connect == []
    with pytest.raises(ValueError):
        session.settings_from_args(_args("connect", ["--zmode", "client", "--listen",
                                                     "tcp/127.0.0.1:1"]))


@pytest.mark.parametrize("bad", ["127.0.0.1:7447", "tcp/127.0.0.1", "tcp/1.2.3.4:70000",
                                 "tcp/", "tcp/a b:1"])
def test_bad_endpoints(bad):
    with pytest.raises(ValueError):
        session.check_endpoint(bad)
    with pytest.raises(SystemExit):
        _args("listen", ["--listen", bad])


def test_config_disables_multicast_and_names_endpoints():
    cfg = session.make_config(session.Settings("peer", ["tcp/127.0.0.1:1"], []))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(cfg.get_json("connect/endpoints")) == []
    assert json.loads(cfg.get_json("mode")) == "peer"


# -- docs/wire.md ------------------------------------------------------------------------

def test_wire_doc_names_every_key_message_and_required_field():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "wire.md").read_text(encoding="utf-8")
    for suffix in (*keys.TOPICS, *keys.QUERYABLES, "alive/<service>"):
        assert f"`ddc/<loop>/{suffix}`" in doc, suffix
    for kind in KINDS:
        assert f"**`{kind}`**" in doc or f"`{kind}`" in doc, kind
        for field in codec.schema(kind)["required"]:
            assert f"`{field}`" in doc, (kind, field)


def test_str_enum_members_encode_as_their_values_and_bad_ones_are_still_rejected():
    """A StrEnum member (the controller's modes) is a str: the codec checks and writes
    its value, on the checked path and the per-sample writer alike."""
    import enum

    class M(enum.StrEnum):
        BANG1 = "BANG1"
        BOGUS = "BOGUS"

    msg = {"loop": "L1", "seq": 3, "t": 1.5, "mv": 0.25}
    assert codec.encode("mv_command", {**msg, "mode": M.BANG1}) == \
        codec.encode("mv_command", {**msg, "mode": "BANG1"})
    write = codec.mv_command_encoder("L1")
    assert write(3, 1.5, 0.25, M.BANG1) == write(3, 1.5, 0.25, "BANG1")
    with pytest.raises(codec.WireError):
        codec.encode("mv_command", {**msg, "mode": M.BOGUS})
    with pytest.raises(codec.WireError):
        write(3, 1.5, 0.25, M.BOGUS)
