"""The fleet's rules (moorwatch.service.pipeline.fleet): rendezvous assignment, who publishes,
what a new publisher sends, and the alert states handed to a new holder."""

from __future__ import annotations

import json
from collections import Counter

from hypothesis import given, settings
from hypothesis import strategies as st

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.events import Events
from moorwatch.service.pipeline.fleet import (
    Handover,
    StateHistory,
    alert_snapshot,
    apply_alert_snapshot,
    decide,
    rank,
    weight,
)
from moorwatch.service.pipeline.protocol import AlertMessage, EstimateMessage
from moorwatch.service.pipeline.site import SitePipeline
from moorwatch.service.pipeline.sites import site_settings

SITES = [f"site-{i:03d}" for i in range(200)]
NAMES = st.lists(st.text("abcdefgh0123456789-", min_size=1, max_size=8), min_size=2, max_size=6, unique=True)


def test_weights_are_the_same_in_every_process():
    # BLAKE2b, not Python's salted hash: a value fixed here holds in any process on any machine
    assert weight("site-a", "i0") == int.from_bytes(__import__("hashlib").blake2b(
        b"site-a\x00i0", digest_size=8).digest(), "big")
    assert rank("site-a", ["i0", "i1", "i2"]) == rank("site-a", ["i2", "i0", "i1"])


def test_sites_spread_evenly_over_instances():
    counts = Counter(rank(s, ["i0", "i1", "i2", "i3"])[0] for s in SITES)
    assert set(counts) == {"i0", "i1", "i2", "i3"}
    assert all(30 <= c <= 70 for c in counts.values()), counts  # 50 each on average


@settings(max_examples=50, deadline=None)
@given(NAMES, st.sampled_from(SITES))
def test_removing_an_instance_moves_only_its_own_sites(names, site):
    """Rendezvous hashing: the order of the others is unchanged when one goes."""
    gone = names[0]
    before = rank(site, names)
    after = rank(site, names[1:])
    assert after == [i for i in before if i != gone]


def _decide_all(live, warm, claims, replicas=2):
    return {me: {s: decide(s, me, live, warm, claims, replicas) for s in SITES[:40]} for me in live}


def test_a_cold_fleet_publishes_each_site_once_from_its_first_ranked_instance():
    live = ["i0", "i1", "i2"]
    views = _decide_all(live, {}, {})
    for s in SITES[:40]:
        pubs = [me for me in live if views[me][s].publish]
        assert pubs == [rank(s, live)[0]]
        holders = [me for me in live if views[me][s].role is not None]
        assert sorted(holders) == sorted(rank(s, live)[:2])


def test_a_cold_newcomer_never_displaces_the_publisher_and_a_warm_one_takes_its_sites():
    s = next(x for x in SITES if rank(x, ["old", "new"])[0] == "new")
    live = ["old", "new"]
    # the newcomer ranks first but is cold: the old publisher keeps the site
    cold = {"old": frozenset(), "new": frozenset()}
    claims = {"old": frozenset({s}), "new": frozenset()}
    assert decide(s, "old", live, cold, claims, 2).publish
    d = decide(s, "new", live, cold, claims, 2)
    assert not d.publish and d.role == "warming" and d.target == "old"
    # warm: the old one stops at once; the new one waits until the old one says it stopped
    warm = {"old": frozenset({s}), "new": frozenset({s})}
    assert not decide(s, "old", live, warm, claims, 2).publish
    d = decide(s, "new", live, warm, claims, 2)
    assert d.target == "new" and not d.publish  # the old one still claims it
    assert decide(s, "new", live, warm, {"old": frozenset(), "new": frozenset()}, 2).publish


def test_when_the_publisher_goes_its_warm_replica_publishes():
    live = ["i0", "i1", "i2"]
    s = SITES[7]
    first, second = rank(s, live)[:2]
    warm = {i: frozenset({s}) for i in (first, second)}
    claims = {first: frozenset({s})}
    assert decide(s, second, live, warm, claims, 2).role == "replica"
    survivors = [i for i in live if i != first]
    d = decide(s, second, survivors, warm, {}, 2)
    assert d.publish and d.role == "primary"


@settings(max_examples=100, deadline=None)
@given(NAMES, st.data())
def test_never_two_publishers_when_the_views_agree(names, data):
    """Whatever the warm and claimed sets, instances that see the same facts never both
    publish a site (a hand-over passes through nobody, never through two)."""
    s = data.draw(st.sampled_from(SITES))
    warm = {i: frozenset({s}) if data.draw(st.booleans()) else frozenset() for i in names}
    claimers = data.draw(st.lists(st.sampled_from(names), max_size=2, unique=True))
    claims = {i: frozenset({s}) for i in claimers}
    pubs = [me for me in names if decide(s, me, names, warm, claims, 2).publish]
    assert len(pubs) <= 1
    if not claimers:  # nobody publishes now: exactly one starts
        assert len(pubs) == 1


def _estimate(t: int) -> EstimateMessage:
    return EstimateMessage(site="s", time_ns=t, window_start_ns=t - 600 * 10**9, mean_speed_m_s=10.0,
                           direction_deg=0.0, sigma_u_m_s=1.0, sigma_v_m_s=1.0, sigma_w_m_s=1.0,
                           turbulence_intensity=0.1, count=12000, availability=1.0, integral_time_s=None,
                           length_scale_u_m=None, length_scale_rel_uncertainty=None, sigma_u_rel_uncertainty=None,
                           sufficient=True, flags=[])


def _alert(t: int, identity: str, to: str) -> AlertMessage:
    site, comp, kind, sev = identity.split("/")
    return AlertMessage(site=site, identity=identity, component=comp, kind=kind, severity=sev, from_state="normal",
                        to_state=to, time_ns=t, probability=0.5, peak_probability=0.5, started_ns=t, ended_ns=None)


def test_a_new_publisher_sends_what_came_after_the_old_ones_last_message():
    h = Handover(keep_s=30.0)
    a, b = "s/line_1/slack/warning", "s/line_1/slack/critical"
    for t in range(1, 6):
        ev = Events(estimates=[_estimate(t * 10**9)])
        if t == 3:
            ev.alerts = [_alert(t * 10**9, a, "pending"), _alert(t * 10**9, b, "pending")]
        h.keep(ev, 0)
    # the old publisher got as far as t = 3, and only the first of that update's two alerts
    h.seen.observe("estimate", {"time_ns": 3 * 10**9})
    h.seen.observe("alerts", {"time_ns": 3 * 10**9, "identity": a, "to_state": "pending"})
    sent = h.unsent()
    assert [m.time_ns for ev, _ in sent for m in ev.estimates] == [4 * 10**9, 5 * 10**9]
    assert [(m.identity, m.time_ns) for ev, _ in sent for m in ev.alerts] == [(b, 3 * 10**9)]
    assert h.unsent() == []  # sent once


def test_a_handover_keeps_only_its_last_seconds():
    h = Handover(keep_s=5.0)
    for t in range(100):
        h.keep(Events(estimates=[_estimate(t * 10**9)]), 0)
    kept = [ev.estimates[0].time_ns // 10**9 for ev, _ in h.kept]
    assert kept[0] >= 94 and kept[-1] == 99


# gusty enough to fire and clear alerts all along (hold times 0)
STORM = Scenario("t", (Segment(60.0, 14.0, 24.0, 0.16, 0.18), Segment(60.0, 24.0, 12.0, 0.18, 0.12),
                       Segment(60.0, 12.0, 24.0, 0.12, 0.18)))


def test_a_new_holder_takes_the_publishers_alert_states_at_its_own_last_update():
    cfg = load_config(None, sites=[{"id": "s", "window_s": 20.0, "alerts": {"for_s": 0.0, "clear_s": 0.0}}])
    st_ = site_settings(cfg.sites[0])
    blocks = scenario_blocks(STORM, 20.0, seed=5, start_ns=10**18)
    ref, new = SitePipeline(st_), SitePipeline(st_)
    hist = StateHistory(size=10)
    states_at = {}
    ref_alerts = []
    for b in blocks[:90]:
        ref_alerts += ref.feed(b).alerts
        hist.record(ref)
        if ref.last_estimate is not None:
            states_at[ref.last_estimate.time_ns] = list(ref.bank.states)
    assert any(a.to_state == "firing" for a in ref_alerts), "the scenario should fire something"
    snap = json.loads(json.dumps(alert_snapshot(ref, hist)))  # as it crosses the wire
    assert [t for t, _ in snap["history"]] == sorted(states_at)[-10:]
    # a newcomer that saw only a little: its own states until it reaches the snapshot's updates
    early = SitePipeline(st_)
    early.feed(blocks[60])
    assert apply_alert_snapshot(early, snap) == "behind"
    # the newcomer, behind the publisher but within its history, takes the states of its own update
    for b in blocks[60:85]:
        new.feed(b)
    assert new.bank.states != states_at[new.last_estimate.time_ns]  # its own, from a cold start
    assert apply_alert_snapshot(new, snap) is None
    assert new.bank.states == states_at[new.last_estimate.time_ns]
    for b in blocks[85:90]:
        new.feed(b)
    assert new.bank.states == ref.bank.states
    # from here on both give the same transitions
    a = [x for b in blocks[90:] for x in ref.feed(b).alerts]
    c = [x for b in blocks[90:] for x in new.feed(b).alerts]
    assert [(x.identity, x.time_ns, x.to_state) for x in a] == [(x.identity, x.time_ns, x.to_state) for x in c]
    assert a, "the rest of the scenario should change some alert"
    # a pipeline that has passed the snapshot's updates asks again
    assert apply_alert_snapshot(new, snap) == "ahead"
