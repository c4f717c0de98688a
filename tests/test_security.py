"""Authentication and TLS: the service with the right credentials connects, a wrong client is refused."""

from __future__ import annotations

import json
import shutil
import subprocess
import time

import pytest
import zenoh
from recent import RECENT_T0

from moorwatch.service.live import build_service, zenoh_config
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.sinks import MemorySink
from tests.test_live import free_port

pytestmark = pytest.mark.timeout(60)
SAMPLE = json.dumps({"v": 1, "samples": [{"time_ns": RECENT_T0 + i * 50_000_000, "u_m_s": 9.0,
                                          "v_m_s": 0.1 * (i % 3), "w_m_s": 0.0} for i in range(10)]}).encode()


def router_config(endpoint: str, extra: dict) -> zenoh.Config:
    c = zenoh_config("router", listen=[endpoint])
    for key, value in extra.items():
        c.insert_json5(key, json.dumps(value))
    return c


def client_file(tmp_path, name: str, endpoint: str, extra: dict) -> str:
    body = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}},
            "transport": extra}
    f = tmp_path / f"{name}.json5"
    f.write_text(json.dumps(body))
    return str(f)


def run_service_through(tmp_path, endpoint, good_file, bad_file):
    cfg = load_config(None, zenoh={"config_file": good_file})
    mem = MemorySink()
    with zenoh.open(zenoh_config("client", config_file=good_file)) as svc, \
            zenoh.open(zenoh_config("client", config_file=good_file)) as tx:
        service = build_service(cfg, svc, [mem])
        time.sleep(0.5)
        tx.put("moorwatch/site-a/wind", SAMPLE)
        time.sleep(1.0)
        service.wait_idle()
        service.close()
    assert len(mem.samples_in) == 10
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config("client", config_file=bad_file))


def test_user_and_password(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    users = tmp_path / "users.txt"
    users.write_text("moorwatch:s3cret\n")
    good = client_file(tmp_path, "good", endpoint, {"auth": {"usrpwd": {"user": "moorwatch", "password": "s3cret"}}})
    bad = client_file(tmp_path, "bad", endpoint, {"auth": {"usrpwd": {"user": "moorwatch", "password": "guess"}}})
    with zenoh.open(router_config(endpoint, {"transport/auth/usrpwd": {"dictionary_file": str(users)}})):
        run_service_through(tmp_path, endpoint, good, bad)


def test_tls(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")

    def ssl(*args):
        subprocess.run(["openssl", *args], cwd=tmp_path, check=True, capture_output=True)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=moorwatch-test-ca")
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    (tmp_path / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
        "server.pem", "-days", "2", "-extfile", "ext.cnf")
    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "other.key", "-out", "other.pem", "-days", "2",
        "-subj", "/CN=someone-else")
    endpoint = f"tls/localhost:{free_port()}"
    def trust(name):
        return {"link": {"tls": {"root_ca_certificate": str(tmp_path / name)}}}

    good = client_file(tmp_path, "good", endpoint, trust("ca.pem"))
    bad = client_file(tmp_path, "bad", endpoint, trust("other.pem"))
    tls = {"listen_certificate": str(tmp_path / "server.pem"), "listen_private_key": str(tmp_path / "server.key")}
    with zenoh.open(router_config(endpoint, {"transport/link/tls": tls})):
        run_service_through(tmp_path, endpoint, good, bad)
