"""Argument handling shared by the ``ddc`` sub-commands."""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from runtime.cli import Parser  # noqa: F401  (re-exported: ddc's parsers)


class CliError(Exception):
    """A request the command cannot carry out: one line, exit ``code``."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code




def number(text: str) -> float:
    """A float argument; NaN and inf are passed on so the library can say why they are
    invalid (the request then gets status ``invalid``, exit 1)."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def positive(text: str) -> float:
    v = number(text)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0: {text!r}")
    return v


def finite(text: str) -> float:
    v = number(text)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number: {text!r}")
    return v


def values(text: str) -> list[float]:
    """``a,b,c`` or ``lo:hi:n`` (n evenly spaced values, ends included)."""
    try:
        if ":" in text:
            lo, hi, n = text.split(":")
            n = int(n)
            if n < 1 or n > 1000:
                raise ValueError
            out = np.linspace(float(lo), float(hi), n).tolist()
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
    print(json.dumps(_clean(obj), allow_nan=False))


def _clean(o):
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    return o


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
