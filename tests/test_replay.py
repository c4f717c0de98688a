"""Replay: the golden log, a fresh service log, a cut-off log, a foreign log, what-if runs and
--publish, all through the real pipeline, real MCAP files and (where named) real Zenoh."""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.records import Message
from mcap.writer import CompressionType, Writer
from recent import RECENT_T0

from moorwatch.model.synthesis import Scenario, Segment, add_spikes, scenario_blocks
from moorwatch.replay.errors import LogError
from moorwatch.replay.reader import Scan
from moorwatch.replay.run import disagreements, replay
from moorwatch.replay.sources import FieldMapping, time_ns_of
from moorwatch.service.cli.commands import log_metadata, recover
from moorwatch.service.cli.main import main
from moorwatch.service.live import build_service, zenoh_config
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.inputs import to_batch
from moorwatch.service.pipeline.modelfile import default_model_text
from moorwatch.service.pipeline.protocol import batch_payload
from moorwatch.service.pipeline.sinks import McapSink, MemorySink
from moorwatch.service.pipeline.site import SitePipeline
from tests.test_live import free_port
from tests.test_robustness import _feed, _serve, _wait_accepted

pytestmark = pytest.mark.timeout(240)
GOLDEN = Path(__file__).parent / "data" / "golden.mcap"
T0 = RECENT_T0
GOLDEN_T0 = 1_800_000_000 * 10**9  # the golden log's first sample (2027-01-15T08:00:00Z)


def recorded(path: Path, kind: str) -> list[dict]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic.endswith(f"/{kind}")]


def transitions(alerts) -> list[tuple]:
    return [(a["identity"], a["from_state"], a["to_state"], a["time_ns"]) if isinstance(a, dict) else
            (a.identity, a.from_state, a.to_state, a.time_ns) for a in alerts]


def test_golden_log_replays_to_its_recorded_outputs():
    """Every estimate, load and alert transition the golden log recorded comes back: the same
    count, the same times and the same alert transitions; the numbers bit for bit on the
    machine that wrote it (scripts/make_golden_log.py), and anywhere within what another CPU's
    SIMD and BLAS kernels explain (:func:`moorwatch.replay.run.disagreements`: the analysis's
    iterations converge to about 1e-9 of an RMS, not to the bit)."""
    mem = MemorySink()
    res = replay([GOLDEN], [mem], compare=True)
    c = res.comparison
    assert not any(c["missing"].values()) and not any(c["extra"].values())
    assert c["reproduced"], c["examples"]
    assert sum(c["matched"].values()) + sum(c["close"].values()) == sum(
        len(recorded(GOLDEN, k)) for k in ("estimate", "loads", "alerts"))
    for kind, got in (("estimate", mem.estimates), ("loads", mem.loads), ("alerts", mem.alerts)):
        want = recorded(GOLDEN, kind)
        assert len(got) == len(want)
        bad = [d for w, g in zip(want, got, strict=True) for d in disagreements(w, json.loads(g.model_dump_json()))]
        assert not bad, (kind, len(bad), bad[:5])
    assert transitions(mem.alerts) == transitions(recorded(GOLDEN, "alerts"))
    assert [e.time_ns for e in mem.estimates] == [e["time_ns"] for e in recorded(GOLDEN, "estimate")]
    # the rejections come back with the same reasons (7123 accepted when it was written)
    assert res.accepted == 7123
    assert res.rejected == {"invalid_sample": 1, "spike": 72, "non_finite": 4, "malformed_json": 1,
                            "unknown_site": 1}


def _golden_with_loads_scaled(path: Path, factor: float) -> None:
    """A copy of the golden log (its metadata, channels and every record) whose recorded loads
    messages have every RMS multiplied by ``factor``."""
    from mcap.reader import make_reader as reader_of

    with open(GOLDEN, "rb") as f, open(path, "wb") as out:
        r = reader_of(f)
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library="a test's copy")
        for meta in r.iter_metadata():
            w.add_metadata(meta.name, meta.metadata)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for sch, ch, m in r.iter_messages(log_time_order=False):
            if sch.id not in schemas:
                schemas[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
            if ch.id not in channels:
                channels[ch.id] = w.register_channel(ch.topic, ch.message_encoding, schemas[sch.id])
            data = m.data
            if ch.topic.endswith("/loads"):
                d = json.loads(data)
                for c in d["components"]:
                    c["rms"] *= factor
                data = json.dumps(d).encode()
            w.add_message(channels[ch.id], log_time=m.log_time, data=data, publish_time=m.publish_time,
                          sequence=m.sequence)
        w.finish()


def test_compare_tells_another_cpus_rounding_from_a_difference(tmp_path, capsys):
    """`replay --compare` on a log whose recorded RMS values are 2e-9 off (what another CPU's
    kernels do): reproduced within rounding, exit 0, the loads counted as 'within rounding';
    2e-5 off (a real change of the model or the code): DIFFERENT, exit 1, with the field named.
    And the comparator itself: within rounding for 1e-8 in an RMS and 1e-9 in a tail
    probability's probit, not for 1e-6 or a changed state."""
    near, far = tmp_path / "near.mcap", tmp_path / "far.mcap"
    _golden_with_loads_scaled(near, 1 + 2e-9)
    _golden_with_loads_scaled(far, 1 + 2e-5)
    assert main(["replay", str(near), "--compare"]) == 0
    text = capsys.readouterr().out
    assert "within another CPU's rounding" in text and "'loads': 624" in text.split("within rounding")[1]
    assert main(["replay", str(far), "--compare"]) == 1
    text = capsys.readouterr().out
    assert "DIFFERENT" in text and ".components.rms" in text
    assert not disagreements({"rms": 1000.0}, {"rms": 1000.0 * (1 + 1e-8)})
    assert disagreements({"rms": 1000.0}, {"rms": 1000.0 * (1 + 1e-6)})
    p = 3e-20  # about 9.2 sigma
    assert not disagreements({"p_slack": p}, {"p_slack": p * (1 + 1e-7)})
    assert disagreements({"p_slack": p}, {"p_slack": p * 1.01})
    assert not disagreements({"p_slack": 1 - 1e-14}, {"p_slack": 1 - 1e-14 + 2.2e-16})
    assert disagreements({"to_state": "firing"}, {"to_state": "pending"})
    assert not disagreements({"summary": "P = 3.86e-14"}, {"summary": "P = 3.87e-14"})
    assert disagreements({"summary": "P = 3.86e-14"}, {"summary": "P = 3.96e-14"})


def test_the_golden_log_summary_is_the_one_written_beside_it():
    """tests/data/golden.summary.json (written by scripts/make_golden_log.py with the log) is what
    `moorwatch report` reads from the log: its counts, alert episodes and highest probabilities."""
    from moorwatch.replay.report import LogStats

    got = LogStats([GOLDEN]).summary()
    del got["files"]
    want = json.loads(GOLDEN.with_suffix(".summary.json").read_text())
    assert json.loads(json.dumps(got)) == want
    site = want["sites"]["golden"]
    assert site["accepted"] == 7123 and site["alerts_fired"] >= 2 and site["alerts_cleared"] >= 1


SC = Scenario("replay", (Segment(200.0, 14.0, 24.0, 0.12, 0.18), Segment(100.0, 24.0, None, 0.18)))


def _record_live(tmp_path: Path, cfg_kw: dict | None = None) -> tuple[Path, MemorySink]:
    """A real service behind a real router records a log of a stream with faults."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / "live.mcap"
    cfg = load_config(None, sites=[{"id": "site-a", "window_s": 60.0, **(cfg_kw or {})}],
                      zenoh={"endpoints": [endpoint]}, mcap={"path": str(path)})
    mem = MemorySink()
    rng = np.random.default_rng(5)
    with zenoh.open(zenoh_config("router", listen=[endpoint])), \
            zenoh.open(zenoh_config("client", [endpoint])) as svc, \
            zenoh.open(zenoh_config("client", [endpoint])) as tx:
        service = build_service(cfg, svc, [mem, McapSink(path, metadata=log_metadata(cfg))])
        time.sleep(0.5)
        pub = tx.declare_publisher("moorwatch/site-a/wind", congestion_control=zenoh.CongestionControl.BLOCK)
        for i, b in enumerate(scenario_blocks(SC, 20.0, 9, T0)):
            b, _ = add_spikes(b, 0.005, 9.0, rng)
            pub.put(batch_payload(b))
            if i % 50 == 3:
                pub.put(b"not json")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and service.monitor.counts.received < 306:
            time.sleep(0.1)
        service.wait_idle()
        pub.undeclare()
        service.close()
    return path, mem


def test_a_fresh_service_log_replays_identically_and_what_ifs_differ(tmp_path):
    path, live = _record_live(tmp_path)
    assert live.loads and live.alerts
    mem = MemorySink()
    res = replay([path], [mem], compare=True)
    assert res.comparison["identical"], res.comparison
    assert [x.model_dump() for x in mem.loads] == [x.model_dump() for x in live.loads]
    assert transitions(mem.alerts) == transitions(live.alerts)
    assert res.rejected.get("malformed_json") == 6 and res.rejected.get("spike", 0) > 0

    # what-if 1: lower limits on the lines: the same loads, higher overload probabilities
    cfg = load_config(None, sites=[{"id": "site-a", "window_s": 60.0, "limits": {
        "line_1": 20_000.0, "line_2": 20_000.0, "line_3": 20_000.0, "line_4": 20_000.0}}], mcap={"path": None})
    out = tmp_path / "whatif.mcap"
    res2 = replay([path], [McapSink(out, metadata=log_metadata(cfg))], cfg)
    assert res2.loads == res.loads
    a, b = recorded(path, "loads"), recorded(out, "loads")
    pa = max(c["p_overload"] for m in a for c in m["components"] if c["component"] == "line_2")
    pb = max(c["p_overload"] for m in b for c in m["components"] if c["component"] == "line_2")
    assert pb > pa
    assert [m["components"][3]["rms"] for m in a] == [m["components"][3]["rms"] for m in b]
    from moorwatch.replay.report import compare_logs

    text, data = compare_logs(path, out)
    assert "line_2/overload" in text
    row = data["site-a"]["components"]["line_2/overload"]
    assert row["a"] == pytest.approx(pa) and row["b"] == pytest.approx(pb)

    # what-if 2: a model with ten times the bearing's viscous damping: other RMS values
    line = next(x for x in default_model_text().splitlines() if x.startswith("viscous_n_m_s_rad"))
    text_model = default_model_text().replace(line, f"viscous_n_m_s_rad = {10 * float(line.split('=')[1])}")
    assert text_model != default_model_text()
    model = tmp_path / "damped.toml"
    model.write_text(text_model)
    cfg3 = load_config(None, sites=[{"id": "site-a", "window_s": 60.0, "model": str(model)}], mcap={"path": None})
    mem3 = MemorySink()
    replay([path], [mem3], cfg3)
    i = [c.component for c in mem.loads[0].components].index("boom_torque")
    assert len(mem3.loads) == len(mem.loads)
    assert np.mean([x.components[i].rms for x in mem3.loads]) < np.mean([x.components[i].rms for x in mem.loads])


def test_a_log_cut_off_by_sigkill_replays_to_its_last_complete_chunk(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config("router", listen=[endpoint])):
        proc, mcap = _serve(tmp_path, endpoint, background=False)  # the worker writes it: cut off by the kill
        try:
            sent = _feed(endpoint, scenario_blocks(SC, 20.0, 3, T0), 5.0)
            _wait_accepted(endpoint, 20 * sent - 50)
            time.sleep(2.0)
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
    with pytest.raises(Exception):  # noqa: B017 - the point: the ordinary reader cannot open it
        with open(mcap, "rb") as f:
            list(make_reader(f).iter_messages())
    mem = MemorySink()
    res = replay([mcap], [mem], compare=True)
    assert str(mcap) in res.truncated
    n, copy = recover(str(mcap), None)
    wind = recorded(copy, "wind")
    assert res.accepted == sum(len(m["samples"]) for m in wind) > 0
    c = res.comparison
    assert not any(c["mismatched"].values()) and not any(c["missing"].values()), c["examples"]
    assert sum(c["extra"].values()) <= 3  # outputs of the last message whose chunk was lost


def _foreign_log(path: Path, blocks, bad: int = 3) -> int:
    """A separate small writer: ROS-like JSON on /anemometer, nested stamps, other field names."""
    n = 0
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2ish", library="a test's own writer")
        sid = w.register_schema("acme/Sonic", "jsonschema", b'{"type": "object"}')
        ch = w.register_channel("/anemometer", "json", sid)
        other = w.register_channel("/gps", "json", sid)
        for b in blocks:
            for i in range(len(b)):
                t = int(b.time_ns[i])
                msg = {"header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "sonic"},
                       "Ux": float(b.u_m_s[i]), "Uy": float(b.v_m_s[i]), "Uz": float(b.w_m_s[i])}
                w.add_message(ch, log_time=t + 5_000_000, data=json.dumps(msg).encode(), publish_time=t)
                n += 1
            w.add_message(other, log_time=int(b.time_ns[0]), data=b'{"lat": 1}', publish_time=int(b.time_ns[0]))
        for k in range(bad):
            w.add_message(ch, log_time=T0 + k, data=b'{"header": {}, "Ux": 1}', publish_time=T0 + k)
        w.finish()
    return n


def test_a_foreign_log_replays_with_the_field_mapping(tmp_path):
    blocks = scenario_blocks(Scenario("f", (Segment(240.0, 12.0, None, 0.1),)), 20.0, 4, T0)
    path = tmp_path / "foreign.mcap"
    n = _foreign_log(path, blocks)
    cfg = load_config(None, sites=[{"id": "mast-1", "window_s": 60.0}], mcap={"path": None})
    mapping = FieldMapping.parse("u=Ux,v=Uy,w=Uz,time=header.stamp")
    mem = MemorySink()
    res = replay([path], [mem], cfg, topic="/anemometer", mapping=mapping, sites=["mast-1"])
    assert res.accepted == n
    assert res.rejected == {"invalid_sample": 3}
    # the same samples straight into the pure pipeline, grouped by second of event time as the
    # replay groups one-sample messages, give the same estimates to the bit; one at a time, the
    # same to round-off (the estimator's running sums add in another order)
    from moorwatch.service.pipeline.protocol import SonicSample
    from moorwatch.service.pipeline.sites import build_pipelines

    samples = [SonicSample(time_ns=int(b.time_ns[i]), u_m_s=float(b.u_m_s[i]), v_m_s=float(b.v_m_s[i]),
                           w_m_s=float(b.w_m_s[i])) for b in blocks for i in range(len(b))]
    by_second: dict[int, list] = {}
    for x in samples:
        by_second.setdefault(x.time_ns // 10**9, []).append(x)
    pipe: SitePipeline = build_pipelines(cfg)["mast-1"]
    grouped = [e for g in by_second.values() for e in pipe.feed(to_batch(g)).estimates]
    assert [e.model_dump() for e in mem.estimates] == [e.model_dump() for e in grouped]
    pipe = build_pipelines(cfg)["mast-1"]
    single = [e for x in samples for e in pipe.feed(to_batch([x])).estimates]
    assert len(single) == len(grouped)
    for a, b in zip(single, grouped, strict=True):
        assert a.time_ns == b.time_ns and a.count == b.count and a.sufficient == b.sufficient
        assert a.sigma_u_m_s == pytest.approx(b.sigma_u_m_s, rel=1e-12)
        assert a.mean_speed_m_s == pytest.approx(b.mean_speed_m_s, rel=1e-12)
    assert mem.loads

    # and from the command line, with a clear error when the topic holds nothing
    assert main(["replay", str(path), "--topic", "/anemometer", "--fields", "u=Ux,v=Uy,w=Uz,time=header.stamp",
                 "--site", "replay"]) == 0
    with pytest.raises(LogError, match=r"nothing usable.*'/wind'.*topics in the log: \['/anemometer', '/gps'\]"):
        replay([path], [], cfg, topic="/wind", mapping=mapping)
    with pytest.raises(LogError, match="no usable sample"):
        replay([path], [], cfg, topic="/gps", mapping=mapping)


def test_field_mapping_and_time_stamps_are_checked():
    with pytest.raises(LogError, match="item 'speed=Ux'"):
        FieldMapping.parse("speed=Ux")
    assert time_ns_of({"sec": 3, "nsec": 5}) == 3 * 10**9 + 5
    assert time_ns_of(1_800_000_000.5) == 1_800_000_000_500_000_000
    assert time_ns_of(1_800_000_000_000) == 1_800_000_000 * 10**9  # ms
    assert time_ns_of(1_800_000_000 * 10**9) == 1_800_000_000 * 10**9
    with pytest.raises(ValueError, match="expected a number"):
        time_ns_of("yesterday")


def test_replay_errors_name_the_problem(tmp_path):
    with pytest.raises(LogError, match="does not exist"):
        replay([tmp_path / "nope.mcap"], [])
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(LogError, match="not an MCAP file"):
        replay([junk], [])
    bare = tmp_path / "bare.mcap"
    _foreign_log(bare, [], bad=1)
    with pytest.raises(LogError, match="no recorded configuration"):
        replay([bare], [])
    assert main(["replay", str(bare)]) == 2


def test_publish_puts_the_recorded_samples_back_on_zenoh():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # the golden log's samples are stamped in 2027: a service that takes them as live input has to
    # be told not to reject samples from the future (max_future_s = inf)
    cfg = load_config(None, sites=[{"id": "golden", "rate_hz": 10.0, "window_s": 120.0, "max_future_s": math.inf,
                                    "alerts": {"clear_s": 30.0}}], zenoh={"endpoints": [endpoint]})
    mem = MemorySink()
    with zenoh.open(zenoh_config("router", listen=[endpoint])), \
            zenoh.open(zenoh_config("client", [endpoint])) as svc:
        service = build_service(cfg, svc, [mem])
        time.sleep(0.3)
        assert main(["replay", str(GOLDEN), "--publish", "--endpoint", endpoint]) == 0
        deadline = time.monotonic() + 60
        mon = service.monitor
        while time.monotonic() < deadline and mon.counts.accepted + sum(mon.rejections.values()) < 7199:
            time.sleep(0.1)
        service.wait_idle()
        service.close()
    # every sample the recording service saw, and the same verdicts on them
    assert service.monitor.counts.accepted == 7123
    assert dict(service.monitor.rejections) == {"spike": 72, "non_finite": 4}
    assert transitions(mem.alerts) == transitions(recorded(GOLDEN, "alerts"))


def test_the_scan_reads_every_message_in_order():
    scan = Scan(GOLDEN)
    times = [r.log_time for r in scan]
    assert not scan.truncated and scan.messages == len(times)
    assert times == sorted(times)
    assert "configuration" in scan.metadata and "models" in scan.metadata


def _chunks(path: Path) -> list:
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        return [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_chunk_records_are_mcaps_own(tmp_path, compression):
    """The scan's chunk parser gives every record mcap's breakup_chunk gives, field for field:
    on the golden log, and on a file of each compression whose chunks hold schemas and channels
    among messages, an empty message and one of 100 kB."""
    from mcap.stream_reader import breakup_chunk

    from moorwatch.replay.reader import chunk_records

    path = tmp_path / "mixed.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4096, compression=CompressionType.ZSTD if compression == "zstd"
                   else CompressionType.NONE)
        w.start()
        sizes = [0, 1, 21, 22, 23, 100_000] + list(range(30, 400, 37))
        for i, size in enumerate(sizes):
            if i % 4 == 0:  # a new schema and channel in the middle of the messages
                sid = w.register_schema(f"s{i}", "jsonschema", b"{}")
                cid = w.register_channel(f"/t{i}", "json", sid, {"k": str(i)})
            w.add_message(cid, log_time=10**18 + i, publish_time=10**18 - i, sequence=2**32 - 1 - i,
                          data=bytes(range(256)) * (size // 256) + bytes(size % 256))
        w.finish()
    chunks = _chunks(GOLDEN) + _chunks(path)
    assert len(chunks) > 3
    for ch in chunks:
        want = breakup_chunk(ch, validate_crc=True)
        assert chunk_records(ch) == want
        # the scan's form: each message as (channel, log time, publish time, data), the rest as they are
        assert chunk_records(ch, raw=True) == [(r.channel_id, r.log_time, r.publish_time, r.data)
                                               if isinstance(r, Message) else r for r in want]
    # and the scan over the whole file: every message mcap's reader gives, in the order written
    with open(path, "rb") as f:
        ref = [(c.topic, sch.name, m.log_time, m.publish_time, m.data)
               for sch, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert [(r.topic, r.schema, r.log_time, r.publish_time, r.data) for r in Scan(path)] == ref


def test_a_chunk_record_cut_short_is_refused():
    """A chunk whose last record runs past its end (a chunk without CRC, cut): EOFError, which
    the scan counts as a corrupt chunk (tests/test_sinks.py), where mcap would cut the message's
    data short."""
    import dataclasses
    import struct

    from moorwatch.replay.reader import chunk_records

    ch = next(c for c in _chunks(GOLDEN) if c.compression == "zstd")
    import zstandard

    raw = zstandard.decompress(ch.data, ch.uncompressed_size)
    cut = dataclasses.replace(ch, compression="", data=raw[:-5], uncompressed_size=len(raw) - 5, uncompressed_crc=0)
    with pytest.raises(EOFError):
        chunk_records(cut)
    short = struct.pack("<BQ", 5, 10) + bytes(10)  # a message record of 10 bytes: no room for its fields
    with pytest.raises(struct.error):
        chunk_records(dataclasses.replace(cut, data=short, uncompressed_size=len(short)))


def test_replay_to_rerun_with_a_time_range(tmp_path):
    """`replay --rerun save FILE --start --end`: the .rrd holds the dashboard's entities, and only
    the chosen stretch of event time was replayed."""
    from rerun.chunk import RrdReader

    rrd = tmp_path / "replay.rrd"
    start, end = GOLDEN_T0 + 100 * 10**9, GOLDEN_T0 + 250 * 10**9
    assert main(["replay", str(GOLDEN), "--rerun", "save", str(rrd), "--start", "1800000100",
                 "--end", "2027-01-15T08:04:10Z", "--out", str(tmp_path / "part.mcap")]) == 0
    entities = {ch.entity_path for ch in RrdReader(str(rrd)).stream()}
    assert {"/golden/wind/speed/U_m_s", "/golden/alerts", "/golden/rejected", "/golden/model/structure",
            "/golden/model/state/line_1"} <= entities
    # a replay's log is on the samples' clock: log_time is the event time, as publish_time
    with open(tmp_path / "part.mcap", "rb") as f:
        times = [(m.log_time, m.publish_time) for _, _, m in make_reader(f).iter_messages()]
    assert times and all(lt == pt for lt, pt in times)
    scene = recorded(tmp_path / "part.mcap", "scene")
    assert scene and {e["id"] for e in scene[0]["entities"]} >= {"structure", "element/line_1", "element/spring_line"}
    est = recorded(tmp_path / "part.mcap", "estimate")
    assert est and all(start <= e["time_ns"] <= end + 10**9 for e in est)
    wind = recorded(tmp_path / "part.mcap", "wind")
    assert all(start <= s["time_ns"] < end for w in wind for s in w["samples"])
    rej = recorded(tmp_path / "part.mcap", "rejected")
    # the bad JSON and the unknown site came at 300 s: outside the range, and left out
    reasons = {r["reason"] for r in rej}
    assert {"non_finite", "invalid_sample"} <= reasons <= {"spike", "non_finite", "invalid_sample"}


def test_a_damaged_record_is_counted_and_the_rest_replays(tmp_path):
    """A moorwatch-shaped log with one unreadable wind record among good ones: the replay counts
    it as 'unreadable_record' (naming the topic and the log time) and takes every other sample."""
    cfg = load_config(None, sites=[{"id": "s", "window_s": 60.0}], mcap={"path": None})
    path = tmp_path / "damaged.mcap"
    sink = McapSink(path, metadata=log_metadata(cfg))
    blocks = scenario_blocks(Scenario("d", (Segment(120.0, 12.0, None, 0.1),)), 20.0, 8, T0)
    from moorwatch.service.pipeline.protocol import SonicSample

    n = 0
    for i, b in enumerate(blocks):
        if i == 40:
            sink._write("/s/wind", "moorwatch.WindRecord", {}, b'{"site": "s", "samples": [{"time_ns": ',
                        T0 + i * 10**9, T0 + i * 10**9)
            continue
        samples = [SonicSample(time_ns=int(t), u_m_s=float(u), v_m_s=float(v), w_m_s=float(w))
                   for t, u, v, w in zip(b.time_ns, b.u_m_s, b.v_m_s, b.w_m_s, strict=True)]
        sink.samples("s", samples, T0 + i * 10**9)
        n += len(samples)
    sink.close()
    mem = MemorySink()
    res = replay([path], [mem])
    assert res.rejected.get("unreadable_record") == 1
    assert res.accepted + sum(v for k, v in res.rejected.items() if k != "unreadable_record") == n
    detail = next(d for _, r, d in mem.rejections if r == "unreadable_record")
    assert "/s/wind" in detail and str(T0 + 40 * 10**9) in detail
    assert mem.estimates


@pytest.mark.parametrize("args, message", [
    (["--site", "nowhere"], "--site ['nowhere']: not in the configuration"),
    (["--start", "last tuesday"], "time 'last tuesday': expected ISO 8601"),
    (["--speed", "-3"], "--speed '-3': expected 'max' or a factor > 0"),
    (["--topic", "/x", "--fields", "u=Ux,wind=W"], "item 'wind=W'"),
])
def test_bad_replay_arguments_are_named(args, message, capsys):
    assert main(["replay", str(GOLDEN), *args]) == 2
    assert message in capsys.readouterr().err


def test_a_log_replays_with_its_recorded_model_after_the_file_is_gone(tmp_path):
    """The log carries each site's model text: replaying months later, without the model file,
    gives the same outputs."""
    from moorwatch.service.pipeline.monitor import Monitor
    from moorwatch.service.pipeline.sites import build_pipelines

    model = tmp_path / "stiff_bearing.toml"
    model.write_text(default_model_text().replace("viscous_n_m_s_rad = 1105.5499051134984",
                                                  "viscous_n_m_s_rad = 2211.0998102269968"))
    cfg = load_config(None, sites=[{"id": "m", "window_s": 60.0, "model": str(model)}], mcap={"path": None})
    path = tmp_path / "custom.mcap"
    live = MemorySink()
    mon = Monitor(build_pipelines(cfg), [live, McapSink(path, metadata=log_metadata(cfg))])
    for i, b in enumerate(scenario_blocks(Scenario("c", (Segment(150.0, 18.0, None, 0.15),)), 20.0, 6, T0)):
        mon.handle("moorwatch/m/wind", batch_payload(b), T0 + i * 10**9)
    mon.close()
    model.unlink()
    mem = MemorySink()
    res = replay([path], [mem], compare=True)
    assert res.comparison["identical"] and mem.loads
    assert [x.model_dump() for x in mem.loads] == [x.model_dump() for x in live.loads]


def test_rerun_words_do_not_swallow_the_logs():
    from moorwatch.service.cli.replay import split_rerun_words

    assert split_rerun_words(["spawn", "a.mcap"], []) == (["spawn"], ["a.mcap"])
    assert split_rerun_words(["save", "x.rrd", "a.mcap", "b.mcap"], []) == (["save", "x.rrd"], ["a.mcap", "b.mcap"])
    assert split_rerun_words(["connect", "a.mcap"], []) == (["connect"], ["a.mcap"])
    assert split_rerun_words(["connect", "rerun+http://h:9876/proxy"], ["a.mcap"]) == (
        ["connect", "rerun+http://h:9876/proxy"], ["a.mcap"])
    assert main(["replay"]) == 2


def test_a_log_with_a_sensor_clock_gone_wrong_replays_identically_and_paced(tmp_path):
    """Samples from the future (an hour ahead, int64's end) are rejected as 'future' by their
    recorded receive times, so the replay gives the same verdicts and outputs; a paced replay
    follows the receive times and does not wait for the year 2262."""
    from moorwatch.service.pipeline.monitor import Monitor
    from moorwatch.service.pipeline.sites import build_pipelines

    cfg = load_config(None, sites=[{"id": "m", "window_s": 30.0}], mcap={"path": None})
    path = tmp_path / "clock.mcap"
    live = MemorySink()
    mon = Monitor(build_pipelines(cfg), [live, McapSink(path, metadata=log_metadata(cfg))])
    for i, b in enumerate(scenario_blocks(Scenario("c", (Segment(60.0, 14.0, None, 0.12),)), 20.0, 6, T0)):
        body = json.loads(batch_payload(b))
        if i in (20, 40):
            body["samples"][3]["time_ns"] = 2**63 - 1 if i == 40 else body["samples"][3]["time_ns"] + 3600 * 10**9
        mon.handle("moorwatch/m/wind", json.dumps(body).encode(), T0 + (i + 1) * 10**9)
    mon.close()
    assert mon.rejections["future"] == 2 and live.loads
    mem = MemorySink()
    t = time.monotonic()
    res = replay([path], [mem], compare=True, speed=200.0)
    assert time.monotonic() - t < 10.0  # 60 s of receive times at 200x
    assert res.comparison["identical"], res.comparison["examples"]
    assert res.rejected == {"future": 2} and res.event_span_s < 61.0
    assert [x.model_dump() for x in mem.loads] == [x.model_dump() for x in live.loads]


def test_batched_replay_gives_the_outputs_of_one_message_at_a_time(monkeypatch):
    """An unpaced replay feeds consecutive wind messages together (replay.run.BATCH): every
    estimate, loads message and alert transition is the same, in the same order, as feeding
    them one at a time (the golden log: two sites' worth of inputs, rejections, a silence and
    an acknowledgement between the messages)."""
    import moorwatch.replay.run as run_mod

    def outputs(batch: int) -> tuple:
        monkeypatch.setattr(run_mod, "BATCH", batch)
        mem = MemorySink()
        replay([GOLDEN], [mem])
        return ([e.model_dump_json() for e in mem.estimates], [x.model_dump_json() for x in mem.loads],
                [a.model_dump_json() for a in mem.alerts], mem.rejections, [s.model_dump_json() for s in mem.silences])

    default = run_mod.BATCH
    assert default > 1
    one, many = outputs(1), outputs(default)
    assert one == many
    assert len(one[0]) > 500 and len(one[2]) > 20 and one[4]
