"""The layering a reader sees from the folder list: every import points down.

    schemas  <  runtime  <  plant_sim  <  controller  <  supervisor  <  recorder
             <  foxglove_bridge  <  ddc

(``bench`` and ``tests`` sit above everything.)  The mathematics -- plant models,
switching times, model responses, fitting, PID, the controller's mode logic, the
supervisor's checks -- imports no Zenoh, no MCAP, no service runtime and nothing that
reads a clock or touches files or processes; the services inject time and move the
messages.  Checked on the source (every import statement, inside functions too), so a
deferred import cannot hide a wrong dependency.
"""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("schemas", "runtime", "plant_sim", "controller", "supervisor", "recorder",
          "foxglove_bridge", "ddc")

#: The adapters of the service packages: the modules that may do I/O.  Every other
#: module of these packages is mathematics.
ADAPTERS = {
    "plant_sim": ("__init__", "__main__", "cli", "service"),
    "controller": ("__init__", "__main__", "cli", "service", "learning", "adapt", "outbox",
                   "recording", "transient_log", "transient_file", "wire", "warmstart"),
    "supervisor": ("__init__", "__main__", "cli", "service", "options", "requestlog",
                   "client"),
    "foxglove_bridge": ("__init__", "__main__", "cli", "service", "client"),
}
MATH = {pkg: tuple(sorted(p.stem for p in (ROOT / pkg).glob("*.py") if p.stem not in names))
        for pkg, names in ADAPTERS.items()}
#: What a pure module may not import (top-level names).
IMPURE = {"zenoh", "mcap", "runtime", "socket", "subprocess", "threading", "time", "os",
          "pathlib", "signal", "shutil", "tempfile", "io", "logging", "datetime"}


def _imports(path: Path) -> set[str]:
    """Top-level names of every module ``path`` imports (relative ones resolved)."""
    pkg = path.parent.name
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:                      # from . import x / from .x import y
                out.add(pkg)
            elif node.module:
                out.add(node.module.split(".")[0])
    return out


def _modules(pkg: str):
    return sorted((ROOT / pkg).rglob("*.py"))


@pytest.mark.parametrize("pkg", LAYERS)
def test_imports_point_down(pkg):
    rank = LAYERS.index(pkg)
    above = set(LAYERS[rank + 1:]) | {"bench", "tests"}
    wrong = {f"{p.relative_to(ROOT)} imports {m}" for p in _modules(pkg)
             for m in _imports(p) & above}
    assert not wrong, sorted(wrong)


@pytest.mark.parametrize("pkg,name", [(p, n) for p, names in MATH.items() for n in names])
def test_the_mathematics_does_no_io(pkg, name):
    path = ROOT / pkg / f"{name}.py"
    bad = _imports(path) & IMPURE
    assert not bad, f"{pkg}/{name}.py imports {sorted(bad)}"


def test_every_package_is_in_a_layer():
    pkgs = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"bench", "tests"}
    assert pkgs == set(LAYERS)
