"""Plain JSON values: the one cleaner every writer of JSON uses.

``plain(x)`` returns a copy of ``x`` that strict JSON can hold: dicts with string keys
and lists (tuples become lists), numpy scalars and arrays as Python numbers and lists,
non-finite floats (NaN, +-inf) as ``None``, anything else as its ``str``.  numpy is never
imported here; its types are recognised by their ``tolist`` method.
"""
from __future__ import annotations

import math

__all__ = ["plain"]


def plain(x):
    """``x`` with every non-finite float replaced by None and numpy values made Python."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, bool) or x is None or isinstance(x, (str, int)):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if hasattr(x, "tolist"):                # numpy scalar or array
        return plain(x.tolist())
    if hasattr(x, "__float__"):             # any other real number type
        return plain(float(x))
    return str(x)                           # anything else as its text (a Path, an Enum)
