"""A stand-in for a sonic anemometer: publishes synthetic samples over Zenoh.

The samples come from :func:`moorwatch.model.synthesis.scenario_blocks` (the synthesis this
drives, pure and seeded) and go out as the wire's wind messages
(:func:`moorwatch.service.pipeline.protocol.batch_payload`)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh

from moorwatch.model.synthesis import SCENARIOS, Scenario, scenario_from_dict
from moorwatch.model.wind import NS, SampleBatch
from moorwatch.service.live import sensor_publisher
from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.modelfile import read_toml
from moorwatch.service.pipeline.protocol import batch_payload


def first_sample_ns(duration_s: float, speed: float | None, now_ns: int | None = None) -> int:
    """The event time (ns) to stamp a simulated record's first sample with: now for a run at real
    time or slower; for a faster one (``speed`` > 1, or None: as fast as possible) now less the
    record's duration, so that no sample is ever stamped ahead of the wall clock (the service
    rejects samples from the future: ``max_future_s``)."""
    now = time.time_ns() if now_ns is None else now_ns
    if speed is not None and speed <= 1.0:
        return now
    return now - round(duration_s * NS)


def publish_blocks(session: zenoh.Session, key: str, blocks: list[SampleBatch], speed: float | None,
                   stop: threading.Event | None = None, on_block=None) -> int:
    """Put each block on ``key``; ``speed`` None publishes as fast as possible, else at
    ``speed`` times real time (by the blocks' event times). Returns the blocks sent."""
    pub = sensor_publisher(session, key)
    try:
        t0_wall = time.monotonic()
        t0_event = int(blocks[0].time_ns[0]) if blocks else 0
        sent = 0
        for b in blocks:
            if stop is not None and stop.is_set():
                break
            if speed is not None:
                due = t0_wall + (int(b.time_ns[-1]) - t0_event) / NS / speed
                delay = due - time.monotonic()
                if delay > 0:
                    if stop is not None:
                        stop.wait(delay)
                    else:
                        time.sleep(delay)
            pub.put(batch_payload(b))
            sent += 1
            if on_block is not None:
                on_block(b)
        return sent
    finally:
        pub.undeclare()


def scenario_by_name(name: str) -> Scenario:
    """A built-in scenario by name, or a TOML scenario file (see moorwatch.model.synthesis.scenario_from_dict)."""
    if name in SCENARIOS:
        return SCENARIOS[name]
    path = Path(name)
    if path.suffix == ".toml":
        return scenario_from_dict(read_toml(path, "scenario file"), path.stem)
    raise ConfigError(f"scenario {name!r}: expected one of {sorted(SCENARIOS)} or a .toml file")
