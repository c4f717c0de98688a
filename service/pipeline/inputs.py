"""A wind message's valid samples as the pipeline takes them (:class:`SiteInput`), their arrays
for the estimator, and the pipeline's first step over a batch of them
(:func:`estimate_inputs`): what the monitor runs, and the replay's front process too
(:mod:`moorwatch.replay.front`), which needs nothing of the loads' numerics."""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from moorwatch.model.wind import Fed, SampleBatch, WindEstimator
from moorwatch.model.wind.sites import feed_sites
from moorwatch.service.pipeline.protocol import EncodedSamples, SonicSample, WireSamples

_TIME_NS = operator.attrgetter("time_ns")
_FIELDS = operator.attrgetter("time_ns", "u_m_s", "v_m_s", "w_m_s", "temperature_k", "diagnostic", "valid")


def to_batch(samples: Sequence[SonicSample]) -> SampleBatch:
    """Valid wire samples as the estimator's :class:`moorwatch.model.wind.SampleBatch`."""
    if not samples:
        return SampleBatch.of([], [], [], [])
    return _batch_of(_columns(_plain(samples)))


def _plain(samples: Sequence[SonicSample]) -> Sequence:
    """Objects with the samples' fields as attributes: the decoded structs of
    :class:`WireSamples` (no SonicSample made), else the samples themselves."""
    return samples.raw if isinstance(samples, WireSamples) else samples


def _columns(samples: Sequence) -> tuple[tuple, ...]:
    """The seven fields of every sample (n > 0; SonicSample objects or the structs of
    :func:`_plain`), a tuple per field, in one pass (attrgetter and zip in C, no per-sample
    tuple built in Python)."""
    return tuple(zip(*map(_FIELDS, samples), strict=True))


def _batch_of(columns: tuple[tuple, ...]) -> SampleBatch:
    """:func:`_columns` as a SampleBatch, each column straight into its array (the same values
    as field by field): a missing temperature NaN, diagnostic word 0 and validity flag True
    where some sample has the field, the array None where none has it."""
    t, u, v, w, temp_l, diag_l, valid_l = columns
    n = len(t)
    temp = diag = valid = None
    if temp_l.count(None) != n:  # a vendor's optional fields, where given
        temp = np.array([np.nan if x is None else x for x in temp_l], dtype=float)
    if diag_l.count(None) != n:
        diag = np.array([0 if x is None else x for x in diag_l], dtype=np.int64)
    if valid_l.count(None) != n:
        valid = np.array([True if x is None else x for x in valid_l], dtype=bool)
    return SampleBatch(np.array(t, dtype=np.int64), np.array(u, dtype=float), np.array(v, dtype=float),
                       np.array(w, dtype=float), temp, diag, valid)


def to_blocks(messages: list[Sequence[SonicSample]]) -> tuple[SampleBatch, list[int]] | None:
    """Several messages' valid wire samples as one :class:`moorwatch.model.wind.SampleBatch`
    and the bounds of each message in it (message k: samples ``bounds[k]:bounds[k + 1]``), for
    :meth:`moorwatch.model.wind.WindEstimator.feed_blocks`, with what :func:`to_batch` gives
    each message: a missing diagnostic word is 0 and a missing validity flag True there too. A
    missing temperature is NaN there, but only within a message that has one, and NaN fails the
    temperature check: where some samples have a temperature and some do not, None (each
    message through :func:`to_batch`)."""
    flat = [s for msg in messages for s in _plain(msg)]
    if not flat:
        return None
    columns = _columns(flat)
    if 0 < columns[4].count(None) < len(flat):  # some samples with a temperature, some without
        return None
    bounds = [0]
    for msg in messages:
        bounds.append(bounds[-1] + len(msg))
    return _batch_of(columns), bounds


class SiteInput(NamedTuple):
    """One message's valid samples for a site (a list, or from the replay's front process
    :class:`EncodedSamples`): ``recv_ns`` its receive time (wall clock, ns); ``payload`` the
    message as received, logged with an internal error (optional)."""

    site: str
    samples: Sequence[SonicSample]
    recv_ns: int
    payload: bytes | None = None


def estimate_inputs(estimators: dict[str, WindEstimator], inputs: list[SiteInput]) -> list[Fed | BaseException | None]:
    """Step 1 for inputs in the order received: each site's inputs, in order, through its
    estimator, together where they are more than one
    (:meth:`moorwatch.model.wind.WindEstimator.feed_blocks`, the same to the bit as one by one),
    and the sites with one input each together too
    (:func:`moorwatch.model.wind.sites.feed_sites`, the same to the bit as site by site).
    Per input: its :class:`Fed`; None for a site without an estimator; or the exception an
    unexpected error raised in it (the site's inputs after it are then taken one at a time).
    No sinks, no counts: the monitor runs it, and so does the replay's front process
    (:mod:`moorwatch.replay.front`)."""
    out: list[Fed | BaseException | None] = [None] * len(inputs)
    by_site: dict[str, list[int]] = {}
    for i, inp in enumerate(inputs):
        if inp.site in estimators:
            by_site.setdefault(inp.site, []).append(i)
    singles = [idx[0] for idx in by_site.values() if len(idx) == 1]
    if len(singles) > 1:  # one message from each of several sites (a synchronised burst): together
        batches: list[SampleBatch] = []
        for i in singles:
            try:
                batches.append(to_batch(inputs[i].samples))
            except Exception as exc:  # noqa: BLE001 - as below
                out[i] = exc
        singles = [i for i in singles if out[i] is None]
        fed = feed_sites([estimators[inputs[i].site] for i in singles], batches, [inputs[i].recv_ns for i in singles])
        for i, f in zip(singles, fed, strict=True):
            out[i] = f
        by_site = {s: idx for s, idx in by_site.items() if len(idx) > 1}
    for site, idx in by_site.items():
        est = estimators[site]
        mine = [inputs[i] for i in idx]
        done: list = []
        blocks = to_blocks([inp.samples for inp in mine]) if len(mine) > 1 else None
        if blocks is not None:
            try:
                est.feed_blocks(blocks[0], blocks[1], [inp.recv_ns for inp in mine], done)
            except Exception as exc:  # noqa: BLE001 - the input's result: logged and counted by the monitor
                done.append(exc)
        for k, fed in enumerate(done):
            out[idx[k]] = fed
        for k in range(len(done), len(mine)):
            try:
                out[idx[k]] = est.feed(to_batch(mine[k].samples), mine[k].recv_ns)
            except Exception as exc:  # noqa: BLE001 - as above
                out[idx[k]] = exc
    return out


def accepted_span(samples: Sequence[SonicSample], verdicts: Sequence[str]) -> tuple[int, int] | None:
    """The earliest and latest time (ns) of the samples whose verdict is '' (accepted); None
    when there is none."""
    if isinstance(samples, EncodedSamples):  # every one accepted (how it is made)
        return samples.span
    if any(verdicts):
        times = [s.time_ns for s, v in zip(_plain(samples), verdicts, strict=True) if not v]
        if not times:
            return None
    else:
        if not samples:
            return None
        times = list(map(_TIME_NS, _plain(samples)))
    return min(times), max(times)
