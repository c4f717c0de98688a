"""Benchmark: the live statistics core.

1. Wind estimator throughput (samples/s) for one-second batches and for single samples, with a
   600 s window and 1 s updates, on a synthetic 20 Hz sonic record; beside a bare numpy baseline
   in the same run (the mean vector and covariance of each 600 s window recomputed from the raw
   samples once a second, with no quality checks).
2. Exceedance plus alert update for nine outputs (overload and slack probabilities, two
   severities each), microseconds per update.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_stats.py [--minutes N]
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

from moorwatch.model import synthesis as syn
from moorwatch.model.alerts import AlertBank, AlertRule
from moorwatch.model.exceedance import exceedance_probabilities
from moorwatch.model.turbulence import WindState
from moorwatch.model.wind import NS, WindEstimator

RATE = 20.0


def bench_estimator(minutes: float) -> None:
    rng = np.random.default_rng(1)
    batch, _ = syn.sonic_record(WindState(15.0, 1.5), 240.0, RATE, minutes * 60.0, rng,
                                syn.SensorPose(30.0, 3.0, -2.0))
    blocks = syn.split(batch)
    n = len(batch)

    est = WindEstimator("bench", RATE, heading_deg=30.0)
    t0 = time.perf_counter()
    for blk in blocks:
        est.feed(blk)
    batched = n / (time.perf_counter() - t0)

    est = WindEstimator("bench", RATE, heading_deg=30.0)
    tt, uu, vv, ww = (batch.time_ns.tolist(), batch.u_m_s.tolist(), batch.v_m_s.tolist(), batch.w_m_s.tolist())
    t0 = time.perf_counter()
    for i in range(n):
        est.feed_one(tt[i], uu[i], vv[i], ww[i])
    single = n / (time.perf_counter() - t0)

    # baseline: bare numpy, recompute the window's mean and covariance once a second
    xyz = np.column_stack([batch.u_m_s, batch.v_m_s, batch.w_m_s])
    w = int(600 * RATE)
    t0 = time.perf_counter()
    for end in range(w, n + 1, int(RATE)):
        win = xyz[end - w:end]
        win.mean(axis=0)
        np.cov(win.T)
    base = (n - w) / (time.perf_counter() - t0)
    print(f"estimator, {n} samples at {RATE:g} Hz, 600 s window, 1 s updates:")
    print(f"  one-second batches      {batched:12,.0f} samples/s")
    print(f"  single samples          {single:12,.0f} samples/s")
    print(f"  numpy baseline (window recomputed each second, no checks) {base:12,.0f} samples/s")


def bench_alerts(updates: int) -> None:
    """Two load histories for nine outputs: 'storm', loads that swell and ease over ten
    minutes (alerts fire and clear a few times: the live case); 'churn', every load redrawn at
    random each update (states change all the time: the worst case)."""
    rng = np.random.default_rng(2)
    comps = [f"c{i}" for i in range(9)]
    rules = [AlertRule("s", c, kind, sev, thr) for c in comps for kind in ("overload", "slack")
             for sev, thr in (("warning", 0.01), ("critical", 0.1))]
    limits = np.concatenate([np.full(9, 8000.0), np.zeros(9)])
    upper = np.concatenate([np.ones(9, bool), np.zeros(9, bool)])
    index = np.array([comps.index(r.component) + (0 if r.kind == "overload" else 9) for r in rules])
    k = np.arange(updates)[:, None]
    phase = rng.uniform(0, 2 * np.pi, 9)
    swell = 0.5 + 0.5 * np.sin(2 * np.pi * k / 600.0 + phase)  # (updates, 9)
    histories = {
        "storm": (1500.0 + 2500.0 * swell, 200.0 + 1200.0 * swell),
        "churn": (rng.uniform(500, 5000, (updates, 9)), rng.uniform(100, 1500, (updates, 9))),
    }
    for name, (means, sig) in histories.items():
        bank = AlertBank(rules)
        transitions = 0
        # per update the model gives each output's static value and moments; the alert rules
        # ask for an overload (upper) and a slack (lower) probability per output
        mean = np.hstack([means, means])
        m0 = np.hstack([sig, sig]) ** 2
        m1, m2 = 0.3 * m0, 4.0 * m0
        t0 = time.perf_counter()
        for j in range(updates):
            probs = exceedance_probabilities(mean[j], m0[j], m1[j], m2[j], limits, 600.0, upper)
            transitions += len(bank.update(probs[index], j * NS))
        dt = (time.perf_counter() - t0) / updates
        print(f"exceedance + alerts, 9 outputs x (overload, slack) x 2 severities, {name:5s}: "
              f"{dt * 1e6:7.1f} us per update ({transitions / updates:.2f} transitions per update)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--updates", type=int, default=3000)
    args = ap.parse_args()
    bench_estimator(args.minutes)
    bench_alerts(args.updates)


if __name__ == "__main__":
    main()
