"""deploy/foxglove/ddc-loop.json: the shipped Foxglove layout names only real topics and fields.

The truth is independent of the layout: the topic names come from ``schemas/keys.py``
(the key expressions the MCAP files and the live bridge use as topic names) and each
field from the topic's JSON Schema in ``schemas/``.  A message path is Foxglove's
``topic.field.field[slice]{filter}``; topic names like ``ddc/loop1/pv`` (slashes, no
leading slash) are valid unquoted in it, so the layout writes them as they are.
"""
from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

from schemas import codec, keys

LAYOUT = Path(__file__).resolve().parent.parent / "deploy" / "foxglove" / "ddc-loop.json"
LOOP = "loop1"          # Foxglove has no variables in topic names: the layout names loop1
PANEL_TYPES = {"Plot", "StateTransitions", "RawMessages", "Table", "Publish", "Tab"}
_TOPIC = re.compile(r"[A-Za-z0-9_/-]+")
_ELEMENT = re.compile(r"\.([A-Za-z0-9_-]+)(\[[^\]]*\])?(\{[^}]*\})?")


def topic_kinds(loop: str) -> dict[str, str]:
    """Topic name -> message kind of every topic a Foxglove client can see for ``loop``:
    the published keys, and the bridge's own topics (its reply to a request)."""
    bridge = getattr(keys, "FOXGLOVE_TOPICS", None) or {
        "supervisor/reply": keys.QUERYABLES["supervisor/request"][1]}
    return {f"{keys.ROOT}/{loop}/{suffix}": kind
            for suffix, kind in {**keys.TOPICS, **bridge}.items()}


def parse_path(path: str) -> tuple[str, list[tuple[str, bool]]]:
    """``(topic, [(field, sliced), ...])`` of a Foxglove message path; ValueError if it
    is not one this layout should use."""
    m = _TOPIC.match(path)
    if m is None:
        raise ValueError(f"no topic in {path!r}")
    fields, pos = [], m.end()
    while pos < len(path):
        e = _ELEMENT.match(path, pos)
        if e is None:
            raise ValueError(f"cannot read {path[pos:]!r} in {path!r}")
        fields.append((e.group(1), e.group(2) is not None))
        pos = e.end()
    return m.group(0), fields


def _resolve(root: dict, node: dict) -> dict:
    while "$ref" in node:
        ref = node["$ref"]
        assert ref.startswith("#/"), ref
        node = root
        for part in ref[2:].split("/"):
            node = node[part]
    return node


def field_schema(kind: str, fields: list[tuple[str, bool]]) -> dict:
    """The schema node that ``fields`` reach in message ``kind``; KeyError naming the
    first field the schema does not declare."""
    root = codec.schema(kind)
    node = root
    for name, sliced in fields:
        props = _resolve(root, node).get("properties", {})
        if name not in props:
            raise KeyError(f"{kind} has no field {name!r} (has {sorted(props)})")
        node = _resolve(root, props[name])
        if sliced:
            node = _resolve(root, node["items"])
    return _resolve(root, node)


def _types(node: dict) -> set[str]:
    t = node.get("type", [])
    return {t} if isinstance(t, str) else set(t)


def message_paths(layout: dict) -> list[tuple[str, str, str]]:
    """``(panel id, role, path)`` of every message path in the layout's panel configs."""
    out = []
    for pid, cfg in layout["configById"].items():
        for key in ("topicPath", "diffTopicPath"):
            if cfg.get(key):
                out.append((pid, key, cfg[key]))
        for series in cfg.get("paths", []):
            out.append((pid, "series", series["value"]))
    return out


def layout_problems(layout: dict, loop: str = LOOP) -> list[str]:
    """Every message path that names a topic or a field that does not exist, and every
    plotted path that does not end at a number."""
    topics, problems = topic_kinds(loop), []
    for pid, role, path in message_paths(layout):
        try:
            topic, fields = parse_path(path)
            if topic not in topics:
                raise KeyError(f"no topic {topic!r}")
            node = field_schema(topics[topic], fields)
        except (KeyError, ValueError) as e:
            problems.append(f"{pid} {path}: {e}")
            continue
        if pid.startswith("Plot!") and not _types(node) & {"number", "integer"}:
            problems.append(f"{pid} {path}: plots {sorted(_types(node))}, not a number")
    return problems


def tree_ids(node) -> list[str]:
    """Panel ids at the leaves of a Foxglove mosaic tree (a string, or a split with
    ``first`` and ``second``)."""
    if isinstance(node, str):
        return [node]
    assert set(node) >= {"first", "second", "direction"}, node
    return tree_ids(node["first"]) + tree_ids(node["second"])


def placed_ids(layout: dict) -> list[str]:
    """Every panel id the layout shows: the main tree's and those in each Tab's tabs."""
    ids, todo = [], tree_ids(layout["layout"])
    while todo:
        pid = todo.pop()
        ids.append(pid)
        if pid.startswith("Tab!"):
            for tab in layout["configById"].get(pid, {}).get("tabs", []):
                todo.extend(tree_ids(tab["layout"]))
    return ids


@pytest.fixture(scope="module")
def layout() -> dict:
    return json.loads(LAYOUT.read_text())


def test_layout_is_an_exported_foxglove_layout(layout):
    assert set(layout) >= {"configById", "layout", "globalVariables", "userNodes"}
    ids = placed_ids(layout)
    assert len(ids) == len(set(ids)), "a panel is placed twice"
    assert sorted(ids) == sorted(layout["configById"]), "placed panels != configured panels"
    assert {pid.split("!")[0] for pid in ids} <= PANEL_TYPES


def test_every_path_names_a_topic_and_a_field(layout):
    assert layout_problems(layout) == []


def test_layout_covers_the_loop(layout):
    """PV, SP and MV plotted, mode as state transitions, status tables for all three
    services, and raw views of the plan, fit, model and event."""
    by_type: dict[str, set[str]] = {}
    for pid, _role, path in message_paths(layout):
        by_type.setdefault(pid.split("!")[0], set()).add(path)
    assert {"ddc/loop1/pv.pv", "ddc/loop1/status/controller.sp", "ddc/loop1/mv.mv"} <= by_type["Plot"]
    assert "ddc/loop1/status/controller.mode" in by_type["StateTransitions"]
    assert {f"ddc/loop1/{s}" for s in keys.TOPICS if s.startswith("status/")} <= by_type["Table"]
    raw = {p.split(".")[0] for p in by_type["RawMessages"]}
    assert {"ddc/loop1/fit", "ddc/loop1/model", "ddc/loop1/event"} <= raw
    assert "ddc/loop1/status/controller.plan" in by_type["RawMessages"]


def test_publish_panel_sends_a_valid_request_to_the_supervisor(layout):
    (cfg,) = [c for pid, c in layout["configById"].items() if pid.startswith("Publish!")]
    query_kind = keys.QUERYABLES["supervisor/request"][0]
    assert cfg["topicName"] == keys.supervisor_request(LOOP)
    assert cfg["datatype"] == query_kind
    codec.decode(query_kind, cfg["value"], loop=LOOP)     # raises if the sample is not valid


@pytest.mark.parametrize("panel, slot, old, new", [
    ("Plot!pvsp", "paths", "pv.pv", "pv.pvv"),
    ("StateTransitions!mode", "paths", "controller.mode", "controller.mdoe"),
    ("RawMessages!plan", "topicPath", "controller.plan", "controller.plan.t3"),
    ("Table!plant", "topicPath", "status/plant", "status/plants"),
    ("Plot!mv", "paths", "pv.mv_applied", "pv.saturated"),
])
def test_checker_catches_a_misspelt_field(layout, panel, slot, old, new):
    """The check above is not vacuous: one misspelt topic or field (or a plot of a
    boolean) in a copy of the layout is reported."""
    bad = copy.deepcopy(layout)
    cfg = bad["configById"][panel]
    if slot == "paths":
        series = next(s for s in cfg["paths"] if s["value"].endswith(old))
        series["value"] = series["value"].replace(old, new)
    else:
        assert cfg[slot].endswith(old)
        cfg[slot] = cfg[slot].replace(old, new)
    problems = layout_problems(bad)
    assert len(problems) == 1 and problems[0].startswith(panel), problems


def test_field_schema_follows_refs_and_slices():
    """The schema walk reaches fields behind a $ref and inside arrays."""
    assert _types(field_schema("controller_status", [("models", False), ("up", False),
                                                     ("Kp", False)])) == {"number"}
    assert _types(field_schema("mv_command", [("fallback_plan", True)])) == {"array"}
    with pytest.raises(KeyError):
        field_schema("controller_status", [("models", False), ("up", False), ("kp", False)])
