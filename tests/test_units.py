"""Units a reviewer can hold: no function or method of the product over 80 lines or
cyclomatic complexity 15 (radon's count, closures included) without the reason written
in a comment just above it (a comment naming "complexity" or "long")."""
from pathlib import Path

from radon import complexity as radon      # a dev dependency (pyproject.toml)

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "runtime", "plant_sim", "controller", "supervisor", "recorder", "ddc",
            "bench")
MAX_COMPLEXITY, MAX_LINES = 15, 80


def _units(blocks):
    for b in blocks:
        yield b
        yield from _units(getattr(b, "closures", []))
        yield from _units(getattr(b, "methods", []))


def _excused(lines: list[str], lineno: int) -> bool:
    """The comment block right above the def (over its decorators) names the reason."""
    i, block = lineno - 2, []
    while i >= 0 and lines[i].strip().startswith(("#", "@")):
        block.append(lines[i].lower())
        i -= 1
    text = " ".join(block)
    return "complexity" in text or "long" in text


def test_no_unit_over_the_limits_without_a_reason():
    over = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            text = path.read_text()
            lines = text.splitlines()
            for u in _units(radon.cc_visit(text)):
                if not hasattr(u, "complexity") or u.__class__.__name__ == "Class":
                    continue
                n = u.endline - u.lineno + 1
                if (u.complexity > MAX_COMPLEXITY or n > MAX_LINES) and \
                        not _excused(lines, u.lineno):
                    over.append(f"{path.relative_to(ROOT)}:{u.lineno} {u.name} "
                                f"complexity {u.complexity}, {n} lines")
    assert not over, "\n".join(over)
