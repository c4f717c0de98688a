"""The service under a router restart, SIGKILL and SIGTERM: real processes, real Zenoh on loopback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader
from recent import RECENT_T0

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.service.cli.commands import recover
from moorwatch.service.live import build_service, zenoh_config
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.protocol import batch_payload
from moorwatch.service.pipeline.sinks import MemorySink
from tests.test_live import free_port

pytestmark = pytest.mark.timeout(180)
SC = Scenario("r", (Segment(600.0, 16.0, None, 0.1),))
T0 = RECENT_T0


def test_router_restart_mid_stream(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    blocks = scenario_blocks(SC, 20.0, 2, T0)
    cfg = load_config(None, sites=[{"id": "site-a", "window_s": 60.0}], zenoh={"endpoints": [endpoint]})
    mem = MemorySink()
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    try:
        with zenoh.open(zenoh_config("client", [endpoint])) as svc, \
                zenoh.open(zenoh_config("client", [endpoint])) as tx:
            service = build_service(cfg, svc, [mem])
            time.sleep(0.5)
            for b in blocks[:100]:  # blocking, as a sensor's publisher is: a busy machine drops none of them
                tx.put("moorwatch/site-a/wind", batch_payload(b), congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(1.0)
            before = service.monitor.counts.accepted
            router.close()
            time.sleep(1.0)
            for b in blocks[100:150]:  # lost: nobody routes them
                tx.put("moorwatch/site-a/wind", batch_payload(b))
            router = zenoh.open(zenoh_config("router", listen=[endpoint]))
            deadline = time.monotonic() + 20
            sent_after = 0
            while time.monotonic() < deadline and service.monitor.counts.accepted <= before:
                if sent_after < 300:
                    tx.put("moorwatch/site-a/wind", batch_payload(blocks[150 + sent_after]))
                    sent_after += 1
                time.sleep(0.05)
            for b in blocks[150 + sent_after:]:
                tx.put("moorwatch/site-a/wind", batch_payload(b))
            time.sleep(1.5)
            service.wait_idle()
            service.close()
    finally:
        router.close()
    assert before >= 0.99 * 100 * 20  # all taken, but for a rare false spike
    assert service.monitor.counts.accepted > before + 100 * 20  # it resumed after the restart
    times = sorted(s.time_ns for _, s in mem.samples_in)
    gaps = [b - a for a, b in zip(times[:-1], times[1:], strict=True) if b - a > 10**9]
    assert gaps and max(gaps) >= 40 * 10**9  # the log shows the gap (blocks 100..150 at least)
    # and says so: an outage counted and logged, its estimates flagged while their window holds it
    assert service.monitor.site_counts["site-a"]["outages"] >= 1
    assert any("gap" in e.flags for e in mem.estimates)


def _serve(tmp_path: Path, endpoint: str, background: bool = True) -> tuple[subprocess.Popen, Path]:
    mcap = tmp_path / "serve.mcap"
    cfg = tmp_path / "serve.toml"
    cfg.write_text(f'[[sites]]\nid = "site-a"\nwindow_s = 60.0\n[zenoh]\nendpoints = ["{endpoint}"]\n'
                   f'[mcap]\npath = "{mcap}"\nbackground = {str(background).lower()}\n')
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "moorwatch.service.cli", "serve", "--config", str(cfg)],
                            cwd=Path(__file__).resolve().parents[1], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    line = proc.stdout.readline()
    assert "serving" in line, line
    return proc, mcap


def _feed(endpoint: str, blocks, seconds: float) -> int:
    with zenoh.open(zenoh_config("client", [endpoint])) as tx:
        time.sleep(0.5)
        end = time.monotonic() + seconds
        n = 0
        for b in blocks:
            if time.monotonic() > end:
                break
            tx.put("moorwatch/site-a/wind", batch_payload(b))
            n += 1
            time.sleep(0.01)
        return n


def _wait_accepted(endpoint: str, n: int, timeout_s: float = 60.0, site: str = "site-a") -> None:
    import json

    with zenoh.open(zenoh_config("client", [endpoint])) as q:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for reply in q.get(f"moorwatch/{site}/status", timeout=2.0):
                if reply.ok and json.loads(reply.ok.payload.to_bytes())["counts"].get("accepted", 0) >= n:
                    return
            time.sleep(0.3)
    raise AssertionError(f"the service did not take {n} samples of {site} in {timeout_s} s")


@pytest.mark.parametrize("background", [False, True], ids=["written-by-the-worker", "written-by-a-child"])
def test_sigkill_leaves_a_log_recoverable_up_to_its_last_second(tmp_path, background):
    """SIGKILL: the log holds everything taken more than a second before. Written by the
    worker, it is cut off (recover gives it a footer); written by a child process, the child
    finishes it when its parent's socket ends, and the ordinary reader reads it whole."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with zenoh.open(zenoh_config("router", listen=[endpoint])):
        proc, mcap = _serve(tmp_path, endpoint, background)
        try:
            sent = _feed(endpoint, scenario_blocks(SC, 20.0, 3, T0), 6.0)
            _wait_accepted(endpoint, 20 * sent)  # it has taken everything sent...
            time.sleep(2.5)  # ...and more than its 1 s flush interval has passed
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
    if background:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:  # the child finishes the file once it sees the socket end
            with open(mcap, "rb") as f:
                try:
                    if make_reader(f).get_summary() is not None:
                        break
                except Exception:  # noqa: BLE001 - not finished yet
                    pass
            time.sleep(0.2)
        dst = mcap
    else:
        _, dst = recover(str(mcap), None)
    with open(dst, "rb") as f:
        topics = {}
        for _, ch, _m in make_reader(f).iter_messages():
            topics[ch.topic] = topics.get(ch.topic, 0) + 1
    assert topics["/site-a/wind"] == sent  # everything it had taken more than a second ago
    assert topics["/site-a/estimate"] >= sent - 5


def test_sigterm_finishes_the_log(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with zenoh.open(zenoh_config("router", listen=[endpoint])):
        proc, mcap = _serve(tmp_path, endpoint)
        try:
            sent = _feed(endpoint, scenario_blocks(SC, 20.0, 4, T0), 3.0)
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=30) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()  # a finished file has its summary
        assert summary is not None
        n = sum(1 for _, ch, _m in reader.iter_messages() if ch.topic == "/site-a/wind")
    assert n == sent


def test_sigterm_under_a_flood_stops_within_five_seconds_and_keeps_every_accepted_sample(tmp_path):
    """150 large invalid messages queued behind good ones, then SIGTERM: the service drains for at
    most its stop time (4 s), drops and counts the rest, and exits within 5 s with a finished log
    holding every sample it accepted (none written after the log was closed)."""
    import json

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    flood = json.dumps({"v": 1, "samples": [{"time_ns": T0 + i, "u_m_s": "x", "v_m_s": 0, "w_m_s": 0}
                                            for i in range(15_000)]}, separators=(",", ":")).encode()
    with zenoh.open(zenoh_config("router", listen=[endpoint])):
        proc, mcap = _serve(tmp_path, endpoint)
        try:
            sent = _feed(endpoint, scenario_blocks(SC, 20.0, 4, T0), 2.0)
            with zenoh.open(zenoh_config("client", [endpoint])) as tx:
                pub = tx.declare_publisher("moorwatch/site-a/wind", congestion_control=zenoh.CongestionControl.BLOCK)
                for _ in range(150):
                    pub.put(flood)
                time.sleep(0.5)
            t = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=30) == 0
            stopped_s = time.monotonic() - t
        finally:
            if proc.poll() is None:
                proc.kill()
    assert stopped_s < 5.0
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # finished
        wind = [json.loads(m.data) for _, ch, m in reader.iter_messages() if ch.topic == "/site-a/wind"]
    assert len(wind) == sent  # every good message, each written whole


def test_a_sensor_with_a_cache_loses_nothing_across_a_router_restart(tmp_path):
    """The simulator's publisher keeps its last messages (Zenoh's advanced publisher) and the
    service's subscriber recovers what it missed: every block sent while the router was down
    arrives once it is back, in order, and no outage shows."""
    from moorwatch.service.live import sensor_publisher

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    blocks = scenario_blocks(SC, 20.0, 2, T0)[:90]
    cfg = load_config(None, sites=[{"id": "site-a", "window_s": 60.0}], zenoh={"endpoints": [endpoint]})
    mem = MemorySink()
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    try:
        with zenoh.open(zenoh_config("client", [endpoint])) as svc, \
                zenoh.open(zenoh_config("client", [endpoint])) as tx:
            service = build_service(cfg, svc, [mem])
            pub = sensor_publisher(tx, "moorwatch/site-a/wind")
            time.sleep(0.5)
            for b in blocks[:30]:
                pub.put(batch_payload(b))
                time.sleep(0.02)
            time.sleep(0.5)
            router.close()
            for b in blocks[30:60]:  # nobody routes these now: the publisher's cache keeps them
                pub.put(batch_payload(b))
                time.sleep(0.02)
            time.sleep(1.0)
            router = zenoh.open(zenoh_config("router", listen=[endpoint]))
            time.sleep(3.0)
            for b in blocks[60:]:
                pub.put(batch_payload(b))
                time.sleep(0.02)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and service.monitor.counts.accepted < 90 * 20:
                time.sleep(0.1)
            service.wait_idle()
            pub.undeclare()
            service.close()
    finally:
        router.close()
    assert service.monitor.counts.accepted == 90 * 20 and service.missed == 0
    times = [s.time_ns for _, s in mem.samples_in]
    assert times == sorted(times) and service.monitor.site_counts["site-a"]["outages"] == 0


def test_a_stderr_nobody_reads_neither_stalls_the_service_nor_keeps_it_from_exiting(tmp_path):
    """Alert lines on a stderr pipe that is never read: the pipe fills (64 kB), the service goes
    on taking samples, and SIGTERM still ends it with a finished log (a logging handler blocked
    in its write held its lock, and the interpreter's shutdown waited for it forever)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    storm = Scenario(name="loud", segments=(Segment(40.0, 8.0, None, 0.1), Segment(80.0, 30.0, None, 0.2),
                                            Segment(120.0, 8.0, None, 0.1)))
    sites = [f"s{i}" for i in range(12)]
    cfg = tmp_path / "loud.toml"
    cfg.write_text("".join(f'[[sites]]\nid = "{s}"\nwindow_s = 20.0\n' for s in sites)
                   + f'[zenoh]\nendpoints = ["{endpoint}"]\n[mcap]\npath = "{tmp_path / "loud.mcap"}"\n')
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    with zenoh.open(zenoh_config("router", listen=[endpoint])):
        proc = subprocess.Popen([sys.executable, "-m", "moorwatch.service.cli", "serve", "--config", str(cfg)],
                                cwd=Path(__file__).resolve().parents[1], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)  # stderr: never read
        try:
            assert "serving" in proc.stdout.readline()
            blocks = scenario_blocks(storm, 20.0, 6, T0)
            with zenoh.open(zenoh_config("client", [endpoint])) as tx:
                time.sleep(0.5)
                for b in blocks:
                    for s in sites:
                        tx.put(f"moorwatch/{s}/wind", batch_payload(b))
            _wait_accepted(endpoint, int(0.95 * 20 * len(blocks)), site=sites[-1])
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=30) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
    with open(tmp_path / "loud.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None  # finished

