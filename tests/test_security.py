"""Authentication and TLS: the service with the right credentials connects, a wrong client is refused."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh
from recent import RECENT_T0

from moorwatch.service.live import build_service, zenoh_config
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.sinks import MemorySink
from tests.test_live import free_port

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[1]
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


def _acl_router(tmp_path, endpoint: str) -> zenoh.Config:
    """docs/zenoh/router-acl.json5 as shipped, with this test's endpoint and users file."""
    users = tmp_path / "zenoh-users.txt"
    users.write_text("sensor:s1\nservice:s2\nviewer:s3\n")
    text = (ROOT / "docs" / "zenoh" / "router-acl.json5").read_text()
    text = text.replace('"tcp/127.0.0.1:7447"', json.dumps(endpoint)).replace(
        '"/etc/moorwatch/zenoh-users.txt"', json.dumps(str(users)))
    return zenoh.Config.from_json5(text)


def test_the_access_control_example_lets_each_role_do_only_its_part(tmp_path):
    """With docs/zenoh/router-acl.json5: the sensor's wind reaches the service and the service's
    estimates and status reach the viewer; a sensor's fake loads reach nobody and a viewer's
    wind does not reach the service."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def login(user, password):
        f = client_file(tmp_path, user, endpoint, {"auth": {"usrpwd": {"user": user, "password": password}}})
        return zenoh.open(zenoh_config("client", config_file=f))

    wind = json.dumps({"v": 1, "samples": [{"time_ns": RECENT_T0 + i * 50_000_000, "u_m_s": 9.0 + 0.1 * (i % 5),
                                            "v_m_s": 0.1 * (i % 3), "w_m_s": 0.0} for i in range(60)]}).encode()
    got: dict[str, list] = {"estimate": [], "loads": []}
    with zenoh.open(_acl_router(tmp_path, endpoint)), login("service", "s2") as svc, \
            login("sensor", "s1") as sensor, login("viewer", "s3") as viewer:
        cfg = load_config(None, zenoh={"endpoints": [endpoint]})
        mem = MemorySink()
        service = build_service(cfg, svc, [mem])
        subs = [viewer.declare_subscriber(f"moorwatch/site-a/{k}", lambda s, k=k: got[k].append(s)) for k in got]
        time.sleep(0.5)
        sensor.put("moorwatch/site-a/wind", wind)
        sensor.put("moorwatch/site-a/loads", b'{"fake": true}')  # refused: not the sensor's to put
        svc.put("moorwatch/site-a/loads", b'{"from": "service"}')  # the control: the service's own put
        viewer.put("moorwatch/site-a/wind", wind)  # refused: a viewer feeds no site
        time.sleep(1.5)
        service.wait_idle()
        replies = list(viewer.get("moorwatch/site-a/status", timeout=5.0))
        for s in subs:
            s.undeclare()
        service.close()
    assert service.monitor.counts.received == 1 and len(mem.samples_in) == 60  # the sensor's message only
    assert got["estimate"]  # the service's outputs arrive
    assert [s.payload.to_bytes() for s in got["loads"]] == [b'{"from": "service"}']  # the sensor's fake did not
    assert [json.loads(r.ok.payload.to_bytes())["site"] for r in replies] == ["site-a"]


def test_replay_publish_logs_in_with_a_zenoh_config_file(tmp_path):
    """`replay --publish --zenoh-config FILE`: the recorded wind goes through the access-controlled
    router as the sensor user (router, simulate and replay --publish all take the file)."""
    from moorwatch.service.cli.main import main

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sensor = client_file(tmp_path, "sensor", endpoint, {"auth": {"usrpwd": {"user": "sensor", "password": "s1"}}})
    service_file = client_file(tmp_path, "service", endpoint,
                               {"auth": {"usrpwd": {"user": "service", "password": "s2"}}})
    golden = ROOT / "tests" / "data" / "golden.mcap"
    # the golden log's samples are stamped in 2027: this service takes them (max_future_s = inf)
    cfg = load_config(None, sites=[{"id": "golden", "rate_hz": 10.0, "window_s": 120.0, "max_future_s": "inf"}])
    with zenoh.open(_acl_router(tmp_path, endpoint)), zenoh.open(zenoh_config("client", config_file=service_file)) \
            as svc:
        service = build_service(cfg, svc, [])
        time.sleep(0.5)
        assert main(["replay", str(golden), "--publish", "--zenoh-config", sensor]) == 0
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and service.monitor.counts.accepted < 7123:
            time.sleep(0.1)
        service.close()
    assert service.monitor.counts.accepted == 7123


def test_behind_the_access_control_router_a_sensor_cache_still_fills_a_restart(tmp_path):
    """The shipped ACL lets the advanced publisher's and subscriber's recovery through: what the
    sensor sent while the router was down reaches the service once it is back."""
    from moorwatch.service.live import sensor_publisher, wind_subscriber

    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def login(user, password):
        f = client_file(tmp_path, user, endpoint, {"auth": {"usrpwd": {"user": user, "password": password}}})
        return zenoh.open(zenoh_config("client", config_file=f))

    got: list[int] = []
    missed: list[int] = []
    router = zenoh.open(_acl_router(tmp_path, endpoint))
    try:
        with login("service", "s2") as svc, login("sensor", "s1") as sensor:
            sub = wind_subscriber(svc, "moorwatch/*/wind", lambda s: got.append(int(s.payload.to_bytes())),
                                  missed.append)
            pub = sensor_publisher(sensor, "moorwatch/site-a/wind")
            time.sleep(0.5)
            n = 0
            for phase in range(3):
                for _ in range(10 if phase != 1 else 20):
                    pub.put(str(n).encode())
                    n += 1
                    time.sleep(0.05)
                if phase == 0:
                    time.sleep(0.3)
                    router.close()
                elif phase == 1:
                    time.sleep(1.0)
                    router = zenoh.open(_acl_router(tmp_path, endpoint))
                    time.sleep(3.0)
            time.sleep(3.0)
            pub.undeclare()
            sub.undeclare()
    finally:
        router.close()
    assert sorted(got) == list(range(n)) and not missed


def test_a_fleet_behind_the_access_control_router_takes_over_and_nobody_else_can_pose_as_it(tmp_path):
    """Two instances logged in as the service, behind docs/zenoh/router-acl.json5: they see each
    other, one takes over when the other's session goes, the viewer reads the fleet's status and
    the monitor alert; a viewer's fake heartbeat and token reach no instance."""
    from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
    from moorwatch.service.pipeline.protocol import batch_payload

    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def login(user, password):
        f = client_file(tmp_path, f"{user}-{free_port()}", endpoint,
                        {"auth": {"usrpwd": {"user": user, "password": password}}})
        return zenoh.open(zenoh_config("client", config_file=f))

    blocks = scenario_blocks(Scenario("acl", (Segment(120.0, 15.0, None, 0.12),)), 20.0, 2, RECENT_T0)
    loads, monitor = [], []
    with zenoh.open(_acl_router(tmp_path, endpoint)), login("service", "s2") as s1, login("service", "s2") as s2, \
            login("sensor", "s1") as sensor, login("viewer", "s3") as viewer:
        services = {}
        for name, sess in (("acl-0", s1), ("acl-1", s2)):
            cfg = load_config(None, sites=[{"id": "site-a", "window_s": 20.0}], zenoh={"endpoints": [endpoint]},
                              fleet={"enabled": True, "instance": name, "heartbeat_s": 0.5})
            services[name] = build_service(cfg, sess, [MemorySink()])
        # a viewer posing as a third instance that publishes the site: refused by the router
        fake_token = viewer.liveliness().declare_token("moorwatch/@fleet/intruder")
        viewer.put("moorwatch/@fleet/intruder/heartbeat",
                   json.dumps({"instance": "intruder", "publishing": ["site-a"], "warm": ["site-a"]}))
        subs = [viewer.declare_subscriber("moorwatch/site-a/loads", lambda s: loads.append(s)),
                viewer.declare_subscriber("moorwatch/@fleet/*/monitor", lambda s: monitor.append(s))]
        time.sleep(2.0)
        for b in blocks[:60]:
            sensor.put("moorwatch/site-a/wind", batch_payload(b))
            time.sleep(0.01)
        time.sleep(1.5)
        status = {json.loads(r.ok.payload.to_bytes())["instance"]: json.loads(r.ok.payload.to_bytes())
                  for r in viewer.get("moorwatch/@fleet/*/status", timeout=3.0) if r.ok}
        assert sorted(status) == ["acl-0", "acl-1"]
        assert all(v["live"] == ["acl-0", "acl-1"] for v in status.values())  # no intruder
        publisher = next(n for n, v in status.items() if v["publishing"] == ["site-a"])
        other = next(n for n in services if n != publisher)
        assert "site-a" in status[other]["warm"]
        n_before = len(loads)
        assert n_before > 20
        (s1 if publisher == "acl-0" else s2).close()  # its session gone, as in a crash
        for b in blocks[60:90]:
            sensor.put("moorwatch/site-a/wind", batch_payload(b))
            time.sleep(0.01)
        time.sleep(1.5)
        services[other].wait_idle()
        assert services[other].fleet.publishing == frozenset({"site-a"})
        for s in subs:
            s.undeclare()
        fake_token.undeclare()
        services[other].close()
        services[publisher].close()  # its worker, whose session is gone, stops too
    times = [json.loads(s.payload.to_bytes())["time_ns"] for s in loads]
    assert len(times) == len(set(times)) and all(b - a == 10**9 for a, b in zip(times, times[1:], strict=False))
    assert len(times) > n_before + 25  # the loads went on, from the other instance
    assert [json.loads(m.payload.to_bytes())["instance"] for m in monitor] == [publisher]
