"""Wind samples from sonic (or cup-and-vane) anemometers and the streaming wind estimator.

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
import zlib
from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.fft
from numpy.typing import NDArray

from moorwatch.model.errors import AnalysisInputError

Array = NDArray[np.float64]
NS = 1_000_000_000
#: the spike test's reference statistics are renewed every this many intervals
SPIKE_REFRESH = 5
#: rejection reasons, in the order the checks run
REASONS = ("non_finite", "out_of_range", "sensor_invalid", "diagnostic", "temperature", "late", "duplicate",
           "stuck", "spike")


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
    u, v, w = mean.tolist()
    h = math.hypot(u, v)
    m = math.sqrt(h * h + w * w)
    ct, st = (u / h, v / h) if h > 0 else (1.0, 0.0)
    cp, sp = (h / m, w / m) if m > 0 else (1.0, 0.0)
    return np.array([[cp * ct, cp * st, sp], [-st, ct, 0.0], [-sp * ct, -sp * st, cp]])


def direction_from_deg(mean: Array, heading_deg: float) -> float:
    """The direction the mean wind comes from, degrees clockwise from north, for a sensor whose
    +x points to ``heading_deg``: the air goes toward heading - atan2(v, u)."""
    toward = heading_deg - math.degrees(math.atan2(float(mean[1]), float(mean[0])))
    return (toward + 180.0) % 360.0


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


class WindEstimate(NamedTuple):
    """The wind over the window [start_ns, end_ns); ``time_ns`` = end_ns, the update time.

    ``mean_speed_m_s``: the streamwise mean |mean vector| (double rotation); direction the wind
    comes from (deg, clockwise from north); sigmas in the mean-wind frame; turbulence
    intensity sigma_u/U; ``count`` accepted samples; ``availability`` = count / (window x rate);
    integral time (s) and length (m, Taylor: L = U T) scales of u with relative uncertainty;
    ``sigma_u_rel_uncertainty`` = sqrt(T/(2 W)) from the effective number of independent samples;
    ``sufficient``: enough data to act on; ``flags``: the quality flags raised. Immutable (a
    named tuple: one is made every second per site, and its construction is cheap)."""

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


class _Bins:
    """Per-cadence-interval sums in a ring of arrays: count, sum of (x - ref) (3,) and sum of
    (x - ref)(x - ref)^T (3, 3), with ``ref`` a fixed reference velocity (the first sample)
    so that the window's covariance S2/n - d d^T loses no digits to a large mean wind."""

    def __init__(self, size: int):
        self.size = size
        self.index = np.full(size, -(2**62), dtype=np.int64)  # which interval each slot holds
        self.n = np.zeros(size)
        self.s1 = np.zeros((size, 3))
        self.s2 = np.zeros((size, 3, 3))
        self.ref: Array | None = None
        self.max_index = -(2**62)
        self.windows: list[_Running] = []

    def _slot(self, b: int) -> int:
        k = b % self.size
        if self.index[k] != b:
            self.index[k] = b
            self.n[k] = 0.0
            self.s1[k] = 0.0
            self.s2[k] = 0.0
        return k

    def add(self, b: int, xs: Array) -> None:
        """Add samples xs (m, 3) of interval b (and to every running window that holds b)."""
        if self.ref is None:
            self.ref = xs[0].copy()
        k = self._slot(b)
        d = xs - self.ref
        m, s1, s2 = float(xs.shape[0]), d.sum(axis=0), d.T @ d
        self.n[k] += m
        self.s1[k] += s1
        self.s2[k] += s2
        self.max_index = max(self.max_index, b)
        for win in self.windows:
            if win.first is not None and b >= win.first:
                win.n += m
                win.s1 += s1
                win.s2 += s2


class _Running:
    """Running sums over intervals [first, newest] of a :class:`_Bins`, so that a window costs
    O(1) per update: intervals are added as their samples arrive and subtracted as they leave.
    Every ``exact_every`` queries the sums are recomputed from the bins (no drift)."""

    def __init__(self, bins: _Bins, exact_every: int = 600):
        self.bins = bins
        self.first: int | None = None
        self.n = 0.0
        self.s1 = np.zeros(3)
        self.s2 = np.zeros((3, 3))
        self.exact_every = exact_every
        self._queries = 0
        bins.windows.append(self)

    def _exact(self, first: int) -> None:
        b = self.bins
        sel = (b.index >= first).astype(float)
        self.first = first
        self.n = float(sel @ b.n)
        self.s1 = sel @ b.s1
        self.s2 = (sel @ b.s2.reshape(b.size, 9)).reshape(3, 3)

    def query(self, first: int, last: int) -> tuple[int, Array, Array]:
        """(count, mean (3,), scatter about the mean (3, 3)) of intervals first..last."""
        b = self.bins
        self._queries += 1
        if self.first is None or first < self.first or first - self.first > 8 or self._queries % self.exact_every == 0:
            self._exact(first)
        while self.first < first:
            k = self.first % b.size
            if b.index[k] == self.first:
                self.n -= b.n[k]
                self.s1 = self.s1 - b.s1[k]
                self.s2 = self.s2 - b.s2[k]
            self.first += 1
        n, s1, s2 = self.n, self.s1, self.s2
        for extra in range(last + 1, b.max_index + 1):  # intervals newer than the window
            k = extra % b.size
            if b.index[k] == extra:
                n, s1, s2 = n - b.n[k], s1 - b.s1[k], s2 - b.s2[k]
        if n <= 0 or b.ref is None:
            return 0, np.zeros(3), np.zeros((3, 3))
        dm = s1 / n
        return int(round(n)), b.ref + dm, s2 - n * np.outer(dm, dm)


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
    sensor_invalid (the validity flag), diagnostic (non-zero vendor word), temperature, late,
    duplicate (a time already taken), stuck (the same three values ``stuck_samples`` times in a
    row), spike (a Mahalanobis distance beyond ``spike_sigmas`` from the previous
    ``spike_window_s`` of accepted data, after Vickers and Mahrt 1997; a run longer than
    ``spike_max_consecutive`` is a real change and is accepted). :meth:`feed` (batches,
    vectorised) and :meth:`feed_one` (one sample) apply the same rules and give the same result.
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
        self._bins = _Bins(self.n_bins + self.spike_bins + 4)
        self._main = _Running(self._bins)
        self._spike_win = _Running(self._bins)
        self.rejections: Counter[str] = Counter()
        self.accepted = 0
        self.gaps = 0
        self._published_upto: int | None = None  # last published interval index
        self._first_bin: int | None = None
        self._last_time: int | None = None
        raw_cap = int(math.ceil(window_s * rate_hz * 1.5)) + 16
        self._raw_t = np.zeros(raw_cap, dtype=np.int64)
        self._raw_x = np.zeros((raw_cap, 3))
        self._raw_head = 0  # next write position (ring)
        self._raw_len = 0
        self._seen = np.full(max(64, int(8 * rate_hz * max(cadence_s, 1.0))), -1, dtype=np.int64)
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
        self.last_verdicts = np.zeros(0, dtype=np.int8)
        self._scale: tuple[float | None, float | None, float | None] = (None, None, None)
        self._scale_at: int | None = None
        self.stuck_seen = 0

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
                self._spike_ref = (key, mean, _inverse_3x3(cov))
        _, mean, icov = self._spike_ref
        return None if mean is None else (mean, icov)

    def _is_outlier(self, x: Array, ref: tuple[Array, Array]) -> NDArray[np.bool_]:
        mean, icov = ref
        d = np.atleast_2d(x) - mean
        return ((d @ icov) * d).sum(axis=1) > self.quality.spike_sigmas**2

    def _remember(self, times: NDArray[np.int64]) -> None:
        times = times[-self._seen.size:]
        pos = (self._seen_head + np.arange(len(times))) % self._seen.size
        self._seen[pos] = times
        self._seen_head = (self._seen_head + len(times)) % self._seen.size

    def _store_raw(self, times: NDArray[np.int64], xs: Array) -> None:
        cap = self._raw_t.size
        m = len(times)
        if m >= cap:
            times, xs, m = times[-cap:], xs[-cap:], cap
        pos = (self._raw_head + np.arange(m)) % cap
        self._raw_t[pos] = times
        self._raw_x[pos] = xs
        self._raw_head = (self._raw_head + m) % cap
        self._raw_len = min(cap, self._raw_len + m)

    def _after_accept(self, times: NDArray[np.int64]) -> None:
        if self._first_bin is None:
            self._first_bin = int(times[0]) // self.cadence_ns
        prev = self._last_time
        limit = 2.0 * NS / self.rate_hz
        first = int(times[0])
        if prev is not None and first - prev > limit:
            self.gaps += 1
        if len(times) > 1:
            self.gaps += int(np.count_nonzero((times[1:] - times[:-1]) > limit))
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
            out = self.feed(batch)
        if until_ns is not None:
            out.extend(self._publish_until(int(until_ns)))
        return out

    # ---- batches ------------------------------------------------------------------------
    def feed(self, batch: SampleBatch) -> list[WindEstimate]:
        """Take a batch (in any order; it is sorted by time first); returns the estimates it
        caused to be published. Equivalent to :meth:`feed_one` on each sample in time order:
        within a sorted batch no sample can be late for an update its own batch triggers, and
        the spike reference of an interval ends one interval earlier."""
        n = len(batch)
        if n == 0:
            return []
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
        out = self._publish_until(int(t[0]))
        bad = self._feed_sorted(batch, order, t, x, t // self.cadence_ns)
        if in_order:
            self.last_verdicts = bad
        else:
            verdict = np.empty(n, dtype=np.int8)
            verdict[order] = bad
            self.last_verdicts = verdict
        out.extend(self._publish_until(int(t[-1])))
        return out

    def verdicts(self) -> list[str]:
        """Per sample of the last :meth:`feed`, in its input order: '' for accepted, else the
        rejection reason."""
        return ["" if k == 0 else REASONS[k - 1] for k in self.last_verdicts.tolist()]

    def _feed_sorted(self, batch: SampleBatch, idx, t, x, bins) -> NDArray[np.int8]:
        q = self.quality
        n = len(t)
        bad = np.zeros(n, dtype=np.int8)  # 0 = good, else the index of the reason + 1
        reasons = REASONS

        def mark(mask, k):
            bad[mask & (bad == 0)] = k + 1

        # one cheap test for the usual clean block: |x| <= limit is False for NaN too
        with np.errstate(invalid="ignore"):
            clean = bool((np.abs(x).max(axis=1) <= q.max_component_m_s).all())
        if clean and batch.valid is not None:
            clean = bool(batch.valid[idx].all())
        if clean and batch.diagnostic is not None:
            clean = not batch.diagnostic[idx].any()
        if clean and batch.temperature_k is not None:
            tk = batch.temperature_k[idx]
            clean = bool(((tk >= q.min_temperature_k) & (tk <= q.max_temperature_k)).all())
        if not clean:
            finite = np.isfinite(x).all(axis=1)
            if not finite.all():
                mark(~finite, 0)
            with np.errstate(invalid="ignore"):
                big = (np.abs(x) > q.max_component_m_s).any(axis=1)
            if big.any():
                mark(big, 1)
            if batch.valid is not None:
                v = batch.valid[idx]
                if not v.all():
                    mark(~v.astype(bool), 2)
            if batch.diagnostic is not None:
                dg = batch.diagnostic[idx] != 0
                if dg.any():
                    mark(dg, 3)
            if batch.temperature_k is not None:
                tk = batch.temperature_k[idx]
                with np.errstate(invalid="ignore"):
                    badt = ~((tk >= q.min_temperature_k) & (tk <= q.max_temperature_k))
                if badt.any():
                    mark(badt, 4)
        if self._published_upto is not None and bins[0] <= self._published_upto:
            mark(bins <= self._published_upto, 5)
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
            mark(dup, 6)
        good = np.flatnonzero(bad == 0)
        if good.size:
            xs = x[good]
            prev = np.array(self._last_value if self._last_value is not None else (np.nan,) * 3)
            same = np.all(xs == np.vstack([prev, xs[:-1]]), axis=1)
            if same.any() or self._same_run:
                run = _run_lengths(same, self._same_run)
                self._same_run = int(run[-1])
                stuck = run >= q.stuck_samples
                if stuck.any():
                    self.stuck_seen += int(stuck.sum())
                    bad[good[stuck]] = 8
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
                orun = _run_lengths(outl[c_idx], self._outlier_run)
                if c_idx.size:
                    self._outlier_run = int(orun[-1])
                spike = np.zeros(good.size, bool)
                spike[c_idx] = outl[c_idx] & (orun <= q.spike_max_consecutive)
                bad[good[spike]] = 9
                good = good[~spike]
        if good.size != n:
            counts = np.bincount(bad, minlength=len(reasons) + 1)
            for k, c in enumerate(counts[1:]):
                if c:
                    self.rejections[reasons[k]] += int(c)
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
        if self._first_bin is None:
            return []
        lateness = round(self.quality.lateness_s * NS)
        last_closed = (t - lateness) // self.cadence_ns - 1
        if self._published_upto is None:
            self._published_upto = self._first_bin - 1
        if last_closed <= self._published_upto:
            return []
        # after a long silence publish at most one window of (empty) updates
        start = max(self._published_upto + 1, last_closed - self.n_bins + 1)
        out = [self._estimate(b) for b in range(start, last_closed + 1)]
        self._published_upto = last_closed
        return out

    def advance(self, time_ns: int) -> list[WindEstimate]:
        """Take any held samples and publish the updates due by event time ``time_ns`` (the end
        of a replay, a heartbeat)."""
        return self.flush(int(time_ns))

    def _window_raw(self, start_ns: int, end_ns: int) -> tuple[NDArray[np.int64], Array]:
        n = self._raw_len
        cap = self._raw_t.size
        pos = (self._raw_head - n + np.arange(n)) % cap
        t = self._raw_t[pos]
        sel = (t >= start_ns) & (t < end_ns)
        return t[sel], self._raw_x[pos][sel]

    def _estimate(self, last_bin: int) -> WindEstimate:
        end_ns = (last_bin + 1) * self.cadence_ns
        start_ns = end_ns - self.window_ns
        n, mean, scatter = self._main.query(last_bin - self.n_bins + 1, last_bin)
        expected = self.window_ns / NS * self.rate_hz
        availability = n / expected
        flags = []
        if availability < self.quality.min_availability:
            flags.append("low_availability")
        if self.stuck_seen:
            flags.append("stuck_sensor_seen")
        if n < 3:
            return WindEstimate(self.site, end_ns, start_ns, math.nan, math.nan, math.nan, math.nan, None,
                                math.nan, n, availability, None, None, None, None, False,
                                tuple([*flags, "no_data"]), (math.nan,) * 3, math.nan)
        cov = scatter / (n - 1)
        r = rotation_to_mean_wind(mean)
        # variances along the rotated axes: diag(R C R^T), row by row
        var = ((r @ cov) * r).sum(axis=1).tolist()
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
        return WindEstimate(self.site, end_ns, start_ns, speed, direction, su, sv, sw,
                            su / speed if speed > 0 else math.nan, n, availability, t_int, l_u, l_unc, sig_unc,
                            sufficient, tuple(flags), (mx, my, mz), tilt)


def _inverse_3x3(a: Array) -> Array:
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


def _run_lengths(flags: NDArray[np.bool_], carry: int) -> NDArray[np.int64]:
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


def integral_scale(t: NDArray[np.int64], xyz: Array, rotation: Array, speed_m_s: float, rate_hz: float,
                   window_s: float) -> tuple[float | None, float | None, float | None]:
    """Integral time scale (s) of the streamwise fluctuation, its length scale U T (m, Taylor's
    hypothesis) and an approximate relative uncertainty.

    T = integral of the autocorrelation up to its first zero crossing, on a uniform grid at the
    nominal rate (gaps left empty and excluded pair by pair). Uncertainty ~ sqrt(2 T0 / W), T0
    the integration limit, W the record length: the random error of an average over W of a
    process with correlation time T0 (in the style of Lenschow, Mann and Kristensen 1994)."""
    if len(t) < 64 or speed_m_s <= 0:
        return (None, None, None)
    dt_ns = NS / rate_hz
    idx = np.round((t - t.min()) / dt_ns).astype(np.int64)
    m = int(idx.max()) + 1
    us = xyz @ rotation[0]
    x = np.zeros(m)
    have = np.zeros(m)
    x[idx] = us
    have[idx] = 1.0
    x -= (x * have).sum() / have.sum() * have
    maxlag = m // 2
    nfft = scipy.fft.next_fast_len(m + maxlag, real=True)  # no wrap-around up to maxlag
    fx = scipy.fft.rfft(x, nfft)
    num = scipy.fft.irfft(fx * np.conj(fx), nfft)[:maxlag]
    if len(t) == m:  # no gaps: the number of pairs at lag k is m - k
        pairs = m - np.arange(maxlag, dtype=float)
    else:
        fh = scipy.fft.rfft(have, nfft)
        pairs = scipy.fft.irfft(fh * np.conj(fh), nfft)[:maxlag]
    acf = num / np.maximum(pairs, 1.0)
    acf = acf / acf[0]
    below = np.flatnonzero(acf <= 0.0)
    if below.size == 0:
        return (None, None, None)
    k0 = int(below[0])
    t_int = float(np.trapezoid(acf[: k0 + 1], dx=1.0 / rate_hz))
    if t_int <= 0:
        return (None, None, None)
    unc = math.sqrt(2.0 * (k0 / rate_hz) / window_s)
    return (t_int, t_int * speed_m_s, unc)


def batch_statistics(time_ns: NDArray[np.int64], xyz: Array, start_ns: int, end_ns: int, heading_deg: float = 0.0):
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
