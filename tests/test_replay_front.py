"""The replay's front half (the scan and the estimators) in a child process gives what the
replaying process alone gives: the same estimates, loads, alerts, rejections, samples and
result, and the same log written with them (moorwatch.replay.front)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

import moorwatch.replay.front as front_mod
import moorwatch.replay.run as run_mod
from moorwatch.model import synthesis as syn
from moorwatch.model.timebase import NS
from moorwatch.replay.errors import LogError
from moorwatch.replay.run import replay
from moorwatch.replay.sources import FieldMapping
from moorwatch.service.cli.commands import log_metadata
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.protocol import SonicSample
from moorwatch.service.pipeline.sinks import McapSink, MemorySink

GOLDEN = Path(__file__).parent / "data" / "golden.mcap"
T0 = 1_800_000_000 * 10**9
SC = syn.Scenario("front", (syn.Segment(150.0, 12.0, 22.0, 0.12, 0.16), syn.Segment(150.0, 22.0, 9.0, 0.16)))


def _outputs(mem: MemorySink) -> tuple:
    return ([e.model_dump_json() for e in mem.estimates], [x.model_dump_json() for x in mem.loads],
            [a.model_dump_json() for a in mem.alerts], [s.model_dump_json() for s in mem.silences], mem.rejections,
            [(site, s.model_dump_json()) for site, s in mem.samples_in])


def _result(r) -> tuple:
    return (r.inputs, r.samples, r.accepted, r.rejected, r.estimates, r.loads, r.alerts, r.first_ns, r.last_ns,
            r.truncated, r.comparison)


def _messages(path: Path) -> list[tuple]:
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.publish_time, m.data)
                for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def _both(paths, tmp_path: Path, **kw) -> tuple:
    """(inline, front): each the memory sink's outputs, the result and the messages of the log
    written beside."""
    got = []
    for front in (False, True):
        mem = MemorySink()
        out = tmp_path / f"out-{front}.mcap"
        r = replay(paths, [mem, McapSink(out, background=front)], front=front, **kw)
        got.append((_outputs(mem), _result(r), _messages(out)))
    return got[0], got[1]


def test_the_golden_log_replays_the_same_with_the_front_in_a_child(tmp_path):
    """Two sites' inputs (one unknown), rejections of every kind, a silence and an
    acknowledgement, compared with the recorded outputs: the same either way."""
    inline, front = _both([GOLDEN], tmp_path, compare=True)
    assert inline == front
    outputs, result, messages = inline
    assert len(outputs[0]) > 500 and len(outputs[2]) > 20 and outputs[3] and len(outputs[4]) > 50
    assert result[-1]["identical"] and len(messages) > 2000


def _site_log(path: Path, sites: list[str], configured: int) -> None:
    """Several sites' one-second blocks interleaved, as one service logs them, with spikes,
    dropped samples, a stuck run, duplicates, samples out of order and two outages; the
    configuration of the first ``configured`` sites only (the others are unknown to it)."""
    cfg = load_config(None, sites=[{"id": s, "window_s": 60.0} for s in sites[:configured]], mcap={"path": None})
    sink = McapSink(path, metadata=log_metadata(cfg), flush_s=1e9)
    per_site = []
    for k in range(len(sites)):
        rng = np.random.default_rng(k)
        b, _, _ = syn.scenario_record(SC, 20.0, rng, syn.SensorPose(0.0, 2.0, -1.0), T0)
        b, _ = syn.add_spikes(b, 0.004, 10.0, rng)
        b = syn.drop(b, 0.02, rng)
        b = syn.stuck(b, 3000 + 500 * k, 30)
        b = syn.duplicate(b, 0.003, rng)
        b = syn.reorder(b, 0.003, rng)
        t = b.time_ns - T0
        b = syn._take(b, np.flatnonzero(((t < 100 * NS) | (t >= 104 * NS)) & ((t < 170_500_000_000) | (t >= 175 * NS))))
        per_site.append(syn.split(b))
    for blocks in zip(*per_site, strict=False):
        for site, b in zip(sites, blocks, strict=True):
            samples = [SonicSample(time_ns=int(t), u_m_s=float(u), v_m_s=float(v), w_m_s=float(w))
                       for t, u, v, w in zip(b.time_ns, b.u_m_s, b.v_m_s, b.w_m_s, strict=True)]
            sink.samples(site, samples, int(b.time_ns.max()) + 50_000_000)
    sink.close()


def test_several_sites_with_faults_replay_the_same_with_the_front_in_a_child(tmp_path, monkeypatch):
    """Four sites' interleaved blocks (one unknown to the configuration) with every fault the
    estimator checks and two outages each, in small batches (so that the child's estimator
    groups span several of the parent's batches and a site's block many groups; the replay's
    own batches are the golden log's test): the same either way."""
    monkeypatch.setattr(run_mod, "BATCH", 7)
    log = tmp_path / "sites.mcap"
    _site_log(log, ["s0", "s1", "s2", "s3"], configured=3)
    inline, front = _both([log], tmp_path)
    assert inline == front
    outputs, result, _ = inline
    assert result[3].get("unknown_site") and result[3].get("spike") and result[3].get("stuck")
    assert len(outputs[1]) > 500
    # a time range and one site
    lo, hi = T0 + 90 * NS, T0 + 200 * NS
    inline, front = _both([log], tmp_path, start_ns=lo, end_ns=hi, sites=["s1"])
    assert inline == front
    assert inline[1][7] >= lo and inline[1][8] < hi and {m[0].split("/")[1] for m in inline[2]} == {"s1"}


def test_the_site_counts_every_outage_at_the_message_that_revealed_it(tmp_path, monkeypatch):
    """Two outages 70 s apart, both within one batch of the monitor (of 256 inputs): each
    counted once, with the front in a child and without."""
    from moorwatch.replay.run import replay as run_replay
    from moorwatch.service.pipeline import monitor as monitor_mod

    monkeypatch.setattr(run_mod, "BATCH", 256)
    log = tmp_path / "one.mcap"
    _site_log(log, ["s0"], configured=1)
    counts = []
    real = monitor_mod.Monitor.close

    def keep(self):
        counts.append(self.site_counts["s0"]["outages"])
        real(self)

    for front in (False, True):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(monitor_mod.Monitor, "close", keep)
            run_replay([log], [], front=front)
    assert counts == [2, 2]


def test_a_foreign_log_replays_the_same_with_the_front_in_a_child(tmp_path):
    path = tmp_path / "foreign.mcap"
    rng = np.random.default_rng(3)
    b, _, _ = syn.scenario_record(SC, 20.0, rng, syn.SensorPose(0.0, 2.0, -1.0), T0)
    b, _ = syn.add_spikes(b, 0.004, 10.0, rng)
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2ish", library="a test's own writer")
        sid = w.register_schema("acme/Sonic", "jsonschema", b'{"type": "object"}')
        ch = w.register_channel("/anemometer", "json", sid)
        for i in range(len(b)):
            t = int(b.time_ns[i])
            msg = {"header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}}, "Ux": float(b.u_m_s[i]),
                   "Uy": float(b.v_m_s[i]), "Uz": float(b.w_m_s[i])}
            w.add_message(ch, log_time=t + 5_000_000, data=json.dumps(msg).encode(), publish_time=t)
        w.add_message(ch, log_time=T0 + 7, data=b'{"header": {}, "Ux": 1}', publish_time=T0 + 7)
        w.finish()
    cfg = load_config(None, sites=[{"id": "acme", "window_s": 60.0}], mcap={"path": None})
    mapping = FieldMapping.parse("u=Ux,v=Uy,w=Uz,time=header.stamp")
    inline, front = _both([path], tmp_path, config=cfg, topic="/anemometer", mapping=mapping)
    assert inline == front
    assert len(inline[0][1]) > 200 and inline[1][3]


def test_the_front_in_a_child_says_what_is_wrong_with_a_log(tmp_path):
    bad = tmp_path / "not.mcap"
    bad.write_bytes(b"this is not an MCAP file at all" * 100)
    cfg = load_config(None, sites=[{"id": "a"}], mcap={"path": None})
    messages = []
    for front in (False, True):
        with pytest.raises(LogError) as exc:
            replay([bad], [], cfg, front=front)
        messages.append(str(exc.value))
    assert messages[0] == messages[1] and "not.mcap" in messages[0]


def test_a_long_unpaced_replay_takes_the_child_and_a_paced_one_does_not(tmp_path, monkeypatch):
    """The default: the front in a child for logs of FRONT_MIN_BYTES or more, unpaced; the
    child process ends with the replay."""
    started = []
    real = front_mod.Front.__init__

    def spy(self):
        real(self)
        started.append(self)

    monkeypatch.setattr(front_mod.Front, "__init__", spy)
    monkeypatch.setattr(run_mod, "Front", front_mod.Front)
    monkeypatch.setattr(run_mod, "FRONT_MIN_BYTES", GOLDEN.stat().st_size)
    replay([GOLDEN], [])
    assert len(started) == 1 and started[0]._proc.poll() == 0
    replay([GOLDEN], [], speed=1e6)
    monkeypatch.setattr(run_mod, "FRONT_MIN_BYTES", GOLDEN.stat().st_size + 1)
    replay([GOLDEN], [])
    assert len(started) == 1


def test_the_output_log_takes_a_process_of_its_own_only_where_a_core_is_free(monkeypatch):
    """out_in_child: the long unpaced replay keeps two cores busy (its front's child and the
    loads), so its output log's writer gets a child process only from three cores up; a replay
    without the front's child, from two."""
    monkeypatch.setattr(run_mod, "FRONT_MIN_BYTES", GOLDEN.stat().st_size)
    for cores, long_unpaced, paced in ((1, False, False), (2, False, True), (3, True, True), (8, True, True)):
        monkeypatch.setattr(run_mod.os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
        assert run_mod.out_in_child([GOLDEN], None) is long_unpaced, cores
        assert run_mod.out_in_child([GOLDEN], 10.0) is paced, cores
    assert run_mod.front_in_child([GOLDEN, GOLDEN.with_name("no-such.mcap")], None)
    monkeypatch.delattr(run_mod.os, "sched_getaffinity")  # a system without CPU affinity (macOS)
    monkeypatch.setattr(run_mod.os, "cpu_count", lambda: 4)
    assert run_mod.usable_cores() == 4 and run_mod.out_in_child([GOLDEN], None)


def test_the_child_sends_at_most_its_bytes_ahead_and_everything_in_order(monkeypatch):
    """The front child's sender holds the child once the messages it has not yet written pass
    SEND_AHEAD_BYTES (a message larger than that alone still goes), and the parent then
    receives every message, in order."""
    import socket
    import threading
    import time
    from multiprocessing.connection import Connection

    monkeypatch.setattr(front_mod, "SEND_AHEAD_BYTES", 200_000)
    mine, theirs = socket.socketpair()
    reader = Connection(mine.detach())
    sender = front_mod._Sender(Connection(theirs.detach()))
    blob = bytes(60_000)
    sent: list[int] = []

    def send_all():
        for i in range(40):
            sender.send((i, blob))
            sent.append(i)
        sender.send((40, bytes(1_000_000)))  # larger than the bound: sent once the queue is empty
        sent.append(40)

    t = threading.Thread(target=send_all, daemon=True)
    t.start()
    time.sleep(0.5)  # the parent reads nothing: the socket's buffer and the bytes ahead fill
    held = len(sent)
    assert held < 40 and t.is_alive()
    assert sender._ahead[1] <= 200_000
    got = [reader.recv()[0] for _ in range(41)]
    t.join(timeout=10)
    sender.close()
    assert got == list(range(41)) and sent == list(range(41))
    reader.close()
