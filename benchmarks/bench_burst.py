"""Benchmark: the worker's CPU per site update for a synchronised burst, in-process.

A burst of ``--sites`` one-second wind messages (20 Hz) through ``Monitor.handle_many`` as the
live service's worker takes them (parse, estimators, the loads of all updates together, alerts,
and every message encoded once, as the Zenoh output and the MCAP log need), after the windows
have filled; beside it, in the same run, the floor: parsing and validating the same messages
alone (``parse_wind``). CPU time (``time.process_time``), the median over ``--bursts`` bursts.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_burst.py [--sites 200] [--bursts 35]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from moorwatch.model.synthesis import SensorPose, sonic_record, split
from moorwatch.model.turbulence import WindState
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.monitor import Monitor
from moorwatch.service.pipeline.protocol import batch_payload, parse_wind
from moorwatch.service.pipeline.sinks import NullSink

T0 = 1_800_000_000 * 10**9


class Encoded(NullSink):
    """Encodes every output once, as the Zenoh output and the MCAP log do."""

    def events(self, site, ev, recv_ns):
        for m in (*ev.estimates, *ev.loads, *ev.alerts):
            ev.encoded(m)


def main() -> None:
    from moorwatch.service.pipeline.sites import build_pipelines

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sites", type=int, default=200)
    ap.add_argument("--bursts", type=int, default=35)
    args = ap.parse_args()
    n, fill = args.sites, 35
    cfg = load_config(None, sites=[{"id": f"s{i}", "window_s": 30.0, "max_future_s": float("inf")}
                                   for i in range(n)])
    mon = Monitor(build_pipelines(cfg), [Encoded()])
    rng = np.random.default_rng(1)
    blocks = {f"s{i}": split(sonic_record(WindState(14.0 + 0.02 * i, 1.5), 270.0, 20.0, fill + args.bursts, rng,
                                          SensorPose(0.0), T0)[0]) for i in range(n)}

    def burst(k):
        return [(f"moorwatch/{s}/wind", batch_payload(b[k]), int(b[k].time_ns[-1])) for s, b in blocks.items()]

    for k in range(fill):  # the windows fill
        mon.handle_many(burst(k))
    whole, floor = [], []
    for k in range(fill, fill + args.bursts):
        items = burst(k)
        t = time.process_time()
        for _, payload, _ in items:
            parse_wind(payload)
        floor.append(time.process_time() - t)
        t = time.process_time()
        mon.handle_many(items)
        whole.append(time.process_time() - t)
    med = float(np.median(whole))
    fl = float(np.median(floor))
    print(f"burst of {n} sites, median of {args.bursts} (CPU):")
    print(f"  Monitor.handle_many   {1e3 * med:7.1f} ms   {1e6 * med / n:5.0f} us per site update")
    print(f"  parse_wind alone      {1e3 * fl:7.1f} ms   {1e6 * fl / n:5.0f} us per site update   "
          f"(whole / parse: {med / fl:.1f})")


if __name__ == "__main__":
    main()
