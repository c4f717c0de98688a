"""The transport-free core of the service: messages in, the site pipelines, every sink out.

:class:`Monitor` takes raw wind messages (key, payload, receive time) or parsed samples, runs
each site's :class:`moorwatch.service.pipeline.site.SitePipeline`, counts what it accepts and rejects (with the
reason) and writes everything through its sinks. The live service (``moorwatch.service.live``) feeds it
from Zenoh; replay (``moorwatch.replay.run``) feeds it from MCAP logs. Never raises on bad input.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from moorwatch.model.wind import SampleBatch
from moorwatch.service.pipeline.protocol import RejectedInput, SonicSample, parse_wind
from moorwatch.service.pipeline.site import Events, SitePipeline, compute_loads

log = logging.getLogger("moorwatch.service")


def to_batch(samples: list[SonicSample]) -> SampleBatch:
    def col(name, dtype=float, fill=None):
        vals = [getattr(s, name) for s in samples]
        if all(v is None for v in vals):
            return None
        return np.array([fill if v is None else v for v in vals], dtype=dtype)

    return SampleBatch(np.array([s.time_ns for s in samples], dtype=np.int64), col("u_m_s"), col("v_m_s"),
                       col("w_m_s"), col("temperature_k", float, np.nan), col("diagnostic", np.int64, 0),
                       col("valid", bool, True))


@dataclass
class Counts:
    received: int = 0
    accepted: int = 0
    dropped: int = 0


class Monitor:
    """Pipelines and sinks (see the module docstring). ``config``: shown by status queries."""

    def __init__(self, pipelines: dict[str, SitePipeline], sinks: list, config: dict | None = None,
                 immediate: list | None = None, defer: bool = False):
        """``immediate``: sinks written at once (the Zenoh outputs); ``sinks``: the others (logs,
        dashboards), written at once too unless ``defer``, in which case their calls wait, in
        order, for :meth:`drain` (the live service drains whenever its input queue is empty, so
        that under a burst of inputs the outputs go out first and the logs follow)."""
        self.pipelines = pipelines
        self.immediate = list(immediate or [])
        self.sinks = [*sinks, *self.immediate]
        self._logs = list(sinks)
        self.defer = defer
        self._pending: list = []
        self.pending_since = 0.0  # time.monotonic() of the oldest deferred call
        self.config = config or {}
        self.counts = Counts()
        self.rejections: Counter[str] = Counter()
        self.site_counts: dict[str, Counter[str]] = {s: Counter() for s in pipelines}
        self.last_sample_ns: dict[str, int | None] = {s: None for s in pipelines}
        self.sink_errors = 0

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """One received message on ``<prefix>/<site>/wind`` (see :meth:`handle_many`)."""
        self.handle_many([(key, payload, recv_ns)])

    def handle_many(self, items: list[tuple[str, bytes, int]]) -> None:
        """Received messages (key, payload, receive time ns), in order: each parsed and checked
        on its own, the loads of all of them computed together (:meth:`feed_many`). An
        unexpected error in one message is logged and counted as ``internal_error``; the others
        go on."""
        feeds: list[tuple[str, list[SonicSample], int]] = []
        payloads: list[bytes] = []
        for key, payload, recv_ns in items:
            try:
                got = self._parse(key, payload, recv_ns)
            except Exception:
                log.exception("unexpected error on %s", key)
                self.reject("?", "internal_error", "see the service log", None, payload, recv_ns)
                continue
            if got is not None:
                feeds.append(got)
                payloads.append(payload)
        if feeds:
            self.feed_many(feeds, payloads)

    def _parse(self, key: str, payload: bytes, recv_ns: int) -> tuple[str, list[SonicSample], int] | None:
        self.counts.received += 1
        parts = key.split("/")
        site = parts[-2] if len(parts) >= 2 else "?"
        if site not in self.pipelines:
            self.reject(site, "unknown_site", f"site {site!r} is not configured; known: {sorted(self.pipelines)}",
                        None, payload, recv_ns)
            return None
        try:
            _, good, bad = parse_wind(payload)
        except RejectedInput as exc:
            self.reject(site, exc.reason, exc.detail, None, payload, recv_ns)
            return None
        for _, detail in bad:
            self.reject(site, "invalid_sample", detail, None, None, recv_ns)
        return (site, good, recv_ns) if good else None

    def feed(self, site: str, good: list[SonicSample], recv_ns: int) -> Events:
        """Valid samples of one message (see :meth:`feed_many`)."""
        return self.feed_many([(site, good, recv_ns)])[0]

    def feed_many(self, feeds: list[tuple[str, list[SonicSample], int]],
                  payloads: list[bytes] | None = None) -> list[Events]:
        """Valid samples of messages (site, samples, receive time ns), in the order received:
        every site's estimator first, then the loads of all their updates in one
        :func:`moorwatch.service.pipeline.site.compute_loads` (the same numbers as one at a time), then per
        message its alerts and sinks, in order. A sample the estimator rejects is logged with
        its reason, the sample itself and its position in its message, so that a replay can
        rebuild the message exactly. An unexpected error in one message's estimator or sinks
        is counted as ``internal_error`` for that message alone (logged with ``payloads[i]``,
        the message as received, when given)."""
        stage: list = []
        jobs: list = []
        for n, (site, good, recv_ns) in enumerate(feeds):
            pipe = self.pipelines[site]
            try:
                estimates = pipe.estimator.feed(to_batch(good))
                verdicts = pipe.estimator.verdicts()
            except Exception:
                log.exception("unexpected error in the estimator of %s", site)
                self.reject(site, "internal_error", "see the service log", None,
                            payloads[n] if payloads else None, recv_ns)
                continue
            need = [e for e in estimates if pipe.needs_loads(e)]
            stage.append((site, good, recv_ns, estimates, verdicts, len(jobs), len(need)))
            jobs += [(pipe, e) for e in need]
        try:
            loads = compute_loads(jobs)
        except Exception:  # one at a time, so that one bad update spoils only its own message
            log.exception("unexpected error computing loads; retrying one update at a time")
            loads = []
            for job in jobs:
                try:
                    loads += compute_loads([job])
                except Exception:
                    log.exception("unexpected error computing the loads of %s", job[0].settings.site)
                    loads.append(None)
        out = []
        for site, good, recv_ns, estimates, verdicts, j0, nj in stage:
            mine = loads[j0:j0 + nj]
            if any(x is None for x in mine):
                self.reject(site, "internal_error", "see the service log", None, None, recv_ns)
                out.append(Events())
                continue
            try:
                out.append(self._finish(site, good, recv_ns, estimates, verdicts, mine))
            except Exception:
                log.exception("unexpected error finishing a message of %s", site)
                self.reject(site, "internal_error", "see the service log", None, None, recv_ns)
                out.append(Events())
        return out

    def _finish(self, site: str, good: list[SonicSample], recv_ns: int, estimates: list, verdicts: list[str],
                loads: list) -> Events:
        pipe = self.pipelines[site]
        ev = pipe.complete(estimates, loads)
        accepted = [s for s, v in zip(good, verdicts, strict=True) if not v]
        for i, (s, v) in enumerate(zip(good, verdicts, strict=True)):
            if v:
                # json.dumps keeps NaN and infinities (as NaN, Infinity) where pydantic would write null
                self.reject(site, v, f"sample at {s.time_ns} rejected by the estimator: {v}", s.time_ns,
                            json.dumps(s.model_dump(exclude_none=True)).encode(), recv_ns, position=i)
        self.counts.accepted += len(accepted)
        self.site_counts[site]["accepted"] += len(accepted)
        if accepted:
            self.last_sample_ns[site] = max(s.time_ns for s in accepted)
        for sink in self.immediate:
            self._each(sink, "events", site, ev, recv_ns)
        if self.defer:
            self._defer(self._write_feed, (site, accepted, ev, recv_ns))
        else:
            self._write_feed(site, accepted, ev, recv_ns)
        return ev

    def _write_feed(self, site: str, accepted: list[SonicSample], ev: Events, recv_ns: int) -> None:
        for sink in self._logs:
            self._each(sink, "samples", site, accepted, recv_ns)
            self._each(sink, "events", site, ev, recv_ns)

    def _each(self, sink, method: str, *args) -> None:
        """One sink's write; a failing sink (disk full, viewer gone) is counted and logged, and
        the other sinks and the service go on. In replay (no deferral) it raises: a replay whose
        output cannot be written should stop and say why."""
        if not self.defer:
            getattr(sink, method)(*args)
            return
        try:
            getattr(sink, method)(*args)
        except Exception:
            self.sink_errors += 1
            log.exception("sink %s failed in %s; the service runs on", type(sink).__name__, method)

    def _defer(self, fn, args: tuple) -> None:
        if not self._pending:
            self.pending_since = time.monotonic()
        self._pending.append((fn, args))

    def drain(self) -> int:
        """Write every deferred sink call, in order; returns how many."""
        n = len(self._pending)
        pending, self._pending = self._pending, []
        for fn, args in pending:
            fn(*args)  # each sink's write is isolated in _each
        return n

    @property
    def pending(self) -> int:
        return len(self._pending)

    def reject(self, site: str, reason: str, detail: str, time_ns: int | None, payload: bytes | None,
               recv_ns: int, position: int | None = None) -> None:
        self.rejections[reason] += 1
        if site in self.site_counts:
            self.site_counts[site][f"rejected.{reason}"] += 1
        log.info("rejected input for %s: %s: %s", site, reason, detail)
        if self.defer:
            self._defer(self._write_reject, (site, reason, detail, time_ns, payload, recv_ns, position))
        else:
            self._write_reject(site, reason, detail, time_ns, payload, recv_ns, position)

    def _write_reject(self, site, reason, detail, time_ns, payload, recv_ns, position) -> None:
        for sink in self.sinks:
            self._each(sink, "rejected", site, reason, detail, time_ns, payload, recv_ns, position)

    def flush(self) -> None:
        self.drain()
        for s in self.sinks:
            self._each(s, "flush")

    def close(self) -> None:
        self.drain()
        for s in self.sinks:
            s.close()
