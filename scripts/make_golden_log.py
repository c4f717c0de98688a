"""Regenerate the golden log tests/data/golden.mcap (run: `.venv/bin/python scripts/make_golden_log.py`).

Twelve minutes of one site's sonic at 10 Hz through the service's own core (moorwatch.service.pipeline.monitor,
the same code as `moorwatch serve`, without the network), with fixed receive times so the file
is reproducible: a calm start, a ramp to 28 m/s that fires overload and slack alerts, and back
down so that they clear. Faults in the stream: spikes, a NaN burst, a malformed message, an
invalid sample and a message for an unknown site, so every path of the log is exercised; a
silence and an acknowledgement mid-storm, so that replay applies them again.
Beside it, tests/data/golden.summary.json: the log's summary as `moorwatch report` computes it
(counts, rejections by reason, alert episodes, highest probabilities), to read without tools.
Regenerate both (and commit them) whenever a change to the pipeline changes its outputs on
purpose; tests/test_replay.py then checks that replaying the log reproduces what it recorded and
that its summary is the one written beside it.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from moorwatch.model.synthesis import add_spikes, nan_bursts, scenario_blocks, scenario_from_dict
from moorwatch.service.cli.commands import log_metadata
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.monitor import Monitor
from moorwatch.service.pipeline.protocol import batch_payload
from moorwatch.service.pipeline.sinks import McapSink
from moorwatch.service.pipeline.sites import build_pipelines

GOLDEN = Path(__file__).resolve().parents[1] / "tests" / "data" / "golden.mcap"
SUMMARY = GOLDEN.with_suffix(".summary.json")
SCENARIO = scenario_from_dict({"name": "golden", "segments": [
    {"duration_s": 120, "speed_m_s": 8.0, "intensity": 0.10},
    {"duration_s": 180, "speed_m_s": 8.0, "speed_end_m_s": 28.0, "intensity": 0.10, "intensity_end": 0.18},
    {"duration_s": 120, "speed_m_s": 28.0, "intensity": 0.18},
    {"duration_s": 120, "speed_m_s": 28.0, "speed_end_m_s": 8.0, "intensity": 0.18, "intensity_end": 0.10},
    {"duration_s": 180, "speed_m_s": 8.0, "intensity": 0.10}]})
SITE = "golden"
T0 = 1_800_000_000 * 10**9  # 2027-01-15T08:00:00Z
RATE_HZ = 10.0


def config():
    return load_config(None, sites=[{"id": SITE, "rate_hz": RATE_HZ, "window_s": 120.0,
                                     "alerts": {"clear_s": 30.0}}], mcap={"path": None})


def write(path: Path) -> dict:
    cfg = config()
    path.parent.mkdir(parents=True, exist_ok=True)
    sink = McapSink(path, metadata=log_metadata(cfg), flush_s=1e9)
    mon = Monitor(build_pipelines(cfg), [sink], json.loads(cfg.model_dump_json()))
    rng = np.random.default_rng(2027)
    key = f"moorwatch/{SITE}/wind"
    recv = T0 + 250_000_000  # received a quarter of a second after each block's start
    for i, b in enumerate(scenario_blocks(SCENARIO, RATE_HZ, 2027, T0)):
        b, _ = add_spikes(b, 0.004, 9.0, rng)
        if i == 200:
            b = nan_bursts(b, 1, 4, rng)
        payload = batch_payload(b)
        if i == 150:  # one bad sample in an otherwise good message
            body = json.loads(payload)
            body["samples"][2]["u_m_s"] = "fast"
            payload = json.dumps(body).encode()
        mon.handle(key, payload, recv + i * 10**9)
        if i == 140:  # a crew silences the lines' slack for two minutes as the wind rises
            mon.handle(f"moorwatch/{SITE}/silence", json.dumps(
                {"action": "silence", "kind": "slack", "by": "golden crew", "reason": "drill", "duration_s": 120.0,
                 "id": "golden-silence"}).encode(), recv + i * 10**9 + 500)
        if i == 250:  # and acknowledges a condition that fired
            mon.handle(f"moorwatch/{SITE}/silence", json.dumps(
                {"action": "acknowledge", "component": "nose_lateral", "kind": "overload", "by": "golden crew",
                 "duration_s": 600.0, "id": "golden-ack"}).encode(), recv + i * 10**9 + 600)
        if i == 300:
            mon.handle(key, b'{"samples": [', recv + i * 10**9 + 1000)
            mon.handle("moorwatch/elsewhere/wind", batch_payload(b), recv + i * 10**9 + 2000)
    mon.close()
    return {"accepted": mon.counts.accepted, "rejected": dict(mon.rejections)}


def expected_summary(path: Path) -> dict:
    """The log's summary (moorwatch.replay.report.LogStats), without the file names."""
    from moorwatch.replay.report import LogStats

    out = LogStats([path]).summary()
    del out["files"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=GOLDEN)
    args = ap.parse_args()
    counts = write(args.out)
    summary = args.out.with_suffix(".summary.json")
    summary.write_text(json.dumps(expected_summary(args.out), indent=1, sort_keys=True) + "\n")
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes): {counts}, and {summary}")


if __name__ == "__main__":
    main()
