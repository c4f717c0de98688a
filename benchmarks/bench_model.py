"""Benchmark: one complete re-analysis at a new wind speed, per method, beside the direct solve.

Each run does the static solution, K(U) and C(U), modes, the response (with the Coulomb
friction linearisation) and the moments of all outputs, at a wind speed it has not seen.
Prints the median and p90 time per method, the speed-up over the direct solve measured in the
same run, and the largest relative RMS difference from the direct solve over all outputs.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_model.py [--repeats N]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from moorwatch.model.analysis import METHODS, analyze, prepare
from moorwatch.model.turbulence import WindState
from moorwatch.service.pipeline.modelfile import load_model


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--direct-repeats", type=int, default=6)
    args = ap.parse_args()
    structure = prepare(load_model(None))
    speeds = [15.0 + 10.0 * i / max(args.repeats - 1, 1) for i in range(args.repeats)]
    reference = {u: analyze(structure, WindState(u, 0.075 * u), "direct", describe_modes=0)
                 for u in speeds[:: max(1, len(speeds) // args.direct_repeats)]}
    rows = []
    for method in ("direct", *[m for m in METHODS if m != "direct"]):
        times = []
        worst = 0.0
        runs = speeds if method != "direct" else list(reference)
        analyze(structure, WindState(19.9, 1.5), method, describe_modes=0)  # warm-up
        for u in runs:
            t0 = time.perf_counter()
            res = analyze(structure, WindState(u, 0.075 * u), method, describe_modes=0)
            times.append(time.perf_counter() - t0)
            if u in reference:
                for a, b in zip(reference[u].loads, res.loads, strict=True):
                    worst = max(worst, abs(b.rms - a.rms) / a.rms)
        rows.append((method, statistics.median(times), sorted(times)[int(0.9 * (len(times) - 1))], worst,
                     res.n_modes_used))
    base = rows[0][1]
    print(f"model: aerostat_50m, {structure.n} free DOFs; {args.repeats} wind speeds 15-25 m/s, TI 7.5 %")
    print(f"{'method':<10} {'median ms':>10} {'p90 ms':>8} {'speed-up vs direct':>19} "
          f"{'max RMS diff':>13} {'modes':>6}")
    for method, med, p90, worst, nm in rows:
        print(f"{method:<10} {med * 1e3:10.2f} {p90 * 1e3:8.2f} {base / med:19.1f} {worst * 100:12.4f}% {nm:6d}")
    service_grid(structure, speeds)


def service_grid(structure, speeds: list[float]) -> None:
    """The live pipeline's costs on its own grid (SiteSettings' grid_points and peak_points):
    an exact analysis, a response-table node, and a table query between computed nodes."""
    from moorwatch.model.table import ResponseTable
    from moorwatch.service.pipeline.site import SiteSettings

    gp, pp = SiteSettings.grid_points, SiteSettings.peak_points

    def median_ms(fn, items) -> float:
        times = []
        for x in items:
            t0 = time.perf_counter()
            fn(x)
            times.append(time.perf_counter() - t0)
        return 1e3 * statistics.median(times)

    exact = median_ms(lambda u: analyze(structure, WindState(u, 0.075 * u), describe_modes=0, grid_points=gp,
                                        peak_points=pp), speeds[:20])
    table = ResponseTable(structure, grid_points=gp, peak_points=pp)
    node = median_ms(table._node, range(400, 460, 3))
    for u in speeds:
        table.evaluate(WindState(u, 0.075 * u))  # its nodes computed, so that the queries below only query
    query = median_ms(lambda u: table.evaluate(WindState(u * 1.0003, 0.075 * u)), speeds * 5)
    print(f"service grid ({gp} + {pp} per mode): exact analysis {exact:.2f} ms, table node {node:.2f} ms, "
          f"table query {query:.3f} ms (medians)")


if __name__ == "__main__":
    main()
