"""The plant catalogue: every simulated plant by name, each imported on first use.

``make_plant(name, **overrides)`` builds a fresh plant at rest at its scenario's ``r0``;
the overrides each plant takes are in its module (:mod:`plant_sim.linear_catalog` for the
paper's linear test plants, :mod:`plant_sim.water_tank`, :mod:`plant_sim.reactor`).

The catalogue names its plants as ``"module:attribute"`` strings, so listing them
(:func:`plant_names`, which the command-line parsers call for their help text) imports no
plant, numpy or scipy; :func:`make_plant` imports a plant's module when it is first built.
Other plants join with :func:`register`, as a factory or as such a string::

    register("my-plant", "mypackage.plants:MyPlant")

A factory is any callable taking keyword overrides and returning a fresh
:class:`~plant_sim.base.Plant` whose ``name`` is the registered name.
"""
from __future__ import annotations

from importlib import import_module

# Not typing.TYPE_CHECKING: importing typing costs a command's start-up more than this
# module's whole work (type checkers read this spelling too).
TYPE_CHECKING = False
if TYPE_CHECKING:
    from collections.abc import Callable

    from .base import Plant

    Factory = Callable[..., Plant]

__all__ = ["PLANTS", "register", "make_plant", "plant_names"]

#: Registered plants by catalogue name (insertion order is display order): a factory,
#: or where to import it from (``"module:attribute"``), replaced by the factory itself
#: when :func:`make_plant` first imports it.
PLANTS: dict[str, Factory | str] = {
    "normalized": "plant_sim.linear_catalog:normalized",
    "second-order": "plant_sim.linear_catalog:second_order",
    "third-order": "plant_sim.linear_catalog:third_order",
    "triple-lag": "plant_sim.linear_catalog:triple_lag",
    "tenth-order": "plant_sim.linear_catalog:tenth_order",
    "underdamped": "plant_sim.linear_catalog:underdamped",
    "sopdt": "plant_sim.linear_catalog:sopdt",
    "reactor": "plant_sim.reactor:Reactor",
    "water-tank": "plant_sim.water_tank:WaterTank",
}


def register(name: str, factory: Factory | str, *,
             replace_existing: bool = False) -> None:
    """Add ``factory`` (a callable, or ``"module:attribute"`` naming one) under ``name``;
    re-registering a name needs ``replace_existing``."""
    if name in PLANTS and not replace_existing:
        raise ValueError(f"plant {name!r} is already registered")
    if isinstance(factory, str) and ":" not in factory:
        raise ValueError(f"plant {name!r}: expected 'module:attribute', got {factory!r}")
    PLANTS[name] = factory


def plant_names() -> list[str]:
    """Registered plant names, in registration order (imports nothing)."""
    return list(PLANTS)


def make_plant(name: str, **overrides) -> Plant:
    """A fresh plant ``name`` at rest at its scenario's ``r0`` (see the module docstring).

    Raises
    ------
    KeyError
        Unknown name (the message lists the known ones).
    TypeError
        An override the plant does not accept.
    """
    try:
        factory = PLANTS[name]
    except KeyError:
        raise KeyError(f"unknown plant {name!r}; known: {', '.join(PLANTS)}") from None
    if isinstance(factory, str):
        module, _, attribute = factory.partition(":")
        factory = PLANTS[name] = getattr(import_module(module), attribute)
    return factory(**overrides)
