"""Instances that share sites over Zenoh: liveliness, heartbeats, take-over (the rules are in
``moorwatch.service.pipeline.fleet``; this module is their transport).

Keys, under the service's prefix (``@fleet`` is a Zenoh verbatim chunk: no wildcard of the
sites' keys, such as ``<prefix>/*/wind``, matches it):

- ``<prefix>/@fleet/<instance>``: the instance's liveliness token (gone within milliseconds when
  its process dies, or after ``lease_s`` when its host drops off the network);
- ``<prefix>/@fleet/<instance>/heartbeat``: every ``heartbeat_s``, what it holds, which sites it
  holds warm and which it publishes, its backlog and lag (:class:`Fleet.heartbeat`);
- ``<prefix>/@fleet/<instance>/status``: a queryable, the same and the instance's counts;
- ``<prefix>/@fleet/<instance>/snapshot/<site>``: a queryable, the alert states and silences of
  a site it holds (:func:`~moorwatch.service.pipeline.fleet.alert_snapshot`), for an instance
  that starts holding it;
- ``<prefix>/@fleet/<instance>/monitor``: the ``monitor`` alert of an instance whose token went
  (firing) or came back (resolved), raised by one survivor (the first in rendezvous order for
  ``@monitor/<instance>``).

Every Zenoh callback only appends to a queue; :meth:`Fleet.step`, on the service's worker
thread, does the rest.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import zenoh

from moorwatch.model.timebase import NS
from moorwatch.service.pipeline.events import Events
from moorwatch.service.pipeline.fleet import (
    Decision,
    Handover,
    StateHistory,
    alert_snapshot,
    apply_alert_snapshot,
    decide,
    rank,
)
from moorwatch.service.pipeline.site import SitePipeline

log = logging.getLogger("moorwatch.service")

OUTPUT_KINDS = ("estimate", "loads", "alerts", "silences")


def undeclare(*entities) -> None:
    """Undeclare Zenoh entities, each on its own: one whose session is already gone (a closed
    session undeclares everything it had) raises nothing here, and the others still go."""
    for e in entities:
        try:
            e.undeclare()
        except zenoh.ZError:
            pass


@dataclass(frozen=True)
class FleetSettings:
    """``instance``: this instance's id (unique among the live ones); ``replicas``: instances
    that hold each site (1: no warm replica); ``heartbeat_s``: seconds between heartbeats;
    ``keep_s``: event-time seconds of outputs a replica keeps for a take-over."""

    instance: str
    replicas: int = 2
    heartbeat_s: float = 1.0
    keep_s: float = 30.0


@dataclass
class _Peer:
    warm: frozenset[str] = frozenset()
    claims: frozenset[str] = frozenset()
    heartbeat: dict | None = None
    seen_ns: int = 0  # wall clock of its last heartbeat


class _Acquired:
    """A site this instance started holding: its window fills from the samples it receives; its
    alert states come from the instance publishing it (``source``, found from the heartbeats;
    while nobody publishes it, from whoever starts to), or are its own if it publishes the site
    itself first (a cold start). Forgotten (:attr:`Fleet.acquired`) once its states are settled."""

    def __init__(self) -> None:
        self.source: str | None = None
        self.snapshot: dict | None = None
        self.asked = 0.0  # time.monotonic() of the last request


class Fleet:
    """One instance's part in a fleet (see the module docstring). ``service``: the
    :class:`moorwatch.service.live.Service` whose pipelines it decides on."""

    def __init__(self, session: zenoh.Session, prefix: str, settings: FleetSettings, service):
        self.session = session
        self.prefix = prefix
        self.settings = s = settings
        self.me = s.instance
        self.service = service
        self.sites = sorted(service.pipelines)
        self.root = f"{prefix}/@fleet"
        self._lock = threading.Lock()
        self._inbox: deque = deque()  # (kind, ...) from callbacks, for step()
        # the others' outputs, apart and bounded: a stalled worker must not hoard them (the
        # newest count; a hand-over then at worst repeats what it could not see)
        self._outputs: deque = deque(maxlen=50_000)
        self.live: set[str] = {self.me}
        self.peers: dict[str, _Peer] = {}
        self.down: dict[str, int] = {}  # instance -> when its token went (wall ns), while its alert fires
        self.decisions: dict[str, Decision] = {}
        self.held: frozenset[str] = frozenset()
        self.publishing: frozenset[str] = frozenset()
        self.handovers: dict[str, Handover] = {}
        self.histories: dict[str, StateHistory] = {}
        self.acquired: dict[str, _Acquired] = {}
        self.started_ns = time.time_ns()
        self.takeovers = 0
        self.stopping = False
        self._last_beat = 0.0
        self._changed = True
        self._warm_decided: frozenset[str] = frozenset()
        self._t0 = time.monotonic()
        self._check_unique()
        self._status = json.dumps({"v": 1, "instance": self.me, "starting": True, "publishing": [], "warm": [],
                                   "roles": {}}).encode()
        # what others publish first (so that a take-over knows where they stopped), then the
        # heartbeats, then the token: an instance is never seen live before it can act
        self.subs = [session.declare_subscriber(f"{prefix}/*/{k}", lambda smp, k=k: self._on_output(smp, k),
                                                allowed_origin=zenoh.Locality.REMOTE) for k in OUTPUT_KINDS]
        self.subs.append(session.declare_subscriber(f"{self.root}/*/heartbeat", self._on_heartbeat,
                                                    allowed_origin=zenoh.Locality.REMOTE))
        self.heartbeat_pub = session.declare_publisher(f"{self.root}/{self.me}/heartbeat")
        self.monitor_pubs: dict[str, zenoh.Publisher] = {}
        self.queryables = [
            session.declare_queryable(f"{self.root}/{self.me}/status", self._on_status_query),
            session.declare_queryable(f"{self.root}/{self.me}/snapshot/*", self._on_snapshot_query),
        ]
        self.live_sub = session.liveliness().declare_subscriber(f"{self.root}/*", self._on_liveliness, history=True)
        self.token = session.liveliness().declare_token(f"{self.root}/{self.me}")

    def _check_unique(self) -> None:
        from moorwatch.service.pipeline.errors import ConfigError

        for reply in self.session.liveliness().get(f"{self.root}/{self.me}", timeout=1.0):
            if reply.ok is not None:
                raise ConfigError(f"fleet.instance = {self.me!r}: an instance of that id is live already on "
                                  f"{self.root}; expected an id unique among the instances")

    # ---- callbacks: hand off only --------------------------------------------------------------
    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        inst = str(sample.key_expr).rsplit("/", 1)[-1]
        self._inbox.append(("live", inst, sample.kind == zenoh.SampleKind.PUT))

    def _on_heartbeat(self, sample: zenoh.Sample) -> None:
        self._inbox.append(("beat", str(sample.key_expr), sample.payload.to_bytes()))

    def _on_output(self, sample: zenoh.Sample, kind: str) -> None:
        site = str(sample.key_expr).split("/")[-2]
        if site in self.held and site not in self.publishing:
            self._outputs.append((site, kind, sample.payload.to_bytes()))

    def _on_status_query(self, q: zenoh.Query) -> None:
        with self._lock:
            body = self._status
        q.reply(f"{self.root}/{self.me}/status", body)  # its own key: a wildcard query gets one per instance

    def _on_snapshot_query(self, q: zenoh.Query) -> None:
        self._inbox.append(("snapq", q))  # answered by the worker, between its rounds

    def _on_snapshot_reply(self, reply: zenoh.Reply, site: str) -> None:
        if reply.ok is not None:
            self._inbox.append(("snap", site, reply.ok.payload.to_bytes()))

    # ---- the worker's part --------------------------------------------------------------------
    def accepts(self, site: str) -> bool:
        """Whether this instance takes a site's input now (it holds the site)."""
        return site in self.held

    def step(self) -> None:
        """Take what the callbacks queued, decide every site again when something changed, act
        on the changes, answer snapshot queries and send the heartbeat when it is due. Runs on
        the service's worker thread, between rounds."""
        while self._outputs:
            self._take_out(*self._outputs.popleft())
        while self._inbox:
            item = self._inbox.popleft()
            getattr(self, f"_take_{item[0]}")(*item[1:])
        self._sync()
        # the first decision waits for the others' tokens and heartbeats (one and a half
        # heartbeats): a newcomer that decided alone would publish every site for a moment
        if self._changed and time.monotonic() - self._t0 >= 1.5 * self.settings.heartbeat_s:
            self._changed = False
            self._decide()
        now = time.monotonic()
        if now - self._last_beat >= self.settings.heartbeat_s:
            self._last_beat = now
            if self.warm() != self._warm_decided:
                self._changed = True  # a window filled here: decide again (and say so)
            self._beat()

    def _take_live(self, inst: str, alive: bool) -> None:
        if inst == self.me:
            return
        if alive:
            self.live.add(inst)
            if inst in self.down:
                self._monitor_alert(inst, firing=False)
        elif inst in self.live:
            self.live.discard(inst)
            gone = self.peers.pop(inst, None)
            if gone is not None and gone.heartbeat and gone.heartbeat.get("stopping"):
                log.info("fleet %s: instance %s stopped in order; its sites are taken over", self.me, inst)
            else:
                log.warning("fleet %s: instance %s is gone (its liveliness token went); it published %d sites",
                            self.me, inst, len(gone.claims) if gone else 0)
                self._monitor_alert(inst, firing=True, sites=sorted(gone.claims) if gone else [])
        self._changed = True

    def _take_beat(self, key: str, payload: bytes) -> None:
        try:
            hb = json.loads(payload)
            inst = hb["instance"]
            peer = _Peer(frozenset(hb.get("warm", [])), frozenset(hb.get("publishing", [])), hb, time.time_ns())
        except (ValueError, KeyError, TypeError):
            log.warning("fleet %s: a heartbeat on %s that is not one: ignored", self.me, key)
            return
        if inst == self.me or inst not in self.live:
            return  # a heartbeat can overtake its token; it counts once the token is seen
        old = self.peers.get(inst)
        self.peers[inst] = peer
        if old is None or old.warm != peer.warm or old.claims != peer.claims:
            self._changed = True

    def _take_out(self, site: str, kind: str, payload: bytes) -> None:
        h = self.handovers.get(site)
        if h is None:
            return
        try:
            h.seen.observe(kind, json.loads(payload))
        except (ValueError, AttributeError):
            pass  # not ours to judge: the publisher's consumers see it as it is

    def _take_snapq(self, q: zenoh.Query) -> None:
        try:
            site = str(q.key_expr).rsplit("/", 1)[-1]
            pipe = self.service.pipelines.get(site)
            if pipe is None or site not in self.held:
                q.reply_err(json.dumps({"reason": f"site {site!r} is not held by {self.me}"}).encode())
            else:
                body = alert_snapshot(pipe, self.histories[site])
                q.reply(f"{self.root}/{self.me}/snapshot/{site}", json.dumps(body).encode())
        finally:
            q.drop()

    def _take_snap(self, site: str, payload: bytes) -> None:
        acq = self.acquired.get(site)
        if acq is not None:
            try:
                acq.snapshot = json.loads(payload)
            except ValueError:
                acq.snapshot = None

    def _sync(self) -> None:
        """Sites being acquired: take the publisher's alert states when this pipeline is at the
        same update; ask again when it has passed it, or after 2 s without an answer."""
        now = time.monotonic()
        for site, acq in list(self.acquired.items()):
            if site in self.publishing:  # nobody had it to give: this instance's states stand
                del self.acquired[site]
                self._changed = True
                continue
            if not self._full(site):
                continue  # the states are taken once the window is full: until then its updates go no_data
            if acq.source not in self.live or site not in self.peers[acq.source].claims:
                acq.source = next((i for i in rank(site, self.live) if i in self.peers
                                   and site in self.peers[i].claims), None)
                acq.snapshot, acq.asked = None, 0.0
                if acq.source is None:
                    continue  # wait for a publisher (or to become it)
            if acq.snapshot is not None:
                why = apply_alert_snapshot(self.service.pipelines[site], acq.snapshot)
                if why is None:
                    del self.acquired[site]
                    self.handovers[site] = Handover(self.settings.keep_s)  # what it computed before: not its
                    self._changed = True
                    log.info("fleet %s: %s has %s's alert states", self.me, site, acq.source)
                    self.service.resynced(site)
                    continue
                if why == "behind":
                    continue
                if why not in ("ahead", "empty"):
                    log.error("fleet %s: site %s: cannot take %s's alert states: %s", self.me, site, acq.source, why)
                    del self.acquired[site]  # its own states stand
                    self._changed = True
                    continue
                acq.snapshot = None
                acq.asked = now - 1.75  # ahead of what it had: ask again in a quarter of a second
            if now - acq.asked > 2.0:
                acq.asked = now
                self.session.get(f"{self.root}/{acq.source}/snapshot/{site}",
                                 lambda r, site=site: self._on_snapshot_reply(r, site), timeout=2.0)

    def warm(self) -> frozenset[str]:
        """The sites this instance holds warm: its window spans the site's window of event time
        received by itself, and its alert states are the publisher's."""
        return frozenset(s for s in self.held if s not in self.acquired and self._full(s))

    def _full(self, site: str) -> bool:
        """Whether the site's window spans its whole length of event time received here."""
        pipe = self.service.pipelines[site]
        start, last = pipe.estimator.started_ns, pipe.last_estimate
        return start is not None and last is not None and last.time_ns - start >= round(pipe.settings.window_s * NS)

    def _decide(self) -> None:
        warm = {i: p.warm for i, p in self.peers.items()}
        claims = {i: p.claims for i, p in self.peers.items()}
        warm[self.me] = self._warm_decided = self.warm()
        claims[self.me] = self.publishing
        before = self.publishing
        d = {site: decide(site, self.me, self.live, warm, claims, self.settings.replicas) for site in self.sites}
        if log.isEnabledFor(logging.DEBUG):  # its arguments cost a sort per instance
            log.debug("fleet %s: deciding: live %s, claims %s, warm %s", self.me, sorted(self.live),
                      {i: sorted(c) for i, c in claims.items()}, {i: sorted(w) for i, w in warm.items()})
        held = frozenset(s for s, x in d.items() if x.role is not None)
        pub = frozenset(s for s, x in d.items() if x.publish)
        for site in held - self.held:  # newly held: a fresh pipeline, alert states from the publisher
            self._reset(site)
            self.acquired[site] = _Acquired()
            self.handovers[site] = Handover(self.settings.keep_s)
            self.histories[site] = StateHistory()
            log.info("fleet %s: now holding %s", self.me, site)
        for site in self.held - held:
            self.handovers.pop(site, None)
            self.histories.pop(site, None)
            self.acquired.pop(site, None)
            self._reset(site)
            log.info("fleet %s: no longer holding %s", self.me, site)
        self.held = held | pub
        for site in pub - self.publishing:
            self._start_publishing(site)
        for site in self.publishing - pub:
            self.service.stop_publishing(site)
            log.info("fleet %s: %s no longer published here (instance %s takes it)", self.me, site, d[site].target)
        self.publishing = pub
        self.decisions = d
        if self.publishing != before:
            self._beat()  # at once: a hand-over waits for it

    def _start_publishing(self, site: str) -> None:
        h = self.handovers.get(site)
        sent = h.unsent() if h is not None else []
        if h is not None and h.seen.latest_ns >= 0:
            self.takeovers += 1
            log.warning("fleet %s: taking over %s; its last output seen at %d ns; %d updates sent on", self.me, site,
                        h.seen.latest_ns, len(sent))
        self.service.start_publishing(site, sent)

    def _reset(self, site: str) -> None:
        old = self.service.pipelines[site]
        self.service.pipelines[site] = SitePipeline(old.settings, old.table)

    def kept(self, site: str, ev: Events, recv_ns: int) -> None:
        """A held site's outputs while another instance publishes it."""
        h = self.handovers.get(site)
        if h is not None:
            h.keep(ev, recv_ns)
        self._record(site, ev)

    def sent(self, site: str, ev: Events) -> None:
        """A site's outputs this instance published."""
        h = self.handovers.get(site)
        if h is not None:
            h.seen.sent(ev)
        self._record(site, ev)

    def _record(self, site: str, ev: Events) -> None:
        hist = self.histories.get(site)
        if hist is not None and ev.estimates:
            hist.record(self.service.pipelines[site])

    # ---- heartbeat, status, monitor alerts ---------------------------------------------------
    def heartbeat(self) -> dict:
        """What the heartbeat and the status say: the instance, its roles per site, its peers,
        the instances down."""
        svc = self.service
        roles = {s: d.role for s, d in self.decisions.items() if d.role is not None}
        now = time.time_ns()
        lag = {}
        for site in self.publishing:
            t = svc.monitor.last_sample_ns.get(site)
            if t is not None:
                lag[site] = round((now - t) / NS, 3)
        return {"v": 1, "instance": self.me, "time_ns": now, "started_ns": self.started_ns,
                "replicas": self.settings.replicas, "publishing": sorted(self.publishing),
                "warm": sorted(self.warm()), "roles": roles, "live": sorted(self.live),
                "backlog": svc.backlog(), "lag_s": lag, "max_lag_s": max(lag.values(), default=None),
                "takeovers": self.takeovers, "down": {i: t for i, t in self.down.items()},
                "stopping": self.stopping}

    def _beat(self) -> None:
        hb = self.heartbeat()
        body = json.dumps(hb).encode()
        self.heartbeat_pub.put(body)
        counts = self.service.monitor.counts
        status = {**hb, "counts": {"received": counts.received, "accepted": counts.accepted,
                                   "dropped": counts.dropped},
                  "peers": {i: {"seen_s_ago": round((time.time_ns() - p.seen_ns) / NS, 3),
                                "publishing": len(p.claims)} for i, p in self.peers.items()}}
        with self._lock:
            self._status = json.dumps(status).encode()

    def _monitor_alert(self, inst: str, firing: bool, sites: list[str] | None = None) -> None:
        """The ``monitor`` alert of ``inst``, sent by the first survivor in rendezvous order."""
        now = time.time_ns()
        since = self.down.get(inst, now)
        if firing:
            self.down[inst] = now
        else:
            self.down.pop(inst, None)
        if rank(f"@monitor/{inst}", self.live - {inst})[0] != self.me:
            return
        msg = {"v": 1, "identity": f"@fleet/{inst}/monitor", "instance": inst, "kind": "monitor",
               "severity": "critical", "state": "firing" if firing else "resolved", "time_ns": now,
               "started_ns": since, "ended_ns": None if firing else now, "raised_by": self.me,
               "sites": sites or [],
               "summary": (f"moorwatch instance {inst} stopped (its liveliness token is gone): its sites are taken "
                           "over by their replicas" if firing else f"moorwatch instance {inst} is back")}
        log.warning("fleet %s: monitor alert %s: %s", self.me, msg["state"], msg["summary"])
        pub = self.monitor_pubs.get(inst)
        if pub is None:
            pub = self.monitor_pubs[inst] = self.session.declare_publisher(
                f"{self.root}/{inst}/monitor", congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(json.dumps(msg).encode())
        self.service.monitor_alert(msg)

    def close(self) -> None:
        """A last heartbeat saying it stops in order (no monitor alert then), the token (the
        others take over at once), then the rest."""
        self.stopping = True
        try:
            self._beat()
        except zenoh.ZError:  # the session is gone already: nobody to tell
            pass
        undeclare(self.token, self.live_sub, *self.subs, *self.queryables, self.heartbeat_pub,
                  *self.monitor_pubs.values())
