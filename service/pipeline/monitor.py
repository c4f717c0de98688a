"""The transport-free core of the service: messages in, the site pipelines, every sink out.

:class:`Monitor` takes raw wind messages (key, payload, receive time: :meth:`Monitor.handle_many`)
or parsed ones (:class:`SiteInput`: :meth:`Monitor.feed`, the one entry both lead to), runs each
site's :class:`moorwatch.service.pipeline.site.SitePipeline` in its three steps (estimates, the
loads of the whole batch in one :func:`moorwatch.service.pipeline.site.compute_loads`, alerts),
counts what it accepts and rejects (with the reason) and writes everything through its sinks.
The live service (``moorwatch.service.live``) feeds it from Zenoh; replay
(``moorwatch.replay.run``) from MCAP logs. Never raises on bad input.
"""

from __future__ import annotations

import json
import logging
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from enum import Enum

from moorwatch.model.wind import Fed, WindEstimate, verdict_labels
from moorwatch.service.pipeline.events import Events
from moorwatch.service.pipeline.inputs import SiteInput, accepted_span, estimate_inputs
from moorwatch.service.pipeline.protocol import (
    EXPLAINED_SAMPLES,
    MAX_SILENCE_S,
    MAX_SILENCES,
    RejectedInput,
    SilenceMessage,
    SonicSample,
    parse_silence,
    parse_wind,
)
from moorwatch.service.pipeline.site import LoadJob, SiteLoads, SitePipeline, compute_loads

log = logging.getLogger("moorwatch.service")
class ErrorPolicy(Enum):
    """What a failing sink (a full disk, a viewer gone) does to the run."""

    #: stop and say why (replay: an output that cannot be written should end the replay)
    RAISE = "raise"
    #: count it (``sink_errors``), log it and go on with the other sinks (the live service)
    ISOLATE = "isolate"


@dataclass
class FeedResult:
    """What one input produced: the estimates it caused to be published, each sample's verdict
    ('' accepted, else the estimator's reason), the events written to the sinks and the
    accepted samples' time span."""

    site: str
    estimates: list[WindEstimate] = field(default_factory=list)
    verdicts: list[str] = field(default_factory=list)
    events: Events = field(default_factory=Events)
    #: the earliest and latest event time (ns) of the accepted samples, None: none accepted
    span: tuple[int, int] | None = None


@dataclass
class Counts:
    received: int = 0
    accepted: int = 0
    dropped: int = 0


class Monitor:
    """Pipelines and sinks (see the module docstring). ``config``: shown by status queries."""

    def __init__(self, pipelines: dict[str, SitePipeline], sinks: list, config: dict | None = None,
                 immediate: list | None = None, errors: ErrorPolicy = ErrorPolicy.RAISE, defer_logs: bool = False):
        """``immediate``: sinks written at once (the Zenoh outputs); ``sinks``: the others (logs,
        dashboards), written at once too unless ``defer_logs``, in which case their calls wait,
        in order, for :meth:`drain` (the live service drains whenever its input queue is empty,
        so that under a burst of inputs the outputs go out first and the logs follow).
        ``errors``: what a failing sink does (:class:`ErrorPolicy`)."""
        self.pipelines = pipelines
        self.immediate = list(immediate or [])
        self.sinks = [*sinks, *self.immediate]
        self._logs = list(sinks)
        self.errors = errors
        self.defer_logs = defer_logs
        self._pending: list = []
        self.pending_since = 0.0  # time.monotonic() of the oldest deferred call
        self.config = config or {}
        self.counts = Counts()
        self.rejections: Counter[str] = Counter()
        self.site_counts: dict[str, Counter[str]] = {s: Counter() for s in pipelines}
        self.last_sample_ns: dict[str, int | None] = {s: None for s in pipelines}
        self.sink_errors = 0

    # ---- raw messages ----------------------------------------------------------------------
    def handle(self, key: str, payload: bytes, recv_ns: int) -> list[FeedResult]:
        """One received message on ``<prefix>/<site>/wind`` (see :meth:`handle_many`)."""
        return self.handle_many([(key, payload, recv_ns)])

    def handle_many(self, items: list[tuple[str, bytes, int]]) -> list[FeedResult]:
        """Received messages (key, payload, receive time ns), in order: each parsed and checked
        on its own (a bad one is counted and rejected with its reason), the valid samples of the
        others through :meth:`feed` together. An unexpected error in one message is logged and
        counted as ``internal_error``; the others go on."""
        inputs: list[SiteInput] = []
        out: list[FeedResult] = []
        for key, payload, recv_ns in items:
            if key.endswith("/silence") and not any(c in key for c in "*$#?"):
                if inputs:  # in the order received: the samples before it first
                    out += self.feed(inputs)
                    inputs = []
                self.silence(key.split("/")[-2] if key.count("/") else "?", payload, recv_ns)
                continue
            try:
                got = self._parse(key, payload, recv_ns)
            except Exception:
                log.exception("unexpected error on %s", key)
                self.counts.received += 1
                self.reject("?", "internal_error", "see the service log", None, payload, recv_ns)
                continue
            if got is not None:
                inputs.append(got)
        return out + self.feed(inputs) if inputs else out

    def _parse(self, key: str, payload: bytes, recv_ns: int) -> SiteInput | None:
        """A message's valid samples, or None when nothing in it is usable (counted here then)."""
        parts = key.split("/")
        site = parts[-2] if len(parts) >= 2 else "?"
        if parts[-1] != "wind" or any(c in key for c in "*$#?"):
            # a put on a wildcard key (<prefix>/site-a/*) reaches the wind subscriber too: it is
            # nobody's wind, and it would reach every subscriber of the site's outputs as well
            self.counts.received += 1
            self.reject(site if site in self.pipelines else "?", "invalid_key",
                        f"key {key!r}: expected <prefix>/<site>/wind, without wildcards", None, payload, recv_ns)
            return None
        if not self._known(site, payload, recv_ns):
            self.counts.received += 1
            return None
        try:
            _, good, bad = parse_wind(payload)
        except RejectedInput as exc:
            self.counts.received += 1
            self.reject(site, exc.reason, exc.detail, None, payload, recv_ns)
            return None
        for _, detail in bad[:EXPLAINED_SAMPLES]:
            self.reject(site, "invalid_sample", detail, None, None, recv_ns)
        if len(bad) > EXPLAINED_SAMPLES:  # a flood of them: one record for the rest
            more = len(bad) - EXPLAINED_SAMPLES
            self.reject(site, "invalid_sample", f"{more} more invalid samples in this message (the first "
                        f"{EXPLAINED_SAMPLES} are explained one by one)", None, None, recv_ns, count=more)
        if not good:
            self.counts.received += 1
            return None
        return SiteInput(site, good, recv_ns, payload)

    def _known(self, site: str, payload: bytes | None, recv_ns: int) -> bool:
        if site in self.pipelines:
            return True
        self.reject(site, "unknown_site", f"site {site!r} is not configured; known: {sorted(self.pipelines)}",
                    None, payload, recv_ns)
        return False

    # ---- the one entry ---------------------------------------------------------------------
    def feed(self, inputs: list[SiteInput]) -> list[FeedResult]:
        """Valid samples of messages, in the order received: each counted as received; every
        site's estimator first (a site's messages together: :func:`estimate_inputs`), then the
        loads of all their updates in one :func:`compute_loads` (the same numbers as one at a
        time), then per message its alerts (:meth:`SitePipeline.complete`) and sinks, in order.
        A sample the estimator rejects is logged with its reason, the sample itself and its
        position in its message, so that a replay can rebuild the message exactly. An input for
        a site that is not configured is rejected as ``unknown_site``; an unexpected error in
        one message's estimator or sinks is counted as ``internal_error`` for that message
        alone."""
        self._receive(inputs)
        sites = {inp.site for inp in inputs}
        estimators = {s: self.pipelines[s].estimator for s in sites if s in self.pipelines}
        return self._complete(inputs, estimate_inputs(estimators, inputs))

    def feed_estimated(self, inputs: list[SiteInput], estimated: list[Fed | BaseException | None]) -> list[FeedResult]:
        """:meth:`feed` for inputs whose first step ran elsewhere, by estimators of the same
        sites and settings that took the same inputs before (the replay's front process,
        :mod:`moorwatch.replay.front`): ``estimated`` what :func:`estimate_inputs` gave for
        ``inputs``. The same counts, loads, alerts and sink records as :meth:`feed`; this
        monitor's own estimators are left as they are."""
        self._receive(inputs)
        return self._complete(inputs, estimated)

    def _receive(self, inputs: list[SiteInput]) -> None:
        for inp in inputs:
            self.counts.received += 1
            self._known(inp.site, inp.payload, inp.recv_ns)

    def _complete(self, inputs: list[SiteInput], estimated: list[Fed | BaseException | None]) -> list[FeedResult]:
        """Steps 2 and 3 and the sinks for estimated inputs (see :meth:`feed`)."""
        stage: list = []
        jobs: list[LoadJob] = []
        out: list[FeedResult] = []
        for inp, fed in zip(inputs, estimated, strict=True):
            if isinstance(fed, BaseException):
                log.error("unexpected error in the estimator of %s", inp.site, exc_info=fed)
                self.reject(inp.site, "internal_error", "see the service log", None, inp.payload, inp.recv_ns)
                fed = None
            if fed is None:
                out.append(FeedResult(inp.site))
                continue
            pipe = self.pipelines[inp.site]
            need = [LoadJob(pipe, e) for e in fed.estimates if pipe.needs_loads(e)]
            result = FeedResult(inp.site, fed.estimates, verdict_labels(fed.verdicts))
            result.span = accepted_span(inp.samples, result.verdicts)
            stage.append((inp, result, len(jobs), len(need), fed.outages))
            out.append(result)
            jobs += need
        loads = self._loads(jobs)
        for inp, result, j0, nj, outages in stage:
            mine = loads[j0:j0 + nj]
            if any(x is None for x in mine):
                self.reject(inp.site, "internal_error", "see the service log", None, None, inp.recv_ns)
                continue
            try:
                result.events = self._finish(inp, result, mine, outages)
            except Exception:
                if self.errors is ErrorPolicy.RAISE:
                    raise
                log.exception("unexpected error finishing a message of %s", inp.site)
                self.reject(inp.site, "internal_error", "see the service log", None, None, inp.recv_ns)
        return out

    def _loads(self, jobs: list[LoadJob]) -> list[SiteLoads | None]:
        try:
            return compute_loads(jobs)
        except Exception:  # one at a time, so that one bad update spoils only its own message
            log.exception("unexpected error computing loads; retrying one update at a time")
        loads: list[SiteLoads | None] = []
        for job in jobs:
            try:
                loads += compute_loads([job])
            except Exception:
                log.exception("unexpected error computing the loads of %s", job.pipeline.settings.site)
                loads.append(None)
        return loads

    def _finish(self, inp: SiteInput, result: FeedResult, loads: list[SiteLoads],
                outages: tuple[tuple[int, int], ...]) -> Events:
        """Step 3 and the sinks for one input; ``outages``: those its samples revealed."""
        site = inp.site
        ev = self.pipelines[site].complete(result.estimates, loads)
        if any(result.verdicts):
            accepted = [s for s, v in zip(inp.samples, result.verdicts, strict=True) if not v]
            for i, (s, v) in enumerate(zip(inp.samples, result.verdicts, strict=True)):
                if v:
                    # json.dumps keeps NaN and infinities (as NaN, Infinity) where pydantic would write null
                    self.reject(site, v, f"sample at {s.time_ns} rejected by the estimator: {v}", s.time_ns,
                                json.dumps(s.model_dump(exclude_none=True)).encode(), inp.recv_ns, position=i)
        else:  # every sample accepted (the usual message)
            accepted = inp.samples
        self.counts.accepted += len(accepted)
        self.site_counts[site]["accepted"] += len(accepted)
        for a, b in outages:
            self.site_counts[site]["outages"] += 1
            log.warning("site %s: no samples for %.1f s of event time (from %d to %d ns): samples were missed",
                        site, (b - a) / 1e9, a, b)
        if result.span is not None:
            self.last_sample_ns[site] = result.span[1]
        for sink in self.immediate:
            self._each(sink, "events", site, ev, inp.recv_ns)
        if self.defer_logs:
            self._defer(self._write_feed, (site, accepted, ev, inp.recv_ns))
        else:
            self._write_feed(site, accepted, ev, inp.recv_ns)
        return ev

    # ---- silences and acknowledgements ---------------------------------------------------------
    def silence(self, site: str, payload: bytes, recv_ns: int, new_id: str | None = None) -> SilenceMessage | None:
        """A silence request received at ``recv_ns`` (wall clock, ns): validated, given an id
        (the request's, else ``new_id``, else a fresh one), applied to the site's pipeline and
        written through every sink as a :class:`SilenceMessage`, which is returned. A bad
        request is counted and rejected with its reason ('invalid_silence'); None then."""
        self.counts.received += 1
        if not self._known(site, payload, recv_ns):
            return None
        try:
            req = parse_silence(payload)
        except RejectedInput as exc:
            self.reject(site, exc.reason, exc.detail, None, payload, recv_ns)
            return None
        pipe = self.pipelines[site]
        sid = req.id or new_id or uuid.uuid4().hex[:12]
        if req.action == "expire":
            old = pipe.silences.get(sid)
            if old is None:
                self.reject(site, "invalid_silence", f"id {sid!r}: no silence or acknowledgement of that id is in "
                            f"force; in force: {sorted(pipe.silences)}", None, payload, recv_ns)
                return None
            msg = old.model_copy(update={"action": "expire", "by": req.by, "reason": req.reason or old.reason,
                                         "ends_ns": recv_ns, "time_ns": recv_ns})
        else:
            if len(pipe.silences) >= MAX_SILENCES and sid not in pipe.silences:
                self.reject(site, "invalid_silence", f"{MAX_SILENCES} silences and acknowledgements are in force "
                            "already: expire one first", None, payload, recv_ns)
                return None
            if req.component != "*" and req.component not in pipe.components:
                self.reject(site, "invalid_silence", f"component {req.component!r} is not one of the site's "
                            f"{pipe.components} or '*'", None, payload, recv_ns)
                return None
            ends = req.until_ns if req.until_ns is not None else (
                recv_ns + round((req.duration_s if req.duration_s is not None else MAX_SILENCE_S) * 1e9))
            if ends <= recv_ns or ends - recv_ns > round(MAX_SILENCE_S * 1e9):
                self.reject(site, "invalid_silence", f"until_ns = {ends}: expected a time after the request "
                            f"({recv_ns}) and at most {MAX_SILENCE_S / 86400:.0f} days later", None, payload, recv_ns)
                return None
            msg = SilenceMessage(site=site, id=sid, action=req.action, component=req.component, kind=req.kind,
                                 severity=req.severity, by=req.by, reason=req.reason, starts_ns=recv_ns, ends_ns=ends,
                                 time_ns=recv_ns)
        self.apply_silence(site, msg, recv_ns)
        return msg

    def apply_silence(self, site: str, msg: SilenceMessage, recv_ns: int) -> None:
        """Apply an accepted silence message (what :meth:`silence` made, or a log recorded) and
        write it through the sinks, in order with the samples around it."""
        pipe = self.pipelines.get(site)
        if pipe is None:
            self._known(site, None, recv_ns)
            return
        pipe.apply_silence(msg)
        log.warning("site %s: %s %s of %s/%s/%s by %s until %d: %s", site, msg.action, msg.id, msg.component,
                    msg.kind, msg.severity, msg.by, msg.ends_ns, msg.reason)
        ev = Events(silences=[msg])
        for sink in self.immediate:
            self._each(sink, "events", site, ev, recv_ns)
        if self.defer_logs:
            self._defer(self._write_feed, (site, [], ev, recv_ns))
        else:
            self._write_feed(site, [], ev, recv_ns)

    # ---- rejections --------------------------------------------------------------------------
    def record_rejected(self, site: str, reason: str, detail: str, time_ns: int | None, payload: bytes | None,
                        recv_ns: int, count: int = 1) -> None:
        """A rejection before the pipeline, as a log recorded it (replay): a message counted as
        received, and its rejection(s) counted and written through the sinks. A record of
        invalid samples stands for ``count`` of them but one message: counted as received once,
        with the message's first record (its ``count`` is 1) or alone."""
        if reason != "invalid_sample" or count == 1:
            self.counts.received += 1
        self.reject(site, reason, detail, time_ns, payload, recv_ns, count=count)

    def reject(self, site: str, reason: str, detail: str, time_ns: int | None, payload: bytes | None,
               recv_ns: int, position: int | None = None, count: int = 1) -> None:
        """Count a rejection (of a message or one sample; ``count`` of them for a summary record)
        by reason and site, log it and write it through every sink."""
        self.rejections[reason] += count
        if site in self.site_counts:
            self.site_counts[site][f"rejected.{reason}"] += count
        log.info("rejected input for %s: %s: %s", site, reason, detail)
        args = (site, reason, detail, time_ns, payload, recv_ns, position, count)
        if self.defer_logs:
            self._defer(self._write_reject, args)
        else:
            self._write_reject(*args)

    # ---- sinks -------------------------------------------------------------------------------
    def _write_feed(self, site: str, accepted: list[SonicSample], ev: Events, recv_ns: int) -> None:
        for sink in self._logs:
            self._each(sink, "samples", site, accepted, recv_ns)
            self._each(sink, "events", site, ev, recv_ns)

    def _write_reject(self, site, reason, detail, time_ns, payload, recv_ns, position, count) -> None:
        for sink in self.sinks:
            if count == 1:
                self._each(sink, "rejected", site, reason, detail, time_ns, payload, recv_ns, position)
            else:
                self._each(sink, "rejected", site, reason, detail, time_ns, payload, recv_ns, position, count)

    def _each(self, sink, method: str, *args) -> None:
        """One sink's write, under the :class:`ErrorPolicy`."""
        if self.errors is ErrorPolicy.RAISE:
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
            fn(*args)  # each sink's write is under the error policy in _each
        return n

    @property
    def pending(self) -> int:
        return len(self._pending)

    def flush(self) -> None:
        self.drain()
        for s in self.sinks:
            self._each(s, "flush")

    def close(self) -> None:
        self.drain()
        for s in self.sinks:
            s.close()
