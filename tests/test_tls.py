"""The site over mutual TLS (``ddc up --tls``, issue 12 item 6): a client without a
certificate of the site's CA cannot connect, and the loop runs as before.

The site runs two meshed routers with passwords too (``--routers 2 --users``), so the
clients refused here offer a valid password: only the certificate is missing or wrong.
"""
import json
import shutil
import subprocess
import threading

import pytest

from runtime.acl import read_auth_file
from runtime.session import SessionError, Settings, open_session, tls_config
from test_routers import R1, Watcher, ddc, regulating_at, setpoint, site  # noqa: F401
from zenoh_fixtures import wait_for

USERS = "deploy/zenoh/users.txt"
MAKE_CERTS = "deploy/zenoh/make-certs.sh"

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None,
                                reason="openssl is not installed: make-certs.sh cannot "
                                       "make the site's certificates")


def _pv_reaches(info: dict, state, extra: dict, config_file=None, endpoint=None) -> str:
    """What a client of the site with TLS settings ``extra`` (or ``config_file``) and
    the supervisor's valid password gets: "refused" when Zenoh does not open the
    session, else "sees PV" or "sees nothing" after 2 s subscribed to the PV."""
    user, password = read_auth_file(str(state / "auth" / "supervisor.auth"))
    try:
        s = open_session(Settings("client", connect=[endpoint or info["endpoints"][0]],
                                  user=user, password=password, extra=extra,
                                  config_file=config_file))
    except SessionError:
        return "refused"
    got = threading.Event()
    try:
        s.declare_subscriber("ddc/loop1/pv", lambda _sample: got.set())
        return "sees PV" if got.wait(2.0) else "sees nothing"
    finally:
        s.close()


def _flat(cfg: dict, prefix: str = "") -> dict:
    """A nested Zenoh configuration as ``{path: value}`` (Settings.extra)."""
    out = {}
    for k, v in cfg.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_a_tls_site_refuses_clients_without_the_sites_certificate_and_runs(site, tmp_path):
    state, w = site("--lockstep", "--tls", "--routers", "2", "--users", USERS)
    info = w.info
    assert info["tls"] and all(ep.startswith("tls/127.0.0.1:") for ep in info["endpoints"])
    certs = state / "tls"
    # The operator's own configuration works (so the refusals below are the certificate's).
    assert _pv_reaches(info, state, {}, config_file=info["zenoh_config"]) == "sees PV"
    # No certificate: the CA is trusted but nothing is presented.
    mine = _flat(tls_config(str(certs), "supervisor"))
    no_cert = {k: v for k, v in mine.items() if "connect_" not in k}
    assert _pv_reaches(info, state, no_cert) == "refused"
    # A certificate from another CA (make-certs.sh's own, for the same names).
    other = tmp_path / "other-ca"
    subprocess.run(["sh", MAKE_CERTS, str(other)], check=True, capture_output=True)
    assert _pv_reaches(info, state, _flat(tls_config(str(other), "supervisor"))) == "refused"
    # Plain TCP to a TLS port.
    tcp = info["endpoints"][0].replace("tls/", "tcp/")
    assert _pv_reaches(info, state, {}, endpoint=tcp) == "refused"
    # None of them has a session, so none can put a set point or read a PV.  The loop runs as before: a set-point change through the TLS routers completes.
    setpoint(state, R1)
    wait_for(lambda: "transient_done" in w.kinds() and regulating_at(w, R1), timeout=60,
             what="the transient to the new set point to end")
    assert "transient_aborted" not in w.kinds()
    # Every service process presented its role's certificate.
    for name, argv in info["commands"].items():
        role = name.partition("-")[0]
        cfg = argv[argv.index("--zenoh-config" if role != "router" else "--config") + 1]
        tls = json.loads(open(cfg).read())["transport"]["link"]["tls"]
        assert tls["connect_certificate"].endswith(f"/{role}.pem") and tls["enable_mtls"]


def test_tls_dir_must_hold_every_certificate(tmp_path):
    """--tls-dir with a certificate missing: one line naming it, exit 2, nothing runs."""
    certs = tmp_path / "certs"
    subprocess.run(["sh", MAKE_CERTS, str(certs)], check=True, capture_output=True)
    (certs / "recorder-key.pem").unlink()
    state = tmp_path / "state"
    code, out, err = ddc("up", "--state", str(state), "--lockstep", "--tls-dir", str(certs))
    assert code == 2 and "recorder-key.pem" in err and len(err.strip().splitlines()) == 1, err
    assert not (state / "pids").exists() or not list((state / "pids").iterdir())
