"""Every Zenoh key expression of the system, all under ``ddc/<loop>/...``.

One loop (one plant, its controller, its supervisor) owns the subtree ``ddc/<loop>``::

    ddc/<loop>/pv                   pv_sample          plant -> controller
    ddc/<loop>/mv                   mv_command         controller -> plant
    ddc/<loop>/setpoint             setpoint           supervisor -> controller
    ddc/<loop>/model                model_update       controller -> anyone
    ddc/<loop>/event                transient_event    controller -> anyone
    ddc/<loop>/fit                  fit_result         controller -> anyone
    ddc/<loop>/status/controller    controller_status  controller -> anyone
    ddc/<loop>/status/plant         plant_status       plant -> anyone
    ddc/<loop>/status/supervisor    supervisor_status  supervisor -> anyone
    ddc/<loop>/plant/describe       queryable: reply plant_description
    ddc/<loop>/supervisor/request   queryable: query setpoint_request, reply setpoint_reply
    ddc/<loop>/supervisor/reply     setpoint_reply     Foxglove only: the bridge's reply to
                                    a request a Foxglove client published
                                    (not a Zenoh key: nothing is put on it)
    ddc/<loop>/alive/<service>      liveliness token while <service> runs
    ddc/_site/alive/<router>        liveliness token while a router runs (router,
                                    router-2, ... with several)

A loop or service name is 1-64 characters from ``[A-Za-z0-9_-]``, so it can never
contain a Zenoh wildcard (``*``, ``$*``, ``**``) or a separator.
"""
from __future__ import annotations

import re

__all__ = ["ROOT", "NAME_PATTERN", "SERVICES", "TOPICS", "QUERYABLES", "check_loop",
           "check_service", "pv", "mv", "setpoint", "model", "event", "fit",
           "controller_status", "plant_status", "supervisor_status", "plant_describe",
           "supervisor_request", "supervisor_reply", "FOXGLOVE_TOPICS",
           "alive", "alive_all", "router_alive", "site_all", "loop_all", "topic_of"]

ROOT = "ddc"
NAME_PATTERN = r"[A-Za-z0-9_-]{1,64}"
_NAME = re.compile(NAME_PATTERN)

#: Services that declare a liveliness token ``ddc/<loop>/alive/<service>``.
SERVICES = ("plant", "controller", "supervisor", "recorder")

#: Published topics: key suffix under ``ddc/<loop>/`` -> message kind (schema file).
TOPICS = {
    "pv": "pv_sample",
    "mv": "mv_command",
    "setpoint": "setpoint",
    "model": "model_update",
    "event": "transient_event",
    "fit": "fit_result",
    "status/controller": "controller_status",
    "status/plant": "plant_status",
    "status/supervisor": "supervisor_status",
}

#: Queryables: key suffix -> (query payload kind or None, reply kind).
QUERYABLES = {
    "plant/describe": (None, "plant_description"),
    "supervisor/request": ("setpoint_request", "setpoint_reply"),
}

#: Topics of the Foxglove bridge alone (no Zenoh key): key suffix -> message kind.
FOXGLOVE_TOPICS = {
    "supervisor/reply": "setpoint_reply",
}


def check_loop(loop: str) -> str:
    """``loop`` if it is a valid loop name, else ValueError saying why."""
    if not isinstance(loop, str) or _NAME.fullmatch(loop) is None:
        raise ValueError(f"invalid loop name {loop!r}: use 1-64 of A-Z a-z 0-9 _ -")
    return loop


def check_service(service: str) -> str:
    """``service`` if it is a valid service name (same rule as loop names)."""
    if not isinstance(service, str) or _NAME.fullmatch(service) is None:
        raise ValueError(f"invalid service name {service!r}: use 1-64 of A-Z a-z 0-9 _ -")
    return service


def _key(loop: str, suffix: str) -> str:
    return f"{ROOT}/{check_loop(loop)}/{suffix}"


def pv(loop: str) -> str:
    """PV samples, plant -> controller."""
    return _key(loop, "pv")


def mv(loop: str) -> str:
    """MV commands, controller -> plant."""
    return _key(loop, "mv")


def setpoint(loop: str) -> str:
    """Set points, from the supervisor only."""
    return _key(loop, "setpoint")


def model(loop: str) -> str:
    """Model updates (every adopted model), controller -> anyone."""
    return _key(loop, "model")


def event(loop: str) -> str:
    """Transient events, controller -> anyone."""
    return _key(loop, "event")


def fit(loop: str) -> str:
    """Refit (and identification) results, controller -> anyone."""
    return _key(loop, "fit")


def controller_status(loop: str) -> str:
    return _key(loop, "status/controller")


def plant_status(loop: str) -> str:
    return _key(loop, "status/plant")


def supervisor_status(loop: str) -> str:
    return _key(loop, "status/supervisor")


def plant_describe(loop: str) -> str:
    """Queryable of the plant simulator: replies with a plant_description."""
    return _key(loop, "plant/describe")


def supervisor_request(loop: str) -> str:
    """Queryable of the supervisor: setpoint_request in, setpoint_reply out."""
    return _key(loop, "supervisor/request")


def supervisor_reply(loop: str) -> str:
    """Foxglove topic (not a Zenoh key) of the bridge's replies to the set-point requests
    Foxglove clients publish on :func:`supervisor_request`."""
    return _key(loop, "supervisor/reply")


def alive(loop: str, service: str) -> str:
    """Liveliness token of ``service`` on ``loop``."""
    return _key(loop, f"alive/{check_service(service)}")


def alive_all(loop: str) -> str:
    """Key expression matching every liveliness token of ``loop``."""
    return _key(loop, "alive/*")


def router_alive(name: str = "router") -> str:
    """Liveliness token of the site's router ``name`` (``router``, ``router-2``, ...;
    under ``ddc/_site``: no loop's name)."""
    return f"{ROOT}/_site/alive/{check_service(name)}"


def site_all() -> str:
    """Key expression matching the site's own keys (not any loop's)."""
    return f"{ROOT}/_site/**"


def loop_all(loop: str) -> str:
    """Key expression matching everything of ``loop`` (for a recorder)."""
    return _key(loop, "**")


def topic_of(key: str) -> tuple[str, str] | None:
    """``(loop, message kind)`` of a concrete published key, or None if it is not one."""
    parts = str(key).split("/", 2)
    if len(parts) != 3 or parts[0] != ROOT or _NAME.fullmatch(parts[1]) is None:
        return None
    kind = TOPICS.get(parts[2])
    return None if kind is None else (parts[1], kind)
