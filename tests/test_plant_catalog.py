"""The plant catalogue names plants without importing them, and builds each on demand;
one discretisation cache serves every linear plant."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from plant_sim import catalog
from plant_sim.catalog import PLANTS, make_plant, plant_names, register
from plant_sim.zoh import CACHE_MAX, ZOHCache

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "plant_sim.base", "plant_sim.linear", "plant_sim.reactor",
         "plant_sim.water_tank", "typing")


def _modules_after(code: str) -> list[str]:
    """Modules (of :data:`HEAVY`) a fresh interpreter has loaded after ``code``."""
    probe = (f"import sys\n{code}\nprint(__import__('json').dumps(sorted("
             f"m for m in sys.modules if m.split('.')[0] in {{'numpy', 'scipy', 'typing'}}"
             f" or m.startswith('plant_sim.'))))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True,
                         text=True, timeout=60, check=True).stdout
    return [m for m in json.loads(out) if m.startswith(HEAVY)]


def test_naming_the_plants_imports_no_plant_numpy_or_scipy():
    assert _modules_after("import plant_sim") == []
    assert _modules_after("from plant_sim.catalog import plant_names; plant_names()") == []


def test_building_a_plant_imports_its_own_module_only():
    loaded = _modules_after("from plant_sim.catalog import make_plant; "
                            "make_plant('water-tank')")
    assert "plant_sim.water_tank" in loaded
    assert "plant_sim.reactor" not in loaded and "plant_sim.linear" not in loaded


def test_every_name_builds_a_plant_of_that_name_in_display_order():
    assert plant_names() == ["normalized", "second-order", "third-order", "triple-lag",
                             "tenth-order", "underdamped", "sopdt", "reactor",
                             "water-tank"]
    for name in plant_names():
        assert make_plant(name).name == name
        assert callable(PLANTS[name])           # imported once, then kept


def test_register_takes_a_factory_or_where_to_import_it_from():
    register("test-tank", "plant_sim.water_tank:WaterTank")
    try:
        assert plant_names()[-1] == "test-tank"
        assert type(make_plant("test-tank")).__name__ == "WaterTank"
        register("test-tank", lambda **kw: make_plant("normalized"), replace_existing=True)
        assert make_plant("test-tank").name == "normalized"
    finally:
        PLANTS.pop("test-tank")
    with pytest.raises(ValueError, match="module:attribute"):
        register("test-bad", "plant_sim.water_tank.WaterTank")
    assert "test-bad" not in PLANTS
    with pytest.raises(KeyError, match="known: normalized"):
        catalog.make_plant("no-such-plant")


# -- the discretisation cache -----------------------------------------------------------

def _system(n: int, m: int | None, seed: int = 0):
    rng = np.random.default_rng(seed)
    A = -np.diag(rng.uniform(0.5, 2.0, n)) + 0.1 * rng.standard_normal((n, n))
    B = rng.standard_normal(n) if m is None else rng.standard_normal((n, m))
    return A, B


@pytest.mark.parametrize("m", [None, 1, 3])
def test_zoh_is_the_augmented_matrix_exponential(m):
    A, B = _system(3, m)
    hold = ZOHCache(A, B)(0.37)
    cols = 1 if m is None else m
    M = np.zeros((3 + cols, 3 + cols))
    M[:3, :3], M[:3, 3:] = A, B.reshape(3, cols)
    E = expm(M * 0.37)
    np.testing.assert_array_equal(hold.phi, E[:3, :3])
    np.testing.assert_array_equal(hold.gamma, E[:3, 3] if m is None else E[:3, 3:])
    assert hold.gamma.shape == B.shape
    assert hold.phi_flat == tuple(E[:3, :3].ravel().tolist())
    assert hold.gamma_flat == tuple(hold.gamma.ravel().tolist())


def test_zoh_cache_shares_entries_for_lengths_equal_to_12_digits_and_stays_bounded():
    cache = ZOHCache(*_system(2, None))
    a = cache(0.1)
    assert cache(0.1) is a
    assert cache(0.30000000000000004 - 0.2) is a       # 0.1 up to round-off
    assert cache(0.1000001) is not a
    for k in range(3 * CACHE_MAX):
        cache(0.001 * (k + 1))
    assert len(cache._rounded) <= CACHE_MAX and len(cache._exact) <= CACHE_MAX
    np.testing.assert_array_equal(cache(0.1).phi, a.phi)  # recomputed, the same bits
