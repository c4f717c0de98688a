"""The transport-free core of the service: messages in, the site pipelines, every sink out.

:class:`Monitor` takes raw wind messages (key, payload, receive time) or parsed samples, runs
each site's :class:`service.pipeline.SitePipeline`, counts what it accepts and rejects (with the
reason) and writes everything through its sinks. The live service (``service.live``) feeds it
from Zenoh; replay (``replay.run``) feeds it from MCAP logs. Never raises on bad input.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from model.wind import SampleBatch
from service.pipeline import Events, SitePipeline
from service.protocol import RejectedInput, SonicSample, parse_wind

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

    def handle_safely(self, key: str, payload: bytes, recv_ns: int) -> None:
        """:meth:`handle`, with an unexpected error logged and counted instead of raised."""
        try:
            self.handle(key, payload, recv_ns)
        except Exception:
            log.exception("unexpected error on %s", key)
            self.reject("?", "internal_error", "see the service log", None, payload, recv_ns)

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """One received message on ``<prefix>/<site>/wind``."""
        self.counts.received += 1
        parts = key.split("/")
        site = parts[-2] if len(parts) >= 2 else "?"
        if site not in self.pipelines:
            self.reject(site, "unknown_site", f"site {site!r} is not configured; known: {sorted(self.pipelines)}",
                        None, payload, recv_ns)
            return
        try:
            _, good, bad = parse_wind(payload)
        except RejectedInput as exc:
            self.reject(site, exc.reason, exc.detail, None, payload, recv_ns)
            return
        for _, detail in bad:
            self.reject(site, "invalid_sample", detail, None, None, recv_ns)
        if not good:
            return
        self.feed(site, good, recv_ns)

    def feed(self, site: str, good: list[SonicSample], recv_ns: int) -> Events:
        """Valid samples of one message, in the order received. A sample the estimator rejects
        is logged with its reason, the sample itself and its position in ``good``, so that a
        replay can rebuild the message exactly."""
        pipe = self.pipelines[site]
        ev = pipe.feed(to_batch(good))
        verdicts = pipe.estimator.verdicts()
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
            sink.events(site, ev, recv_ns)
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
