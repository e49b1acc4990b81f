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
    assert mods == {"runtime.router", "plant_sim", "controller", "supervisor", "recorder"}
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
