"""deploy/: the systemd units verify and run only entry points that exist."""
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNITS = Path(__file__).resolve().parent.parent / "deploy" / "systemd"


def units():
    return sorted(p for p in UNITS.iterdir() if p.suffix in (".service", ".target"))


def test_units_name_only_entry_points_that_exist():
    mods = set()
    for u in units():
        for line in u.read_text().splitlines():
            if line.startswith("ExecStart="):
                m = re.search(r"python -m ([\w.]+)", line)
                assert m, line
                mods.add(m.group(1))
    assert mods == {"runtime.router", "plant_sim", "controller", "supervisor", "recorder",
                    "foxglove_bridge"}
    for mod in mods:
        p = subprocess.run([sys.executable, "-m", mod, "--help"], capture_output=True, text=True, timeout=60)
        assert p.returncode == 0 and "usage" in p.stdout.lower(), (mod, p.stderr)


def test_systemd_analyze_verify(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:                         # .ci/run installs Debian's systemd package
        pytest.fail("systemd-analyze is not installed (apt-get install systemd)")
    files = []
    for u in units():
        text = u.read_text().replace("/opt/timeopt-ddc/.venv/bin/python", sys.executable)
        text = re.sub(r"^(User|Group)=ddc$", r"\1=root", text, flags=re.M)
        names = [u.name.replace("@.", "@loop1.")] if "@." in u.name else [u.name]
        for n in names:
            (tmp_path / n).write_text(text)
            files.append(str(tmp_path / n))
    p = subprocess.run([exe, "verify", "--man=no", *files], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    problems = [l for l in (p.stdout + p.stderr).splitlines()
                if str(tmp_path) in l or "ddc-" in l]
    assert p.returncode == 0 and not problems, p.stdout + p.stderr


def test_the_loopback_zenoh_configurations_load_and_bind_loopback_only():
    import json

    import zenoh
    for name, mode in (("router-loopback.json5", "router"), ("client-loopback.json5", "client")):
        cfg = zenoh.Config.from_file(str(UNITS.parent / "zenoh" / name))
        assert json.loads(cfg.get_json("mode")) == mode
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        eps = json.loads(cfg.get_json("listen/endpoints" if mode == "router"
                                      else "connect/endpoints"))
        assert eps and all(e.startswith("tcp/127.0.0.1:") for e in eps), eps


def _settings(path: Path) -> dict[str, str]:
    """``{Section/Key: value}`` of a unit file (the last value of a key wins)."""
    out, section = {}, ""
    for line in path.read_text().splitlines():
        line = line.strip()
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
        elif "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            out[f"{section}/{key}"] = value
    return out


def _restarts_within(window: float) -> int:
    """Restarts the watchdog's back-off makes in ``window`` s of a process that dies at
    once every time it is started (a fake clock: no processes, no waiting)."""
    from ddc.backoff import Backoff
    now = [0.0]
    b = Backoff(lambda: now[0])
    b.started()
    n = 0
    while True:
        now[0] += b.died()
        if now[0] >= window:
            return n
        b.started()
        n += 1


def test_every_unit_restarts_on_failure_as_the_watchdog_without_a_fast_loop():
    """Restart on failure after the watchdog's first delay, never for exit 2 (a
    configuration the service cannot use; the watchdog does not restart it either), and
    at most the starts the watchdog's back-off makes in its reset window."""
    from ddc import backoff
    services = [u for u in units() if u.suffix == ".service"]
    assert len(services) == 10       # the router, 4 per loop and its Foxglove bridge, 4 per group
    burst = 1 + _restarts_within(backoff.RESET_AFTER)        # the first start and 5
    assert burst == 6
    for u in services:
        s = _settings(u)
        assert s["Service/Restart"] == "on-failure", u.name
        assert float(s["Service/RestartSec"]) == backoff.FIRST_DELAY, u.name
        assert s["Service/RestartPreventExitStatus"] == "2", u.name
        assert float(s["Unit/StartLimitIntervalSec"]) == backoff.RESET_AFTER, u.name
        assert int(s["Unit/StartLimitBurst"]) == burst, u.name


def test_the_backoff_drop_in_backs_off_as_the_watchdog():
    """deploy/systemd/ddc-backoff.conf (systemd >= 254): systemd's delays (RestartSec
    growing geometrically to RestartMaxDelaySec over RestartSteps restarts) within 6 %
    of the watchdog's doubling, the same cap, and no start limit (the watchdog never
    gives up)."""
    from ddc.backoff import Backoff, MAX_DELAY
    s = _settings(UNITS / "ddc-backoff.conf")
    first, cap = float(s["Service/RestartSec"]), float(s["Service/RestartMaxDelaySec"])
    steps = int(s["Service/RestartSteps"])
    assert s["Service/Restart"] == "on-failure" and cap == MAX_DELAY
    assert s["Unit/StartLimitIntervalSec"] == "0"
    b = Backoff(lambda: 0.0)
    for n in range(1, 10):
        ours = b.died()
        b.started()
        theirs = cap if n > steps else first * (cap / first) ** ((n - 1) / steps)
        assert theirs == pytest.approx(ours, rel=0.06), (n, theirs, ours)
