"""One loop across three hosts (issue 12, item 5): the Zenoh router, the plant, and the
controller with the supervisor, each in its own Linux network namespace, joined to the
router's only by a veth pair with private addresses (tests/netns_fixtures.py).  The
services' command lines are ``ddc up``'s (:func:`ddc.up.commands`), each connected to the
router's address on its own link.  Skipped with the reason where namespaces cannot be
made (not root, no iproute2).

The water tank in real time at 20x: one set-point change end to end through the
supervisor's request queryable; then a second change with the plant's link taken down
for 2 s of wall time mid-transient.
"""
import json
import time

import pytest

from ddc.up import commands
from netns_fixtures import Hosts, Probe, netns_reason
from runtime import sitefile
from zenoh_fixtures import wait_for

LOOP = "L"
PORT = 7447                        # each namespace has its own ports: nothing else listens
MODEL = {"Kp": 12.09, "T": 151.8, "b": 0.5336, "d": 0.1627, "a": 0.0}   # the issue's
SPEED = 20.0
# The plant's MV timeout and the controller's PV timeout, wall s: half the 2 s outage,
# so that the test is not on the edge of either (the defaults are about 2 s).
TIMEOUTS = {"plant": ["--mv-timeout", "1"], "controller": ["--pv-timeout", "1"],
            "supervisor": []}


def _site_commands(runs, requests, endpoint: str) -> dict[str, list[str]]:
    """``ddc up``'s command lines for the loop, every service a client of ``endpoint``."""
    site = sitefile.from_dict({"site": {"clock": "realtime", "speed": SPEED,
                                        "processes": "per-loop"},
                               "loop": [{"name": LOOP, "plant": "water-tank", "model": MODEL}]},
                              "test_netns")
    return commands(site, None, str(runs), str(requests),
                    ["--zmode", "client", "--connect", endpoint], [])


@pytest.fixture(scope="module")
def netsite(tmp_path_factory):
    """Router, plant and controller + supervisor in three namespaces, and a probe beside
    the controller; everything ended and the namespaces deleted at the end."""
    reason = netns_reason()
    if reason:
        pytest.skip(f"network namespaces unavailable: {reason}")
    tmp = tmp_path_factory.mktemp("netns")
    hosts = Hosts(("plant", "control"))
    try:
        ra = hosts.router_addr
        hosts.start("router", ["-m", "runtime.router", "--listen",
                               f"tcp/{ra['plant']}:{PORT},tcp/{ra['control']}:{PORT}"],
                    tmp / "router.log")
        to = {role: f"tcp/{ra[role]}:{PORT}" for role in ("plant", "control")}
        plant = _site_commands(tmp / "runs", tmp / "requests", to["plant"])["plant"]
        hosts.start("plant", plant + TIMEOUTS["plant"], tmp / "plant.log")
        control = _site_commands(tmp / "runs", tmp / "requests", to["control"])
        for service in ("controller", "supervisor"):
            hosts.start("control", control[service] + TIMEOUTS[service], tmp / f"{service}.log")
        probe = Probe(hosts, "control", to["control"], LOOP, tmp / "probe.log")
        yield hosts, probe, tmp
    finally:
        hosts.close()


def _logs(tmp) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(tmp.glob("*.log")))


def _ready(probe: Probe) -> bool:
    c, s = probe.last("status/controller"), probe.last("status/supervisor")
    return bool(c and s and c["mode"] == "REGULATING" and c["condition"] == "OK"
                and s["condition"] == "ready")


def _change(probe: Probe, r: float, tmp) -> tuple[dict, int]:
    """Ask for ``r`` once the loop is ready; the accepted reply and how many events
    came before it."""
    wait_for(lambda: _ready(probe), 60, 0.1, "controller REGULATING and supervisor ready:\n"
             + _logs(tmp))
    before = len(probe.messages("event"))
    probe.request(r)
    reply = wait_for(lambda: probe.replies()[-1:] and probe.replies()[-1], 20, 0.05,
                     "the supervisor's reply")
    assert reply["status"] == "accepted", reply
    return reply, before


def _event(probe: Probe, before: int, kinds: tuple[str, ...], timeout: float, tmp) -> dict:
    """The first event of ``kinds`` after the first ``before`` events."""
    def found():
        return next((e for e in probe.messages("event")[before:] if e["kind"] in kinds), None)
    return wait_for(found, timeout, 0.05, f"an event of {kinds}:\n{_logs(tmp)}")


def test_namespaces_reach_only_each_other(netsite):
    hosts, _, _ = netsite
    for role in hosts.ns:
        routes = hosts.routes(role)
        assert "default" not in routes and "10.213." in routes, (role, routes)


def test_a_setpoint_change_across_three_hosts(netsite):
    """The request goes from the control host to the router host and back; the set point
    reaches the controller, its MV the plant on the third host, and the transient ends
    at rest at the set point."""
    _, probe, tmp = netsite
    wait_for(lambda: probe.last("status/plant"), 60, 0.1, "a plant status:\n" + _logs(tmp))
    r0 = probe.last("status/plant")["pv"]
    r = round(r0 - 2.3, 2)                            # the 2.3 degF decrease
    reply, before = _change(probe, r, tmp)
    started = _event(probe, before, ("transient_started",), 20, tmp)
    assert started["r"] == r and started["direction"] == "down", started
    done = _event(probe, before, ("transient_done", "transient_aborted"), 90, tmp)
    assert done["kind"] == "transient_done", done
    wait_for(lambda: _ready(probe), 30, 0.1, "REGULATING after the change")
    ctl = probe.last("status/controller")
    assert ctl["sp"] == r and abs(ctl["pv"] - r) < 0.05 * 2.3, ctl
    plant = probe.last("status/plant")
    assert plant["mv_source"] == "controller" and plant["counters"]["timeouts"] == 0, plant


def _fallback_on_the_wire() -> bool:
    """Whether the plant reports a fallback MV source and the controller offers one
    (issue 12 item 1: the plant side is helper H1's, the controller's and the abort
    across a gap the coordinator's)."""
    import schemas
    from controller.modes import TimeOptimalController
    with open(f"{schemas.__path__[0]}/plant_status.json") as f:
        plant = "fallback" in json.load(f)["properties"]["mv_source"]["enum"]
    return plant and hasattr(TimeOptimalController, "fallback_mv")


@pytest.mark.skipif(not _fallback_on_the_wire(),
                    reason="waits for the fallback MV on the wire (plant mv_source fallback "
                           "and the controller's fallback_mv, issue 12 item 1)")
def test_the_plant_link_down_for_2_s_mid_transient(netsite):
    """Mid-transient the plant's host loses its link for 2 s of wall time (40 s of plant
    time): the plant, without MV commands for its MV timeout, falls back to the plan's
    final MV mf; the controller aborts the transient (a gap in the PV) and the loop
    recovers at the set point."""
    hosts, probe, tmp = netsite
    wait_for(lambda: _ready(probe), 60, 0.1, "REGULATING before the change:\n" + _logs(tmp))
    r0 = probe.last("status/controller")["sp"]
    r = round(r0 + 2.0, 2)
    _, before = _change(probe, r, tmp)
    started = _event(probe, before, ("transient_started",), 20, tmp)
    mf = started["plan"]["mf"]
    # Into the first bang segment, with its planned end well after the outage's.
    wait_for(lambda: probe.last("status/controller")["mode"] == "BANG1", 10, 0.02, "BANG1")
    statuses = len(probe.messages("status/plant"))
    timeouts = probe.last("status/plant")["counters"]["timeouts"]
    hosts.link("plant", False)
    try:
        time.sleep(2.0)                    # the outage itself: 2 s of wall time
    finally:
        hosts.link("plant", True)
    aborted = _event(probe, before, ("transient_aborted", "transient_done"), 30, tmp)
    assert aborted["kind"] == "transient_aborted", aborted
    fell = wait_for(lambda: next((s for s in probe.messages("status/plant")[statuses:]
                                  if s["mv_source"] == "fallback"), None), 10, 0.05,
                    "a plant status with mv_source fallback:\n" + _logs(tmp))
    # The plant finishes the plan on its own clock (mv_command.fallback_plan): its MV is
    # one of the plan's, the bound of the bang due at that time or mf.
    plan = started["plan"]
    assert any(abs(fell["mv"] - u) <= 1e-9 for u in (plan["first_bound"],
                                                     plan["second_bound"], mf)), fell
    assert probe.last("status/plant")["counters"]["timeouts"] > timeouts
    # The loop recovers: at rest at r (5 % of the change) for 100 s of plant time, under
    # the PID, condition OK.
    t_abort = aborted["t"]
    settled = wait_for(lambda: _at_rest(probe, r, 0.05 * 2.0, 100.0), 120, 0.1,
                       "PV at rest at the set point, REGULATING:\n" + _logs(tmp))
    # (t is null in a status made before the controller's first sample.)
    after = [s for s in probe.messages("status/controller")
             if s["t"] is not None and s["t"] >= t_abort]
    RECOVERY.update(r0=r0, r=r, peak=max(s["pv"] for s in after),
                    mv=after[0]["mv"], fallback=fell["mv"])
    print(f"\nlink down: aborted at t {t_abort:g} s, the controller's MV then "
          f"{after[0]['mv']:g} (the plant's fallback {fell['mv']:g}); at rest at r {r} from "
          f"t {settled:g} s; PV up to {RECOVERY['peak']:.3f}")
    assert probe.last("status/controller")["sp"] == r


#: What the link-down test saw of the recovery, for the overshoot check below.
RECOVERY: dict = {}


def test_the_recovery_after_the_link_down_does_not_overshoot():
    """The fallback is there so that a lost link does not end in an extreme: after it,
    the PV goes beyond the new set point by at most 5 % of the change (the issue's bound
    for a lost router)."""
    if not RECOVERY:
        pytest.skip("the link-down test did not run")
    overshoot = (RECOVERY["peak"] - RECOVERY["r"]) / (RECOVERY["r"] - RECOVERY["r0"])
    assert overshoot <= 0.05, RECOVERY


def _at_rest(probe: Probe, r: float, band: float, span: float) -> float | None:
    """Plant time from which every controller status of the last ``span`` s (or more)
    is REGULATING, OK and within ``band`` of ``r``; None if not so."""
    statuses = probe.messages("status/controller")
    if not statuses:
        return None
    since = None
    for s in reversed(statuses):
        if not (s["mode"] == "REGULATING" and s["condition"] == "OK"
                and abs(s["pv"] - r) <= band):
            break
        since = s["t"]
    return since if since is not None and statuses[-1]["t"] - since >= span else None
