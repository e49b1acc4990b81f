"""docs/layout.md names every module of every package (so the map cannot drift)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "runtime", "plant_sim", "controller", "supervisor", "recorder",
            "foxglove_bridge", "ddc")


def test_layout_lists_every_module_under_its_package():
    text = (ROOT / "docs" / "layout.md").read_text()
    sections = dict(re.findall(r"^## `(\w+)/`.*?\n(.*?)(?=^## |\Z)", text, re.S | re.M))
    assert set(sections) == set(PACKAGES)
    missing = []
    for pkg in PACKAGES:
        named = set(re.findall(r"`(\w+)\.py`", sections[pkg]))
        missing += [f"{pkg}/{p.name}" for p in (ROOT / pkg).glob("*.py")
                    if p.stem not in named and p.stem != "__init__"]
    assert not missing, f"docs/layout.md does not list: {missing}"
