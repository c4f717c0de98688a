"""Several service instances sharing sites: who computes and who publishes each site, and what a
new publisher sends so that consumers see neither a gap nor a duplicate (no Zenoh here; the
transport is ``moorwatch.service.fleet``).

The rules, one site at a time, as every instance evaluates them from the same facts (the live
instances, from their Zenoh liveliness tokens; what each holds warm and which sites each
publishes, from their heartbeats):

- **Rank**: the live instances in rendezvous order (highest random weight: a hash of site and
  instance). Adding or removing one instance moves only the sites it gains or loses.
- **Target publisher**: the first *warm* instance in rank order (its window has been filled from
  samples it received itself, and its alert states were taken from the publisher it replaces);
  if none is warm, whoever publishes the site now (so that a cold newcomer never displaces a
  running one); if nobody does, the first in rank.
- **Holders**: the first ``replicas`` in rank, and the target. A holder receives the site's
  samples and keeps its state; an instance that is no holder drops the site.
- **Publishing**: the target publishes once no other live instance says it does; an instance
  that is not the target stops at once. A hand-over therefore passes through a moment where
  nobody publishes (at most one heartbeat), never one with two publishers.

While it holds a site without publishing it, an instance keeps what it computed (a
:class:`Handover`) and notes what the publisher put out; when it starts publishing it sends first
what was computed after the publisher's last message, so the consumers' stream goes on where it
stopped.
"""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal

from moorwatch.model.timebase import NS
from moorwatch.service.pipeline.events import Events

Role = Literal["primary", "replica", "warming"]


def weight(site: str, instance: str) -> int:
    """The rendezvous weight of ``instance`` for ``site``: 64 bits of BLAKE2b (the same in every
    process and on every machine, unlike Python's ``hash``)."""
    return int.from_bytes(hashlib.blake2b(f"{site}\x00{instance}".encode(), digest_size=8).digest(), "big")


def rank(site: str, instances: Iterable[str]) -> list[str]:
    """``instances`` in rendezvous order for ``site``: the highest weight first (ties, which a
    64-bit hash makes vanishingly rare, by name)."""
    return sorted(instances, key=lambda i: (-weight(site, i), i))


@dataclass(frozen=True)
class Decision:
    """One site as one instance sees it: ``target`` the instance that should publish it,
    ``holders`` those that keep its state, ``role`` this instance's (None: not a holder),
    ``publish`` whether this instance publishes it now."""

    site: str
    target: str
    holders: tuple[str, ...]
    role: Role | None
    publish: bool


def decide(site: str, me: str, live: Iterable[str], warm: dict[str, frozenset[str] | set[str]],
           claims: dict[str, frozenset[str] | set[str]], replicas: int) -> Decision:
    """The rules of the module docstring for ``site`` from instance ``me``'s view. ``live``: the
    live instances (``me`` among them); ``warm`` and ``claims``: per instance, the sites it holds
    warm and the sites it publishes (``me``'s own included); ``replicas``: holders per site
    (>= 1)."""
    order = rank(site, set(live) | {me})
    warm_r = [i for i in order if site in warm.get(i, ())]
    claimed = [i for i in order if site in claims.get(i, ())]
    target = warm_r[0] if warm_r else (claimed[0] if claimed else order[0])
    holders = tuple(dict.fromkeys([*order[:max(1, replicas)], target]))
    others = any(i != me for i in claimed)
    publish = target == me and not others
    if publish:
        role: Role | None = "primary"
    elif me in holders:
        role = "replica" if site in warm.get(me, ()) else "warming"
    else:
        role = None
    return Decision(site, target, holders, role, publish)


@dataclass
class Seen:
    """What the publisher of a site was seen to put out: the event time of its last estimate,
    loads and alert messages, and the alert transitions at the last alert time (identity,
    to_state), since several share one time."""

    estimate_ns: int = -1
    loads_ns: int = -1
    alert_ns: int = -1
    alert_keys: set[tuple[str, str]] = field(default_factory=set)
    silence_ids: deque = field(default_factory=lambda: deque(maxlen=256))

    def observe(self, kind: str, msg: dict) -> None:
        """One message the publisher put on ``<prefix>/<site>/<kind>`` (decoded JSON)."""
        t = msg.get("time_ns")
        if not isinstance(t, int):
            return
        if kind == "estimate":
            self.estimate_ns = max(self.estimate_ns, t)
        elif kind == "loads":
            self.loads_ns = max(self.loads_ns, t)
        elif kind == "alerts" and not msg.get("current"):
            self._alert(t, str(msg.get("identity")), str(msg.get("to_state")))
        elif kind == "silences":
            self.silence_ids.append((msg.get("id"), msg.get("action"), t))

    def _alert(self, t: int, identity: str, to_state: str) -> None:
        if t > self.alert_ns:
            self.alert_ns, self.alert_keys = t, set()
        if t == self.alert_ns:
            self.alert_keys.add((identity, to_state))

    def sent(self, ev: Events) -> None:
        """What this instance itself published (so that, should it publish again after a
        hand-over, it never sends its own messages twice)."""
        if ev.estimates:
            self.estimate_ns = max(self.estimate_ns, ev.estimates[-1].time_ns)
        if ev.loads:
            self.loads_ns = max(self.loads_ns, ev.loads[-1].time_ns)
        for a in ev.alerts:
            if not a.current:
                self._alert(a.time_ns, a.identity, a.to_state)
        for m in ev.silences:
            self.silence_ids.append((m.id, m.action, m.time_ns))

    @property
    def latest_ns(self) -> int:
        return max(self.estimate_ns, self.loads_ns, self.alert_ns)


class Handover:
    """A held site's outputs, kept while another instance publishes them: the last ``keep_s`` of
    event time (and at most ``max_updates`` calls), and what the publisher was seen to send."""

    def __init__(self, keep_s: float = 30.0, max_updates: int = 2_000):
        self.keep_ns = round(keep_s * NS)
        self.kept: deque[tuple[Events, int]] = deque(maxlen=max_updates)
        self.seen = Seen()

    def keep(self, ev: Events, recv_ns: int) -> None:
        """One call's events (as the sinks get them), received at ``recv_ns``."""
        self.kept.append((ev, recv_ns))
        newest = _latest(ev)
        while self.kept and newest is not None:
            t = _latest(self.kept[0][0])
            if t is None or t >= newest - self.keep_ns:
                break
            self.kept.popleft()

    def unsent(self) -> list[tuple[Events, int]]:
        """What was computed after what the publisher was seen to send, in order: the events of
        each kept call, less what the publisher sent already; the kept calls are then
        forgotten."""
        s = self.seen
        out = []
        for ev, recv_ns in self.kept:
            rest = Events(
                estimates=[m for m in ev.estimates if m.time_ns > s.estimate_ns],
                loads=[m for m in ev.loads if m.time_ns > s.loads_ns],
                alerts=[a for a in ev.alerts if a.time_ns > s.alert_ns
                        or (a.time_ns == s.alert_ns and (a.identity, a.to_state) not in s.alert_keys)],
                silences=[m for m in ev.silences if (m.id, m.action, m.time_ns) not in s.silence_ids])
            if rest.estimates or rest.loads or rest.alerts or rest.silences:
                out.append((rest, recv_ns))
        self.kept.clear()
        return out


def _latest(ev: Events) -> int | None:
    times = [m.time_ns for m in ev.estimates] + [m.time_ns for m in ev.loads] + [m.time_ns for m in ev.alerts]
    return max(times) if times else None


class StateHistory:
    """A held site's alert states after each of its recent updates (at most ``size``), so that a
    new holder can take the states of the update it has itself just made, whichever of the two
    is ahead when it asks."""

    def __init__(self, size: int = 120):
        self.entries: deque[tuple[int, tuple]] = deque(maxlen=size)

    def record(self, pipe) -> None:
        """After a call of ``pipe`` that made updates: its states now, at its last update."""
        last = pipe.last_estimate
        if last is not None and (not self.entries or self.entries[-1][0] != last.time_ns):
            self.entries.append((last.time_ns, tuple(pipe.bank.states)))


def alert_snapshot(pipe, history: StateHistory) -> dict:
    """A site pipeline's alert states, to hand to an instance that starts holding the site:
    ``history`` each recent update's event time (ns) and every rule's state (fields in
    :class:`moorwatch.model.alerts.AlertState`'s order, from ``history``), ``identities`` the
    rules' order, and the silences in force."""
    from dataclasses import astuple

    entries = list(history.entries)
    return {"site": pipe.settings.site, "identities": [r.identity for r in pipe.bank.rules],
            "history": [[t, [list(astuple(x)) for x in states]] for t, states in entries],
            "silences": [m.model_dump() for m in pipe.silences.values()]}


def apply_alert_snapshot(pipe, snap: dict) -> str | None:
    """Take the states of ``snap`` (:func:`alert_snapshot` of the publisher) at this pipeline's
    last update: returns None when taken, else why not (``'behind'``: this pipeline has not
    reached the snapshot's updates yet, wait; ``'ahead'``: it has passed them, ask again;
    ``'empty'``; or a mismatch of rules, which is final)."""
    from moorwatch.model.alerts import AlertState
    from moorwatch.service.pipeline.protocol import SilenceMessage

    hist = snap.get("history") or []
    if not hist:
        return "empty"
    last = pipe.last_estimate
    if last is None or last.time_ns < hist[0][0]:
        return "behind"
    at = {t: states for t, states in hist}
    if last.time_ns not in at:
        return "ahead" if last.time_ns > hist[-1][0] else "behind"
    ids = [r.identity for r in pipe.bank.rules]
    if snap.get("identities") != ids:
        return f"the publisher's rules {snap.get('identities')} are not this instance's {ids}"
    pipe.bank.states = [AlertState(*x) for x in at[last.time_ns]]
    pipe.silences = {m["id"]: SilenceMessage(**m) for m in snap.get("silences") or []}
    pipe.alerts_version += 1
    return None
