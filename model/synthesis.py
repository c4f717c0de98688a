"""Seeded synthesis of sonic-anemometer records: turbulence, scenarios and sensor faults.

Frames: the earth frame has x to true north, y to the west, z up (a sensor with heading 0 and
no tilt). The mean-wind frame has x where the air goes, y to its left, z up. A sensor has its
+x at compass ``heading_deg`` and may be tilted by ``pitch_deg`` (about its y axis) and
``roll_deg`` (about its x axis). Velocities in m/s, times in integer ns (see :mod:`moorwatch.model.wind`).
Randomness is always an argument (a ``numpy.random.Generator``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.turbulence import SpectrumKind, WindState, fft_omegas, gaussian_series, velocity_spectra
from moorwatch.model.wind import NS, SampleBatch

Array = NDArray[np.float64]


@dataclass(frozen=True)
class SensorPose:
    """Orientation of a sonic: compass bearing of +x, tilt angles (deg)."""

    heading_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    def earth_to_sensor(self) -> Array:
        """3x3 matrix taking earth-frame components (north, west, up) to sensor components."""
        h = math.radians(self.heading_deg)
        # sensor axes before tilt, in earth components: x at bearing h, y 90 deg anticlockwise
        xs = np.array([math.cos(h), -math.sin(h), 0.0])
        ys = np.array([math.sin(h), math.cos(h), 0.0])
        zs = np.array([0.0, 0.0, 1.0])
        level = np.vstack([xs, ys, zs])
        p, r = math.radians(self.pitch_deg), math.radians(self.roll_deg)
        ry = np.array([[math.cos(p), 0.0, -math.sin(p)], [0.0, 1.0, 0.0], [math.sin(p), 0.0, math.cos(p)]])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(r), math.sin(r)], [0.0, -math.sin(r), math.cos(r)]])
        return rx @ ry @ level


def wind_to_earth(direction_from_deg: float) -> Array:
    """3x3 matrix taking mean-wind-frame components to earth components (north, west, up)."""
    b = math.radians(direction_from_deg + 180.0)  # where the air goes
    return np.array([[math.cos(b), math.sin(b), 0.0], [-math.sin(b), math.cos(b), 0.0], [0.0, 0.0, 1.0]])


def turbulence(wind: WindState, rate_hz: float, duration_s: float, rng: np.random.Generator,
               spectrum: SpectrumKind = "dryden") -> Array:
    """(3, n) zero-mean u, v, w fluctuations (m/s) in the mean-wind frame, n = duration x rate,
    with one-sided spectra of ``spectrum`` ('dryden' or 'von_karman') at ``wind``."""
    if not (rate_hz > 0 and duration_s > 0):
        raise AnalysisInputError(f"rate_hz = {rate_hz!r}, duration_s = {duration_s!r}: expected both > 0")
    n = int(round(duration_s * rate_hz))
    w = fft_omegas(n, 1.0 / rate_hz)
    spec = velocity_spectra(np.maximum(w, 1e-12), wind, spectrum)
    return gaussian_series(spec, w, n, 1.0 / rate_hz, rng)


def sonic_record(wind: WindState, direction_from_deg: float, rate_hz: float, duration_s: float,
                 rng: np.random.Generator, sensor: SensorPose | None = None, start_ns: int = 0,
                 spectrum: SpectrumKind = "dryden", temperature_k: float | None = 288.15) -> tuple[SampleBatch, Array]:
    """A stationary record seen by ``sensor``: returns the batch and the true wind (n, 3) in the
    mean-wind frame (for tests)."""
    sensor = sensor or SensorPose()
    fl = turbulence(wind, rate_hz, duration_s, rng, spectrum)
    true = np.column_stack([wind.mean_speed_m_s + fl[0], fl[1], fl[2]])
    return _to_sensor(true, np.full(len(true), direction_from_deg), rate_hz, sensor, start_ns, temperature_k), true


def _to_sensor(true: Array, direction_from_deg: Array, rate_hz: float, sensor: SensorPose, start_ns: int,
               temperature_k: float | None) -> SampleBatch:
    n = len(true)
    es = sensor.earth_to_sensor()
    out = np.empty_like(true)
    for d in np.unique(direction_from_deg):
        sel = direction_from_deg == d
        out[sel] = true[sel] @ (es @ wind_to_earth(float(d))).T
    t = start_ns + np.round(np.arange(n) * (NS / rate_hz)).astype(np.int64)
    temp = None if temperature_k is None else np.full(n, temperature_k)
    return SampleBatch(t, out[:, 0].copy(), out[:, 1].copy(), out[:, 2].copy(), temp,
                       np.zeros(n, dtype=np.int64), np.ones(n, dtype=bool))


@dataclass(frozen=True)
class Segment:
    """A stretch of a scenario: over ``duration_s`` the mean speed goes linearly from
    ``speed_m_s`` to ``speed_end_m_s`` and the turbulence intensity from ``intensity`` to
    ``intensity_end`` (None: constant); ``direction_from_deg`` constant."""

    duration_s: float
    speed_m_s: float
    speed_end_m_s: float | None = None
    intensity: float = 0.1
    intensity_end: float | None = None
    direction_from_deg: float = 270.0


@dataclass(frozen=True)
class Scenario:
    """A sequence of segments; ``description`` for humans."""

    name: str
    segments: tuple[Segment, ...]
    description: str = ""
    length_scales_m: tuple[float, float, float] = (170.0, 98.0, 53.0)

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)


def scenario_record(scenario: Scenario, rate_hz: float, rng: np.random.Generator,
                    sensor: SensorPose | None = None, start_ns: int = 0) -> tuple[SampleBatch, Array, Array]:
    """A non-stationary record: unit-variance Dryden turbulence at the scenario's mean speed,
    scaled by sigma_u(t) = I(t) U(t) (v, w with the paper's ratios) and added to U(t).
    Returns the batch, U(t) (n,) and sigma_u(t) (n,)."""
    sensor = sensor or SensorPose()
    dur = scenario.duration_s
    n = int(round(dur * rate_hz))
    t = np.arange(n) / rate_hz
    speeds = np.empty(n)
    intens = np.empty(n)
    dirs = np.empty(n)
    t0 = 0.0
    for seg in scenario.segments:
        sel = (t >= t0) & (t < t0 + seg.duration_s)
        f = (t[sel] - t0) / seg.duration_s
        u1 = seg.speed_m_s if seg.speed_end_m_s is None else seg.speed_end_m_s
        i1 = seg.intensity if seg.intensity_end is None else seg.intensity_end
        speeds[sel] = seg.speed_m_s + f * (u1 - seg.speed_m_s)
        intens[sel] = seg.intensity + f * (i1 - seg.intensity)
        dirs[sel] = seg.direction_from_deg
        t0 += seg.duration_s
    u_ref = float(np.mean(speeds))
    lu, lv, lw = scenario.length_scales_m
    unit = turbulence(WindState(u_ref, 1.0, None, None, lu, lv, lw), rate_hz, dur, rng)
    sig = intens * speeds
    true = np.column_stack([speeds + sig * unit[0], sig * unit[1], sig * unit[2]])
    return _to_sensor(true, dirs, rate_hz, sensor, start_ns, 288.15), speeds, sig


STORM = Scenario(
    name="storm",
    description="calm to a storm past the slack and overload thresholds and back: 6 m/s, a ramp to "
                "30 m/s with 20 % turbulence, a gust front, then easing back to 6 m/s",
    # (6 m/s, not 8: at 8 m/s and 10 % the default model's forward lines are 2.7 RMS from slack,
    # under the slack warning's 3, docs/model.md; at 6 m/s every line is beyond 4.5)
    segments=(
        Segment(300.0, 6.0, None, 0.10),
        Segment(600.0, 6.0, 24.0, 0.10, 0.16),
        Segment(120.0, 30.0, None, 0.20),  # gust front: a step up
        Segment(600.0, 30.0, 12.0, 0.20, 0.12),
        Segment(600.0, 6.0, None, 0.10),
    ),
)
STEADY = Scenario(name="steady", description="20 m/s, 7.5 % turbulence (the paper's 1.5 m/s)",
                  segments=(Segment(1800.0, 20.0, None, 0.075),))
SCENARIOS = {s.name: s for s in (STORM, STEADY)}


def scenario_from_dict(data: dict, name: str = "file") -> Scenario:
    """A scenario from its dict form (a TOML file's content):
    ``{"name": ..., "description": ..., "segments": [{"duration_s": 300, "speed_m_s": 8,
    "speed_end_m_s": 20, "intensity": 0.1, "intensity_end": 0.15, "direction_from_deg": 270}]}``."""
    segs = data.get("segments")
    if not isinstance(segs, list) or not segs:
        raise AnalysisInputError(f"scenario {name!r}: 'segments' must be a non-empty list of tables")
    allowed = {"duration_s", "speed_m_s", "speed_end_m_s", "intensity", "intensity_end", "direction_from_deg"}
    out = []
    for i, seg in enumerate(segs):
        unknown = set(seg) - allowed
        if unknown:
            raise AnalysisInputError(f"scenario {name!r} segments[{i}]: unknown keys {sorted(unknown)}; "
                                     f"expected some of {sorted(allowed)}")
        for key in ("duration_s", "speed_m_s"):
            v = seg.get(key)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise AnalysisInputError(f"scenario {name!r} segments[{i}].{key} = {v!r}: expected a number > 0")
        out.append(Segment(float(seg["duration_s"]), float(seg["speed_m_s"]), seg.get("speed_end_m_s"),
                           float(seg.get("intensity", 0.1)), seg.get("intensity_end"),
                           float(seg.get("direction_from_deg", 270.0))))
    return Scenario(str(data.get("name", name)), tuple(out), str(data.get("description", "")))


# ---- faults -----------------------------------------------------------------------------
def _take(batch: SampleBatch, idx: NDArray[np.int64]) -> SampleBatch:
    def pick(a):
        return None if a is None else a[idx]

    return SampleBatch(batch.time_ns[idx], batch.u_m_s[idx], batch.v_m_s[idx], batch.w_m_s[idx],
                       pick(batch.temperature_k), pick(batch.diagnostic), pick(batch.valid), batch.horizontal_only)


def _copy(batch: SampleBatch) -> SampleBatch:
    return _take(batch, np.arange(len(batch)))


def add_spikes(batch: SampleBatch, fraction: float, magnitude_m_s: float,
               rng: np.random.Generator) -> tuple[SampleBatch, NDArray[np.int64]]:
    """Add +-``magnitude_m_s`` to one component of a random ``fraction`` of samples; returns the
    batch and the spiked indices."""
    b = _copy(batch)
    n = len(b)
    idx = np.sort(rng.choice(n, size=int(round(fraction * n)), replace=False))
    comp = rng.integers(0, 3, idx.size)
    sign = rng.choice([-1.0, 1.0], idx.size)
    for c, arr in enumerate((b.u_m_s, b.v_m_s, b.w_m_s)):
        sel = comp == c
        arr[idx[sel]] += sign[sel] * magnitude_m_s
    return b, idx


def drop(batch: SampleBatch, fraction: float, rng: np.random.Generator) -> SampleBatch:
    """Remove a random ``fraction`` of samples (dropouts)."""
    n = len(batch)
    keep = np.sort(rng.choice(n, size=n - int(round(fraction * n)), replace=False))
    return _take(batch, keep)


def nan_bursts(batch: SampleBatch, count: int, length: int, rng: np.random.Generator) -> SampleBatch:
    """Set ``count`` bursts of ``length`` consecutive samples to NaN."""
    b = _copy(batch)
    starts = rng.integers(0, max(1, len(b) - length), count)
    for s in starts:
        b.u_m_s[s : s + length] = np.nan
        b.v_m_s[s : s + length] = np.nan
        b.w_m_s[s : s + length] = np.nan
    return b


def stuck(batch: SampleBatch, start: int, length: int) -> SampleBatch:
    """Hold the values of sample ``start`` for ``length`` samples (a frozen sensor)."""
    b = _copy(batch)
    for arr in (b.u_m_s, b.v_m_s, b.w_m_s):
        arr[start : start + length] = arr[start]
    return b


def clock_jump(batch: SampleBatch, at: int, offset_ns: int) -> SampleBatch:
    """Shift the times of samples from index ``at`` on by ``offset_ns`` (a clock step)."""
    b = _copy(batch)
    b.time_ns[at:] += offset_ns
    return b


def duplicate(batch: SampleBatch, fraction: float, rng: np.random.Generator) -> SampleBatch:
    """Send a random ``fraction`` of samples twice (right after the original)."""
    n = len(batch)
    extra = np.sort(rng.choice(n, size=int(round(fraction * n)), replace=False))
    idx = np.sort(np.concatenate([np.arange(n), extra]), kind="stable")
    return _take(batch, idx)


def reorder(batch: SampleBatch, fraction: float, rng: np.random.Generator, max_shift: int = 5) -> SampleBatch:
    """Swap a random ``fraction`` of samples with a neighbour up to ``max_shift`` places away
    (delivery order, not sample time, changes)."""
    n = len(batch)
    order = np.arange(n)
    for i in rng.choice(n - max_shift, size=int(round(fraction * n)), replace=False):
        j = i + int(rng.integers(1, max_shift + 1))
        order[i], order[j] = order[j], order[i]
    return _take(batch, order)


def flag_diagnostics(batch: SampleBatch, fraction: float, rng: np.random.Generator) -> SampleBatch:
    """Set a non-zero vendor diagnostic word on a random ``fraction`` of samples."""
    b = _copy(batch)
    idx = rng.choice(len(b), size=int(round(fraction * len(b))), replace=False)
    diag = b.diagnostic.copy() if b.diagnostic is not None else np.zeros(len(b), dtype=np.int64)
    diag[idx] = 16
    return replace(b, diagnostic=diag)


def split(batch: SampleBatch, every_s: float = 1.0) -> list[SampleBatch]:
    """Cut a record into consecutive blocks of ``every_s`` of delivery order (logger blocks)."""
    if len(batch) == 0:
        return []
    t0 = int(batch.time_ns.min())
    key = (np.maximum.accumulate(batch.time_ns) - t0) // round(every_s * NS)
    cuts = np.flatnonzero(np.diff(key)) + 1
    bounds = np.concatenate([[0], cuts, [len(batch)]])
    return [_take(batch, np.arange(a, b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


__all__ = [
    "SCENARIOS", "STEADY", "STORM", "Scenario", "Segment", "SensorPose", "add_spikes", "clock_jump", "drop",
    "duplicate", "flag_diagnostics", "nan_bursts", "reorder", "scenario_blocks", "scenario_record", "sonic_record",
    "split", "stuck", "turbulence", "wind_to_earth",
]


def scenario_blocks(scenario: Scenario, rate_hz: float, seed: int, start_ns: int,
                    heading_deg: float = 0.0) -> list[SampleBatch]:
    """A scenario as a sensor's one-second logger blocks: :func:`scenario_record` at ``rate_hz``
    (Hz) from ``seed``, starting at ``start_ns`` (event time, ns), by a sensor on a mast of
    heading ``heading_deg`` (deg) mounted 2 m up and 1 m aside."""
    rng = np.random.default_rng(seed)
    batch, _, _ = scenario_record(scenario, rate_hz, rng, SensorPose(heading_deg, 2.0, -1.0), start_ns)
    return split(batch)
