"""Benchmark: replaying a 24-hour, 20 Hz single-site log, beside reading and decoding it raw.

Generates a day of synthetic sonic wind (a diurnal cycle from 6 to 22 m/s, 10 to 18 %
turbulence, recorded as the service records it: one-second blocks on /<site>/wind, with the
configuration and model in the metadata), then measures, each in a fresh process so that each
peak resident memory is its own:
  raw      the mcap reader's iter_messages over the whole file plus json.loads of every message;
  replay   `replay` with no output sink (estimates, loads, probabilities and alerts computed);
  replay+  the same writing the replay's own MCAP log (the `--out` case).
Then the shortcut's accuracy: a slice replayed with the response table and with the exact
rerun at every update, compared component by component.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_replay.py [--hours 24] [--check-minutes 20]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

T0 = 1_800_000_000 * 10**9
SITE = "bench"


def generate(path: Path, hours: float) -> dict:
    import numpy as np

    from moorwatch.model.synthesis import SensorPose, scenario_from_dict, scenario_record, split
    from moorwatch.service.cli.commands import log_metadata
    from moorwatch.service.pipeline.config import load_config
    from moorwatch.service.pipeline.protocol import SonicSample
    from moorwatch.service.pipeline.sinks import McapSink

    q = hours * 3600 / 4
    sc = scenario_from_dict({"name": "day", "segments": [
        {"duration_s": q, "speed_m_s": 6.0, "speed_end_m_s": 14.0, "intensity": 0.10, "intensity_end": 0.14},
        {"duration_s": q, "speed_m_s": 14.0, "speed_end_m_s": 22.0, "intensity": 0.14, "intensity_end": 0.18},
        {"duration_s": q, "speed_m_s": 22.0, "speed_end_m_s": 10.0, "intensity": 0.18, "intensity_end": 0.12},
        {"duration_s": q, "speed_m_s": 10.0, "speed_end_m_s": 6.0, "intensity": 0.12, "intensity_end": 0.10}]})
    cfg = load_config(None, sites=[{"id": SITE}], mcap={"path": None})
    sink = McapSink(path, metadata=log_metadata(cfg), flush_s=1e9, chunk_size=1024 * 1024)
    batch, _, _ = scenario_record(sc, 20.0, np.random.default_rng(24), SensorPose(0.0, 2.0, -1.0), T0)
    n = 0
    for b in split(batch):
        samples = [SonicSample(time_ns=int(t), u_m_s=float(u), v_m_s=float(v), w_m_s=float(w))
                   for t, u, v, w in zip(b.time_ns, b.u_m_s, b.v_m_s, b.w_m_s, strict=True)]
        sink.samples(SITE, samples, int(b.time_ns[-1]) + 50_000_000)
        n += len(samples)
    sink.close()
    return {"samples": n, "bytes": path.stat().st_size, "event_s": hours * 3600}


def phase(name: str, log: str, out: str | None) -> dict:
    t0 = time.perf_counter()
    if name == "raw":
        from mcap.reader import make_reader

        n = 0
        with open(log, "rb") as f:
            for _, _, m in make_reader(f).iter_messages():
                n += len(json.loads(m.data)["samples"])
        res = {"samples": n}
    else:
        from moorwatch.replay.run import replay
        from moorwatch.service.pipeline.sinks import McapSink

        sinks = [McapSink(out)] if out else []
        r = replay([log], sinks)
        res = {"samples": r.samples, "loads": r.loads, "alerts": r.alerts}
    res["wall_s"] = time.perf_counter() - t0
    res["maxrss_mb"] = peak_rss_mb()
    return res


def peak_rss_mb() -> float:
    """This process's peak resident memory: VmHWM (getrusage's ru_maxrss is inherited across
    fork and exec on Linux, so a child started by a big parent would report the parent's)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_phase(name: str, log: Path, out: Path | None = None) -> dict:
    cmd = [sys.executable, __file__, "--phase", name, "--log", str(log)] + (["--out", str(out)] if out else [])
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def check(log: Path, minutes: float) -> dict:
    """The shortcut against the exact rerun over the first ``minutes`` after the window fills."""
    import dataclasses

    from moorwatch.replay.reader import Scan
    from moorwatch.replay.run import recorded_config
    from moorwatch.replay.sources import WindInput, moorwatch_inputs
    from moorwatch.service.pipeline.monitor import to_batch
    from moorwatch.service.pipeline.site import SitePipeline
    from moorwatch.service.pipeline.sites import site_settings

    cfg, _ = recorded_config(log)
    st = site_settings(cfg.sites[0])
    fast, exact = SitePipeline(st), SitePipeline(dataclasses.replace(st, response="exact"))
    end = T0 + int((600 + minutes * 60) * 1e9)
    worst = {"rms": 0.0, "static": 0.0, "p": 0.0}
    n = 0
    t0 = time.perf_counter()
    for item in moorwatch_inputs(Scan(log)):
        if not isinstance(item, WindInput):
            continue
        if item.samples[0].time_ns >= end:
            break
        b = to_batch(item.samples)
        for x, y in zip(fast.feed(b).loads, exact.feed(b).loads, strict=True):
            n += 1
            for cx, cy in zip(x.components, y.components, strict=True):
                worst["rms"] = max(worst["rms"], abs(cx.rms / cy.rms - 1))
                worst["static"] = max(worst["static"], abs(cx.static - cy.static) / max(abs(cy.static), cy.rms))
                for px, py in ((cx.p_overload, cy.p_overload), (cx.p_slack, cy.p_slack)):
                    if py is not None and py > 1e-6:
                        worst["p"] = max(worst["p"], abs(px / py - 1))
    return {"updates": n, "wall_s": time.perf_counter() - t0, **worst}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--check-minutes", type=float, default=20.0)
    ap.add_argument("--keep", type=Path, help="keep the generated log here (and reuse it if present)")
    ap.add_argument("--phase", help=argparse.SUPPRESS)
    ap.add_argument("--log", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.phase:
        print(json.dumps(phase(args.phase, args.log, args.out)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        log = args.keep or Path(tmp) / "day.mcap"
        if log.exists():
            from mcap.reader import make_reader

            with open(log, "rb") as f:
                stats = make_reader(f).get_summary().statistics
            gen = {"samples": None, "bytes": log.stat().st_size, "event_s": args.hours * 3600,
                   "messages": stats.message_count}
            t_gen = 0.0
        else:
            t0 = time.perf_counter()
            gen = generate(log, args.hours)
            t_gen = time.perf_counter() - t0
        rows = [("raw read+decode", run_phase("raw", log)), ("replay", run_phase("replay", log)),
                ("replay --out", run_phase("replay", log, Path(tmp) / "out.mcap"))]
        print(f"log: {args.hours:g} h at 20 Hz, {rows[0][1]['samples']} samples, {gen['bytes'] / 1e6:.1f} MB "
              f"(generated in {t_gen:.0f} s)")
        print(f"{'':18s} {'wall s':>8s} {'x real time':>12s} {'vs raw':>7s} {'peak RSS MB':>12s} "
              f"{'samples':>9s} {'loads':>7s} {'alerts':>7s}")
        raw = rows[0][1]["wall_s"]
        for name, r in rows:
            print(f"{name:18s} {r['wall_s']:8.1f} {gen['event_s'] / r['wall_s']:12,.0f} {r['wall_s'] / raw:7.1f} "
                  f"{r['maxrss_mb']:12.0f} {r['samples']:9d} {r.get('loads', 0):7d} {r.get('alerts', 0):7d}")
        if args.check_minutes > 0:
            c = check(log, args.check_minutes)
            print(f"shortcut vs exact rerun over {c['updates']} updates ({c['wall_s']:.0f} s): largest relative "
                  f"difference RMS {c['rms']:.2e}, static {c['static']:.2e}, probabilities (> 1e-6) {c['p']:.2e}")


if __name__ == "__main__":
    main()
