"""Data-quality checks of wind samples: the limits, the rejection reasons and the checks that
need no history (the estimator adds the ones that do: late, duplicate, stuck, spike)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from moorwatch.model.wind.samples import Array, SampleBatch

#: the spike test's reference statistics are renewed every this many intervals
SPIKE_REFRESH = 5


class Reason(IntEnum):
    """Why the estimator rejected a sample, in the order the checks run. A verdict array holds
    0 for an accepted sample, else one of these; :attr:`label` is the name on the wire and in
    the counters."""

    NON_FINITE = 1
    OUT_OF_RANGE = 2
    SENSOR_INVALID = 3  # the sensor's own validity flag
    DIAGNOSTIC = 4  # a non-zero vendor diagnostic word
    TEMPERATURE = 5
    FUTURE = 6  # stamped more than max_future_s after it was received
    LATE = 7  # for an update already published
    DUPLICATE = 8  # a time already taken
    STUCK = 9
    SPIKE = 10

    @property
    def label(self) -> str:
        return self.name.lower()


#: the reasons' labels, in :class:`Reason`'s order
REASONS: tuple[str, ...] = tuple(r.label for r in Reason)


def verdict_labels(verdicts: NDArray[np.int8]) -> list[str]:
    """Per sample: '' where accepted (0), else its :class:`Reason`'s label."""
    if not verdicts.any():  # the usual message: every sample accepted
        return [""] * len(verdicts)
    return ["" if k == 0 else REASONS[k - 1] for k in verdicts.tolist()]


@dataclass(frozen=True)
class QualityConfig:
    """Data-quality limits. Speeds in m/s, temperatures in K, times in s."""

    max_component_m_s: float = 75.0
    min_temperature_k: float = 200.0
    max_temperature_k: float = 350.0
    spike_sigmas: float = 5.5  # Mahalanobis radius; Vickers and Mahrt (1997) use 3.5 sigma per component
    spike_window_s: float = 300.0  # V&M's 5-min window
    spike_max_consecutive: int = 3  # longer runs are a real change, not spikes (V&M)
    spike_min_sigma_m_s: float = 0.1
    stuck_samples: int = 20  # identical consecutive samples that mark a stuck sensor
    lateness_s: float = 0.5  # how late a sample may come before its update is published
    min_availability: float = 0.8
    #: a sample stamped more than this after its message was received is rejected as 'future'
    #: (a sensor clock gone wrong; it would otherwise move the site's event time ahead); inf: off
    max_future_s: float = 5.0
    #: this long of samples (at the nominal rate) all rejected as 'late', none accepted, is a
    #: sensor clock that jumped back: the estimator starts afresh from the new clock
    resync_s: float = 30.0
    #: a stretch this long without an accepted sample is an outage (a router restart, a cable):
    #: kept as :attr:`WindEstimator.outages` and flagged 'gap' while a window holds it
    gap_s: float = 2.0


def mark(bad: NDArray[np.int8], mask: NDArray[np.bool_], reason: Reason) -> None:
    """Give ``reason`` to the samples of ``mask`` not already rejected (the first check wins)."""
    bad[mask & (bad == 0)] = reason


def instrument_clean(batch: SampleBatch, order, x: Array, q: QualityConfig) -> bool:
    """Whether :func:`instrument_checks` would reject nothing (same arguments): one cheap test
    for the usual clean block. max |x| <= limit is False for NaN too (the max of an array with a
    NaN is NaN), and so are the temperature bounds."""
    with np.errstate(invalid="ignore"):
        clean = bool(np.abs(x).max() <= q.max_component_m_s)
    if clean and batch.valid is not None:
        clean = bool(batch.valid[order].all())
    if clean and batch.diagnostic is not None:
        clean = not batch.diagnostic[order].any()
    if clean and batch.temperature_k is not None:
        tk = batch.temperature_k[order]
        clean = bool(tk.min() >= q.min_temperature_k) and bool(tk.max() <= q.max_temperature_k)
    return clean


def instrument_checks(batch: SampleBatch, order, x: Array, q: QualityConfig, bad: NDArray[np.int8]) -> None:
    """The checks that need no history, on a batch sorted by ``order`` (an index or a slice) with
    velocities ``x`` (n, 3) m/s in that order: non_finite, out_of_range (any |component| beyond
    ``max_component_m_s``), sensor_invalid, diagnostic and temperature (K, outside
    [min_temperature_k, max_temperature_k]). Marks ``bad`` (n,) in place."""
    if instrument_clean(batch, order, x, q):
        return
    finite = np.isfinite(x).all(axis=1)
    if not finite.all():
        mark(bad, ~finite, Reason.NON_FINITE)
    with np.errstate(invalid="ignore"):
        big = (np.abs(x) > q.max_component_m_s).any(axis=1)
    if big.any():
        mark(bad, big, Reason.OUT_OF_RANGE)
    if batch.valid is not None:
        v = batch.valid[order]
        if not v.all():
            mark(bad, ~v.astype(bool), Reason.SENSOR_INVALID)
    if batch.diagnostic is not None:
        dg = batch.diagnostic[order] != 0
        if dg.any():
            mark(bad, dg, Reason.DIAGNOSTIC)
    if batch.temperature_k is not None:
        tk = batch.temperature_k[order]
        with np.errstate(invalid="ignore"):
            badt = ~((tk >= q.min_temperature_k) & (tk <= q.max_temperature_k))
        if badt.any():
            mark(bad, badt, Reason.TEMPERATURE)


def mahalanobis_outliers(x: Array, mean: Array, icov: Array, sigmas: float) -> NDArray[np.bool_]:
    """Samples x (m, 3) whose Mahalanobis distance sqrt((x - mean)^T C^-1 (x - mean)) from a
    reference (mean (3,), inverse covariance ``icov`` (3, 3)) exceeds ``sigmas``: the spike
    test of Vickers and Mahrt (1997) made independent of the sensor's orientation."""
    d = np.atleast_2d(x) - mean
    # d C^-1 row by row in a fixed order of operations (no BLAS call, whose order of summation
    # may depend on how many rows it is given): each sample's verdict is the same whether it is
    # tested alone, in its message or in a run of messages
    e = d[:, :1] * icov[0] + d[:, 1:2] * icov[1] + d[:, 2:3] * icov[2]
    return (e * d).sum(axis=1) > sigmas**2


def inverse_3x3(a: Array) -> Array:
    """Inverse of a symmetric positive definite 3x3 matrix by its adjugate (a covariance:
    numpy's general inverse costs more in call overhead than in arithmetic at this size)."""
    (a00, a01, a02), (_, a11, a12), (_, _, a22) = a.tolist()
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]) / det


def run_lengths(flags: NDArray[np.bool_], carry: int) -> NDArray[np.int64]:
    """Position of each element within its run of consecutive True values (1, 2, ...; 0 where
    False), the first run continuing a previous run of length ``carry``."""
    f = flags.astype(np.int64)
    idx = np.arange(len(f))
    last_false = np.maximum.accumulate(np.where(f == 0, idx, -1))
    run = idx - last_false
    run = np.where(f == 1, run, 0)
    head = last_false < 0  # still in the run that started before this block
    run = np.where(head & (f == 1), run + carry, run)
    return run
