"""The estimator's short ways against its reference, every check in turn (``_feed_full``): the
block path (``WindEstimator.feed_blocks``, what replay and a site's flood of messages go
through) and one message's short way (``feed``, what the live service's usual message takes)
give the same estimates to the bit, the same verdicts and the same state after, on streams with
every fault the estimator checks, cut into messages aligned with its intervals and not, grouped
into blocks at random."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moorwatch.model import synthesis as syn
from moorwatch.model.turbulence import WindState
from moorwatch.model.wind import NS, Fed, SampleBatch, WindEstimator
from moorwatch.model.wind.quality import QualityConfig
from moorwatch.model.wind.sites import feed_sites

RATE = 20.0
T0 = 1_800_000_000 * NS


def _plain(b: SampleBatch) -> SampleBatch:
    """Without the optional fields (the usual wire message: time and three components)."""
    return SampleBatch(b.time_ns, b.u_m_s, b.v_m_s, b.w_m_s)


def _concat(parts: list[SampleBatch]) -> tuple[SampleBatch, list[int]]:
    bounds = [0]
    for p in parts:
        bounds.append(bounds[-1] + len(p))

    def cat(name):
        arrs = [getattr(p, name) for p in parts]
        return None if arrs[0] is None else np.concatenate(arrs)

    return SampleBatch(cat("time_ns"), cat("u_m_s"), cat("v_m_s"), cat("w_m_s"), cat("temperature_k"),
                       cat("diagnostic"), cat("valid")), bounds


def _state(est: WindEstimator) -> tuple:
    return (dict(est.rejections), est.accepted, est.gaps, est.stuck_seen, est.clock_resets, list(est.outages),
            est.outages_seen,
            est._published_upto, est._last_time, est._last_value, est._same_run, est._outlier_run, est._late_run,
            est._main.acc.tolist(), est._spike_win.acc.tolist(), est._bins.sums.tobytes(), est._bins.index.tolist(),
            est._bins.max_index, est._main.first, est._main._queries, est._spike_win.first, est._spike_win._queries,
            est._seen.tolist(), est._seen_head, est._raw_t.tolist(), est._raw_x.tobytes(), est._raw_head, est._raw_len,
            est._scale, est._scale_at, est._spike_ref is None or est._spike_ref[0])


def _stream(seed: int, faults: bool, optional: bool, aligned: bool) -> list[SampleBatch]:
    rng = np.random.default_rng(seed)
    b, _ = syn.sonic_record(WindState(14.0, 1.6), 250.0, RATE, 420.0, rng, syn.SensorPose(10.0, 2.0, 0.0),
                            start_ns=T0)
    if faults:
        b, _ = syn.add_spikes(b, 0.01, 12.0, rng)
        b = syn.drop(b, 0.05, rng)
        b = syn.nan_bursts(b, 3, 20, rng)
        b = syn.stuck(b, 2000, 40)
        b = syn.duplicate(b, 0.005, rng)
        b = syn.reorder(b, 0.005, rng)
        # two outages (gap_s is 2 s): one between messages of one-second blocks, one within a message
        t = b.time_ns - T0
        b = syn._take(b, np.flatnonzero(((t < 150 * NS) | (t >= 153 * NS)) & ((t < 300_500_000_000) | (t >= 305 * NS))))
        if optional:  # the sensor's own fields: a diagnostic word, temperatures out of range, validity off
            b = syn.flag_diagnostics(b, 0.002, rng)
            temp = b.temperature_k.copy()
            temp[rng.choice(len(b), size=len(b) // 300, replace=False)] = 400.0
            valid = rng.random(len(b)) > 0.003
            b = SampleBatch(b.time_ns, b.u_m_s, b.v_m_s, b.w_m_s, temp, b.diagnostic, valid)
    if not optional:
        b = _plain(b)
    if aligned:
        return syn.split(b)
    cuts = np.sort(rng.choice(np.arange(1, len(b)), size=len(b) // 17, replace=False))
    edges = [0, *cuts.tolist(), len(b)]
    return [SampleBatch(b.time_ns[a:z], b.u_m_s[a:z], b.v_m_s[a:z], b.w_m_s[a:z],
                        None if b.temperature_k is None else b.temperature_k[a:z],
                        None if b.diagnostic is None else b.diagnostic[a:z],
                        None if b.valid is None else b.valid[a:z]) for a, z in zip(edges[:-1], edges[1:], strict=True)]


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), faults=st.booleans(), optional=st.booleans(), aligned=st.booleans(),
       group=st.integers(2, 64), received=st.sampled_from(["none", "on time", "some ahead"]))
def test_blocks_give_what_messages_one_at_a_time_give(seed, faults, optional, aligned, group, received):
    messages = _stream(seed, faults, optional, aligned)
    rng = np.random.default_rng(seed + 1)
    recv = []
    for m in messages:
        if received == "none" or len(m) == 0:
            recv.append(None)
        else:  # a message received as its last sample was taken, or a few sent from the future
            late = int(m.time_ns.max()) + 50_000_000
            recv.append(late - 10 * NS if received == "some ahead" and rng.random() < 0.02 else late)
    q = QualityConfig()
    one = WindEstimator("s", RATE, window_s=120.0, quality=q)
    many = WindEstimator("s", RATE, window_s=120.0, quality=q)
    each = WindEstimator("s", RATE, window_s=120.0, quality=q)
    pairs = list(zip(messages, recv if received != "none" else [None] * len(recv), strict=True))
    want = [one._feed_full(m, r) for m, r in pairs]
    alone = [each.feed(m, r) for m, r in pairs]
    got = []
    k = 0
    while k < len(messages):
        n = int(rng.integers(1, group + 1))
        batch, bounds = _concat(messages[k:k + n])
        many.feed_blocks(batch, bounds, recv[k:k + n] if received != "none" else None, got)
        k += n
    assert len(got) == len(want) == len(alone)
    for w, g, a in zip(want, got, alone, strict=True):
        assert repr(g.estimates) == repr(w.estimates) == repr(a.estimates)  # every float to the bit, NaN too
        assert g.verdicts.tolist() == w.verdicts.tolist() == a.verdicts.tolist()
        assert g.outages == w.outages == a.outages  # each outage reported by the message that revealed it
    assert _state(many) == _state(one) == _state(each)


def test_a_clean_stream_takes_the_short_ways_and_a_spike_leaves_them_for_one_message():
    """The short ways are the ones taken for the usual stream (no message goes through
    ``_feed_full``), in blocks and one message at a time, and a message with a spike candidate
    goes through ``_feed_full`` alone."""
    rng = np.random.default_rng(3)
    b, _ = syn.sonic_record(WindState(12.0, 1.2), 90.0, RATE, 400.0, rng, start_ns=T0)
    messages = syn.split(_plain(b))
    spiky = messages[350]
    spiky.u_m_s[7] += 25.0  # far beyond the reference's 5.5 sigma
    for blocks in (True, False):
        est = WindEstimator("s", RATE, window_s=120.0)
        calls = []
        full = est._feed_full

        def counted(batch, received_ns=None, full=full, calls=calls):
            calls.append(len(batch))
            return full(batch, received_ns)

        est._feed_full = counted
        if blocks:
            batch, bounds = _concat(messages)
            out = est.feed_blocks(batch, bounds, None)
        else:
            out = [est.feed(m) for m in messages]
        assert len(out) == len(messages)
        assert calls == [len(spiky)]
        assert out[350].verdicts.tolist().count(10) == 1  # Reason.SPIKE
        assert est.rejections["spike"] == 1


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), faults=st.lists(st.booleans(), min_size=4, max_size=4),
       optional=st.booleans(), skip=st.floats(0.0, 0.3), received=st.sampled_from(["none", "on time", "some ahead"]))
def test_sites_together_give_what_each_site_alone_gives(seed, faults, optional, skip, received):
    """``feed_sites`` (a service's round with one message from each of several sites) against
    each site's own ``feed`` and its reference ``_feed_full``: the same estimates to the bit,
    verdicts and state after, for four sites with their own limits and faults, each missing
    rounds at random (so that the rounds' sites and message sizes differ)."""
    rng = np.random.default_rng(seed + 7)
    streams = [_stream(seed + 31 * k, faults[k], optional, True) for k in range(4)]
    qualities = [QualityConfig(), QualityConfig(spike_sigmas=4.0), QualityConfig(max_component_m_s=22.0),
                 QualityConfig(max_future_s=0.5)]

    def make():
        return [WindEstimator(f"s{k}", RATE, window_s=120.0, quality=qualities[k]) for k in range(4)]

    ref, alone, together = make(), make(), make()
    pos = [0] * 4
    while any(p < len(s) for p, s in zip(pos, streams, strict=True)):
        sites = [k for k in range(4) if pos[k] < len(streams[k]) and rng.random() >= skip]
        msgs = [streams[k][pos[k]] for k in sites]
        recv = []
        for m in msgs:
            if received == "none" or len(m) == 0:
                recv.append(None)
            else:
                late = int(m.time_ns.max()) + 50_000_000
                recv.append(late - 10 * NS if received == "some ahead" and rng.random() < 0.02 else late)
        got = feed_sites([together[k] for k in sites], msgs, recv)
        for k, m, r, g in zip(sites, msgs, recv, got, strict=True):
            w, a = ref[k]._feed_full(m, r), alone[k].feed(m, r)
            assert repr(g.estimates) == repr(w.estimates) == repr(a.estimates)
            assert g.verdicts.tolist() == w.verdicts.tolist() == a.verdicts.tolist()
            assert g.outages == w.outages == a.outages
            pos[k] += 1
    for k in range(4):
        assert _state(together[k]) == _state(ref[k]) == _state(alone[k])


def test_a_clean_round_of_sites_is_taken_together():
    """The usual round (every site's message clean) takes the stacked way: no site's ``feed``
    is called once the windows have their reference velocity, and a site whose message holds
    a spike candidate goes through ``feed`` alone."""
    rng = np.random.default_rng(5)
    streams = []
    for k in range(5):
        b, _ = syn.sonic_record(WindState(10.0 + k, 1.2), 90.0, RATE, 300.0, rng, start_ns=T0)
        streams.append(syn.split(_plain(b)))
    streams[2][250].u_m_s[4] += 25.0
    ests = [WindEstimator(f"s{k}", RATE, window_s=120.0) for k in range(5)]
    calls: list[tuple[int, int]] = []
    for k, e in enumerate(ests):
        feed = e.feed

        def counted(batch, received_ns=None, feed=feed, k=k):
            calls.append((k, int(batch.time_ns[0])))
            return feed(batch, received_ns)

        e.feed = counted
    for r in range(len(streams[0])):
        out = feed_sites(ests, [s[r] for s in streams], [None] * 5)
        assert all(isinstance(f, Fed) for f in out)
    assert [c for c in calls if c[1] > T0] == [(2, int(streams[2][250].time_ns[0]))]
    assert ests[2].rejections["spike"] == 1


def test_a_fault_in_one_sites_estimate_is_that_sites_result_alone():
    """A site whose estimate raises gets the exception as its message's result; the other
    sites of the round get what they would alone, and a limit beyond int64's range (a huge
    max_future_s) is no fault."""
    rng = np.random.default_rng(8)
    streams = []
    for k in range(4):
        b, _ = syn.sonic_record(WindState(9.0 + k, 1.0), 60.0, RATE, 200.0, rng, start_ns=T0)
        streams.append(syn.split(_plain(b)))
    q = QualityConfig(max_future_s=1e12)
    ests = [WindEstimator(f"s{k}", RATE, window_s=60.0, quality=q) for k in range(4)]
    alone = [WindEstimator(f"s{k}", RATE, window_s=60.0, quality=q) for k in range(4)]
    real = ests[1]._estimate_with
    bad_round = 150

    def broken(*a, **kw):
        if state["round"] == bad_round:
            raise RuntimeError("a bug")
        return real(*a, **kw)

    state = {"round": 0}
    ests[1]._estimate_with = broken
    for r in range(len(streams[0])):
        state["round"] = r
        recv = [int(s[r].time_ns[-1]) + 50_000_000 for s in streams]
        got = feed_sites(ests, [s[r] for s in streams], recv)
        for k in range(4):
            want = alone[k].feed(streams[k][r], recv[k])
            if k == 1 and r == bad_round:
                assert isinstance(got[k], RuntimeError)
            elif k != 1 or r < bad_round:  # (after its fault, the broken site's state is its own)
                assert repr(got[k].estimates) == repr(want.estimates)
