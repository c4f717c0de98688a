"""The live service over real Zenoh on 127.0.0.1, with a router the test starts."""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest
import zenoh
from mcap.reader import make_reader
from recent import RECENT_T0

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.service.live import build_service, zenoh_config
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.protocol import batch_payload
from moorwatch.service.pipeline.sinks import McapSink, MemorySink
from moorwatch.service.pipeline.site import SitePipeline
from moorwatch.service.pipeline.sites import site_settings
from moorwatch.service.simulate import publish_blocks

pytestmark = pytest.mark.timeout(120)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def router():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with zenoh.open(zenoh_config("router", listen=[endpoint])) as r:
        yield endpoint, r


def client(endpoint):
    return zenoh.open(zenoh_config("client", [endpoint]))


SHORT = Scenario("short", (Segment(400.0, 15.0, 20.0, 0.10, 0.12),))


def collect(session, key):
    got = []
    sub = session.declare_subscriber(key, lambda s: got.append(json.loads(s.payload.to_bytes())))
    return got, sub


def test_simulator_router_service_subscriber_end_to_end(router, tmp_path):
    endpoint, _ = router
    cfg = load_config(None, sites=[{"id": "site-a", "window_s": 120.0}], zenoh={"endpoints": [endpoint]})
    mem = MemorySink()
    mcap_path = tmp_path / "live.mcap"
    with client(endpoint) as svc_session, client(endpoint) as sim, client(endpoint) as watcher:
        sink = McapSink(mcap_path, metadata={"config": {"json": cfg.model_dump_json()}})
        service = build_service(cfg, svc_session, [mem, sink])
        loads, sub1 = collect(watcher, "moorwatch/site-a/loads")
        ests, sub2 = collect(watcher, "moorwatch/site-a/estimate")
        time.sleep(0.5)
        blocks = scenario_blocks(SHORT, 20.0, seed=3, start_ns=RECENT_T0)
        publish_blocks(sim, "moorwatch/site-a/wind", blocks, speed=None)
        deadline = time.monotonic() + 30
        while len(ests) < len(blocks) - 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        service.wait_idle()
        time.sleep(1.3)  # the status snapshot is refreshed each second
        current = [json.loads(r.ok.payload.to_bytes()) for r in watcher.get("moorwatch/site-a/alerts", timeout=5.0)]
        service.close()
        sub1.undeclare()
        sub2.undeclare()
    # a late joiner gets every rule's current state from the alerts key
    assert len(current) == 1 and len(current[0]) == len(service.pipelines["site-a"].bank.rules)
    assert all(a["current"] for a in current[0])
    # the same samples through the pure pipeline, offline
    offline = SitePipeline(site_settings(cfg.sites[0]))
    ref_loads, ref_est = [], []
    for b in blocks:
        ev = offline.feed(b)
        ref_loads += [x.model_dump(mode="json") for x in ev.loads]
        ref_est += [x.model_dump(mode="json") for x in ev.estimates]
    assert len(loads) == len(ref_loads) > 100
    assert loads == ref_loads  # JSON round trip: the same numbers, to the last digit
    assert ests == ref_est
    # the MCAP log reads back with the reader: channels and counts
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        counts = {}
        for _, channel, _message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        meta = list(reader.iter_metadata())
    assert counts["/site-a/loads"] == len(ref_loads)
    assert counts["/site-a/estimate"] == len(ref_est)
    assert counts["/site-a/wind"] == len(blocks)
    assert meta and meta[0].name == "config"


def test_bad_messages_are_counted_and_good_samples_survive(router):
    endpoint, _ = router
    cfg = load_config(None, sites=[{"id": "site-a", "window_s": 60.0}], zenoh={"endpoints": [endpoint]})
    mem = MemorySink()
    with client(endpoint) as svc_session, client(endpoint) as sender:
        service = build_service(cfg, svc_session, [mem])
        time.sleep(0.5)
        t0 = RECENT_T0
        good = [{"time_ns": t0 + i * 50_000_000, "u_m_s": 10.0 + 0.01 * i, "v_m_s": 0.1, "w_m_s": 0.0}
                for i in range(40)]
        mixed = {"v": 1, "samples": [*good[:20], {"time_ns": t0 + 5, "u_m_s": "fast", "v_m_s": 0, "w_m_s": 0},
                                     {"time_ns": t0 + 7, "u_m_s": float("nan"), "v_m_s": 0, "w_m_s": 0},
                                     *good[20:]]}
        # BLOCK: Zenoh's default congestion control drops a put behind the 2 MB one when the
        # machine is busy, which is the transport's choice, not the service's
        pub = sender.declare_publisher("moorwatch/site-a/wind", congestion_control=zenoh.CongestionControl.BLOCK)
        for payload in (b"{not json", b'{"v": 1, "samples": [], "extra": 1}', json.dumps(mixed).encode(),
                        b'{"v": 2, "samples": [{"time_ns": 1}]}', b"x" * 2_000_000):
            pub.put(payload)
        sender.put("moorwatch/site-zz/wind", json.dumps({"v": 1, "samples": good[:1]}).encode(),
                   congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(1.0)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and service.monitor.counts.received < 6:
            time.sleep(0.05)
        service.wait_idle()
        reply = list(sender.get("moorwatch/site-a/status", timeout=5.0))
        time.sleep(1.2)
        reply = list(sender.get("moorwatch/site-a/status", timeout=5.0))
        service.close()
    reasons = [r[1] for r in mem.rejections]
    for expected in ("malformed_json", "invalid_message", "invalid_sample", "non_finite", "oversized",
                     "unknown_site"):
        assert expected in reasons, reasons
    assert len(mem.samples_in) == 40  # every good sample of the mixed batch was taken
    status = json.loads(reply[0].ok.payload.to_bytes())
    assert status["counts"]["accepted"] == 40


def test_service_starts_before_its_router():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    stop = threading.Event()
    from moorwatch.service.live import open_with_retry

    result = {}

    def start():
        result["session"] = open_with_retry(zenoh_config("client", [endpoint]), stop, first_wait_s=0.1)

    t = threading.Thread(target=start)
    t.start()
    time.sleep(1.0)
    assert "session" not in result  # still trying
    with zenoh.open(zenoh_config("router", listen=[endpoint])):
        t.join(timeout=10)
        assert result.get("session") is not None
        result["session"].close()
    stop.set()


class _BrokenSink(MemorySink):
    """A log that fails on every write (a full disk, say)."""

    def events(self, site, ev, recv_ns) -> None:
        raise OSError("No space left on device")


def test_a_failing_sink_is_counted_and_the_service_runs_on(router):
    endpoint, _ = router
    cfg = load_config(None, sites=[{"id": "site-a", "window_s": 30.0}], zenoh={"endpoints": [endpoint]})
    mem = MemorySink()
    blocks = scenario_blocks(SHORT, 20.0, 4, RECENT_T0)[:60]
    with client(endpoint) as svc_session, client(endpoint) as sim, client(endpoint) as watcher:
        service = build_service(cfg, svc_session, [_BrokenSink(), mem])
        loads, sub = collect(watcher, "moorwatch/site-a/loads")
        time.sleep(0.5)
        publish_blocks(sim, "moorwatch/site-a/wind", blocks, None)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and service.monitor.counts.received < len(blocks):
            time.sleep(0.05)
        service.wait_idle()
        time.sleep(0.5)
        sub.undeclare()
        service.close()
    assert service.monitor.counts.accepted == 20 * len(blocks)
    assert service.monitor.sink_errors >= len(blocks) - 1  # every deferred write to it failed, counted
    assert len(mem.samples_in) == 20 * len(blocks) and mem.loads  # the other sinks got everything
    assert len(loads) == len(mem.loads)  # and the outputs still went out


def test_a_flood_of_large_invalid_messages_delays_no_other_site(router):
    """One site floods 40 messages of 15,000 invalid samples (0.74 MB each) while another site's
    sensor sends its blocks in real time: the second site's updates still come out within a
    second of the block that completes them, the status answers during the flood, and the flood
    costs one rejection record per explained sample plus one per message for the rest."""
    endpoint, _ = router
    cfg = load_config(None, sites=[{"id": "quiet", "window_s": 30.0}, {"id": "noisy", "window_s": 30.0}],
                      zenoh={"endpoints": [endpoint]})
    flood = json.dumps({"v": 1, "samples": [{"time_ns": RECENT_T0 + i, "u_m_s": "x", "v_m_s": 0, "w_m_s": 0}
                                            for i in range(15_000)]}, separators=(",", ":")).encode()
    blocks = scenario_blocks(SHORT, 20.0, 5, RECENT_T0)[:8]
    sent_at: dict[int, float] = {}
    got_at: dict[int, float] = {}
    mem = MemorySink()
    with client(endpoint) as svc, client(endpoint) as sensor, client(endpoint) as flooder, client(endpoint) as viewer:
        service = build_service(cfg, svc, [mem])
        sub = viewer.declare_subscriber("moorwatch/quiet/estimate", lambda s: got_at.setdefault(
            json.loads(s.payload.to_bytes())["time_ns"], time.monotonic()))
        time.sleep(0.5)
        pub = flooder.declare_publisher("moorwatch/noisy/wind", congestion_control=zenoh.CongestionControl.BLOCK)
        threading.Thread(target=lambda: [pub.put(flood) for _ in range(40)], daemon=True).start()
        status_s = []
        for b in blocks:
            sensor.put("moorwatch/quiet/wind", batch_payload(b), congestion_control=zenoh.CongestionControl.BLOCK)
            sent_at[int(b.time_ns[-1])] = time.monotonic()
            t = time.monotonic()
            assert list(viewer.get("moorwatch/quiet/status", timeout=2.0))
            status_s.append(time.monotonic() - t)
            time.sleep(max(0.0, 1.0 - (time.monotonic() - t)))
        time.sleep(1.0)
        sub.undeclare()
        service.close()
    # the update at boundary B is completed by the block whose last sample passes B + lateness
    delays = [got_at[e] - min(t for last, t in sent_at.items() if last >= e + 500_000_000)
              for e in got_at if any(last >= e + 500_000_000 for last in sent_at)]
    assert len(delays) >= 5 and max(delays) < 1.0, delays
    assert max(status_s) < 1.0
    noisy = [r for r in mem.rejections if r[0] == "noisy"]
    assert service.monitor.rejections["invalid_sample"] + service.monitor.counts.dropped * 15_000 >= 40 * 15_000 * 0.5
    assert len(noisy) <= 40 * 11


def test_a_wildcard_status_query_gets_one_reply_per_site(router):
    endpoint, _ = router
    cfg = load_config(None, sites=[{"id": "a"}, {"id": "b"}, {"id": "c"}], zenoh={"endpoints": [endpoint]})
    with client(endpoint) as svc, client(endpoint) as viewer:
        service = build_service(cfg, svc, [])
        time.sleep(0.5)
        replies = list(viewer.get("moorwatch/*/status", timeout=5.0))
        service.close()
    got = sorted((str(r.ok.key_expr), json.loads(r.ok.payload.to_bytes())["site"]) for r in replies)
    assert got == [("moorwatch/a/status", "a"), ("moorwatch/b/status", "b"), ("moorwatch/c/status", "c")]


def test_status_queries_over_many_sites_are_answered_in_slices_and_after_close(router, monkeypatch):
    """The worker answers status and alerts queries between its rounds, a slice of its time at a
    time: a wildcard query over 16 sites, each slice held to one answer, gets all 16 replies;
    a query that waits while the service closes is answered too, by close()."""
    import moorwatch.service.live as live

    monkeypatch.setattr(live, "QUERY_SLICE_S", 0.0)  # one answer per slice: every query in a later one
    endpoint, _ = router
    ids = [f"s{i:02d}" for i in range(16)]
    cfg = load_config(None, sites=[{"id": i} for i in ids], zenoh={"endpoints": [endpoint]})
    with client(endpoint) as svc, client(endpoint) as viewer:
        service = build_service(cfg, svc, [])
        time.sleep(0.5)
        status = list(viewer.get("moorwatch/*/status", timeout=10.0))
        alerts = list(viewer.get("moorwatch/*/alerts", timeout=10.0))
        service._stop.set()  # the worker ends; a query now waits for close()
        service._worker.join()
        late = viewer.get("moorwatch/s07/status", timeout=10.0)
        time.sleep(0.3)
        service.close()
        late = list(late)
    assert sorted(json.loads(r.ok.payload.to_bytes())["site"] for r in status) == ids
    assert sorted(str(r.ok.key_expr) for r in alerts) == [f"moorwatch/{i}/alerts" for i in ids]
    assert all(isinstance(json.loads(r.ok.payload.to_bytes()), list) for r in alerts)
    assert [json.loads(r.ok.payload.to_bytes())["site"] for r in late] == ["s07"]


def test_a_peer_listens_on_loopback_unless_told():
    assert json.loads(zenoh_config("peer").get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(zenoh_config("peer", listen=["tcp/0.0.0.0:7447"]).get_json("listen/endpoints")) == [
        "tcp/0.0.0.0:7447"]
