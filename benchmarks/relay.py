"""A Zenoh relay with the service's shape and none of its work: the floor of bench_service.py.

A process of its own, as `moorwatch serve` is: a client session, a subscriber on
``moorwatch/*/wind`` whose callback hands (key, payload) to a queue, one worker thread that
takes each message off the queue, reads its site and its first sample's ``time_ns`` and puts a
message of the size of a loads message (``--bytes``) on ``moorwatch/<site>/loads`` with a
blocking publisher. What it adds to raw Zenoh's latency (a second process, two more hops through
the router, the hand-off to a worker thread, a JSON decode and encode) is what any service in
Python on this path adds before it computes anything.

``--work-us N``: the worker first spends N us of its own thread's CPU on each message, holding
the interpreter lock as a service's arithmetic on small arrays does: the latency that an update
of that cost would have on this path (bench_service.py ``--relay-work-us``).

    .venv/bin/python benchmarks/relay.py ENDPOINT [--bytes 5700] [--work-us 0]

Prints "relaying" once subscribed; stops on SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from moorwatch.service.live import zenoh_config


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("endpoint")
    ap.add_argument("--bytes", type=int, default=5700, help="size of each relayed message (a loads message's)")
    ap.add_argument("--work-us", type=float, default=0.0,
                    help="CPU time (us) the worker spends on each message before its put (default 0)")
    args = ap.parse_args()
    work_ns = int(1e3 * args.work_us)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    q: queue.Queue = queue.Queue()
    pad = "x" * args.bytes

    with zenoh.open(zenoh_config("client", [args.endpoint])) as session:
        pubs: dict[str, zenoh.Publisher] = {}

        def work() -> None:
            while True:
                item = q.get()
                if item is None:
                    return
                key, payload = item
                site = key.split("/")[1]
                t = json.loads(payload)["samples"][0]["time_ns"]
                if work_ns:  # the update's arithmetic: this thread's CPU, the interpreter lock held
                    end = time.thread_time_ns() + work_ns
                    while time.thread_time_ns() < end:
                        pass
                pub = pubs.get(site)
                if pub is None:
                    pub = pubs[site] = session.declare_publisher(
                        f"moorwatch/{site}/loads", congestion_control=zenoh.CongestionControl.BLOCK)
                pub.put(json.dumps({"site": site, "time_ns": t, "pad": pad}))

        worker = threading.Thread(target=work, name="relay-worker")
        worker.start()
        sub = session.declare_subscriber("moorwatch/*/wind",
                                         lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
        try:
            print("relaying", flush=True)
            while not stop.wait(0.2):
                pass
        finally:
            sub.undeclare()
            q.put(None)
            worker.join()
            for p in pubs.values():
                p.undeclare()


if __name__ == "__main__":
    main()
