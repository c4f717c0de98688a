"""The monitor core without Zenoh: a burst of messages handled as one batch loses nothing good."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moorwatch.model.synthesis import SensorPose, sonic_record, split
from moorwatch.model.turbulence import WindState
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.monitor import ErrorPolicy, Monitor, SiteInput
from moorwatch.service.pipeline.protocol import batch_payload, parse_wind
from moorwatch.service.pipeline.sinks import MemorySink
from moorwatch.service.pipeline.sites import build_pipelines

T0 = 1_800_000_000 * 10**9


def _setup(n_sites: int = 3):
    cfg = load_config(None, sites=[{"id": f"m{i}", "window_s": 10.0} for i in range(n_sites)])
    rng = np.random.default_rng(11)
    blocks = {f"m{i}": [batch_payload(b) for b in split(sonic_record(WindState(12.0 + i, 1.0), 270.0, 20.0, 14, rng,
                                                                     SensorPose(0.0), T0)[0])]
              for i in range(n_sites)}
    return cfg, blocks


def _received(k: int) -> int:
    """When block k (samples over [T0 + k, T0 + k + 1) s) was received: half a second after its end."""
    return T0 + (k + 1) * 10**9 + 500_000_000


def test_a_batch_with_bad_messages_gives_what_one_at_a_time_gives():
    cfg, blocks = _setup()
    one, many = MemorySink(), MemorySink()
    mon1 = Monitor(build_pipelines(cfg), [one])
    monb = Monitor(build_pipelines(cfg), [many])
    recv = T0 + 12 * 10**9 + 500_000_000
    bad = [("moorwatch/m0/wind", b"{not json", recv), ("moorwatch/zz/wind", blocks["m0"][0], recv),
           ("moorwatch/m1/wind", json.dumps({"v": 1, "samples": [{"time_ns": 5, "u_m_s": "x", "v_m_s": 0,
                                                                  "w_m_s": 0}]}).encode(), recv)]
    for k in range(14):
        items = [(f"moorwatch/{s}/wind", blocks[s][k], _received(k)) for s in blocks]
        if k == 12:
            items = items[:1] + bad + items[1:]
        for it in items:
            mon1.handle(*it)
        monb.handle_many(items)
    assert mon1.counts == monb.counts and mon1.rejections == monb.rejections
    assert monb.rejections["malformed_json"] == 1 and monb.rejections["unknown_site"] == 1
    assert monb.counts.accepted == sum(len(json.loads(b)["samples"]) for v in blocks.values() for b in v)
    for kind in ("estimates", "loads", "alerts", "rejections"):
        a, b = getattr(one, kind), getattr(many, kind)
        assert [x if isinstance(x, tuple) else x.model_dump_json() for x in a] == \
               [x if isinstance(x, tuple) else x.model_dump_json() for x in b], kind
    assert len(many.loads) >= 3 * 3


class _Broken(Exception):
    pass


def test_an_unexpected_error_in_one_message_spoils_only_that_message():
    cfg, blocks = _setup()
    mem = MemorySink()
    mon = Monitor(build_pipelines(cfg), [mem])
    est = mon.pipelines["m1"].estimator
    real = est._publish_until  # what every way through the estimator calls first with a message's samples

    def publish_until(t):
        if t >= T0 + 12 * 10**9:
            raise _Broken("a bug")
        return real(t)

    est._publish_until = publish_until
    for k in range(14):
        mon.handle_many([(f"moorwatch/{s}/wind", blocks[s][k], _received(k)) for s in blocks])
    assert mon.rejections["internal_error"] == 2  # m1's last two messages
    per_site = {s: sum(1 for x in mem.loads if x.site == s) for s in blocks}
    assert per_site["m0"] == per_site["m2"] > per_site["m1"]
    assert mon.counts.accepted == sum(len(json.loads(b)["samples"]) for v in blocks.values() for b in v) - 40


class _FailingSink(MemorySink):
    def events(self, site, ev, recv_ns) -> None:
        raise OSError("no space left on device")


def test_the_error_policy_decides_what_a_failing_sink_does():
    """ISOLATE (the live service): a failing sink is counted and the others still get every
    event; RAISE (replay): the run stops with the sink's error."""
    cfg, blocks = _setup(1)
    good = MemorySink()
    mon = Monitor(build_pipelines(cfg), [_FailingSink(), good], errors=ErrorPolicy.ISOLATE)
    for k in range(14):
        mon.handle("moorwatch/m0/wind", blocks["m0"][k], _received(k))
    assert mon.sink_errors == 14 and len(good.estimates) > 0 and mon.rejections["internal_error"] == 0
    strict = Monitor(build_pipelines(cfg), [_FailingSink()], errors=ErrorPolicy.RAISE)
    with pytest.raises(OSError, match="no space left"):
        for k in range(14):
            strict.handle("moorwatch/m0/wind", blocks["m0"][k], _received(k))


def test_feed_returns_what_each_input_produced():
    """The one entry: per input its estimates, each sample's verdict and the events the sinks
    got; an input for a site that is not configured is rejected and produces nothing."""
    cfg, blocks = _setup(1)
    mem = MemorySink()
    mon = Monitor(build_pipelines(cfg), [mem])
    results = []
    for k in range(14):
        _, samples, _ = parse_wind(blocks["m0"][k])
        samples = list(samples)
        samples[3] = samples[3].model_copy(update={"u_m_s": float("nan")})
        results += mon.feed([SiteInput("m0", samples, _received(k)), SiteInput("nowhere", samples, _received(k))])
    mine = [r for r in results if r.site == "m0"]
    assert all(r.verdicts[3] == "non_finite" and r.verdicts.count("") == len(r.verdicts) - 1 for r in mine)
    assert sum(len(r.estimates) for r in mine) == len(mem.estimates) > 0
    assert [m.time_ns for r in mine for m in r.events.estimates] == [e.time_ns for r in mine for e in r.estimates]
    assert all(not r.estimates for r in results if r.site == "nowhere")
    assert mon.rejections["unknown_site"] == 14 and mon.rejections["non_finite"] == 14
    assert mon.counts.received == 28


def test_a_future_sample_or_a_wildcard_key_blinds_no_site():
    """A sample stamped an hour after its message was received is rejected as 'future' under its
    own site, and the message's other samples and every later message are taken; a put on a
    wildcard key (<prefix>/m0/*) is nobody's wind. The log this makes replays to the same
    outputs (the recorded receive times give the same verdicts)."""
    cfg, blocks = _setup(1)
    mem = MemorySink()
    mon = Monitor(build_pipelines(cfg), [mem])
    for k in range(14):
        payload = blocks["m0"][k]
        if k == 11:
            body = json.loads(payload)
            body["samples"][4]["time_ns"] += 3600 * 10**9
            payload = json.dumps(body).encode()
            mon.handle("moorwatch/m0/*", blocks["m0"][k], _received(k))
        mon.handle("moorwatch/m0/wind", payload, _received(k))
    assert dict(mon.rejections) == {"future": 1, "invalid_key": 1}
    assert mon.site_counts["m0"]["rejected.future"] == 1 and mon.site_counts["m0"]["rejected.invalid_key"] == 1
    assert mon.counts.accepted == 14 * 20 - 1
    assert [e.time_ns for e in mem.estimates] == [T0 + k * 10**9 for k in range(1, 14)]
