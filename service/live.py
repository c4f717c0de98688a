"""The live service: Zenoh in, the pipeline, sinks and Zenoh out.

Composition: :class:`Service` takes an open Zenoh session, the site pipelines and the sinks, and
runs them through a :class:`moorwatch.service.pipeline.monitor.Monitor` of its own (the one
replay uses), with the Zenoh publications as its immediate sink, the logs deferred to the end of
a burst and failing sinks isolated (counted, logged, the service runs on). A Zenoh callback only
hands (key, payload, receive time) to a bounded queue and counts what it has to drop; one worker
thread drains the queue in order, taking what has queued up as one batch
(:meth:`~moorwatch.service.pipeline.monitor.Monitor.handle_many`: the loads of a burst's updates
are computed together). When idle it warms the response tables. A status or alerts query is
handed to the worker too and answered between its rounds, from the state as it is then (nothing
is rebuilt for nobody: a snapshot of every site each second was a stall of the worker).
"""

from __future__ import annotations

import gc
import json
import logging
import queue
import re
import threading
import time
import uuid
from collections import deque
from pathlib import Path

import zenoh
import zenoh.ext

from moorwatch.service.fleet import Fleet, FleetSettings, undeclare
from moorwatch.service.pipeline.config import ServiceConfig
from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.events import Events
from moorwatch.service.pipeline.monitor import ErrorPolicy, Monitor
from moorwatch.service.pipeline.protocol import RejectedInput, parse_silence
from moorwatch.service.pipeline.sinks import NullSink
from moorwatch.service.pipeline.site import SitePipeline
from moorwatch.service.pipeline.sites import build_pipelines

log = logging.getLogger("moorwatch.service")


_SOURCE_PATH = re.compile(r" at /\S+[.]rs:[0-9]+[.]?")


def zenoh_config(mode: str, endpoints: list[str] | None = None, listen: list[str] | None = None,
                 config_file: str | None = None, lease_s: float | None = None) -> zenoh.Config:
    """A Zenoh configuration: multicast scouting off, fast reconnection; or ``config_file`` (a
    json5 file) as it is. Raises :class:`ConfigError` for a file that is missing or not a Zenoh
    configuration."""
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"zenoh config_file {config_file!r} does not exist: expected a Zenoh json5 file")
        try:
            c = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            why = _SOURCE_PATH.sub("", " ".join(str(exc).split()))[:300]  # one line, without Rust's file
            raise ConfigError(f"zenoh config_file {config_file!r} is not a valid Zenoh configuration: {why}") from exc
    else:
        c = zenoh.Config()
    if not config_file:
        c.insert_json5("mode", json.dumps(mode))
        c.insert_json5("scouting/multicast/enabled", "false")
        if endpoints:
            c.insert_json5("connect/endpoints", json.dumps(endpoints))
        if listen:
            c.insert_json5("listen/endpoints", json.dumps(listen))
        elif mode == "peer":  # a peer listens on every interface unless told: loopback only here
            c.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        if mode != "router":
            c.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500}))
        if lease_s is not None:  # how soon the far end sees this session gone when the link goes silent
            c.insert_json5("transport/link/tx/lease", json.dumps(round(lease_s * 1000)))
    return c


def open_session(mode: str, endpoints: list[str] | None = None, listen: list[str] | None = None,
                 config_file: str | None = None) -> zenoh.Session:
    """An open Zenoh session (a context manager: close it) with :func:`zenoh_config`'s settings."""
    return zenoh.open(zenoh_config(mode, endpoints, listen, config_file))


def get_replies(session: zenoh.Session, key: str, timeout_s: float) -> dict[str, dict]:
    """The JSON replies to a query on ``key`` (a wildcard gets one per queryable), by reply key;
    a reply that is an error or not JSON is skipped."""
    out: dict[str, dict] = {}
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            out[str(reply.ok.key_expr)] = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
    return out


def blocking_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher on ``key`` that blocks rather than drops under congestion (Zenoh's default
    drops): every sample of a sensor, or of a log put back on the wire, is wanted."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def sensor_publisher(session: zenoh.Session, key: str, cache_samples: int = 600) -> zenoh.ext.AdvancedPublisher:
    """A sensor's publisher that keeps its last ``cache_samples`` messages and announces a
    heartbeat, so that a service's :func:`wind_subscriber` fetches what it missed while the
    router was down (Zenoh's advanced publisher); blocking rather than dropping under
    congestion, as :func:`blocking_publisher`."""
    return zenoh.ext.declare_advanced_publisher(
        session, key, congestion_control=zenoh.CongestionControl.BLOCK,
        cache=zenoh.ext.CacheConfig(max_samples=cache_samples),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=1.0), publisher_detection=True)


def wind_subscriber(session: zenoh.Session, key: str, on_sample, on_miss) -> zenoh.ext.AdvancedSubscriber:
    """The service's wind subscriber: Zenoh's advanced subscriber, which asks a sensor's
    :func:`sensor_publisher` for the messages it missed (a router restart) and for its recent
    history when it starts; ``on_miss(n)`` is told of messages that could not be recovered.
    Plain publishers' messages arrive as with an ordinary subscriber."""
    sub = zenoh.ext.declare_advanced_subscriber(
        session, key, on_sample, history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
        recovery=zenoh.ext.RecoveryConfig(heartbeat=True), subscriber_detection=True)
    sub.sample_miss_listener(lambda miss: on_miss(miss.nb))
    return sub


def open_with_retry(cfg: zenoh.Config, stop: threading.Event, first_wait_s: float = 0.2,
                    max_wait_s: float = 5.0) -> zenoh.Session | None:
    """Open a session, retrying with back-off while the router is not up (a client fails at
    once). Returns None if ``stop`` is set first."""
    wait = first_wait_s
    while not stop.is_set():
        try:
            return zenoh.open(cfg)
        except zenoh.ZError as exc:
            log.warning("zenoh: cannot connect yet (%s); retrying in %.1f s", exc, wait)
            stop.wait(wait)
            wait = min(max_wait_s, wait * 2)
    return None


class _Gate(NullSink):
    """The Zenoh outputs of the sites this instance publishes; a held site's others go to its
    hand-over (:meth:`Fleet.kept`) instead."""

    def __init__(self, output: ZenohOutput, fleet_of):
        self.output = output
        self.fleet_of = fleet_of

    def events(self, site: str, ev: Events, recv_ns: int) -> None:
        fleet = self.fleet_of()
        if fleet is None:
            self.output.events(site, ev, recv_ns)
        elif site in fleet.publishing:
            self.output.events(site, ev, recv_ns)
            fleet.sent(site, ev)
        else:
            fleet.kept(site, ev, recv_ns)

    def close(self) -> None:
        self.output.close()


class ZenohOutput(NullSink):
    """A sink that publishes estimates, loads and alerts on ``<prefix>/<site>/{estimate,loads,alerts}``.
    Publishers block rather than drop under congestion (Zenoh's default drops): a slow
    subscriber then slows the worker, whose input queue counts what it must drop."""

    def __init__(self, session: zenoh.Session, prefix: str, sites: list[str]):
        self.pubs = {(site, kind): blocking_publisher(session, f"{prefix}/{site}/{kind}")
                     for site in sites for kind in ("estimate", "loads", "alerts", "silences")}

    def events(self, site: str, ev: Events, recv_ns: int) -> None:
        for e in ev.estimates:
            self.pubs[(site, "estimate")].put(ev.encoded(e))
        for ld in ev.loads:
            self.pubs[(site, "loads")].put(ev.encoded(ld))
        for a in ev.alerts:
            self.pubs[(site, "alerts")].put(ev.encoded(a))
        for m in ev.silences:
            self.pubs[(site, "silences")].put(ev.encoded(m))

    def close(self) -> None:
        undeclare(*self.pubs.values())


MAX_BATCH = 256  # messages the worker takes at once
#: what a site may have handled in one round of the worker (at least one message): a site that
#: floods large messages gets this much per round while every other site gets its own
ROUND_BYTES = 128 * 1024
#: what the worker spends at most on status queries between two rounds (s; at least one query),
#: so that a wildcard query over hundreds of sites delays no update by more
QUERY_SLICE_S = 0.002
#: queued beside the wind when a query arrives: it wakes an idle worker to answer it
_WAKE = None


class Service:
    """See the module docstring. ``pipelines``: site id -> pipeline; ``sinks``: MCAP, Rerun...;
    :attr:`monitor` holds the counts."""

    def __init__(self, session: zenoh.Session, pipelines: dict[str, SitePipeline], sinks: list, prefix: str,
                 queue_size: int = 10_000, config: dict | None = None, queue_bytes: int = 64 * 1024 * 1024,
                 stop_s: float = 4.0, fleet: FleetSettings | None = None):
        """``queue_size``, ``queue_bytes``: the input queue's bound in messages and in payload
        bytes (memory: what is queued is at most ``queue_bytes`` of payloads; beyond either bound
        a message is dropped and counted). ``stop_s``: how long :meth:`close` lets the worker
        drain its queue before it drops (and counts) the rest. ``fleet``: share the sites with
        the other instances on ``prefix`` (:mod:`moorwatch.service.fleet`); None: this instance
        alone runs and publishes every site."""
        self.session = session
        self.prefix = prefix
        self.pipelines = pipelines
        self.fleet: Fleet | None = None
        self.output = ZenohOutput(session, prefix, list(pipelines))
        self.monitor = Monitor(pipelines, sinks, config, immediate=[_Gate(self.output, lambda: self.fleet)],
                               errors=ErrorPolicy.ISOLATE, defer_logs=True)
        for sink in sinks:  # the Alertmanager posts for the sites this instance publishes
            if hasattr(sink, "routed"):
                sink.routed = self.publishes
        self.q: queue.Queue = queue.Queue(maxsize=queue_size)
        self.queue_bytes = queue_bytes
        self.stop_s = stop_s
        self._queued_bytes = 0
        self._qlock = threading.Lock()
        self._rounds: dict[str, deque] = {}  # per site, what the worker took from the queue, in order
        self._stop_by: float | None = None
        self._stop = threading.Event()
        self._queries: deque = deque()  # (query, key): status and alerts queries the worker answers
        self._query_lock = threading.Lock()
        self._worker_done = False  # then queries are answered in their callbacks (nothing else runs)
        self._alerts_cache: dict[str, tuple[tuple, list, bytes, float]] = {}  # (pipeline, version), alerts, JSON, when
        self._rules_status = {site: p.rules_status() for site, p in pipelines.items()}
        self.missed = 0  # messages a sensor published that the subscriber could not recover
        self._missed_logged = 0
        self.sub = wind_subscriber(session, f"{prefix}/*/wind", self._on_sample, self._on_miss)
        # silences and acknowledgements put by a crew, applied by the worker in order with the wind
        self.silence_sub = session.declare_subscriber(f"{prefix}/*/silence", self._on_sample)
        self.queryables = [self._queryable(f"{prefix}/status")]
        self._site_queryables: dict[str, list] = {}
        if fleet is None:
            for site in pipelines:
                self._declare_site(site)
        self._tables = list({id(p.table): p.table for p in pipelines.values() if p.table is not None}.values())
        self._worker = threading.Thread(target=self._run, name="moorwatch-pipeline", daemon=True)
        if fleet is not None:
            self.fleet = Fleet(session, prefix, fleet, self)
        self._worker.start()

    def _queryable(self, key: str):
        return self.session.declare_queryable(key, lambda q, k=key: self._on_query(q, k))

    def _declare_site(self, site: str) -> None:
        # a late joiner asks the alerts key itself for the current state of every rule
        self._site_queryables[site] = [self._queryable(f"{self.prefix}/{site}/{k}") for k in ("status", "alerts")]

    # ---- the fleet's calls (on the worker thread) -----------------------------------------
    def publishes(self, site: str) -> bool:
        """Whether this instance publishes ``site`` now (always, outside a fleet)."""
        return self.fleet is None or site in self.fleet.publishing

    def start_publishing(self, site: str, unsent: list) -> None:
        """Start publishing ``site``: first what was computed after the previous publisher's
        last message (``unsent``: (events, receive time) in order), then everything."""
        for ev, recv_ns in unsent:
            self.output.events(site, ev, recv_ns)
        if site not in self._site_queryables:
            self._declare_site(site)
        for sink in self.monitor.sinks:
            if hasattr(sink, "reroute"):
                sink.reroute()

    def stop_publishing(self, site: str) -> None:
        undeclare(*self._site_queryables.pop(site, []))

    def resynced(self, site: str) -> None:
        """``site``'s alert states were replaced (taken from the publisher): the sinks that follow
        alert states (the Alertmanager, the metrics) take them as they now are."""
        alerts = self.pipelines[site].current_alerts()
        self.monitor.drain()  # what they were told before comes first
        for sink in self.monitor.sinks:
            if hasattr(sink, "resync"):
                try:
                    sink.resync(site, alerts)
                except Exception:
                    log.exception("sink %s failed taking the alert states of %s", type(sink).__name__, site)

    def monitor_alert(self, msg: dict) -> None:
        """A fleet's ``monitor`` alert (an instance gone or back), to the sinks that route alerts."""
        for sink in self.monitor.sinks:
            if hasattr(sink, "monitor_alert"):
                try:
                    sink.monitor_alert(msg)
                except Exception:
                    log.exception("sink %s failed on a monitor alert", type(sink).__name__)

    def backlog(self) -> int:
        """Messages taken in and not yet handled."""
        return self._queued()

    # ---- Zenoh callbacks: hand off only -------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        fleet = self.fleet
        if fleet is not None:
            parts = key.split("/")
            if len(parts) >= 2 and parts[-2] in self.pipelines and not fleet.accepts(parts[-2]):
                return  # another instance's site: not held here
        self._enqueue(key, sample.payload.to_bytes())

    def _enqueue(self, key: str, payload: bytes) -> bool:
        """Hand a message to the worker (never blocks); False, and counted as dropped, beyond
        the queue's bounds."""
        n = len(payload)
        with self._qlock:
            if self._queued_bytes + n > self.queue_bytes:
                self.monitor.counts.dropped += 1
                return False
            self._queued_bytes += n
        try:
            self.q.put_nowait((key, payload, time.time_ns()))
        except queue.Full:
            with self._qlock:
                self._queued_bytes -= n
                self.monitor.counts.dropped += 1
            return False
        return True

    def _on_miss(self, n: int) -> None:
        self.missed += n  # logged by the worker (a callback never blocks)

    def _on_query(self, q: zenoh.Query, key: str) -> None:
        """The queryable on ``key`` answers under its own key, so that a wildcard query
        (``<prefix>/*/status``) gets one reply per site. A silence request is checked here; a
        status or alerts query is handed to the worker, which answers it between its rounds
        (:meth:`_answer_queries`) from the state as it then is, and finishes it; once the worker
        has stopped, here."""
        if q.payload is not None and key.endswith("/alerts"):
            try:
                self._on_silence_query(q, key)
            except Exception:
                log.exception("unexpected error answering a silence request on %s", key)
                q.reply_err(b"internal error: see the service log")
            finally:
                # finished now: an exception's traceback would otherwise keep the query alive
                # until the garbage collector ran, and the querier would wait for its timeout
                q.drop()
            return
        with self._query_lock:
            deferred = not self._worker_done
            if deferred:
                self._queries.append((q, key))
        if not deferred:
            self._answer(q, key)
            return
        try:
            self.q.put_nowait(_WAKE)  # an idle worker waits on the wind queue
        except queue.Full:
            pass  # busy: it answers after its round

    def _answer(self, q: zenoh.Query, key: str) -> None:
        try:
            q.reply(key, self._status_body(key))
        except Exception:
            log.exception("unexpected error answering a query on %s", key)
            try:
                q.reply_err(b"internal error: see the service log")
            except zenoh.ZError:
                pass  # the querier has gone
        finally:
            q.drop()  # finished: the querier does not wait for its timeout

    def _answer_queries(self) -> None:
        """Answer the queued status and alerts queries, for at most :data:`QUERY_SLICE_S` (the
        rest after the next round)."""
        end = time.monotonic() + QUERY_SLICE_S
        while self._queries:
            q, key = self._queries.popleft()
            self._answer(q, key)
            if time.monotonic() > end:
                break

    def _on_silence_query(self, q: zenoh.Query, key: str) -> None:
        """A query with a :class:`SilenceRequest` payload on ``<prefix>/<site>/alerts``: checked here
        (a parse, no waiting), given an id, handed to the worker like a put on the site's
        ``silence`` key; the reply says what was accepted, or why not."""
        payload = q.payload.to_bytes()
        try:
            req = parse_silence(payload)
        except RejectedInput as exc:
            q.reply(key, json.dumps({"accepted": False, "reason": exc.reason, "detail": exc.detail}).encode())
            return
        sid = req.id or uuid.uuid4().hex[:12]
        body = json.dumps({**json.loads(payload), "id": sid}).encode()
        site_key = key[: -len("/alerts")] + "/silence"
        if self.fleet is not None:
            # a put, not a hand-off: every instance holding the site applies it (this one too)
            self.session.put(site_key, body)
        elif not self._enqueue(site_key, body):
            q.reply(key, json.dumps({"accepted": False, "reason": "dropped", "detail": "the input queue is full"})
                    .encode())
            return
        q.reply(key, json.dumps({"accepted": True, "id": sid, "action": req.action,
                                 "detail": f"applied in order with the wind; see {site_key}s and the status"}).encode())

    # ---- the worker ------------------------------------------------------------------------
    def _queued(self) -> int:
        return self.q.qsize() + sum(len(d) for d in self._rounds.values())

    def _round(self, wait_s: float) -> list[tuple[str, bytes, int]]:
        """The next round of messages: everything queued moves into per-site queues, then each
        site gives its messages in order up to :data:`ROUND_BYTES` (at least one), up to
        :data:`MAX_BATCH` in all, so that one site's flood delays no other site's updates
        (each site's messages stay in their order; only sites' turns interleave)."""
        try:
            first = [self.q.get(timeout=wait_s)] if not any(self._rounds.values()) else []
        except queue.Empty:
            return []
        moved = first
        while True:
            try:
                moved.append(self.q.get_nowait())
            except queue.Empty:
                break
        for item in moved:
            if item is _WAKE:
                continue
            parts = item[0].split("/")
            self._rounds.setdefault(parts[-2] if len(parts) >= 2 else "?", deque()).append(item)
        out: list = []
        for site, d in list(self._rounds.items()):
            used = 0
            while d and len(out) < MAX_BATCH and (used == 0 or used + len(d[0][1]) <= ROUND_BYTES):
                item = d.popleft()
                used += len(item[1])
                out.append(item)
            if not d:
                del self._rounds[site]
        with self._qlock:
            self._queued_bytes -= sum(len(item[1]) for item in out)
        return out

    def _run(self) -> None:
        mon = self.monitor
        last_flush = time.monotonic()
        gc_off_since: float | None = None
        while True:
            if self._stop.is_set():
                if self._queued() == 0:
                    break
                if time.monotonic() > self._stop_by:  # stopping: what is still queued is dropped, counted
                    left = self._queued()
                    self.monitor.counts.dropped += left
                    log.warning("stopping: %d queued messages dropped after %.0f s of draining", left, self.stop_s)
                    break
            # a short wait while there are response-table nodes to warm in idle time
            items = self._round(0.001 if any(t.warming for t in self._tables) else (0.05 if self.fleet else 0.1))
            if items:
                # the garbage collector waits for the end of the burst (at most a second): its
                # passes otherwise land in the middle, on the last sites' latency
                if gc_off_since is None:
                    gc.disable()
                    gc_off_since = time.monotonic()
                mon.handle_many(items)
            if self._queries:
                self._answer_queries()
            if self.fleet is not None:
                try:
                    self.fleet.step()
                except Exception:
                    log.exception("fleet: unexpected error; the instance runs on")
            now = time.monotonic()
            idle = self.q.empty() and not self._rounds
            if gc_off_since is not None and (idle or now - gc_off_since > 1.0):
                gc.enable()
                gc_off_since = None
            # outputs first: the logs are written once the burst is through (at most 0.25 s late)
            if mon.pending and (idle or now - mon.pending_since > 0.25):
                mon.drain()
            # housekeeping once a second, between bursts (or when a second overdue)
            if now - last_flush >= 1.0 and (idle or now - last_flush >= 2.0):
                mon.flush()
                self._log_missed()
                last_flush = time.monotonic()
            # idle: fill the response tables around the wind speeds in use, a node (~8 ms) at a
            # time, so that a wind rising into new speeds does not compute them in its updates
            if idle and not self._stop.is_set():
                self._warm_tables()
        gc.enable()
        mon.drain()

    def _warm_tables(self) -> None:
        for t in self._tables:
            try:
                if t.warm():
                    return
            except Exception:  # an analysis that fails here fails in the update too, and is counted there
                log.exception("warming a response table failed")

    def _log_missed(self) -> None:
        if self.missed > self._missed_logged:
            log.warning("zenoh: %d wind messages were missed and could not be recovered from their publishers",
                        self.missed - self._missed_logged)
            self._missed_logged = self.missed

    def _status_body(self, key: str) -> bytes:
        """The answer to a query on ``key``: the service's status, a site's status or its current
        alerts (JSON), from the state as it is (the worker's thread, or after it stopped)."""
        mon = self.monitor
        if key == f"{self.prefix}/status":
            return json.dumps({"health": "ok", "counts": {
                "received": mon.counts.received, "accepted": mon.counts.accepted, "dropped": mon.counts.dropped,
                "rejected": dict(mon.rejections), "backlog": self._queued(), "sink_errors": mon.sink_errors,
                "missed": self.missed}, "sites": sorted(self.pipelines), "configuration": mon.config}).encode()
        site, _, kind = key[len(self.prefix) + 1:].rpartition("/")
        pipe = self.pipelines.get(site)
        if pipe is None:
            return b"{}"
        if kind == "alerts":
            return self._alerts_of(site, pipe)[1]
        est = pipe.last_estimate
        body = {
            "site": site, "health": "ok" if est is not None and est.sufficient else "no_data",
            "last_sample_ns": mon.last_sample_ns[site], "counts": dict(mon.site_counts[site]),
            "estimator_rejections": dict(pipe.estimator.rejections),
            "last_outage_ns": list(pipe.estimator.outages[-1]) if pipe.estimator.outages else None,
            "firing": pipe.firing_conditions(), "silences": pipe.silences_status(),
            "monitoring": self._rules_status[site], "alerts": self._alerts_of(site, pipe)[0]}
        if self.fleet is not None:
            d = self.fleet.decisions.get(site)
            body.update(instance=self.fleet.me, role=d.role if d else None, holders=list(d.holders) if d else [])
        return json.dumps(body).encode()

    def _alerts_of(self, site: str, pipe: SitePipeline) -> tuple[list, bytes]:
        """A site's current alerts (dicts, and their JSON): rebuilt when an alert state has
        changed, and for the peaks when they are over 10 s old (36 rules of pydantic dumps per
        site; a dashboard that polls every site each second costs one rebuild per site per 10 s)."""
        cached = self._alerts_cache.get(site)
        if cached is None or cached[0] != (id(pipe), pipe.alerts_version) or time.monotonic() - cached[3] > 10.0:
            alerts = [a.model_dump() for a in pipe.current_alerts()]
            cached = ((id(pipe), pipe.alerts_version), alerts, json.dumps(alerts).encode(), time.monotonic())
            self._alerts_cache[site] = cached
        return cached[1], cached[2]

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Block until the queue is drained (tests)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self._queued() == 0 and not self.monitor.pending:
                time.sleep(0.05)
                if self._queued() == 0 and not self.monitor.pending:
                    return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        """Stop taking input, let the worker drain its queue for at most ``stop_s`` (the rest is
        dropped and counted), wait for it to write what it took, then undeclare and close the
        sinks (the session is the caller's): every accepted sample is in a finished log."""
        undeclare(self.sub, self.silence_sub)
        self._stop_by = time.monotonic() + self.stop_s
        self._stop.set()
        self._worker.join()
        with self._query_lock:  # from now on a query is answered in its callback
            self._worker_done = True
            pending, self._queries = list(self._queries), deque()
        for q, key in pending:
            self._answer(q, key)
        if self.fleet is not None:  # its token last: the others take over where this one stopped
            self.fleet.close()
        for s in self.monitor.sinks:
            s.close()
        undeclare(*self.queryables, *[q for qs in self._site_queryables.values() for q in qs])


def fleet_settings(cfg: ServiceConfig) -> FleetSettings | None:
    """The configuration's ``[fleet]`` as the service takes it (None: not enabled)."""
    f = cfg.fleet
    return FleetSettings(f.instance_id(), f.replicas, f.heartbeat_s) if f.enabled else None


def build_service(cfg: ServiceConfig, session: zenoh.Session, sinks: list) -> Service:
    pipelines = build_pipelines(cfg)
    return Service(session, pipelines, sinks, cfg.zenoh.prefix, cfg.zenoh.queue_size,
                   json.loads(cfg.model_dump_json()), fleet=fleet_settings(cfg))
