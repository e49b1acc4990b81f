"""Hot-path writers of the two per-sample messages, ``pv_sample`` and ``mv_command``.

They write by string formatting rather than through a dict and json: a fraction of the
cost, and ``tests/test_schemas.py`` proves the bytes equal ``codec.encode``'s.
``float.__repr__`` is what json writes for a float, so the text is identical.  With
orjson, a message whose floats are all 0 or of magnitude >= 1e-4 is written by
``orjson.dumps`` instead (formatting three floats is most of the cost otherwise): there
orjson's shortest round-trip text is repr's to the byte; below it orjson writes 0.00001
where repr writes 1e-05, so those take the formatting path.

Private to :mod:`schemas.codec`.
"""
from __future__ import annotations

import json

from . import keys
from ._common import MAXF, WireError, load_orjson, short
from ._text import dumps as _json_dumps

_MAX_SEQ = 2**53 - 1


def _orjson_writes_like_json(orjson) -> bool:
    """orjson writes these messages byte for byte as json does (else it is not used)."""
    if orjson is None:
        return False
    probes = [0.0, -0.0, 1e-4, -1e-4, 0.00012, 0.1, 0.5123456789012345, 1 / 3, 2 / 3, 100.0,
              123456.789, 1e15, 9999999999999998.0, 1e16, 1.2345678901234567e17, 1e22,
              1.5e300, MAXF, -MAXF, 0, 1, _MAX_SEQ, True, False, "a-Z_09"]
    msg = {"loop": "x", "seq": 1, "t": 0.5, "pv": -2.5, "saturated": False}
    try:
        return (all(orjson.dumps(x) == json.dumps(x).encode() for x in probes)
                and orjson.dumps(msg) == _json_dumps(msg).encode())
    except Exception:                      # pragma: no cover - an incompatible orjson
        return False


_orjson = load_orjson()
#: ``orjson.dumps`` when it writes these messages as json does, else None.
_DUMPS = _orjson.dumps if _orjson_writes_like_json(_orjson) else None


def _finite(name: str, x) -> str:
    # What encode() takes as a number: int and float (numpy.float64 is one), not bool
    # (an int to Python, not to JSON) and not a string that float() would read.
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise WireError(f"{name}: expected number, got {short(x)}")
    x = float(x)
    if not -MAXF <= x <= MAXF:
        raise WireError(f"{name}: {x!r} is not a finite float64 number", "non_finite")
    return x.__repr__()


def _seq(seq) -> int:
    if type(seq) is not int or not 0 <= seq <= _MAX_SEQ:
        raise WireError(f"seq: {short(seq)} is not an integer in [0, 2**53 - 1]")
    return seq


def _time(t) -> str:
    s = _finite("t", t)
    if t < 0:
        raise WireError(f"t: {t!r} is below the minimum 0")
    return s


def _head(loop: str) -> tuple[str, str]:
    """(checked loop name, the text of a message up to its ``seq`` value)."""
    loop = str(keys.check_loop(loop))
    return loop, '{"loop":' + json.dumps(loop) + ',"seq":'


def pv_sample_encoder(loop: str):
    """A fast writer of ``pv_sample`` payloads for ``loop``.

    Returns ``write(seq, t, pv, mv_applied=None, saturated=None, resent=False) -> bytes``
    (``t`` s, ``pv`` PV units, ``mv_applied`` MV units; None omits an optional field);
    the bytes are those ``codec.encode`` writes for the same fields in that order.
    """
    loop, head = _head(loop)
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

    # write() is over the complexity limit on purpose: each "and" of its inline tests
    # counts, and it is the plant's one call per sample, where a helper call per field
    # would cost a visible part of the write.  Its branches only choose between writers
    # of the same bytes, each proven against encode() by tests/test_schemas.py.
    def write(seq, t, pv, mv_applied=None, saturated=None, resent=False) -> bytes:
        # Exact types in range (what the services pass) in one test; anything else, and
        # every refusal, through the checked writer above.
        if (type(seq) is int and 0 <= seq <= _MAX_SEQ and type(t) is float
                and 0.0 <= t <= MAXF and type(pv) is float and -MAXF <= pv <= MAXF
                and resent is False):
            if (type(mv_applied) is float and -MAXF <= mv_applied <= MAXF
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


def mv_command_encoder(loop: str, modes: frozenset):
    """A fast writer of ``mv_command`` payloads for ``loop``; ``modes``: the values the
    schema allows in ``mode``.

    Returns ``write(seq, t, mv, mode=None, fallback=None) -> bytes`` (``t`` s, ``mv``
    and ``fallback`` MV units; None omits an optional field); the bytes are those
    ``codec.encode`` writes for the same fields in that order.
    """
    loop, head = _head(loop)
    dumps = _DUMPS

    def checked(seq, t, mv, mode, fallback) -> bytes:
        s = f'{head}{_seq(seq)},"t":{_time(t)},"mv":{_finite("mv", mv)}'
        if mode is not None:
            if mode not in modes:
                raise WireError(f"mode: {short(mode)} is not one of {sorted(modes)}")
            s += ',"mode":"' + mode + '"'
        if fallback is not None:
            s += ',"fallback":' + _finite("fallback", fallback)
        return (s + "}").encode()

    # Over the complexity limit for the reason given at pv_sample_encoder's write().
    # Without a fallback the branches are the ones before it existed, behind one test.
    def write(seq, t, mv, mode=None, fallback=None) -> bytes:
        if (type(seq) is int and 0 <= seq <= _MAX_SEQ and type(t) is float
                and 0.0 <= t <= MAXF and type(mv) is float and -MAXF <= mv <= MAXF):
            if fallback is None:
                if (dumps is not None and (t >= 1e-4 or t == 0.0)
                        and (mv >= 1e-4 or mv <= -1e-4 or mv == 0.0)):
                    if mode is None:
                        return dumps({"loop": loop, "seq": seq, "t": t, "mv": mv})
                    if isinstance(mode, str) and mode in modes:
                        return dumps({"loop": loop, "seq": seq, "t": t, "mv": mv,
                                      "mode": mode})
                elif mode is None:
                    return f'{head}{seq},"t":{t!r},"mv":{mv!r}}}'.encode()
                elif isinstance(mode, str) and mode in modes:
                    return f'{head}{seq},"t":{t!r},"mv":{mv!r},"mode":"{mode}"}}'.encode()
            elif type(fallback) is float and -MAXF <= fallback <= MAXF:
                if (dumps is not None and (t >= 1e-4 or t == 0.0)
                        and (mv >= 1e-4 or mv <= -1e-4 or mv == 0.0)
                        and (fallback >= 1e-4 or fallback <= -1e-4 or fallback == 0.0)):
                    if mode is None:
                        return dumps({"loop": loop, "seq": seq, "t": t, "mv": mv,
                                      "fallback": fallback})
                    if isinstance(mode, str) and mode in modes:
                        return dumps({"loop": loop, "seq": seq, "t": t, "mv": mv,
                                      "mode": mode, "fallback": fallback})
                elif mode is None:
                    return (f'{head}{seq},"t":{t!r},"mv":{mv!r},"fallback":{fallback!r}}}'
                            ).encode()
                elif isinstance(mode, str) and mode in modes:
                    return (f'{head}{seq},"t":{t!r},"mv":{mv!r},"mode":"{mode}"'
                            f',"fallback":{fallback!r}}}').encode()
        return checked(seq, t, mv, mode, fallback)
    return write
