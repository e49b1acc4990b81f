"""Parsers for the supervisor's command-line values (pure; each raises ValueError saying
what is wrong, which argparse turns into a one-line usage error)."""
from __future__ import annotations

from controller.models import SOPDT
from runtime.cli import parse_number, parse_range  # one syntax for every service

__all__ = ["parse_schedule", "parse_price_schedule", "parse_model", "parse_range"]


def _rows(text: str, n: int, what: str, form: str) -> list[tuple[float, ...]]:
    items = [s.strip() for s in str(text).split(",") if s.strip()]
    if not items:
        raise ValueError(f"{what}: empty (expected {form})")
    rows = []
    for item in items:
        parts = item.split(":")
        if len(parts) != n:
            raise ValueError(f"{what}: {item!r} is not {form}")
        rows.append(tuple(parse_number(p, what) for p in parts))
    times = [row[0] for row in rows]
    if any(t < 0 for t in times):
        raise ValueError(f"{what}: times must be >= 0 s")
    if any(b <= a for a, b in zip(times, times[1:])):
        raise ValueError(f"{what}: times must be strictly increasing")
    return rows


def parse_schedule(text: str) -> list[tuple[float, float]]:
    """``"T:SP,T:SP,..."`` -> ``[(t s, set point PV units), ...]``, times increasing."""
    return _rows(text, 2, "schedule", "T:SP")


def parse_price_schedule(text: str) -> list[tuple[float, float, float]]:
    """``"T:V:C,..."`` -> ``[(t s, product value $/mol, coolant cost $/cc), ...]``."""
    return _rows(text, 3, "price schedule", "T:VALUE:COOLANT_COST")


def parse_model(text: str) -> SOPDT:
    """``"KP,T,B,D[,A]"`` -> a valid :class:`SOPDT` (:meth:`SOPDT.parse`)."""
    return SOPDT.parse(text)


