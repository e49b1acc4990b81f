"""Codec benchmarks: the hand-written schema checks against JSON Schema libraries.

Run: ``python -m bench.codec_bench [--repeat N] [--lockstep]`` (also part of
``python -m bench``).  docs/codec.md reads the figures and says what was decided.

Every figure is a cost per message (best of ``--repeat`` timed batches, us) beside the
baseline measured in the same run, ``json.loads`` + ``jsonschema`` (Draft 2020-12
``validate``), the generic validator the hot path cannot afford:

* **PV sample decode**, the payload as the plant writes it: ``codec.decode`` against
  orjson + ``fastjsonschema`` and orjson + ``jsonschema-rs`` (also its text validator,
  which parses in Rust but returns no object, so orjson parses again).  A library only
  says valid or not, and the codec promises one Python type per field, so each library
  candidate is followed by the same exact-type and loop pass; that is the least a
  library-based decoder would cost.  The check alone, on the parsed dict, is also shown.
* **MV command encode**, as the controller writes it: the codec's writer and
  ``codec.encode`` against a library ``is_valid`` + ``orjson.dumps`` (which neither
  refuses NaN nor writes every float as json does, so again a lower bound).
* **categories**: each library candidate, with orjson parsing, on rejected payloads,
  against the category ``codec.decode`` gives (``not_json``, ``non_finite``, ``schema``,
  ``wrong_loop``).
* **first use** (a fresh Python each): import, and compiling the checks of every kind.
* ``--lockstep``: the plant lockstep over Zenoh (``bench.plant_bench``, two rounds), to
  set the codec's share of one step beside the whole step.

A library that is not installed is left out (they are not dependencies).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import timeit

LOOP = "t1"
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_BASELINE = "json.loads + jsonschema validate"


def _best(fns: dict, repeat: int, target: float = 0.01) -> dict:
    """name -> best cost of one call of ``fns[name]()``, us.

    The candidates take turns, one batch of about ``target`` s each per round, for
    ``repeat`` rounds: load from elsewhere on a shared machine then hits them alike, and
    the best batch is the least disturbed.
    """
    sizes = {k: max(1, int(target / max(timeit.timeit(f, number=20) / 20, 1e-9)))
             for k, f in fns.items()}
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for k, f in fns.items():
            best[k] = min(best[k], timeit.timeit(f, number=sizes[k]) / sizes[k] * 1e6)
    return best


def _exact_pass(schema: dict):
    """``ok(msg, loop)``: every number field of its decoded type, and the loop right.

    What a library-validated message still needs before ``codec.decode`` may return it:
    JSON Schema calls 3.0 an integer and 3 a number, the codec returns int and float.
    """
    props = schema["properties"]
    ints = tuple(k for k, p in props.items() if p.get("type") == "integer")
    floats = tuple(k for k, p in props.items() if p.get("type") == "number")

    def ok(m, loop) -> bool:
        for k in ints:
            if k in m and type(m[k]) is not int:
                return False
        for k in floats:
            if k in m and type(m[k]) is not float:
                return False
        return loop is None or m["loop"] == loop
    return ok


def _libraries(schema: dict) -> dict:
    """name -> ``is_valid(obj) -> bool`` of each installed library, for ``schema``."""
    out = {}
    try:
        import fastjsonschema
    except ImportError:
        pass
    else:
        fv = fastjsonschema.compile(schema)

        def fjs_valid(m) -> bool:
            try:
                fv(m)
            except fastjsonschema.JsonSchemaException:
                return False
            return True
        out["fastjsonschema"] = fjs_valid
    try:
        import jsonschema_rs
    except ImportError:
        pass
    else:
        out["jsonschema-rs"] = jsonschema_rs.validator_for(schema).is_valid
    return out


def _text_validator(schema: dict):
    """jsonschema-rs's validator of JSON text (no Python object built), or None."""
    try:
        import jsonschema_rs
        return jsonschema_rs.JsonTextValidator(schema).is_valid
    except (ImportError, AttributeError):        # absent, or a version without it
        return None


def _baseline(schema: dict):
    """(decode, encode) with json + jsonschema, or None without jsonschema."""
    try:
        import jsonschema
    except ImportError:                          # a dev dependency only
        return None
    v = jsonschema.Draft202012Validator(schema)

    def dec(data):
        m = json.loads(data)
        v.validate(m)
        return m

    def enc(m):
        v.validate(m)
        return json.dumps(m, separators=(",", ":")).encode()
    return dec, enc


def _rows(best: dict, ours: str, base: str | None, group: str, mine: tuple) -> list[dict]:
    """Table rows of ``best`` (name -> us) with ratios to ``ours`` and ``base``."""
    rows = []
    for name, us in best.items():
        if name == base:
            continue
        row = {"name": name, "value": us, "unit": "us", "group": group,
               "vs_ours": us / best[ours], "mine": name in mine}
        if base is not None:
            row.update(baseline=best[base], baseline_name=_BASELINE)
        rows.append(row)
    return rows


def decode_rows(repeat: int = 20) -> list[dict]:
    """PV sample decode (and the check alone): the codec, library candidates, baseline."""
    import orjson

    from schemas import codec

    s = codec.schema("pv_sample")
    data = codec.pv_sample_encoder(LOOP)(123456, 617.25, 0.5123456789012345, 0.61234, False)
    m = orjson.loads(data)
    exact = _exact_pass(s)
    fast = codec._prepare("pv_sample")
    base_fns = _baseline(s)
    dec = {"PV decode: codec.decode": lambda: codec.decode("pv_sample", data, LOOP)}
    chk = {"PV check alone: codec generated check": lambda: fast(m, LOOP)}
    if base_fns:
        dec[_BASELINE] = lambda: base_fns[0](data)
    for name, valid in _libraries(s).items():
        assert valid(m) and exact(m, LOOP), name
        lib = _library_decoder(orjson.loads, valid, exact)
        assert lib(data) == m, name
        dec[f"PV decode, bare: orjson + {name} + exact pass"] = lambda lib=lib: lib(data)
        chk[f"PV check alone: {name} + exact pass"] = (
            lambda valid=valid: valid(m) and exact(m, LOOP))
    text_valid = _text_validator(s)
    if text_valid is not None:
        lib = _library_decoder(orjson.loads, None, exact, text_valid)
        assert lib(data) == m
        dec["PV decode, bare: jsonschema-rs text + orjson + exact pass"] = lambda: lib(data)
    # The adoption as it would be: codec.decode itself, a library's check in the place of
    # the generated one (under a kind name of its own, removed afterwards).
    for name, valid in _libraries(s).items():
        alias = f"pv_sample@{name}"
        codec._DECODE[alias] = codec._DECODE["pv_sample"]
        codec._FAST[alias] = _as_fast_check(valid, exact)
        assert codec.decode(alias, data, LOOP) == m
        dec[f"PV decode: codec.decode, {name} as its fast check"] = (
            lambda alias=alias: codec.decode(alias, data, LOOP))
    try:
        best = _best({**dec, **chk}, repeat)
    finally:
        for name in _libraries(s):
            codec._DECODE.pop(f"pv_sample@{name}", None)
            codec._FAST.pop(f"pv_sample@{name}", None)
    return (_rows({k: best[k] for k in dec}, "PV decode: codec.decode",
                  _BASELINE if base_fns else None, "decode", ("PV decode: codec.decode",))
            + _rows({k: best[k] for k in chk}, "PV check alone: codec generated check",
                    None, "check", ("PV check alone: codec generated check",)))


def _as_fast_check(valid, exact):
    """A library's ``is_valid`` as the codec's ``fast(msg, loop) -> bool``."""
    def fast(m, loop) -> bool:
        try:
            return valid(m) and exact(m, loop)
        except ValueError:     # jsonschema-rs on a lone surrogate or a non-str key
            return False
    return fast


def _library_decoder(loads, valid, exact, text_valid=None):
    """``decode(data) -> msg or None`` of a library candidate, one call as the codec's."""
    if text_valid is not None:
        def decode_text(data):
            if text_valid(data):
                m = loads(data)
                if exact(m, LOOP):
                    return m
            return None
        return decode_text

    def decode(data):
        m = loads(data)
        return m if valid(m) and exact(m, LOOP) else None
    return decode


def encode_rows(repeat: int = 20) -> list[dict]:
    """MV command encode: the codec's writer and encode(), library candidates, baseline."""
    import orjson

    from schemas import codec

    s = codec.schema("mv_command")
    args = (123456, 617.25, 0.61234, "REGULATING")
    msg = {"loop": LOOP, "seq": args[0], "t": args[1], "mv": args[2], "mode": args[3]}
    write = codec.mv_command_encoder(LOOP)
    assert write(*args) == codec.encode("mv_command", msg)
    base_fns = _baseline(s)
    mine = ("MV encode: codec writer", "MV encode: codec.encode (dict)")
    fns = {mine[0]: lambda: write(*args), mine[1]: lambda: codec.encode("mv_command", msg)}
    if base_fns:
        fns[_BASELINE] = lambda: base_fns[1](msg)
    for name, valid in _libraries(s).items():
        enc = _library_encoder(orjson.dumps, valid)
        assert enc(*args) == codec.encode("mv_command", msg), name
        fns[f"MV encode: {name} + orjson.dumps"] = lambda enc=enc: enc(*args)
    return _rows(_best(fns, repeat), mine[0], _BASELINE if base_fns else None, "encode",
                 mine)


def _library_encoder(dumps, valid):
    """``write(seq, t, mv, mode) -> bytes`` of a library candidate (the writer's call)."""
    def write(seq, t, mv, mode):
        m = {"loop": LOOP, "seq": seq, "t": t, "mv": mv, "mode": mode}
        return dumps(m) if valid(m) else None
    return write


def _rejected() -> list[bytes]:
    """MV command payloads the codec rejects, at least one per category."""
    good = {"loop": LOOP, "seq": 7, "t": 0.035, "mv": 0.5}
    text = json.dumps(good)
    return [b"\xff\xfe", b"", b"{'mv': 1}", text[:-1].encode(), text.encode() + b"x",
            b"[" * 3000 + b"]" * 3000, text.replace("0.5", "NaN").encode(),
            text.replace("0.5", "-Infinity").encode(), text.replace("0.5", "1e400").encode(),
            text.replace("0.5", "9" * 400).encode(), b"[1]",
            json.dumps({**good, "mv": "0.5"}).encode(), json.dumps({**good, "seq": -1}).encode(),
            json.dumps({**good, "seq": 1.5}).encode(), json.dumps({**good, "t": -1.0}).encode(),
            json.dumps({**good, "loop": "t1\n"}).encode(),
            json.dumps({**good, "mode": "TURBO"}).encode(),
            json.dumps({**good, "extra": 1}).encode(),
            json.dumps({k: v for k, v in good.items() if k != "mv"}).encode(),
            json.dumps({**good, "loop": "t2"}).encode()]


def category_rows() -> list[dict]:
    """How many rejections each library candidate files under the codec's category."""
    import orjson

    from schemas import codec

    cases = _rejected()
    want = []
    for d in cases:
        try:
            codec.decode("mv_command", d, LOOP)
            raise AssertionError(f"accepted {d[:60]!r}")
        except codec.WireError as e:
            want.append(e.category)

    def lib_category(valid, d) -> str:
        try:
            m = orjson.loads(d)
        except ValueError:
            return "not_json"
        if not valid(m):
            return "schema"
        return "wrong_loop" if m["loop"] != LOOP else "accepted"

    rows = []
    for name, valid in _libraries(codec.schema("mv_command")).items():
        got = [lib_category(valid, d) for d in cases]
        lost = sorted({f"{w} -> {g}" for w, g in zip(want, got) if w != g})
        rows.append({"name": f"categories kept: orjson + {name}", "group": "categories",
                     "value": sum(w == g for w, g in zip(want, got)), "unit": "cases",
                     "of": len(cases), "lost": lost})
    return rows


# The schema files read (through the codec) before the clock starts: what is timed after
# T0() is each candidate's import and compilation of every kind.
_READ = "from schemas import codec\nS = [codec.schema(k) for k in codec.KINDS]\nT0()\n"
_FIRST_USE = {
    "anchor: import argparse, json": "import argparse, json",
    "codec: import schemas.codec": "import schemas.codec",
    "codec: compile every kind (its parts imported)": f"{_READ}for k in codec.KINDS: codec._prepare(k)",
    "codec: import + first PV decode":
        "from schemas import codec\n"
        "codec.decode('pv_sample', b'{\"loop\":\"t1\",\"seq\":1,\"t\":0.5,\"pv\":0.5}')",
    "fastjsonschema: import, compile every kind":
        f"{_READ}import fastjsonschema\nfor s in S: fastjsonschema.compile(s)",
    "jsonschema-rs: import, compile every kind":
        f"{_READ}import jsonschema_rs\nfor s in S: jsonschema_rs.validator_for(s)",
}


def _fresh(code: str, env: dict) -> float | None:
    """Seconds ``code`` takes in a fresh Python (from its start, or from ``T0()``), ms;
    None if it fails (a library not installed)."""
    prog = ("import time\n_t = [time.perf_counter()]\n"
            "def T0(): _t[0] = time.perf_counter()\n"
            + code + "\nprint(time.perf_counter() - _t[0])")
    out = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True,
                         cwd=_ROOT, env=env)
    return float(out.stdout.split()[-1]) * 1e3 if out.returncode == 0 else None


def first_use_rows(runs: int = 5) -> list[dict]:
    """Import and compile costs, each in fresh processes (median of ``runs``), ms.

    Byte code is cached (in a temporary folder), as on an installed system, so the
    figures are not the compiling of the sources.
    """
    with tempfile.TemporaryDirectory(prefix="codec-bench-") as cache:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = cache
        rows = []
        for name, code in _FIRST_USE.items():
            _fresh(code, env)                    # writes the byte code
            got = [_fresh(code, env) for _ in range(runs)]
            if None in got:
                continue
            rows.append({"name": name, "value": statistics.median(got), "unit": "ms",
                         "group": "first use"})
        return rows


def lockstep_rows() -> list[dict]:
    """The plant lockstep over Zenoh, two short rounds (``bench.plant_bench``)."""
    from bench import plant_bench
    rows = [r for r in plant_bench.zenoh_rates(rounds=2, seconds=1.0)
            if r["name"].startswith("plant lockstep")]
    for r in rows:
        r.update(value=r["us"], unit="us", group="lockstep")
    return rows


def run(repeat: int = 20, lockstep: bool = False) -> list[dict]:
    rows = decode_rows(repeat) + encode_rows(repeat) + category_rows() + first_use_rows()
    return rows + (lockstep_rows() if lockstep else [])


def print_table(rows: list[dict]) -> None:
    """One line per figure, with its ratio to the codec's and to the baseline."""
    print(f"{'figure':<56} {'value':>10}  {'vs codec':>8}  {'vs ' + _BASELINE}")
    for r in rows:
        if r["group"] == "categories":
            lost = f"  (lost: {', '.join(r['lost'])})" if r["lost"] else ""
            print(f"{r['name']:<56} {r['value']:>4} of {r['of']:<3}{lost}")
            continue
        vs = f"{r['vs_ours']:>7.2f}x" if "vs_ours" in r else " " * 8
        base = f"{r['value'] / r['baseline']:.3f}x of {r['baseline']:.1f} us" \
            if r.get("baseline") else ""
        print(f"{r['name']:<56} {r['value']:>7.3f} {r['unit']:<2}  {vs}  {base}")
    step = next((r for r in rows if r["group"] == "lockstep"), None)
    if step is not None:
        _print_step_shares(rows, step["value"])


def _print_step_shares(rows: list[dict], step_us: float) -> None:
    """The codec's part of one lockstep step, and what each library in its place would
    change there.  Per step each end decodes one message and writes one; both are
    counted at the PV sample's cost (the larger message), so these are upper bounds."""
    by = {r["name"]: r["value"] for r in rows}
    ours = 2 * (by["PV decode: codec.decode"] + by["MV encode: codec writer"])
    print(f"codec per lockstep step (2 decodes + 2 writes) {ours:.1f} us "
          f"= {ours / step_us:.1%} of the {step_us:.0f} us step")
    for r in rows:
        if "as its fast check" not in r["name"]:
            continue
        lib = r["name"].split(", ")[1].split(" as ")[0]
        enc = by.get(f"MV encode: {lib} + orjson.dumps", by["MV encode: codec writer"])
        delta = 2 * (r["value"] + enc) - ours
        print(f"  {lib} in the codec's place: {delta:+.1f} us per step "
              f"({delta / step_us:+.2%} of the step)")


def summary(rows: list[dict]) -> list[tuple]:
    """Headline figures for ``python -m bench``: the codec's hot path beside the baseline,
    then each library in the codec's place beside the codec (same run)."""
    by = {r["name"]: r for r in rows}
    out = [(n, by[n]["value"], "us", by[n]["baseline_name"], by[n]["baseline"])
           for n in ("PV decode: codec.decode", "MV encode: codec writer")
           if n in by and by[n].get("baseline")]
    for r in rows:
        if "as its fast check" in r["name"]:
            ours = by["PV decode: codec.decode"]["value"]
            out.append((r["name"], r["value"], "us", "codec.decode, generated check", ours))
        elif r["group"] == "encode" and "orjson.dumps" in r["name"]:
            ours = by["MV encode: codec writer"]["value"]
            out.append((r["name"], r["value"], "us", "codec writer", ours))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.codec_bench",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=20, help="timed batches per figure (best)")
    p.add_argument("--lockstep", action="store_true",
                   help="also the plant lockstep over Zenoh (about 20 s)")
    args = p.parse_args(argv)
    t0 = time.monotonic()
    print_table(run(args.repeat, args.lockstep))
    print(f"({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
