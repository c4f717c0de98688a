"""One message of each of many sites at once: :func:`feed_sites`, the estimators' first step of
a service's round (a synchronised burst is one message from every site) with the checks and
sums of the usual message taken as arrays across the sites."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from moorwatch.model.timebase import NS
from moorwatch.model.wind.estimator import Fed, WindEstimator, window_statistics
from moorwatch.model.wind.samples import SampleBatch
from moorwatch.model.wind.window import WIDTH

#: the latest sample time an int64 holds (ns): no 'future' check, or a limit beyond it
_NO_LIMIT = 2**63 - 1


def feed_sites(estimators: Sequence[WindEstimator], batches: Sequence[SampleBatch],
               received_ns: Sequence[int | None]) -> list[Fed | BaseException]:
    """``[e.feed(b, r) for e, b, r in zip(estimators, batches, received_ns)]`` for distinct
    estimators (one message each), the same Feds to the bit and the estimators left in the
    same state; for a message whose estimator raised, the exception instead of its Fed (the
    others are not affected).

    The messages of at least two sites with the same number of samples and the same optional
    fields are checked together for what :meth:`WindEstimator.feed`'s short way asks of a
    message (each site's own limits: in time order within one interval, no sample out of
    range, flagged by the sensor, equal to its neighbour or from the future; then, per site,
    after everything its estimator took; then the spike test against each site's reference),
    and the window sums of the ones that pass (count, sum of x - ref, sum of (x - ref)(x -
    ref)^T, m/s and (m/s)^2 about each window's reference velocity) are one stacked product:
    the same operations per site as one site's :meth:`moorwatch.model.wind.window.IntervalBins.row`
    (tests/test_feed_blocks.py compares them bit for bit). Each site's state changes, updates and
    estimates then follow in turn, as :meth:`WindEstimator.feed` makes them; every other
    message goes through :meth:`WindEstimator.feed` itself."""
    m = len(estimators)
    if not (len(batches) == len(received_ns) == m):
        raise ValueError(f"feed_sites: {m} estimators, {len(batches)} batches and {len(received_ns)} receive "
                         "times: expected one of each per site")
    out: list[Fed | BaseException | None] = [None] * m
    groups: dict[tuple, list[int]] = {}
    for i, b in enumerate(batches):
        n = len(b)
        if n and not b.horizontal_only and estimators[i]._bins.ref is not None:
            key = (n, b.temperature_k is not None, b.diagnostic is not None, b.valid is not None)
            groups.setdefault(key, []).append(i)
    for idx in groups.values():
        if len(idx) > 1:
            try:
                _feed_group([estimators[i] for i in idx], [batches[i] for i in idx], [received_ns[i] for i in idx],
                            idx, out)
            except Exception:  # noqa: BLE001 - a fault of the stacked checks: those not taken go one by one
                pass
    for i in range(m):
        if out[i] is None:
            try:
                out[i] = estimators[i].feed(batches[i], received_ns[i])
            except Exception as exc:  # noqa: BLE001 - this message's result; the others go on
                out[i] = exc
    return out  # type: ignore[return-value]


def _feed_group(ests: list[WindEstimator], batches: list[SampleBatch], rec: list[int | None], idx: list[int],
                out: list) -> None:
    """:func:`feed_sites` for messages of one shape (``idx``: their places in ``out``): the
    Fed (or exception) of every message that takes the short way written to ``out``; the rest
    left None, their estimators unchanged but for the spike references asked of them (kept
    by the estimator, as its own :meth:`WindEstimator.feed` would ask them first)."""
    s, n = len(ests), len(batches[0])
    t = np.array([b.time_ns for b in batches], dtype=np.int64)  # (s, n) ns
    x = np.empty((s, n, 3))  # (s, n, 3) m/s, sensor frame
    x[:, :, 0] = [b.u_m_s for b in batches]
    x[:, :, 1] = [b.v_m_s for b in batches]
    x[:, :, 2] = [b.w_m_s for b in batches]
    qs = [e.quality for e in ests]
    cad = np.array([e.cadence_ns for e in ests], dtype=np.int64)
    b0 = t[:, 0] // cad
    ok = (t[:, -1] // cad) == b0  # one interval
    limit = np.array([_NO_LIMIT if r is None or not math.isfinite(q.max_future_s)
                      else min(r + round(q.max_future_s * NS), _NO_LIMIT) for r, q in zip(rec, qs, strict=True)],
                     dtype=np.int64)
    ok &= t[:, -1] <= limit
    # the checks that need no history (moorwatch.model.wind.quality.instrument_clean, per site)
    with np.errstate(invalid="ignore"):
        ok &= np.abs(x).max(axis=(1, 2)) <= np.array([q.max_component_m_s for q in qs])
        if batches[0].valid is not None:
            ok &= np.array([b.valid for b in batches], dtype=bool).all(axis=1)
        if batches[0].diagnostic is not None:
            ok &= ~np.array([b.diagnostic for b in batches]).any(axis=1)
        if batches[0].temperature_k is not None:
            tk = np.array([b.temperature_k for b in batches], dtype=float)
            ok &= (tk.min(axis=1) >= np.array([q.min_temperature_k for q in qs])) & (
                tk.max(axis=1) <= np.array([q.max_temperature_k for q in qs]))
    gap_free = np.ones(s, bool)
    if n > 1:
        steps = t[:, 1:] - t[:, :-1]
        ok &= (steps.min(axis=1) > 0) & ~(x[:, 1:] == x[:, :-1]).all(axis=2).any(axis=1)
        gap_free = steps.max(axis=1) <= 2.0 * NS / np.array([e.rate_hz for e in ests])
    # per site, its state: after everything taken, then its spike reference
    take: list[int] = []
    refs: list[tuple] = []
    for j in np.flatnonzero(ok).tolist():
        e, b = ests[j], int(b0[j])
        try:
            if e._may_start(int(t[j, 0]), x[j, 0], b):
                refs.append(e._spike_reference(b))
                take.append(j)
        except Exception as exc:  # noqa: BLE001 - as in feed_sites
            out[idx[j]] = exc
    if not take:
        return
    tested = [j for j, r in zip(take, refs, strict=True) if r is not None]
    spiky: set[int] = set()
    if tested:
        sel = np.array(tested)
        mean = np.array([r[0] for r in refs if r is not None])  # (k, 3)
        icov = np.array([r[1] for r in refs if r is not None])  # (k, 3, 3)
        sig2 = np.array([ests[j].quality.spike_sigmas**2 for j in tested])  # as Python squares it there
        # moorwatch.model.wind.quality.mahalanobis_outliers, the same operations per sample
        d = x[sel] - mean[:, None, :]
        e = d[:, :, :1] * icov[:, None, 0] + d[:, :, 1:2] * icov[:, None, 1] + d[:, :, 2:3] * icov[:, None, 2]
        bad = ((e * d).sum(axis=2) > sig2[:, None]).any(axis=1)
        spiky = {tested[k] for k in np.flatnonzero(bad).tolist()}  # feed's long way
    take = [j for j in take if j not in spiky]
    if not take:
        return
    sel = np.array(take)
    # IntervalBins.row of each message, stacked (the same operations as site by site)
    d = x[sel] - np.array([ests[j]._bins.ref for j in take])[:, None, :]
    rows = np.empty((len(take), WIDTH))
    rows[:, 0] = n
    rows[:, 1:4] = d.sum(axis=1)
    rows[:, 4:] = np.matmul(d.transpose(0, 2, 1), d).reshape(-1, 9)
    # each site's state, then the windows of the updates its last sample made due
    tested_set = set(tested)
    gf = gap_free.tolist()
    heads: dict[int, tuple[list, int]] = {}
    due: list[tuple[int, int, np.ndarray]] = []  # (site, interval, the window's sums)
    for k, j in enumerate(take):
        e = ests[j]
        try:
            heads[j] = e._accept_clean(t[j], x[j], int(b0[j]), gf[j], j in tested_set, rows[k])
            for b in e._due(int(t[j, -1])):
                due.append((j, b, e._main.totals(b - e.n_bins + 1, b)))
        except Exception as exc:  # noqa: BLE001 - as in feed_sites
            heads.pop(j, None)
            out[idx[j]] = exc
    try:
        estimates = _estimates(ests, due)
    except Exception as exc:  # noqa: BLE001 - their states have moved: each such message's result
        estimates = dict.fromkeys(heads, exc)
    for j, (head, seen) in heads.items():
        if isinstance(estimates.get(j), BaseException):
            out[idx[j]] = estimates[j]
        else:
            out[idx[j]] = Fed(head + estimates.get(j, []), np.zeros(n, dtype=np.int8), ests[j]._new_outages(seen))


def _estimates(ests: list[WindEstimator], due: list[tuple[int, int, np.ndarray]]) -> dict[int, list | BaseException]:
    """The updates ``due`` (site, interval, the window's sums (WIDTH,) from
    :meth:`RunningWindow.totals`), in order, by site: the moments, the rotation to the mean
    wind and the variances along its axes of all of them as stacked arrays (the operations of
    :meth:`RunningWindow.moments` and :meth:`WindEstimator._estimate_from`, element by element
    and one matrix product per window), then each site's :meth:`WindEstimator._estimate_with`;
    a site's exception instead of its list where one was raised."""
    got: dict[int, list | BaseException] = {}
    if not due:
        return got
    refs = np.array([ests[j]._bins.ref for j, _, _ in due])  # (k, 3) m/s
    counts, mean, rot, var = window_statistics(np.array([a for _, _, a in due]), refs)
    for i, (j, b, _) in enumerate(due):
        mine = got.setdefault(j, [])
        if isinstance(mine, BaseException):
            continue
        try:
            mine.append(ests[j]._estimate_with(b, counts[i], mean[i], rot[i].copy(), var[i]))
        except Exception as exc:  # noqa: BLE001 - as in feed_sites
            got[j] = exc
    return got
