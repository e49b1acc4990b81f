"""Argument handling shared by the ``ddc`` sub-commands (light: no numpy, no Zenoh)."""
from __future__ import annotations

import argparse
import json
import math
import sys

from runtime.cli import CliError, Parser, arg_type, finite, positive  # noqa: F401  (ddc's parsers)
from runtime.cli import number as _number
from schemas.plain import plain

#: A float argument; NaN and inf are passed on so the library can say why they are
#: invalid (the request then gets status ``invalid``, exit 1).
number = _number(finite=False)


def _model(text: str):
    from controller.models import SOPDT      # numpy only when a model is given
    return SOPDT.parse(text)


#: An argparse type: ``KP,T,B,D[,A]`` as a valid SOPDT model.
model_arg = arg_type(_model)


def values(text: str) -> list[float]:
    """``a,b,c`` or ``lo:hi:n`` (n evenly spaced values, ends included, as
    ``numpy.linspace``)."""
    try:
        if ":" in text:
            lo, hi, n = text.split(":")
            lo, hi, n = float(lo), float(hi), int(n)
            if n < 1 or n > 1000:
                raise ValueError
            step = (hi - lo) / (n - 1) if n > 1 else 0.0
            out = [lo + i * step for i in range(n)]
            if n > 1:
                out[-1] = hi
        else:
            out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a,b,c or lo:hi:n with 1 <= n <= 1000: {text!r}") from None
    if not out or not all(math.isfinite(v) for v in out):
        raise argparse.ArgumentTypeError(f"values must be finite numbers: {text!r}")
    return out


def print_json(obj) -> None:
    """One JSON object on one line; non-finite floats become null (strict JSON)."""
    print(json.dumps(plain(obj), allow_nan=False))


def fmt(v, unit: str = "", digits: int = 6) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.{digits}g}{(' ' + unit) if unit else ''}"


def open_input(path: str):
    """A text file, or stdin for ``-``; a missing file is a one-line error."""
    if path == "-":
        return sys.stdin
    try:
        return open(path, encoding="utf-8")
    except OSError as e:
        raise CliError(f"cannot read {path}: {e.strerror}") from None
