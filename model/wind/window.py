"""The running window: per-interval sums of the accepted samples and running totals over a
window of intervals, so that an update costs O(1) whatever the window's length."""

from __future__ import annotations

import numpy as np

from moorwatch.model.wind.samples import Array

#: one interval's sums side by side: the count, sum of (x - ref) (3) and sum of
#: (x - ref)(x - ref)^T (9, row-major), so that adding or removing an interval is one vector op
#: (each element is added on its own: the same arithmetic as separate arrays)
WIDTH = 13


class IntervalBins:
    """Per-cadence-interval sums in a ring: count, sum of (x - ref) (3,) and sum of
    (x - ref)(x - ref)^T (3, 3) (see ``WIDTH``), with ``ref`` a fixed reference velocity (the
    first sample) so that the window's covariance S2/n - d d^T loses no digits to a large mean
    wind."""

    def __init__(self, size: int):
        self.size = size
        self.index = np.full(size, -(2**62), dtype=np.int64)  # which interval each slot holds
        self.sums = np.zeros((size, WIDTH))
        self.ref: Array | None = None
        self.max_index = -(2**62)
        self.windows: list[RunningWindow] = []

    def row(self, xs: Array) -> Array:
        """The sums (WIDTH,) of samples xs (m, 3) m/s about :attr:`ref` (set): count, sum of
        x - ref, sum of (x - ref)(x - ref)^T row-major."""
        d = xs - self.ref
        row = np.empty(WIDTH)
        row[0] = xs.shape[0]
        row[1:4] = d.sum(axis=0)
        row[4:] = (d.T @ d).ravel()
        return row

    def _slot(self, b: int) -> int:
        k = b % self.size
        if self.index[k] != b:
            self.index[k] = b
            self.sums[k] = 0.0
        return k

    def add(self, b: int, xs: Array, row: Array | None = None) -> None:
        """Add samples xs (m, 3) of interval b (and to every running window that holds b);
        ``row``: their :meth:`row`, when the caller has it (then :attr:`ref` is set)."""
        if self.ref is None:
            self.ref = xs[0].copy()
        k = self._slot(b)
        if row is None:
            row = self.row(xs)
        self.sums[k] += row
        if b > self.max_index:
            self.max_index = b
        for win in self.windows:
            if win.first is not None and b >= win.first:
                win.acc += row


def stacked_moments(acc: Array, ref: Array) -> tuple[list[int], Array, Array]:
    """:meth:`RunningWindow.moments` of k windows at once, the same operations element by
    element: ``acc`` (k, WIDTH) their sums about the reference velocities ``ref`` ((3,) or
    (k, 3), m/s). Returns the counts (k ints, 0 where not positive), the means (k, 3) m/s and
    the scatters about them (k, 3, 3) (m/s)^2, not to be used where the count is 0."""
    n = acc[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        dm = acc[:, 1:4] / n[:, None]
        mean = ref + dm
        scatter = acc[:, 4:].reshape(-1, 3, 3) - n[:, None, None] * (dm[:, :, None] * dm[:, None, :])
    return [0 if c <= 0 else int(round(c)) for c in n.tolist()], mean, scatter


class RunningWindow:
    """Running sums over intervals [first, newest] of a :class:`IntervalBins`, so that a window costs
    O(1) per update: intervals are added as their samples arrive and subtracted as they leave.
    Every ``exact_every`` queries the sums are recomputed from the bins (no drift)."""

    def __init__(self, bins: IntervalBins, exact_every: int = 600):
        self.bins = bins
        self.first: int | None = None
        self.acc = np.zeros(WIDTH)
        self.exact_every = exact_every
        self._queries = 0
        bins.windows.append(self)

    def _exact(self, first: int) -> None:
        b = self.bins
        sel = (b.index >= first).astype(float)
        self.first = first
        self.acc = sel @ b.sums

    def query(self, first: int, last: int) -> tuple[int, Array, Array]:
        """(count, mean (3,), scatter about the mean (3, 3)) of intervals first..last."""
        return self.moments(self.totals(first, last))

    def moments(self, acc: Array) -> tuple[int, Array, Array]:
        """(count, mean (3,) m/s, scatter about the mean (3, 3) (m/s)^2) of a window's sums
        (WIDTH,) about the bins' reference (:meth:`totals`); (0, zeros, zeros) where the count
        is not positive."""
        b = self.bins
        n = float(acc[0])
        if n <= 0 or b.ref is None:
            return 0, np.zeros(3), np.zeros((3, 3))
        dm = acc[1:4] / n
        return int(round(n)), b.ref + dm, acc[4:].reshape(3, 3) - n * (dm[:, None] * dm[None, :])

    def totals(self, first: int, last: int) -> Array:
        """The sums (WIDTH,) of intervals first..last (the window moved to start at ``first``:
        each query in turn, as :meth:`query`)."""
        b = self.bins
        self._queries += 1
        if self.first is None or first < self.first or first - self.first > 8 or self._queries % self.exact_every == 0:
            self._exact(first)
        while self.first < first:
            k = self.first % b.size
            if b.index[k] == self.first:
                self.acc = self.acc - b.sums[k]
            self.first += 1
        acc = self.acc
        for extra in range(last + 1, b.max_index + 1):  # intervals newer than the window
            k = extra % b.size
            if b.index[k] == extra:
                acc = acc - b.sums[k]
        return acc
