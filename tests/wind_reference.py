"""A batch reference for the wind estimator's tests: the window's statistics computed directly."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from moorwatch.model.wind import direction_from_deg, rotation_to_mean_wind


def batch_statistics(time_ns: NDArray[np.int64], xyz: NDArray[np.float64], start_ns: int, end_ns: int,
                     heading_deg: float = 0.0):
    """Batch reference for tests: (count, U, direction, sigma_u, sigma_v, sigma_w) of the samples with
    start <= t < end, computed directly (mean and covariance of the samples, double rotation)."""
    sel = (time_ns >= start_ns) & (time_ns < end_ns)
    x = xyz[sel]
    mean = x.mean(axis=0)
    cov = np.cov(x.T, ddof=1)
    r = rotation_to_mean_wind(mean)
    rc = r @ cov @ r.T
    return (int(sel.sum()), float(np.linalg.norm(mean)), direction_from_deg(mean, heading_deg),
            math.sqrt(rc[0, 0]), math.sqrt(rc[1, 1]), math.sqrt(rc[2, 2]))
