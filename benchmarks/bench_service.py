"""Benchmark: how many 20 Hz sites one service process sustains, and its latency.

For each number of sites: a router, the service as it is deployed (`moorwatch serve` in its own
process, writing its MCAP log) and one publisher per site on loopback, in this process. The
first 30 s of each site's record go as fast as possible (to fill the estimator windows), then
one-second blocks are sent in real time for ``--seconds``: with ``burst`` arrivals every
site's block at the top of each second (the worst case for the last site), with ``staggered``
ones each site at its own phase within the second (free-running loggers). Latency: from sending the block whose
first sample makes an update due to receiving that update's loads message. "Sustained" means
nothing dropped and the worker keeps up (its queue, by its status queryable, ends the run
empty, and every update's loads arrive). The baseline is raw Zenoh in the same run: the same
blocks from the same publishers to one plain subscriber. ``--relay`` adds a third row,
benchmarks/relay.py: a process of the service's shape (a subscriber handing each message to a
worker thread through a queue, a put of a loads message's size back through the router) that
computes nothing, the floor of any service in Python on this path. ``--relay-work-us`` adds a
row per value: the relay spending that much of its worker's CPU on each message (holding the
interpreter lock), the latency an update of that cost has on this path: the budget of an
update under a latency target.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_service.py [--sites 25,50,100,200] [--seconds 20]
        [--arrivals burst,staggered] [--relay] [--relay-work-us 250,500] [--no-service] [--workers 1,2 [--replicas 1]]

``--workers``: run the service as a fleet, ``serve --workers N`` (N instance processes sharing the
sites, ``--replicas`` holders per site; 1: each site computed once, the way to use N cores),
each N beside the others and beside raw Zenoh; counts and backlog are then summed over the
instances' status.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import zenoh

from moorwatch.model.synthesis import SensorPose, sonic_record, split
from moorwatch.model.turbulence import WindState
from moorwatch.service.live import zenoh_config
from moorwatch.service.pipeline.protocol import batch_payload

ROOT = Path(__file__).resolve().parents[1]
RATE = 20.0
# an hour back, on a whole second: the service rejects samples stamped ahead of their receive time
T0 = (time.time_ns() // 10**9 - 3600) * 10**9


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def records(n_sites: int, seconds: int) -> dict[str, list[bytes]]:
    rng = np.random.default_rng(0)
    out = {}
    for i in range(n_sites):
        b, _ = sonic_record(WindState(10.0 + 0.05 * i, 1.0), 270.0, RATE, 30 + seconds + 2, rng, SensorPose(0.0), T0)
        out[f"s{i:03d}"] = [batch_payload(x) for x in split(b)]
    return out


def start_service(tmp: Path, sites: list[str], endpoint: str, workers: int | None = None,
                  replicas: int = 1) -> subprocess.Popen:
    """`moorwatch serve` in its own process, logging to MCAP under ``tmp``; with ``workers``,
    `serve --workers N`: a fleet of N instance processes."""
    import tomli_w

    cfg = {"sites": [{"id": s, "window_s": 30.0} for s in sites], "zenoh": {"endpoints": [endpoint]},
           "mcap": {"path": str(tmp / "bench.mcap")}}
    if workers is not None:
        cfg["fleet"] = {"enabled": True, "replicas": replicas}
    path = tmp / "bench.toml"
    path.write_text(tomli_w.dumps(cfg))
    extra = [] if workers is None else ["--workers", str(workers), "--instance", "bench"]
    proc = subprocess.Popen([sys.executable, "-m", "moorwatch.service.cli", "serve", "--config", str(path), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    line = proc.stdout.readline()
    if "serving" not in line and "instances" not in line:
        raise RuntimeError(f"the service did not start: {line}")
    return proc


def service_status(session, fleet: bool) -> list[dict]:
    key = "moorwatch/@fleet/*/status" if fleet else "moorwatch/status"
    return [json.loads(r.ok.payload.to_bytes()) for r in session.get(key, timeout=5.0) if r.ok]


def wait_status(session, ok, timeout_s: float = 120.0, fleet: bool = False) -> dict:
    """The service's status (``<prefix>/status``; a fleet's counts and backlog summed over its
    instances) once ``ok(status)`` holds."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        replies = service_status(session, fleet)
        if fleet and replies:
            st = {"counts": {k: sum(r.get("counts", {}).get(k, 0) for r in replies)
                             for k in ("received", "accepted", "dropped")},
                  "publishing": sorted(x for r in replies for x in r.get("publishing", [])),
                  "instances": len(replies)}
            st["counts"]["backlog"] = sum(r.get("backlog", 0) for r in replies)
            replies = [st]
        for st in replies:
            if ok(st):
                return st
        time.sleep(0.5)
    raise RuntimeError("the service's status did not reach the expected state")


def pct(xs: list[float], p: float) -> float:
    return float(np.percentile(xs, p)) if xs else float("nan")


def wait_for(done, timeout_s: float) -> None:
    """Poll ``done()`` until it is true; RuntimeError after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > end:
            raise RuntimeError(f"not done after {timeout_s} s")
        time.sleep(0.01)


def start_relay(endpoint: str, work_us: float = 0.0) -> subprocess.Popen:
    """benchmarks/relay.py in its own process: the service's shape with none of its work, or
    with ``work_us`` of CPU per message."""
    proc = subprocess.Popen([sys.executable, str(ROOT / "benchmarks" / "relay.py"), endpoint,
                             "--work-us", str(work_us)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = proc.stdout.readline()
    if "relaying" not in line:
        raise RuntimeError(f"the relay did not start: {line}")
    return proc


def run(n_sites: int, seconds: int, baseline: bool, stagger: bool = False, workers: int | None = None,
        replicas: int = 1, relay: bool = False, work_us: float = 0.0) -> dict:
    """One run: raw Zenoh (``baseline``), the relay (``relay``: benchmarks/relay.py, spending
    ``work_us`` of CPU per message) or the service (``workers``: as a fleet)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    recs = records(n_sites, seconds)
    sites = sorted(recs)
    sent_at: dict[tuple[str, int], float] = {}
    lat: list[float] = []
    received = [0]

    def on_loads(sample):
        now = time.monotonic()
        msg = json.loads(sample.payload.to_bytes())
        # the update ending at second k is made due by block k, which starts at second k (its
        # samples from k + 0.5 s on pass the lateness allowance)
        k = (msg["time_ns"] - T0) // 10**9
        t = sent_at.get((msg["site"], int(k)))
        if t is not None:
            lat.append(now - t)
        received[0] += 1

    def on_raw(sample):
        now = time.monotonic()
        site = str(sample.key_expr).split("/")[1]
        body = json.loads(sample.payload.to_bytes())
        k = (body["samples"][0]["time_ns"] - T0) // 10**9
        t = sent_at.get((site, int(k)))
        if t is not None:
            lat.append(now - t)
        received[0] += 1

    with zenoh.open(zenoh_config("router", listen=[endpoint])), \
            zenoh.open(zenoh_config("client", [endpoint])) as tx, \
            zenoh.open(zenoh_config("client", [endpoint])) as rx, \
            tempfile.TemporaryDirectory() as tmp:
        proc = (None if baseline else start_relay(endpoint, work_us) if relay
                else start_service(Path(tmp), sites, endpoint, workers, replicas))
        service = proc is not None and not relay
        fleet = workers is not None
        try:
            if proc is not None and fleet:  # every site held before anything is sent
                wait_status(rx, lambda st: st["instances"] == workers and st["publishing"] == sites, fleet=True)
            sub = rx.declare_subscriber("moorwatch/*/wind" if baseline else "moorwatch/*/loads",
                                        on_raw if baseline else on_loads)
            pubs = {s: tx.declare_publisher(f"moorwatch/{s}/wind",
                                            congestion_control=zenoh.CongestionControl.BLOCK) for s in sites}
            time.sleep(1.0)
            for k in range(30):  # fill the windows, in steps the service's queue can hold
                for s in sites:
                    sent_at[(s, k)] = time.monotonic()
                    pubs[s].put(recs[s][k])
                if relay and k % 5 == 4:  # the relay has no status: its outputs tell
                    wait_for(lambda k=k: received[0] >= (k + 1) * n_sites, 60.0)
                if service and k % 5 == 4:
                    wait_status(rx, lambda st, k=k: st["counts"]["received"] + st["counts"]["dropped"]
                                >= (k + 1) * n_sites * (replicas if fleet else 1) and st["counts"]["backlog"] == 0,
                                fleet=fleet)
            time.sleep(1.0)
            lat.clear()
            received[0] = 0
            start = time.monotonic()
            for j in range(seconds):
                k = 30 + j
                for i, s in enumerate(sites):
                    # burst: every block at the top of the second; staggered: each site at its own
                    # phase within the second, as free-running loggers would send
                    due = start + j + (i / n_sites if stagger else 0.0)
                    while time.monotonic() < due:
                        time.sleep(0.0005)
                    sent_at[(s, k)] = time.monotonic()
                    pubs[s].put(recs[s][k])
            time.sleep(2.0)
            backlog = dropped = 0
            if service:
                st = wait_status(rx, lambda st: True, fleet=fleet)
                backlog, dropped = st["counts"]["backlog"], st["counts"]["dropped"]
            sub.undeclare()
            for p in pubs.values():
                p.undeclare()
        finally:
            if proc is not None:
                proc.send_signal(signal.SIGTERM)
                proc.wait(timeout=60)
    expected = n_sites * seconds
    return {"sites": n_sites, "received": received[0], "expected": expected, "backlog": backlog,
            "dropped": dropped, "p50_ms": 1e3 * pct(lat, 50), "p99_ms": 1e3 * pct(lat, 99),
            "sustained": dropped == 0 and backlog == 0 and received[0] >= expected - n_sites}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sites", default="25,50,100,200")
    ap.add_argument("--seconds", type=int, default=20)
    ap.add_argument("--arrivals", default="burst,staggered", help="burst, staggered or both (comma-separated)")
    ap.add_argument("--workers", help="fleets of these many instances (comma-separated, e.g. 1,2) instead of one "
                    "plain service")
    ap.add_argument("--replicas", type=int, default=1, help="holders per site in a fleet (default 1)")
    ap.add_argument("--relay", action="store_true", help="also run benchmarks/relay.py: a process with the "
                    "service's shape (subscriber, queue, worker thread, a put of a loads message's size) and "
                    "none of its work, the floor of any service in Python on this path")
    ap.add_argument("--relay-work-us", default="", help="also run the relay spending each of these CPU times "
                    "(us, comma-separated) on every message: the latency of an update of that cost")
    ap.add_argument("--no-service", action="store_true", help="the floors only (raw Zenoh and the relays)")
    args = ap.parse_args()
    works = [float(x) for x in args.relay_work_us.split(",") if x]
    counts = [int(x) for x in args.sites.split(",")]
    kinds: list[int | None] = [None] if not args.workers else [int(x) for x in args.workers.split(",")]
    if args.no_service:
        kinds = []
    print(f"{'':14} {'arrivals':>9} {'sites':>6} {'updates':>9} {'of':>7} {'backlog':>8} {'dropped':>8} "
          f"{'p50 ms':>8} {'p99 ms':>8}  sustained")
    for arrivals in args.arrivals.split(","):
        for n in counts:
            relays: list = [*([0.0] if args.relay else []), *works]
            for kind in ["raw", *(("relay", w) for w in relays), *kinds]:
                relay = isinstance(kind, tuple)
                r = run(n, args.seconds, kind == "raw", arrivals == "staggered",
                        None if kind == "raw" or relay else kind, args.replicas, relay, kind[1] if relay else 0.0)
                name = ("raw zenoh" if kind == "raw" else "python relay" if relay and not kind[1]
                        else f"relay +{kind[1]:.0f} us" if relay
                        else "moorwatch" if kind is None
                        else f"{kind} worker{'s' if kind > 1 else ''}")
                print(f"{name:14} {arrivals:>9} {r['sites']:6d} {r['received']:9d} {r['expected']:7d} "
                      f"{r['backlog']:8d} {r['dropped']:8d} {r['p50_ms']:8.1f} {r['p99_ms']:8.1f}  {r['sustained']}",
                      flush=True)



if __name__ == "__main__":
    main()
