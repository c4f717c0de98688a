"""Load: 100 sites at 20 Hz for 60 s through one router; every sample accounted for, memory bounded."""

from __future__ import annotations

import resource
import threading
import time

import numpy as np
import pytest
import zenoh
from recent import RECENT_T0

from moorwatch.model.synthesis import SensorPose, sonic_record, split
from moorwatch.model.turbulence import WindState
from moorwatch.service.live import build_service, zenoh_config
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.protocol import batch_payload
from tests.test_live import free_port

pytestmark = pytest.mark.timeout(300)
SITES, RATE, SECONDS = 100, 20.0, 60


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def test_hundred_sites_at_twenty_hertz_for_a_minute():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sites = [f"s{i:03d}" for i in range(SITES)]
    cfg = load_config(None, sites=[{"id": s, "window_s": 30.0} for s in sites], zenoh={"endpoints": [endpoint]})
    rng = np.random.default_rng(0)
    t0 = RECENT_T0
    records = {}
    for i, s in enumerate(sites):
        batch, _ = sonic_record(WindState(8.0 + 0.1 * i, 1.0), 270.0, RATE, SECONDS, rng, SensorPose(0.0), t0)
        records[s] = [batch_payload(b) for b in split(batch)]
    published = SITES * int(RATE * SECONDS)
    with zenoh.open(zenoh_config("router", listen=[endpoint])), \
            zenoh.open(zenoh_config("client", [endpoint])) as svc, \
            zenoh.open(zenoh_config("client", [endpoint])) as tx:
        service = build_service(cfg, svc, [])
        time.sleep(0.5)
        start_mb = rss_mb()
        # a sensor's publisher blocks rather than drop under congestion (Zenoh's default drops)
        pubs = {s: tx.declare_publisher(f"moorwatch/{s}/wind", congestion_control=zenoh.CongestionControl.BLOCK)
                for s in sites}
        peak = [start_mb]
        stop = threading.Event()

        def watch():
            while not stop.wait(1.0):
                peak[0] = max(peak[0], rss_mb())

        w = threading.Thread(target=watch)
        w.start()
        start = time.monotonic()
        for k in range(SECONDS):  # one block per site per second, in real time
            due = start + k + 1
            while time.monotonic() < due:
                time.sleep(0.01)
            for s in sites:
                pubs[s].put(records[s][k])
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            done = service.monitor.counts.accepted + sum(
                sum(pipe.estimator.rejections.values()) for pipe in service.pipelines.values())
            if done + service.monitor.counts.dropped >= published and service.q.empty():
                break
            time.sleep(0.2)
        stop.set()
        w.join()
        for p in pubs.values():
            p.undeclare()
        service.close()
    rejected = sum(sum(pipe.estimator.rejections.values()) for pipe in service.pipelines.values())
    assert service.monitor.counts.accepted + rejected + service.monitor.counts.dropped == published
    assert service.monitor.counts.dropped == 0
    assert service.monitor.counts.accepted >= 0.999 * published
    assert peak[0] - start_mb < 300  # MB: bounded by the windows, not by the stream
    assert all(pipe.last_loads is not None for pipe in service.pipelines.values())
