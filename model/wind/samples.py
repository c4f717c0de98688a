"""Wind samples: the sample blocks a sensor sends, their frame and the mean-wind rotation.

Sensor frame of a sonic anemometer: x along the sensor's reference mark, whose compass bearing
is ``heading_deg`` (clockwise from true north); z up along the sensor's axis; y = z x x, i.e.
90 degrees anticlockwise from x seen from above (to the left of x). u, v, w (m/s) are the
components of the air's velocity (where the air goes) along x, y, z. A sensor may be tilted:
the estimator applies the double rotation (mean v = 0, then mean w = 0) to the window's mean
vector and covariance matrix, so no levelling is needed.

Cup-and-vane sensors give a horizontal speed and the direction the wind comes from; they are
turned into u, v (w = 0) in a frame with x to true north (heading 0).

Time: integer nanoseconds since the Unix epoch, the sensor's own sample time (event time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from moorwatch.model.errors import AnalysisInputError

Array = NDArray[np.float64]


@dataclass(frozen=True)
class SampleBatch:
    """A block of samples (a logger often sends one block a second).

    ``time_ns`` (n,) int64; ``u_m_s``, ``v_m_s``, ``w_m_s`` (n,) float64 in the sensor frame;
    optional ``temperature_k`` (n,) sonic temperature; ``diagnostic`` (n,) the vendor's raw
    diagnostic word (0 = good); ``valid`` (n,) bool, the sensor's own validity flag.
    ``horizontal_only``: w was not measured (cup and vane), sigma_w is not estimated."""

    time_ns: NDArray[np.int64]
    u_m_s: Array
    v_m_s: Array
    w_m_s: Array
    temperature_k: Array | None = None
    diagnostic: NDArray[np.int64] | None = None
    valid: NDArray[np.bool_] | None = None
    horizontal_only: bool = False

    def __post_init__(self) -> None:
        n = len(self.time_ns)
        for name in ("u_m_s", "v_m_s", "w_m_s", "temperature_k", "diagnostic", "valid"):
            arr = getattr(self, name)
            if arr is not None and len(arr) != n:
                raise AnalysisInputError(
                    f"sample batch field {name} has {len(arr)} values, expected {n} (one per time)")

    def __len__(self) -> int:
        return len(self.time_ns)

    @classmethod
    def of(cls, time_ns, u, v, w, temperature_k=None, diagnostic=None, valid=None) -> SampleBatch:
        """Build from sequences, converting types."""
        return cls(np.asarray(time_ns, dtype=np.int64), np.asarray(u, float), np.asarray(v, float),
                   np.asarray(w, float), None if temperature_k is None else np.asarray(temperature_k, float),
                   None if diagnostic is None else np.asarray(diagnostic, dtype=np.int64),
                   None if valid is None else np.asarray(valid, dtype=bool))

    @classmethod
    def from_cup_and_vane(cls, time_ns, speed_m_s, direction_from_deg, valid=None) -> SampleBatch:
        """Horizontal speed (m/s) and the direction the wind comes from (degrees clockwise
        from true north) -> u (toward north), v (toward west), w = 0, in a frame with heading 0."""
        s = np.asarray(speed_m_s, float)
        d = np.radians(np.asarray(direction_from_deg, float))
        # the air moves toward d + 180: north component -s cos d, east -s sin d; y points west
        return cls(np.asarray(time_ns, dtype=np.int64), -s * np.cos(d), s * np.sin(d), np.zeros_like(s),
                   valid=None if valid is None else np.asarray(valid, dtype=bool), horizontal_only=True)


def rotation_to_mean_wind(mean: Array) -> Array:
    """3x3 rotation R (double rotation) with R @ mean = (|mean|, 0, 0): first about z by
    atan2(v, u), then about the new y by atan2(w, sqrt(u^2 + v^2)); written out, with
    cos and sin taken from the components: R = [[cp ct, cp st, sp], [-st, ct, 0],
    [-sp ct, -sp st, cp]]."""
    return np.array(rotation_rows(*mean.tolist()))


def rotation_rows(u: float, v: float, w: float) -> list[list[float]]:
    """:func:`rotation_to_mean_wind` of the mean (u, v, w) m/s as nested lists (rows), for
    stacking the rotations of many windows into one array."""
    h = math.hypot(u, v)
    m = math.sqrt(h * h + w * w)
    ct, st = (u / h, v / h) if h > 0 else (1.0, 0.0)
    cp, sp = (h / m, w / m) if m > 0 else (1.0, 0.0)
    return [[cp * ct, cp * st, sp], [-st, ct, 0.0], [-sp * ct, -sp * st, cp]]


def direction_from_deg(mean: Array, heading_deg: float) -> float:
    """The direction the mean wind comes from, degrees clockwise from north, for a sensor whose
    +x points to ``heading_deg``: the air goes toward heading - atan2(v, u)."""
    toward = heading_deg - math.degrees(math.atan2(float(mean[1]), float(mean[0])))
    return (toward + 180.0) % 360.0
