"""Silences and acknowledgements: time-bounded, over Zenoh (a put on the site's silence key, or a
query on its alerts key), shown in status, logged to MCAP and applied again by replay."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.replay.run import replay
from moorwatch.service.cli.commands import log_metadata
from moorwatch.service.live import build_service, zenoh_config
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.monitor import Monitor
from moorwatch.service.pipeline.protocol import batch_payload
from moorwatch.service.pipeline.sinks import McapSink, MemorySink
from moorwatch.service.pipeline.sites import build_pipelines
from tests.recent import RECENT_T0
from tests.test_live import free_port

NS = 10**9
T0 = 1_800_000_000 * NS
STORM = Scenario(name="s", description="calm, storm, calm",
                 segments=(Segment(60.0, 8.0, None, 0.10), Segment(180.0, 30.0, None, 0.20),
                           Segment(200.0, 8.0, None, 0.10)))


def _config(**kw):
    return load_config(None, sites=[{"id": "s", "window_s": 60.0, "max_future_s": float("inf")}], **kw)


def _run(mon, blocks, silences: dict[int, dict]):
    """Feed the blocks one message each (received at their last sample's time); before block k
    put ``silences[k]`` on the site's silence key."""
    for k, b in enumerate(blocks):
        recv = int(b.time_ns[-1])
        if k in silences:
            mon.handle("moorwatch/s/silence", json.dumps(silences[k]).encode(), recv)
        mon.handle("moorwatch/s/wind", batch_payload(b), recv)


@pytest.fixture(scope="module")
def blocks():
    return scenario_blocks(STORM, 20.0, 9, T0)


def test_a_silence_marks_its_alerts_for_its_time_only(blocks):
    mem = MemorySink()
    mon = Monitor(build_pipelines(_config()), [mem])
    until = T0 + 200 * NS
    _run(mon, blocks, {30: {"action": "silence", "component": "line_1", "kind": "*", "by": "crew-a",
                            "reason": "line 1 being re-rigged", "until_ns": until}})
    (s,) = mem.silences
    assert s.action == "silence" and s.by == "crew-a" and s.ends_ns == until and s.component == "line_1"
    line1 = [a for a in mem.alerts if a.component == "line_1"]
    others = [a for a in mem.alerts if a.component != "line_1"]
    assert any(a.time_ns < until for a in line1) and any(a.time_ns >= until for a in line1)
    for a in line1:
        assert a.silenced == (s.starts_ns <= a.time_ns < until), a
        assert a.silence_id == (s.id if a.silenced else None)
    assert others and not any(a.silenced for a in others)
    assert not mon.pipelines["s"].silences  # gone once its time is up


def test_an_acknowledgement_lasts_until_its_condition_clears(blocks):
    mem = MemorySink()
    mon = Monitor(build_pipelines(_config()), [mem])
    _run(mon, blocks[:120], {})
    firing = {f["condition"] for f in mon.pipelines["s"].firing_conditions()}
    assert "s/line_2/slack" in firing
    _run(mon, blocks[120:], {0: {"action": "acknowledge", "component": "line_2", "kind": "slack", "by": "Ana",
                                 "reason": "watching it", "duration_s": 3600.0}})
    after = [a for a in mem.alerts if a.condition == "s/line_2/slack" and a.time_ns >= blocks[120].time_ns[0]]
    assert after and after[0].acknowledged_by == "Ana"
    cleared_at = max(a.time_ns for a in after if a.to_state == "normal")
    assert all(a.acknowledged_by == "Ana" for a in after if a.time_ns <= cleared_at)
    assert not mon.pipelines["s"].silences  # the condition cleared: the acknowledgement is over


@pytest.mark.parametrize("request_, detail", [
    ({"action": "silence", "by": "a", "reason": "r"}, "exactly one of until_ns or duration_s"),
    ({"action": "silence", "by": "a", "duration_s": 60.0}, "a silence needs a reason"),
    ({"action": "silence", "reason": "r", "duration_s": 60.0}, "by: Field required"),
    ({"action": "silence", "by": "a", "reason": "r", "duration_s": 30 * 86400.0}, "duration_s: Input should be less"),
    ({"action": "acknowledge", "by": "a", "component": "line_1"}, "names one condition"),
    ({"action": "expire", "by": "a", "id": "nope"}, "id 'nope': no silence or acknowledgement of that id"),
    ({"action": "silence", "by": "a", "reason": "r", "duration_s": 60.0, "component": "line_9"},
     "component 'line_9' is not one of the site's"),
    ({"action": "mute", "by": "a"}, "action: Input should be 'silence', 'acknowledge' or 'expire'"),
])
def test_a_bad_request_is_rejected_naming_the_field(request_, detail):
    mem = MemorySink()
    mon = Monitor(build_pipelines(_config()), [mem])
    mon.handle("moorwatch/s/silence", json.dumps(request_).encode(), T0)
    assert not mem.silences
    assert [r for r in mem.rejections if r[1] == "invalid_silence" and detail in r[2]], mem.rejections


def test_an_expiry_ends_a_silence_at_once(blocks):
    mem = MemorySink()
    mon = Monitor(build_pipelines(_config()), [mem])
    _run(mon, blocks[:40], {10: {"action": "silence", "by": "a", "reason": "test", "duration_s": 3600.0,
                                 "id": "maint-1"}})
    assert "maint-1" in mon.pipelines["s"].silences
    _run(mon, blocks[40:], {0: {"action": "expire", "by": "a", "id": "maint-1"}})
    assert [m.action for m in mem.silences] == ["silence", "expire"]
    assert "maint-1" not in mon.pipelines["s"].silences
    assert not any(a.silenced for a in mem.alerts if a.time_ns >= blocks[40].time_ns[0])


def test_replay_applies_the_logged_silences_again_identically(blocks, tmp_path):
    cfg = _config(mcap={"path": None})
    path = tmp_path / "silenced.mcap"
    sink = McapSink(path, metadata=log_metadata(cfg), flush_s=1e9)
    mon = Monitor(build_pipelines(cfg), [sink])
    _run(mon, blocks, {30: {"action": "silence", "component": "*", "kind": "slack", "by": "crew", "reason": "drill",
                            "duration_s": 120.0},
                       100: {"action": "acknowledge", "component": "nose_lateral", "kind": "overload", "by": "Bo",
                             "duration_s": 600.0}})
    mon.close()
    assert sink.counts["/s/silences"] == 2
    res = replay([path], [], compare=True)
    assert res.comparison["identical"], res.comparison
    silenced = [json.loads(r) for r in _records(path, "/s/alerts") if json.loads(r)["silenced"]]
    acked = [json.loads(r) for r in _records(path, "/s/alerts") if json.loads(r)["acknowledged_by"] == "Bo"]
    assert silenced and acked  # what the comparison held identical includes both


def _records(path, topic):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [m.data for _, ch, m in make_reader(fh).iter_messages(topics=[topic])]


@pytest.mark.timeout(60)
def test_over_zenoh_a_query_sets_a_silence_that_status_shows():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(None, sites=[{"id": "s", "window_s": 60.0}], zenoh={"endpoints": [endpoint]})
    mem = MemorySink()
    with zenoh.open(zenoh_config("router", listen=[endpoint])), \
            zenoh.open(zenoh_config("client", [endpoint])) as svc, zenoh.open(zenoh_config("client", [endpoint])) as c:
        service = build_service(cfg, svc, [mem])
        try:
            time.sleep(0.5)
            for b in scenario_blocks(STORM, 20.0, 9, RECENT_T0)[:20]:
                c.put("moorwatch/s/wind", batch_payload(b))
            req = {"action": "silence", "component": "line_1", "kind": "slack", "by": "crew-a",
                   "reason": "re-rigging", "duration_s": 1800.0}
            (reply,) = list(c.get("moorwatch/s/alerts", payload=json.dumps(req).encode(), timeout=5.0))
            answer = json.loads(reply.ok.payload.to_bytes())
            assert answer["accepted"] and answer["id"]
            bad = list(c.get("moorwatch/s/alerts", payload=b'{"action": "silence", "by": "x"}', timeout=5.0))
            assert bad[0].ok is not None, bad[0].err.payload.to_string()
            refused = json.loads(bad[0].ok.payload.to_bytes())
            assert not refused["accepted"] and "exactly one of until_ns or duration_s" in refused["detail"]
            assert service.wait_idle()
            status = {}
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not status.get("silences"):
                (r,) = list(c.get("moorwatch/s/status", timeout=5.0))
                status = json.loads(r.ok.payload.to_bytes())
                time.sleep(0.2)
            (s,) = status["silences"]
            assert s["id"] == answer["id"] and s["by"] == "crew-a" and s["reason"] == "re-rigging"
            assert s["ends_ns"] - s["starts_ns"] == 1800 * NS
        finally:
            service.close()
    assert [m.id for m in mem.silences] == [answer["id"]]
