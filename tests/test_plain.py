"""schemas.plain: the one JSON cleaner."""
import enum
import json
import math
from pathlib import Path

import numpy as np

from schemas.plain import plain


def test_plain_makes_strict_json_of_what_services_and_plants_describe():
    class Kind(enum.Enum):
        A = 1

    x = {1: (1.5, math.nan, -math.inf), "np": [np.float64(2.0), np.int64(3), np.bool_(True)],
         "arr": np.array([[1.0, np.nan]]), "path": Path("/tmp/x"), "kind": Kind.A,
         "none": None, "ok": True}
    out = plain(x)
    assert out == {"1": [1.5, None, None], "np": [2.0, 3, True], "arr": [[1.0, None]],
                   "path": "/tmp/x", "kind": "Kind.A", "none": None, "ok": True}
    json.dumps(out, allow_nan=False)            # strict JSON
