"""The streaming wind estimator of one site: accepted samples in, an estimate of the mean wind
and its turbulence each cadence of event time out (see :class:`WindEstimator`)."""

from __future__ import annotations

import math
import operator
import zlib
from collections import Counter
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.timebase import NS
from moorwatch.model.wind.quality import (
    REASONS,
    SPIKE_REFRESH,
    QualityConfig,
    Reason,
    instrument_checks,
    instrument_clean,
    inverse_3x3,
    mahalanobis_outliers,
    mark,
    run_lengths,
    verdict_labels,
)
from moorwatch.model.wind.samples import Array, SampleBatch, rotation_rows, rotation_to_mean_wind
from moorwatch.model.wind.scales import integral_scale
from moorwatch.model.wind.window import WIDTH, IntervalBins, RunningWindow, stacked_moments


def _part(batch: SampleBatch, a: int, b: int) -> SampleBatch:
    """Samples a:b of ``batch`` (views)."""
    def cut(arr):
        return None if arr is None else arr[a:b]

    return SampleBatch(batch.time_ns[a:b], batch.u_m_s[a:b], batch.v_m_s[a:b], batch.w_m_s[a:b],
                       cut(batch.temperature_k), cut(batch.diagnostic), cut(batch.valid), batch.horizontal_only)


@dataclass(frozen=True, slots=True, kw_only=True)
class WindEstimate:
    """The wind over the window [start_ns, end_ns); ``time_ns`` = end_ns, the update time.

    ``mean_speed_m_s``: the streamwise mean |mean vector| (double rotation); direction the wind
    comes from (deg, clockwise from north); sigmas in the mean-wind frame; turbulence
    intensity sigma_u/U; ``count`` accepted samples; ``availability`` = count / (window x rate);
    integral time (s) and length (m, Taylor: L = U T) scales of u with relative uncertainty;
    ``sigma_u_rel_uncertainty`` = sqrt(T/(2 W)) from the effective number of independent samples;
    ``sufficient``: enough data to act on; ``flags``: the quality flags raised;
    ``mean_sensor_m_s``: the mean vector in the sensor frame (m/s); ``tilt_deg``: its angle
    above the sensor's horizontal plane. Built by keyword."""

    site: str
    time_ns: int
    start_ns: int
    mean_speed_m_s: float
    direction_deg: float
    sigma_u_m_s: float
    sigma_v_m_s: float
    sigma_w_m_s: float | None
    turbulence_intensity: float
    count: int
    availability: float
    integral_time_s: float | None
    length_scale_u_m: float | None
    length_scale_rel_uncertainty: float | None
    sigma_u_rel_uncertainty: float | None
    sufficient: bool
    flags: tuple[str, ...]
    mean_sensor_m_s: tuple[float, float, float]
    tilt_deg: float

    def __reduce__(self):
        # pickled as its values (the replay's front process sends every estimate): a third of
        # the cost of the slots dataclass's own state, each way
        return _estimate_of, (_ESTIMATE_VALUES(self),)


_ESTIMATE_FIELDS = tuple(f for f in WindEstimate.__dataclass_fields__)
_ESTIMATE_VALUES = operator.attrgetter(*_ESTIMATE_FIELDS)


def _estimate_of(values: tuple) -> WindEstimate:
    """A WindEstimate from its field values in order (unpickling)."""
    e = object.__new__(WindEstimate)
    for name, v in zip(_ESTIMATE_FIELDS, values, strict=True):
        object.__setattr__(e, name, v)
    return e


@dataclass(frozen=True)
class Fed:
    """What one :meth:`WindEstimator.feed` produced: the estimates it published, in event-time
    order, ``verdicts`` (n,) int8 per sample of the batch in its input order (0 accepted, else
    a :class:`Reason`), and the ``outages`` its samples revealed (last sample before, first
    sample after, ns; see :attr:`WindEstimator.outages`), in order."""

    estimates: list[WindEstimate]
    verdicts: NDArray[np.int8]
    outages: tuple[tuple[int, int], ...] = ()

    def labels(self) -> list[str]:
        """The verdicts as labels: '' for accepted, else the reason's label."""
        return verdict_labels(self.verdicts)

    def __reduce__(self):
        if not self.verdicts.any():  # every sample accepted (the usual message): their count
            return _all_accepted, (self.estimates, len(self.verdicts), self.outages)
        return Fed, (self.estimates, self.verdicts, self.outages)


def _all_accepted(estimates: list[WindEstimate], n: int, outages: tuple) -> Fed:
    return Fed(estimates, np.zeros(n, dtype=np.int8), outages)


_IDENTITY = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def window_statistics(acc: Array, ref: Array) -> tuple[list[int], Array, Array, list[list[float]]]:
    """What :meth:`WindEstimator._estimate_from` takes from each of k windows, at once: from
    their sums ``acc`` (k, WIDTH) about the reference velocities ``ref`` ((3,) or (k, 3), m/s)
    the counts, the means (k, 3) m/s (:func:`moorwatch.model.wind.window.stacked_moments`), the
    rotation to each mean wind (k, 3, 3) (:func:`rotation_to_mean_wind`) and the variances along
    its axes, diag(R C R^T) with C the scatter / (count - 1) (k lists of 3, (m/s)^2): the
    operations of :meth:`RunningWindow.moments` and ``_estimate_from``, window by window (one
    matrix product each), so the same bits. Windows of fewer than 3 samples get the identity
    and values not to be used (:meth:`WindEstimator._estimate_with` does not)."""
    counts, mean, scatter = stacked_moments(acc, ref)
    with np.errstate(divide="ignore", invalid="ignore"):
        cov = scatter / (np.array(counts, dtype=float) - 1.0)[:, None, None]
        rot = np.array([rotation_rows(*mu) if c >= 3 else _IDENTITY for mu, c in zip(mean.tolist(), counts,
                                                                                     strict=True)])
        var = (np.matmul(rot, cov) * rot).sum(axis=2).tolist()
    return counts, mean, rot, var


class WindEstimator:
    """Streaming estimator for one site: a rolling ``window_s`` window updated every
    ``cadence_s`` of event time.

    Samples are binned by cadence interval; each bin keeps its count and the sums of x - ref
    and (x - ref)(x - ref)^T (ref: the first sample, so a large mean wind costs no digits), and
    the window keeps running totals of them (intervals added as they arrive, subtracted as they
    leave, recomputed exactly every 600 updates). A sample costs O(1); an update rotates the
    window's mean vector and covariance matrix, not the samples. The update at boundary
    B covers [B - window, B) and is published once a sample at or after B + lateness arrives
    (or :meth:`advance` passes it); a sample for an interval already published is rejected as
    'late'. The raw samples of the window are kept in a ring buffer for the integral scales,
    recomputed at the first update and then once in every ``scale_every_s`` of event time, at
    an offset within that period set by the site's name (a CRC-32 of it, in whole cadences), so
    that the sites of a service that started together do not all recompute in the same update
    (200 sites with 600 s windows would put about 100 ms of extra work into one update a minute).

    Checks, in order, each with its rejection reason: non_finite, out_of_range,
    sensor_invalid (the validity flag), diagnostic (non-zero vendor word), temperature, future
    (stamped over ``max_future_s`` after its receive time, when :meth:`feed` is given it), late,
    duplicate (a time already taken), stuck (the same three values ``stuck_samples`` times in a
    row), spike (a Mahalanobis distance beyond ``spike_sigmas`` from the previous
    ``spike_window_s`` of accepted data, after Vickers and Mahrt 1997; a run longer than
    ``spike_max_consecutive`` is a real change and is accepted). :meth:`feed` (batches,
    vectorised) and :meth:`feed_one` (one sample) apply the same rules and give the same result.
    After ``resync_s`` of samples all late the window starts afresh (a sensor clock that jumped
    back; counted in ``clock_resets``, flagged 'clock_reset' until a new window has filled).
    """

    def __init__(self, site: str, rate_hz: float, heading_deg: float = 0.0, window_s: float = 600.0,
                 cadence_s: float = 1.0, scale_every_s: float = 60.0, quality: QualityConfig | None = None):
        for name, val in (("rate_hz", rate_hz), ("window_s", window_s), ("cadence_s", cadence_s),
                          ("scale_every_s", scale_every_s)):
            if not (isinstance(val, int | float) and math.isfinite(val) and val > 0):
                raise AnalysisInputError(f"wind estimator {name} = {val!r}: expected a finite number > 0")
        if not math.isfinite(heading_deg):
            raise AnalysisInputError(f"wind estimator heading_deg = {heading_deg!r}: expected a finite angle")
        ratio = window_s / cadence_s
        if abs(ratio - round(ratio)) > 1e-9:
            raise AnalysisInputError(f"window_s = {window_s} must be a whole number of cadences ({cadence_s} s)")
        self.site = site
        self.rate_hz = float(rate_hz)
        self.heading_deg = float(heading_deg)
        self.window_ns = round(window_s * NS)
        self.cadence_ns = round(cadence_s * NS)
        self.n_bins = round(ratio)
        self.scale_every_ns = round(scale_every_s * NS)
        periods = max(1, self.scale_every_ns // self.cadence_ns)
        self.scale_phase_ns = (zlib.crc32(site.encode()) % periods) * self.cadence_ns
        self.quality = q = quality or QualityConfig()
        self.spike_bins = max(1, round(q.spike_window_s * NS / self.cadence_ns))
        self.rejections: Counter[str] = Counter()
        self.accepted = 0
        self.gaps = 0
        self.stuck_seen = 0  # samples rejected as stuck, ever
        self.clock_resets = 0
        #: the newest outages (last sample before, first sample after; ns), at most 16
        self.outages: list[tuple[int, int]] = []
        self.outages_seen = 0  # outages ever recorded
        self._reset_bin: int | None = None  # the first interval after the last clock reset
        self._reset()

    @property
    def started_ns(self) -> int | None:
        """The start of the first interval this estimator (or its last reset) took samples in
        (event time, ns since the epoch; None before its first sample)."""
        return None if self._first_bin is None else self._first_bin * self.cadence_ns

    def _reset(self) -> None:
        """The window's state, empty: at the start, and after the sensor's clock jumped back."""
        self._bins = IntervalBins(self.n_bins + self.spike_bins + 4)
        self._main = RunningWindow(self._bins)
        self._spike_win = RunningWindow(self._bins)
        self._published_upto: int | None = None  # last published interval index
        self._first_bin: int | None = None
        self._last_time: int | None = None
        raw_cap = int(math.ceil(self.window_ns / NS * self.rate_hz * 1.5)) + 16
        self._raw_t = np.zeros(raw_cap, dtype=np.int64)
        self._raw_x = np.zeros((raw_cap, 3))
        self._raw_head = 0  # next write position (ring)
        self._raw_len = 0
        self._seen = np.full(max(64, int(8 * self.rate_hz * max(self.cadence_ns / NS, 1.0))), -1, dtype=np.int64)
        self._seen_head = 0
        self._last_value: tuple[float, float, float] | None = None
        self._same_run = 0
        self._outlier_run = 0
        self._spike_ref: tuple[int, Array, Array] | None = None  # (interval, mean, sd)
        self._horizontal_only = False
        self._pending: list[tuple] = []
        self._pending_bin = 0
        self._pending_due = 0
        self._pending_has_temp = False
        self._scale: tuple[float | None, float | None, float | None] = (None, None, None)
        self._scale_at: int | None = None
        self._stuck_last_ns: int | None = None  # the newest sample rejected as stuck
        self._late_run = 0  # samples rejected as late since the last accepted one

    # ---- shared pieces ------------------------------------------------------------------
    def _spike_reference(self, b: int) -> tuple[Array, Array] | None:
        """Mean (3,) and inverse covariance (3, 3) of the accepted samples of the spike window
        that ends one interval before interval b - b % SPIKE_REFRESH (so that a batch can be
        checked whole, and the reference is renewed every SPIKE_REFRESH intervals);
        None until that window is at least half full. A sample is a spike candidate when
        its Mahalanobis distance sqrt((x - mean)^T C^-1 (x - mean)) exceeds ``spike_sigmas``:
        the per-component test of Vickers and Mahrt (1997) made independent of the sensor's
        orientation (the same wind gives the same verdict however the sonic is mounted)."""
        key = b - b % SPIKE_REFRESH  # renewed every few intervals: a 5-minute window barely moves
        if self._spike_ref is None or self._spike_ref[0] != key:
            b = key
            n, mean, scatter = self._spike_win.query(b - 1 - self.spike_bins, b - 2)
            if n < max(10, 0.5 * self.quality.spike_window_s * self.rate_hz):
                self._spike_ref = (key, None, None)
            else:
                floor = self.quality.spike_min_sigma_m_s**2
                cov = scatter / (n - 1) + floor * np.eye(3)
                self._spike_ref = (key, mean, inverse_3x3(cov))
        _, mean, icov = self._spike_ref
        return None if mean is None else (mean, icov)

    def _is_outlier(self, x: Array, ref: tuple[Array, Array]) -> NDArray[np.bool_]:
        return mahalanobis_outliers(x, ref[0], ref[1], self.quality.spike_sigmas)

    def _remember(self, times: NDArray[np.int64]) -> None:
        size = self._seen.size
        times = times[-size:]
        m, h = len(times), self._seen_head
        if h + m <= size:  # no wrap: a slice (the usual case)
            self._seen[h:h + m] = times
        else:
            self._seen[(h + np.arange(m)) % size] = times
        self._seen_head = (h + m) % size

    def _store_raw(self, times: NDArray[np.int64], xs: Array) -> None:
        cap = self._raw_t.size
        m = len(times)
        if m >= cap:
            times, xs, m = times[-cap:], xs[-cap:], cap
        h = self._raw_head
        if h + m <= cap:  # no wrap: slices (the usual case)
            self._raw_t[h:h + m] = times
            self._raw_x[h:h + m] = xs
        else:
            pos = (h + np.arange(m)) % cap
            self._raw_t[pos] = times
            self._raw_x[pos] = xs
        self._raw_head = (h + m) % cap
        self._raw_len = min(cap, self._raw_len + m)

    def _after_accept(self, times: NDArray[np.int64]) -> None:
        if self._first_bin is None:
            self._first_bin = int(times[0]) // self.cadence_ns
            if self.clock_resets and self._reset_bin is None:
                self._reset_bin = self._first_bin
        prev = self._last_time
        limit = 2.0 * NS / self.rate_hz
        first = int(times[0])
        outage_ns = self.quality.gap_s * NS
        if prev is not None and first - prev > limit:
            self.gaps += 1
            if first - prev >= outage_ns:
                self.outages.append((prev, first))
                self.outages_seen += 1
        if len(times) > 1:
            steps = times[1:] - times[:-1]
            gaps = np.flatnonzero(steps > limit)
            if gaps.size:  # the usual block has none: one pass over it
                self.gaps += int(gaps.size)
                new = [(int(times[k]), int(times[k + 1])) for k in gaps.tolist() if steps[k] >= outage_ns]
                self.outages += new
                self.outages_seen += len(new)
        if len(self.outages) > 16:
            del self.outages[:-16]  # the newest few
        last = int(times[-1])
        self._last_time = last if prev is None else max(prev, last)
        self.accepted += len(times)

    # ---- one sample ---------------------------------------------------------------------
    def feed_one(self, time_ns: int, u: float, v: float, w: float, temperature_k: float | None = None,
                 diagnostic: int | None = None, valid: bool | None = None) -> list[WindEstimate]:
        """Take one sample; returns the estimates it caused to be published.

        Samples are held in a small buffer for the current interval and checked together when
        the interval changes or an update falls due (the same rules as :meth:`feed`, in time
        order); :attr:`rejections` counts them then. :meth:`flush` checks what is held."""
        t = int(time_ns)
        b = t // self.cadence_ns
        due = (t - round(self.quality.lateness_s * NS)) // self.cadence_ns - 1
        out: list[WindEstimate] = []
        if self._pending and (b != self._pending_bin or due > self._pending_due):
            out = self.flush(t)
        if not self._pending:
            self._pending_bin = b
            self._pending_due = due
        self._pending.append((t, u, v, w, math.nan if temperature_k is None else temperature_k,
                              0 if diagnostic is None else int(diagnostic), True if valid is None else bool(valid)))
        if temperature_k is not None:
            self._pending_has_temp = True
        return out

    def flush(self, until_ns: int | None = None) -> list[WindEstimate]:
        """Check and take the samples held by :meth:`feed_one`; publish what is due by
        ``until_ns`` (default: the last held sample's time)."""
        out: list[WindEstimate] = []
        if self._pending:
            cols = list(zip(*self._pending, strict=True))
            self._pending = []
            batch = SampleBatch(np.array(cols[0], dtype=np.int64), np.array(cols[1], float), np.array(cols[2], float),
                                np.array(cols[3], float), np.array(cols[4], float) if self._pending_has_temp else None,
                                np.array(cols[5], dtype=np.int64), np.array(cols[6], dtype=bool))
            self._pending_has_temp = False
            out = self.feed(batch).estimates
        if until_ns is not None:
            out.extend(self._publish_until(int(until_ns)))
        return out

    # ---- batches ------------------------------------------------------------------------
    def feed(self, batch: SampleBatch, received_ns: int | None = None) -> Fed:
        """Take a batch (in any order; it is sorted by time first); returns the estimates it
        caused to be published and each sample's verdict. Equivalent to :meth:`feed_one` on
        each sample in time order: within a sorted batch no sample can be late for an update
        its own batch triggers, and the spike reference of an interval ends one interval
        earlier. ``received_ns``: when the batch was received (wall clock, ns); with it, the
        samples stamped more than ``quality.max_future_s`` after it are rejected as 'future'
        and move no clock.

        The usual block (in time order, within one interval, after everything taken, nothing
        out of range, flagged by the sensor, equal to its neighbour, from the future or a spike
        candidate) takes a short way (:meth:`_feed_usual`); anything else the checks one by one
        (:meth:`_feed_full`), with the same result to the bit."""
        fed = self._feed_usual(batch, received_ns)
        return self._feed_full(batch, received_ns) if fed is None else fed

    def _feed_usual(self, batch: SampleBatch, received_ns: int | None) -> Fed | None:
        """:meth:`feed` of a block that none of the checks but the spike test could reject: the
        checks that need no history on the whole block, then :meth:`_take_clean`; None, with
        nothing changed, for any other block."""
        n = len(batch)
        if n == 0 or batch.horizontal_only:
            return None
        t = batch.time_ns
        t0, t1 = int(t[0]), int(t[-1])
        b = t0 // self.cadence_ns
        if t1 // self.cadence_ns != b:
            return None
        q = self.quality
        if received_ns is not None and math.isfinite(q.max_future_s) and t1 > received_ns + round(q.max_future_s * NS):
            return None
        x = np.empty((n, 3))
        x[:, 0], x[:, 1], x[:, 2] = batch.u_m_s, batch.v_m_s, batch.w_m_s
        if not instrument_clean(batch, slice(None), x, q):
            return None
        gap_free = True
        if n > 1:
            steps = t[1:] - t[:-1]
            if steps.min() <= 0 or (x[1:] == x[:-1]).all(axis=1).any():
                return None
            gap_free = bool(steps.max() <= 2.0 * NS / self.rate_hz)
        if not self._may_start(t0, x[0], b):
            return None
        return self._take_clean(t.astype(np.int64, copy=False), x, b, gap_free)

    def _feed_full(self, batch: SampleBatch, received_ns: int | None = None) -> Fed:
        """:meth:`feed` by every check in turn: the reference of the short ways."""
        n = len(batch)
        if n == 0:
            return Fed([], np.zeros(0, dtype=np.int8))
        seen = self.outages_seen
        if batch.horizontal_only:
            self._horizontal_only = True
        in_order = n == 1 or bool((batch.time_ns[1:] >= batch.time_ns[:-1]).all())
        if in_order:
            order = slice(None)
            t = batch.time_ns.astype(np.int64, copy=False)
            x = np.column_stack([batch.u_m_s, batch.v_m_s, batch.w_m_s])
        else:
            order = np.argsort(batch.time_ns, kind="stable")
            t = batch.time_ns[order].astype(np.int64, copy=False)
            x = np.column_stack([batch.u_m_s[order], batch.v_m_s[order], batch.w_m_s[order]])
        cut = n
        if received_ns is not None and math.isfinite(self.quality.max_future_s):
            # sorted by time: the samples from the future are the tail
            limit = received_ns + round(self.quality.max_future_s * NS)
            if t[-1] > limit:
                cut = int(np.searchsorted(t, limit, side="right"))
        out: list[WindEstimate] = []
        if cut:
            head = order if cut == n else (slice(0, cut) if in_order else order[:cut])
            th, xh = (t, x) if cut == n else (t[:cut], x[:cut])
            out = self._publish_until(int(th[0]))
            bad = self._feed_sorted(batch, head, th, xh, th // self.cadence_ns)
            self._watch_clock(bad)
            out.extend(self._publish_until(int(th[-1])))
        if cut < n:
            self.rejections[Reason.FUTURE.label] += n - cut
            bad = np.concatenate([bad, np.full(n - cut, Reason.FUTURE, dtype=np.int8)]) if cut else np.full(
                n, Reason.FUTURE, dtype=np.int8)
        if in_order:
            verdicts = bad
        else:
            verdicts = np.empty(n, dtype=np.int8)
            verdicts[order] = bad
        return Fed(out, verdicts, self._new_outages(seen))

    def _new_outages(self, seen: int) -> tuple[tuple[int, int], ...]:
        """The outages recorded since :attr:`outages_seen` was ``seen`` (the newest 16 at most)."""
        k = self.outages_seen - seen
        return tuple(self.outages[-k:]) if k else ()

    def feed_blocks(self, batch: SampleBatch, bounds: list[int], received_ns: list[int | None] | None = None,
                    out: list[Fed] | None = None) -> list[Fed]:
        """Consecutive messages at once: message k is the samples ``bounds[k]:bounds[k + 1]`` of
        ``batch``, received at ``received_ns[k]`` (wall clock, ns; None: no 'future' check).
        Returns (and appends to ``out``, when given, message by message, so that a caller
        knows how far an exception got) one :class:`Fed` per message, the same to the bit, with
        the estimator left in the same state, as ``[self.feed(message_k, received_ns[k]) ...]``.

        The usual stream is checked for the whole block at once: a run of messages each in
        time order, within one interval, after everything taken before it, with no sample out
        of range, flagged by the sensor's own fields or equal to the one before it, none from
        the future and (checked per message, against the reference of its interval) no spike
        candidate. Those messages take no verdict but 'accepted', so only the window's sums,
        the rings and the updates are left to do one message at a time, in the same order as
        :meth:`feed` does them (:meth:`_take_clean`, as :meth:`_feed_usual` does for one).
        Any other message goes through every check in turn (:meth:`_feed_full`), and the run
        starts again after it."""
        out = [] if out is None else out
        m = len(bounds) - 1
        rec = received_ns if received_ns is not None else [None] * m
        simple = not batch.horizontal_only and m >= 2 and len(batch) > 0
        if not simple:
            for k in range(m):
                out.append(self.feed(_part(batch, bounds[k], bounds[k + 1]), rec[k]))
            return out
        q = self.quality
        t = batch.time_ns.astype(np.int64, copy=False)
        x = np.column_stack([batch.u_m_s, batch.v_m_s, batch.w_m_s])
        bins = t // self.cadence_ns
        lo = np.asarray(bounds[:-1], dtype=np.int64)
        hi = np.asarray(bounds[1:], dtype=np.int64)
        nonempty = hi > lo
        # per sample: anything the checks that need no history reject
        flagged = np.zeros(len(t), dtype=np.int8)
        instrument_checks(batch, slice(None), x, q, flagged)
        instr = flagged != 0
        # per pair (s - 1, s), at s: not later, the same values, another interval, a gap
        steps = t[1:] - t[:-1]
        same = np.all(x[1:] == x[:-1], axis=1)
        link_bad = np.concatenate([[False], (steps <= 0) | same])
        inner_bad = link_bad | np.concatenate([[False], bins[1:] != bins[:-1]])
        gap = np.concatenate([[False], steps > 2.0 * NS / self.rate_hz])

        def count(flags: NDArray[np.bool_], a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.int64]:
            cs = np.concatenate([[0], np.cumsum(flags)])
            return cs[np.maximum(b, a)] - cs[a]

        first = np.minimum(lo, len(t) - 1)
        inner_a = np.minimum(lo + 1, hi)  # the pairs inside message k: lo + 1 .. hi - 1
        clean = nonempty & (count(instr, lo, hi) == 0) & (count(inner_bad, inner_a, hi) == 0)
        if received_ns is not None and math.isfinite(q.max_future_s):
            ahead = round(q.max_future_s * NS)
            last_t = t[np.maximum(hi - 1, 0)]
            clean &= np.array([r is None or int(lt) <= r + ahead for r, lt in zip(rec, last_t.tolist(), strict=True)])
        linked = np.zeros(m, bool)
        linked[1:] = nonempty[:-1] & ~link_bad[first[1:]]
        gap_free = (count(gap, inner_a, hi) == 0).tolist()
        clean_l, linked_l = clean.tolist(), linked.tolist()
        lo_l, hi_l, bins_first = lo.tolist(), hi.tolist(), bins[first].tolist()
        k = 0
        while k < m:
            a = lo_l[k]
            if clean_l[k] and self._may_start(int(t[a]), x[a], bins_first[k]):
                r = k + 1  # a run of clean messages, k .. r - 1
                while r < m and clean_l[r] and linked_l[r]:
                    r += 1
                k = self._take_clean_run(t, x, lo_l, hi_l, bins_first, gap_free, k, r, out)
                if k >= m:
                    break
                if k == r:  # the run ended before message k: test it afresh
                    continue
                # else message k is a spike candidate: the long way
            out.append(self._feed_full(_part(batch, lo_l[k], hi_l[k]), rec[k]))
            k += 1
        return out

    def _may_start(self, t0: int, x0: Array, b0: int) -> bool:
        """Whether a message whose first sample is (t0, x0) in interval b0 can be neither late,
        a duplicate nor the continuation of a run of equal samples (the short ways' condition on
        the estimator's state: :meth:`_feed_usual`, :meth:`feed_blocks`)."""
        return ((self._last_time is None or t0 > self._last_time)
                and (self._published_upto is None or b0 > self._published_upto)
                and (self._last_value is None or tuple(x0.tolist()) != self._last_value))

    def _take_clean(self, t: NDArray[np.int64], x: Array, b: int, gap_free: bool) -> Fed | None:
        """A clean message (:meth:`_feed_usual`, :meth:`feed_blocks`): what :meth:`_feed_full` does with it, in its
        order, knowing that no check but the spike test can reject a sample; None, with nothing
        changed, when the spike test would look at a sample."""
        ref = self._spike_reference(b)
        if ref is not None and self._is_outlier(x, ref).any():
            return None
        out, seen = self._accept_clean(t, x, b, gap_free, ref is not None)
        out.extend(self._publish_until(int(t[-1])))
        return Fed(out, np.zeros(len(t), dtype=np.int8), self._new_outages(seen))

    def _accept_clean(self, t: NDArray[np.int64], x: Array, b: int, gap_free: bool, spike_tested: bool,
                      row: Array | None = None) -> tuple[list[WindEstimate], int]:
        """What :meth:`_take_clean` does with a message whose spike test (``spike_tested``:
        there was a reference to test against) found no candidate, up to the updates its last
        sample makes due (:meth:`_due`, left to the caller): returns the updates its first
        sample made due and :attr:`outages_seen` before it. ``row``: its sums about the
        window's reference velocity (:meth:`IntervalBins.row`), when the caller has them
        (:func:`moorwatch.model.wind.sites.feed_sites`)."""
        if spike_tested:
            self._outlier_run = 0
        out = self._publish_until(int(t[0]))
        self._same_run = 0
        self._last_value = (float(x[-1, 0]), float(x[-1, 1]), float(x[-1, 2]))
        self._bins.add(b, x, row)
        self._remember(t)
        self._store_raw(t, x)
        prev = self._last_time
        limit = 2.0 * NS / self.rate_hz
        seen = self.outages_seen
        if gap_free and self._first_bin is not None and prev is not None and int(t[0]) - prev <= limit:
            self._last_time = int(t[-1])  # later than everything taken before (the run's condition)
            self.accepted += len(t)
        else:
            self._after_accept(t)
        self._late_run = 0
        return out, seen

    def _take_clean_run(self, t: NDArray[np.int64], x: Array, lo: list[int], hi: list[int], bins: list[int],
                        gap_free: list[bool], k: int, r: int, out: list[Fed]) -> int:
        """Messages k .. r - 1 of a block (samples lo[j]:hi[j] of ``t``, ``x``; interval bins[j]),
        a run that none of the checks but the spike test can reject, taken as :meth:`_take_clean`
        takes them one by one (their Feds appended to ``out``): the messages of one spike
        reference together (:meth:`_take_clean_segment`) where they can be, else one by one.
        Returns the first message not taken: a spike candidate, or r."""
        while k < r:
            key = bins[k] - bins[k] % SPIKE_REFRESH
            e = k + 1
            while e < r and bins[e] - bins[e] % SPIKE_REFRESH == key:
                e += 1
            done = self._take_clean_segment(t, x, lo, hi, bins, gap_free, k, e, out) if e - k > 1 else None
            if done is None:  # one by one
                for j in range(k, e):
                    fed = self._take_clean(t[lo[j]:hi[j]], x[lo[j]:hi[j]], bins[j], gap_free[j])
                    if fed is None:
                        return j
                    out.append(fed)
            elif done < e:
                return done
            k = e
        return r

    def _take_clean_segment(self, t: NDArray[np.int64], x: Array, lo: list[int], hi: list[int], bins: list[int],
                            gap_free: list[bool], k: int, e: int, out: list[Fed]) -> int | None:
        """Messages k .. e - 1 of a clean run (see :meth:`_take_clean_run`) whose intervals share
        one spike reference, all at once, with the same results to the bit and the same state
        after as :meth:`_take_clean` on each in turn: the spike test of all their samples in
        one call; the window's sums as the sequence of additions and subtractions the messages
        and their updates make, in the same order (a cumulative sum: each partial sum the same
        floating-point addition as the one at a time), every query of the updates read from it;
        the rings written once. Returns the first message not taken (a spike candidate), e when
        all were; None, with nothing changed, where the run is not the usual one (the
        estimator's first samples, a gap, a window recomputed exactly, rings too small): then
        one at a time."""
        bins_, main, spike = self._bins, self._main, self._spike_win
        if (self._first_bin is None or self._published_upto is None or self._last_time is None or bins_.ref is None
                or main.first is None):
            return None
        ref = self._spike_reference(bins[k])  # what _take_clean asks first (the same for the segment)
        a0 = lo[k]
        if ref is not None:
            bad = np.flatnonzero(self._is_outlier(x[a0:hi[e - 1]], ref))
            if bad.size:  # the messages before the first spike candidate
                first_bad = a0 + int(bad[0])
                j = k
                while hi[j] <= first_bad:
                    j += 1
                if j == k:
                    return k
                e = j
        a1 = hi[e - 1]
        total = a1 - a0
        limit = 2.0 * NS / self.rate_hz
        prev = self._last_time
        for j in range(k, e):  # each message continues its predecessor without a gap (the quick case)
            if not gap_free[j] or int(t[lo[j]]) - prev > limit:
                return None
            prev = int(t[hi[j] - 1])
        if total >= self._raw_t.size - self.window_ns / NS * self.rate_hz:
            return None  # the raw ring must keep every window's samples while the segment is stored at once
        # ---- the sequence, simulated: nothing changes until every step is known --------------
        lateness, cad, nb, size = round(self.quality.lateness_s * NS), self.cadence_ns, self.n_bins, bins_.size
        pub, first, queries, max_index = self._published_upto, main.first, main._queries, bins_.max_index
        deltas: list[Array] = []  # what the main window's sums add, in order (rows, and minus the intervals leaving)
        spike_rows: list[Array] = []
        queried: list[tuple[int, int, int, list[Array]]] = []  # (message, interval, deltas before, extras)
        touched: dict[int, tuple[int, Array]] = {}  # slot -> (interval, sums) as the segment leaves them

        def index_of(slot: int) -> int:
            got = touched.get(slot)
            return int(bins_.index[slot]) if got is None else got[0]

        def sums_of(slot: int) -> Array:
            got = touched.get(slot)
            return bins_.sums[slot] if got is None else got[1]

        def publish(j: int, tq: int) -> bool:  # _publish_until(tq), its queries recorded; False: exact needed
            nonlocal pub, first, queries
            last_closed = (tq - lateness) // cad - 1
            if last_closed <= pub:
                return True
            for b in range(max(pub + 1, last_closed - nb + 1), last_closed + 1):
                qf = b - nb + 1
                queries += 1
                if qf < first or qf - first > 8 or queries % main.exact_every == 0:
                    return False
                while first < qf:
                    slot = first % size
                    if index_of(slot) == first:
                        deltas.append(-sums_of(slot))
                    first += 1
                extras = [sums_of(ex % size) for ex in range(b + 1, max_index + 1) if index_of(ex % size) == ex]
                queried.append((j, b, len(deltas), extras))
            pub = last_closed
            return True

        for j in range(k, e):
            if not publish(j, int(t[lo[j]])):
                return None
            b = bins[j]
            row = bins_.row(x[lo[j]:hi[j]])
            slot = b % size
            base = sums_of(slot) if index_of(slot) == b else np.zeros(WIDTH)
            touched[slot] = (b, base + row)  # IntervalBins.add: sums[slot] += row
            max_index = max(max_index, b)
            if b >= first:
                deltas.append(row)
            if spike.first is not None and b >= spike.first:
                spike_rows.append(row)
            if not publish(j, int(t[hi[j] - 1])):
                return None
        # ---- the queries' values, all at once ---------------------------------------------------
        acc = np.cumsum(np.vstack([main.acc, *deltas]), axis=0)  # acc[i]: the sums after i steps
        if queried:
            q_acc = acc[[p for _, _, p, _ in queried]]
            for depth in range(max(len(ex) for *_, ex in queried)):  # the newer intervals, subtracted in order
                q_acc = q_acc - np.array([ex[depth] if len(ex) > depth else np.zeros(WIDTH) for *_, ex in queried])
            counts, mean, rot, var = window_statistics(q_acc, bins_.ref)
        # ---- the state after, as one at a time leaves it -----------------------------------------
        main.acc, main.first, main._queries = acc[-1].copy(), first, queries
        if spike_rows:
            spike.acc = np.cumsum(np.vstack([spike.acc, *spike_rows]), axis=0)[-1].copy()
        for slot, (b, sums) in touched.items():
            bins_.index[slot] = b
            bins_.sums[slot] = sums
        bins_.max_index = max_index
        ts, xs = t[a0:a1], x[a0:a1]
        if total <= self._seen.size:
            self._remember(ts)
        else:
            for j in range(k, e):
                self._remember(t[lo[j]:hi[j]])
        self._store_raw(ts, xs)
        self._same_run = 0
        self._last_value = (float(xs[-1, 0]), float(xs[-1, 1]), float(xs[-1, 2]))
        if ref is not None:
            self._outlier_run = 0
        self._late_run = 0
        self._last_time = int(ts[-1])
        self.accepted += total
        self._published_upto = pub
        # ---- the updates, in order, and each message's Fed --------------------------------------
        per_message: list[list[WindEstimate]] = [[] for _ in range(k, e)]
        for i, (j, b, _, _) in enumerate(queried):
            per_message[j - k].append(self._estimate_with(b, counts[i], mean[i], rot[i].copy(), var[i]))
        for j in range(k, e):
            out.append(Fed(per_message[j - k], np.zeros(hi[j] - lo[j], dtype=np.int8)))
        return e

    def _watch_clock(self, bad: NDArray[np.int8]) -> None:
        """After ``resync_s`` of samples all late (none accepted) the sensor's clock has jumped
        back: start the window afresh, so that the site recovers by itself."""
        if (bad == 0).any():
            self._late_run = 0
            return
        self._late_run += int(np.count_nonzero(bad == Reason.LATE))
        if self._late_run >= max(1.0, self.quality.resync_s * self.rate_hz):
            self.clock_resets += 1
            self._reset()
            self._reset_bin = None  # set by the next accepted sample (_after_accept)

    def _feed_sorted(self, batch: SampleBatch, idx, t, x, bins) -> NDArray[np.int8]:
        """The checks, in :class:`Reason`'s order, of a batch sorted by time (``idx`` its order,
        ``t`` (n,) ns, ``x`` (n, 3) m/s, ``bins`` (n,) interval indices); the accepted samples go
        into the window. Returns the verdicts (n,) in sorted order (0 = accepted)."""
        q = self.quality
        n = len(t)
        bad = np.zeros(n, dtype=np.int8)
        instrument_checks(batch, idx, x, q, bad)
        if self._published_upto is not None and bins[0] <= self._published_upto:
            mark(bad, bins <= self._published_upto, Reason.LATE)
        # duplicates: a time already taken, or repeated within the batch (sorted: equal neighbours)
        if self._last_time is not None and t[0] <= self._last_time:
            dup = np.isin(t, self._seen)
        else:  # all later than anything taken: only repeats within the batch can be duplicates
            dup = np.zeros(n, bool)
        if n > 1:
            rep = t[1:] == t[:-1]
            if rep.any():
                dup |= np.concatenate([[False], rep]) & (bad == 0)
        if dup.any():
            mark(bad, dup, Reason.DUPLICATE)
        good = np.flatnonzero(bad == 0) if bad.any() else np.arange(n)
        if good.size:
            xs = x[good]
            # each sample equal to the one before it (the first to the last one taken)
            same = np.empty(len(xs), bool)
            same[0] = self._last_value is not None and tuple(xs[0].tolist()) == self._last_value
            if len(xs) > 1:
                np.all(xs[1:] == xs[:-1], axis=1, out=same[1:])
            if same.any() or self._same_run:
                run = run_lengths(same, self._same_run)
                self._same_run = int(run[-1])
                stuck = run >= q.stuck_samples
                if stuck.any():
                    self.stuck_seen += int(stuck.sum())
                    self._stuck_last_ns = int(t[good[stuck][-1]])
                    bad[good[stuck]] = Reason.STUCK
                    good = good[~stuck]
            else:
                self._same_run = 0
            self._last_value = (float(xs[-1, 0]), float(xs[-1, 1]), float(xs[-1, 2]))
        if good.size:
            gb = bins[good]
            b_first, b_last = int(gb[0]), int(gb[-1])
            if b_first - b_first % SPIKE_REFRESH == b_last - b_last % SPIKE_REFRESH:
                # one reference for the whole block (the usual case)
                ref = self._spike_reference(b_first)
                if ref is None:
                    outl = np.zeros(good.size, bool)
                    checked = outl
                else:
                    outl = self._is_outlier(x[good], ref)
                    checked = np.ones(good.size, bool)
            else:
                outl = np.zeros(good.size, bool)
                checked = np.zeros(good.size, bool)
                for b in (gb[np.concatenate([[True], gb[1:] != gb[:-1]])]):
                    ref = self._spike_reference(int(b))
                    if ref is not None:
                        sel = gb == b
                        outl[sel] = self._is_outlier(x[good[sel]], ref)
                        checked[sel] = True
            if outl.any() or self._outlier_run:
                # runs of outliers among the checked samples; unchecked ones leave the run alone
                c_idx = np.flatnonzero(checked)
                orun = run_lengths(outl[c_idx], self._outlier_run)
                if c_idx.size:
                    self._outlier_run = int(orun[-1])
                spike = np.zeros(good.size, bool)
                spike[c_idx] = outl[c_idx] & (orun <= q.spike_max_consecutive)
                bad[good[spike]] = Reason.SPIKE
                good = good[~spike]
        if good.size != n:
            counts = np.bincount(bad, minlength=len(REASONS) + 1)
            for k, c in enumerate(counts[1:]):
                if c:
                    self.rejections[REASONS[k]] += int(c)
        if good.size == 0:
            return bad
        if good.size == n:
            ta, xa, ba = t, x, bins
        else:
            ta, xa, ba = t[good], x[good], bins[good]
        if ba[0] == ba[-1]:
            self._bins.add(int(ba[0]), xa)
        else:
            cuts = np.flatnonzero(np.diff(ba)) + 1
            for part_t, part_x in zip(np.split(ba, cuts), np.split(xa, cuts), strict=True):
                self._bins.add(int(part_t[0]), part_x)
        self._remember(ta)
        self._store_raw(ta, xa)
        self._after_accept(ta)
        return bad

    # ---- publication ----------------------------------------------------------------------
    def _publish_until(self, t: int) -> list[WindEstimate]:
        """Publish every boundary B (end of interval b) with B + lateness <= t."""
        return [self._estimate(b) for b in self._due(t)]

    def _due(self, t: int) -> range:
        """The intervals b whose update is due by event time t (ns): every boundary B (end of
        interval b) with B + lateness <= t not yet published, marked published."""
        if self._first_bin is None:
            return range(0)
        lateness = round(self.quality.lateness_s * NS)
        last_closed = (t - lateness) // self.cadence_ns - 1
        if self._published_upto is None:
            self._published_upto = self._first_bin - 1
        if last_closed <= self._published_upto:
            return range(0)
        # after a long silence publish at most one window of (empty) updates
        start = max(self._published_upto + 1, last_closed - self.n_bins + 1)
        self._published_upto = last_closed
        return range(start, last_closed + 1)

    def advance(self, time_ns: int) -> list[WindEstimate]:
        """Take any held samples and publish the updates due by event time ``time_ns`` (the end
        of a replay, a heartbeat)."""
        return self.flush(int(time_ns))

    def _window_raw(self, start_ns: int, end_ns: int) -> tuple[NDArray[np.int64], Array]:
        """The raw samples held with start_ns <= t < end_ns (ns): times (m,) and velocities
        (m, 3) m/s, in the order taken."""
        n = self._raw_len
        cap = self._raw_t.size
        a = (self._raw_head - n) % cap  # the oldest sample held; the ring in the order taken
        if a + n <= cap:  # not wrapped: one slice of each (views)
            t, x = self._raw_t[a:a + n], self._raw_x[a:a + n]
        else:
            t = np.concatenate([self._raw_t[a:], self._raw_t[:a + n - cap]])
            x = np.concatenate([self._raw_x[a:], self._raw_x[:a + n - cap]])
        sel = (t >= start_ns) & (t < end_ns)
        return t[sel], x[sel]

    def _estimate(self, last_bin: int) -> WindEstimate:
        """The update at the end of interval ``last_bin``: the window's sums queried, then
        :meth:`_estimate_from`."""
        return self._estimate_from(last_bin, *self._main.query(last_bin - self.n_bins + 1, last_bin))

    def _estimate_from(self, last_bin: int, n: int, mean: Array, scatter: Array) -> WindEstimate:
        """The update at the end of interval ``last_bin`` from its window's count ``n``, mean
        (3,) m/s and scatter about the mean (3, 3) (m/s)^2 (:meth:`RunningWindow.query`)."""
        if n < 3:
            return self._estimate_with(last_bin, n, mean, None, None)  # no data: nothing to rotate
        cov = scatter / (n - 1)
        r = rotation_to_mean_wind(mean)
        # variances along the rotated axes: diag(R C R^T), row by row
        var = ((r @ cov) * r).sum(axis=1).tolist()
        return self._estimate_with(last_bin, n, mean, r, var)

    def _estimate_with(self, last_bin: int, n: int, mean: Array, r: Array | None, var: list[float] | None
                       ) -> WindEstimate:
        """:meth:`_estimate_from` from the count, the mean (3,) m/s, the rotation to the mean
        wind ``r`` (3, 3) and the variances along its axes ``var`` (3 floats, (m/s)^2; neither
        read where n < 3: an update without data), however they were computed (window by window,
        or stacked by :func:`window_statistics`, the same operations)."""
        end_ns = (last_bin + 1) * self.cadence_ns
        start_ns = end_ns - self.window_ns
        expected = self.window_ns / NS * self.rate_hz
        availability = n / expected
        flags = []
        if availability < self.quality.min_availability:
            flags.append("low_availability")
        if availability > 1.05:  # more samples than the configured rate gives: say so, count it as full
            flags.append("rate_above_configured")
            availability = 1.0
        if self._stuck_last_ns is not None and self._stuck_last_ns >= start_ns:
            flags.append("stuck_sensor_seen")  # a stuck run within the window
        if self.outages and self.outages[-1][1] > start_ns:
            flags.append("gap")  # the window holds an outage of gap_s or more (estimator.outages)
        if self._reset_bin is not None and last_bin - self.n_bins < self._reset_bin:
            flags.append("clock_reset")  # the window began after the sensor's clock jumped back
        if n < 3 or r is None or var is None:
            return WindEstimate(
                site=self.site, time_ns=end_ns, start_ns=start_ns, mean_speed_m_s=math.nan, direction_deg=math.nan,
                sigma_u_m_s=math.nan, sigma_v_m_s=math.nan, sigma_w_m_s=None, turbulence_intensity=math.nan,
                count=n, availability=availability, integral_time_s=None, length_scale_u_m=None,
                length_scale_rel_uncertainty=None, sigma_u_rel_uncertainty=None, sufficient=False,
                flags=(*flags, "no_data"), mean_sensor_m_s=(math.nan,) * 3, tilt_deg=math.nan)
        mx, my, mz = mean.tolist()
        speed = math.sqrt(mx * mx + my * my + mz * mz)
        su, sv = math.sqrt(max(var[0], 0.0)), math.sqrt(max(var[1], 0.0))
        sw = None if self._horizontal_only else math.sqrt(max(var[2], 0.0))
        tilt = math.degrees(math.atan2(mz, math.hypot(mx, my)))
        every, phase = self.scale_every_ns, self.scale_phase_ns
        if self._scale_at is None or (end_ns - phase) // every != (self._scale_at - phase) // every:
            self._scale = integral_scale(*self._window_raw(start_ns, end_ns), r, speed, self.rate_hz,
                                         self.window_ns / NS)
            self._scale_at = end_ns
        t_int, l_u, l_unc = self._scale
        sig_unc = math.sqrt(t_int / (2.0 * self.window_ns / NS)) if t_int else None
        if speed < 0.5:
            flags.append("calm")
        sufficient = availability >= self.quality.min_availability and speed > 0
        direction = (self.heading_deg - math.degrees(math.atan2(my, mx)) + 180.0) % 360.0  # as direction_from_deg
        return WindEstimate(
            site=self.site, time_ns=end_ns, start_ns=start_ns, mean_speed_m_s=speed, direction_deg=direction,
            sigma_u_m_s=su, sigma_v_m_s=sv, sigma_w_m_s=sw, turbulence_intensity=su / speed if speed > 0 else math.nan,
            count=n, availability=availability, integral_time_s=t_int, length_scale_u_m=l_u,
            length_scale_rel_uncertainty=l_unc, sigma_u_rel_uncertainty=sig_unc, sufficient=sufficient,
            flags=tuple(flags), mean_sensor_m_s=(mx, my, mz), tilt_deg=tilt)
