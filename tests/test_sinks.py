"""MCAP and Rerun sinks read back with their own readers; recovery of a cut-off log."""

from __future__ import annotations

import json
import shutil

import pytest
import rerun as rr
from mcap.reader import make_reader
from rerun.chunk import RrdReader

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.service.cli.commands import recover
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.protocol import SonicSample
from moorwatch.service.pipeline.sinks import McapSink
from moorwatch.service.pipeline.site import SitePipeline
from moorwatch.service.pipeline.sites import site_settings
from moorwatch.service.rerun_sink import RerunSink

SC = Scenario("t", (Segment(200.0, 18.0, None, 0.1),))


def run_pipeline(sinks, seconds=200.0, before=None):
    """The scenario's blocks through a site pipeline into ``sinks``; ``before(k)`` is called
    before block k. Returns the pipeline, the blocks and the number of loads updates."""
    cfg = load_config(None, sites=[{"id": "s1", "window_s": 60.0}])
    pipe = SitePipeline(site_settings(cfg.sites[0]))
    blocks = scenario_blocks(SC, 20.0, 5, 1_800_000_000 * 10**9)
    n_ev = 0
    for k, b in enumerate(blocks):
        if before is not None:
            before(k)
        ev = pipe.feed(b)
        samples = [SonicSample(time_ns=int(b.time_ns[i]), u_m_s=float(b.u_m_s[i]), v_m_s=float(b.v_m_s[i]),
                               w_m_s=float(b.w_m_s[i])) for i in range(len(b))]
        for s in sinks:
            s.samples("s1", samples, int(b.time_ns[-1]))
            s.events("s1", ev, int(b.time_ns[-1]))
        n_ev += len(ev.loads)
    return pipe, blocks, n_ev


def test_mcap_log_has_schemas_channels_and_the_values(tmp_path):
    path = tmp_path / "a.mcap"
    sink = McapSink(path, metadata={"configuration": {"json": "{}"}})
    pipe, blocks, n_loads = run_pipeline([sink])
    sink.rejected("s1", "malformed_json", "not JSON", None, b"{x", 5)
    sink.close()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        last = None
        count = {}
        for _, ch, msg in reader.iter_messages():
            count[ch.topic] = count.get(ch.topic, 0) + 1
            if ch.topic == "/s1/loads":
                last = json.loads(msg.data)
    assert topics == {"/s1/wind": "moorwatch.WindRecord", "/s1/estimate": "moorwatch.Estimate",
                      "/s1/loads": "moorwatch.Loads", "/s1/rejected": "moorwatch.Rejected",
                      "/s1/alerts": "moorwatch.Alert", "/s1/log": "foxglove.Log"}
    assert count["/s1/loads"] == n_loads > 50 and count["/s1/wind"] == len(blocks)
    assert count["/s1/alerts"] == count["/s1/log"] > 0  # every alert also as a foxglove.Log
    assert last == pipe.last_loads.model_dump(mode="json")
    for sch in summary.schemas.values():
        assert sch.encoding == "jsonschema" and json.loads(sch.data)


def test_a_log_cut_off_mid_run_is_recovered_up_to_its_last_flush(tmp_path):
    path = tmp_path / "b.mcap"
    sink = McapSink(path, flush_s=0.0)  # flush at every message, as a 1 s timer would
    run_pipeline([sink])
    sink._file._fh.flush()
    cut = tmp_path / "cut.mcap"
    shutil.copy(path, cut)  # the file as a SIGKILL leaves it: no summary, no footer
    sink.close()
    with open(cut, "rb") as f, pytest.raises(Exception):  # noqa: B017 - the reader refuses it
        list(make_reader(f).iter_messages())
    n, dst = recover(str(cut), None)
    with open(path, "rb") as f:
        total = sum(1 for _ in make_reader(f).iter_messages())
    with open(dst, "rb") as f:
        got = sum(1 for _ in make_reader(f).iter_messages())
    assert got == n and total - 5 <= n <= total


def test_rerun_recording_reads_back(tmp_path):
    path = tmp_path / "c.rrd"
    rec = rr.RecordingStream("moorwatch-test")
    rec.save(str(path))
    cfg = load_config(None, sites=[{"id": "s1", "window_s": 60.0}])
    sink = RerunSink(rec, {"s1": site_settings(cfg.sites[0])}, stream=False)
    _, _, n_loads = run_pipeline([sink])
    sink.close()
    del rec
    entities: dict[str, int] = {}
    chunks: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        entities[chunk.entity_path] = entities.get(chunk.entity_path, 0) + chunk.to_record_batch().num_rows
        chunks[chunk.entity_path] = chunks.get(chunk.entity_path, 0) + 1
    assert entities["/s1/model/structure"] >= 1
    assert entities["/s1/wind/speed/U_m_s"] > 50
    assert entities["/s1/probability/slack/line_1"] >= n_loads  # the style (static) and one row per update
    assert entities["/s1/probability/overload/threshold/warning_0_01"] >= n_loads
    assert "/s1/rms/N/nose_axial" in entities and "/s1/rms/N_m/boom_torque" in entities
    assert any(e.startswith("/s1/model/state/") for e in entities)  # the elements coloured by their state
    # a saved recording: a few chunks per entity (its style, its rows), not one per flush
    assert max(chunks.values()) <= 3, chunks


def test_mcap_rotates_by_size_and_every_file_is_complete(tmp_path):
    path = tmp_path / "rot.mcap"
    sink = McapSink(path, rotate_bytes=60_000, chunk_size=32 * 1024)
    run_pipeline([sink])
    sink.close()
    assert len(sink.files) >= 2  # it rotated
    total = 0
    for f in sink.files:
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            assert reader.get_summary() is not None  # finished, not cut off
            total += sum(1 for _ in reader.iter_messages())
    assert total == sum(sink.counts.values())


class _Disk:
    """Files on a disk that fills up: writes fail with ENOSPC once ``free`` bytes are used, until
    ``free`` is raised again (the MCAP files themselves are real, read back by the readers)."""

    def __init__(self, free: int):
        self.free = free
        self.used = 0

    def open(self, path, mode="wb"):
        disk, real = self, open(path, mode)

        class File:
            def write(self, b):
                if disk.used + len(b) > disk.free:
                    raise OSError(28, "No space left on device")
                disk.used += len(b)
                return real.write(b)

            def __getattr__(self, name):
                return getattr(real, name)

        return File()


def test_a_full_disk_ends_the_file_cleanly_and_a_new_one_follows_when_space_returns(tmp_path, caplog):
    """Every file on disk reads with no corrupt chunk; the failure is logged once (not per
    record); the records of the full-disk spell are counted as lost; writing resumes into the
    next numbered file once space returns."""
    from moorwatch.replay.reader import Scan

    disk = _Disk(free=60_000)
    sink = McapSink(tmp_path / "full.mcap", metadata={"x": {"y": "z"}}, flush_s=0.0, chunk_size=8 * 1024,
                    retry_s=0.0, opener=disk.open)

    def space_returns(k):
        if k == 120:
            disk.free = 10**9

    _, blocks, _ = run_pipeline([sink], before=space_returns)
    sink.close()
    assert sink.write_failures >= 1 and sink.records_lost > 0 and len(sink.files) >= 2
    assert sum("write failed" in r.message for r in caplog.records) == sink.write_failures
    seen = []
    for f in sink.files:
        scan = Scan(f)
        seen += [r.log_time for r in scan if r.topic == "/s1/wind"]
        assert scan.corrupt_chunks == 0, f
    assert seen == sorted(seen) and seen[-1] == int(blocks[-1].time_ns[-1])  # the tail was written again
    with open(sink.files[-1], "rb") as fh:  # the last file is finished: its summary reads
        assert make_reader(fh).get_summary().statistics.message_count > 0


def test_a_corrupt_chunk_is_skipped_and_counted(tmp_path):
    """A chunk whose bytes were damaged is counted and skipped; the records after it are read,
    and recover writes a finished file of the rest."""
    from moorwatch.replay.reader import Scan

    path = tmp_path / "damaged.mcap"
    sink = McapSink(path, flush_s=1e9, chunk_size=16 * 1024)
    run_pipeline([sink])
    sink.close()
    data = bytearray(path.read_bytes())
    whole = [r.log_time for r in Scan(path)]
    with open(path, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    c = chunks[len(chunks) // 2]  # a chunk in the middle of the file: damage its compressed records
    mid = c.chunk_start_offset + c.chunk_length // 2
    data[mid:mid + 64] = bytes(64)
    path.write_bytes(bytes(data))
    scan = Scan(path)
    got = [r.log_time for r in scan]
    assert scan.corrupt_chunks == 1 and 0 < len(got) < len(whole)
    assert got[-1] == whole[-1]  # the scan went on past the damage
    n, dst = recover(str(path), str(tmp_path / "fixed.mcap"))
    assert n == len(got)
    with open(dst, "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count == n


def _records(path):
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data) for _, c, m in make_reader(f).iter_messages()]


def test_a_log_written_in_the_background_holds_what_one_written_here_holds(tmp_path):
    """The same run through a sink writing here and one writing in a child process: the same
    records (topics, times, sequence numbers, bytes), schemas and metadata, and the same counts;
    rotation in the child numbers its files as here."""
    here, there = McapSink(tmp_path / "here.mcap", metadata={"m": {"k": "v"}}), McapSink(
        tmp_path / "there.mcap", metadata={"m": {"k": "v"}}, background=True)
    rot = McapSink(tmp_path / "rot.mcap", rotate_bytes=60_000, chunk_size=32 * 1024, background=True)
    run_pipeline([here, there, rot])
    for s in (here, there, rot):
        s.rejected("s1", "malformed_json", "not JSON", None, b"{x", 5)
        s.close()
    assert _records(here.files[0]) == _records(there.files[0])
    assert there.counts == here.counts and there.files == [tmp_path / "there.mcap"]
    with open(there.files[0], "rb") as f:
        reader = make_reader(f)
        assert [m.name for m in reader.iter_metadata()] == ["m"]
        assert sorted(s.name for s in reader.get_summary().schemas.values()) == sorted(
            s.name for s in make_reader(open(here.files[0], "rb")).get_summary().schemas.values())
    assert len(rot.files) >= 2 and rot.files[1] == tmp_path / "rot.001.mcap"
    # (each file numbers its topics' records from 0, as here)
    assert sorted(r[:3] + r[4:] for f in rot.files for r in _records(f)) == sorted(
        r[:3] + r[4:] for r in _records(here.files[0]))


def test_a_background_writer_that_dies_loses_only_what_it_held_and_the_log_goes_on(tmp_path, caplog):
    """The child killed mid-run: the sink logs it, counts the records it had not taken as lost,
    and writes the rest here, to the next numbered file, finished and readable; the child's own
    file is recovered up to its last flush."""
    import os
    import signal

    sink = McapSink(tmp_path / "bg.mcap", flush_s=0.0, background=True)

    def kill_the_child(k):
        if k == 100:
            sink.flush()
            os.kill(sink._file._proc.pid, signal.SIGKILL)
            sink._file._proc.wait()

    _, blocks, _ = run_pipeline([sink], before=kill_the_child)
    sink.close()
    assert sum("background writer process died" in r.message for r in caplog.records) == 1
    assert sink.files[0] == tmp_path / "bg.mcap" and sink.files[-1] == tmp_path / "bg.001.mcap"
    tail = [r for r in _records(sink.files[-1]) if r[0] == "/s1/wind"]  # finished here
    assert tail[-1][2] == int(blocks[-1].time_ns[0])  # the last block, written here
    n, dst = recover(str(sink.files[0]), None)  # the child's file, cut off by the kill
    head = [r for r in _records(dst) if r[0] == "/s1/wind"]
    assert n > 0 and head and head[-1][2] < tail[0][2]
    assert sink.records_lost <= 8  # at most a batch in flight: with flush_s 0 every write ships at once


def test_a_background_writer_finishes_its_file_when_the_sink_is_gone(tmp_path):
    """The writing process killed before closing (its socket ends): the child finishes the file,
    which reads whole, summary and all."""
    sink = McapSink(tmp_path / "orphan.mcap", background=True)
    run_pipeline([sink], seconds=60.0)
    sink._file._ship()
    sink._file._conn.close()  # as the end of this process would leave it
    assert sink._file._proc.wait(30) == 0
    with open(tmp_path / "orphan.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == sum(1 for _ in reader.iter_messages()) > 0


def test_a_background_log_that_cannot_be_opened_fails_at_start_naming_the_path(tmp_path):
    """A path that cannot be written (here a directory) fails when the sink is made, in this
    process, with the path in the error, as a log written here does; and no other opener."""
    (tmp_path / "adir").mkdir()
    for background in (False, True):
        with pytest.raises(OSError, match="adir"):
            McapSink(tmp_path / "adir", background=background)
    with pytest.raises(ValueError, match="opener"):
        McapSink(tmp_path / "y.mcap", background=True, opener=_Disk(10).open)


def test_a_background_log_closed_while_its_child_still_flushes_finishes_whole(tmp_path):
    """close() right after a flush, the child still busy with a large batch: the flush's answer
    arrives while close() waits for the child's last one, and the file is finished with every
    record."""
    sink = McapSink(tmp_path / "busy.mcap", background=True)
    payload = b'{"x": "' + b"y" * 4000 + b'"}'
    for k in range(3):
        for i in range(3000):
            sink._write("/s/loads", "moorwatch.Loads", {}, payload, 10**9 * k + i, 10**9 * k + i)
        sink.flush()
    sink.close()
    assert sink.counts == {"/s/loads": 9000}
    with open(tmp_path / "busy.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == 9000
    sink.flush()  # after close: nothing to do
    with pytest.raises(ValueError, match="after the log was closed"):
        sink._write("/s/loads", "moorwatch.Loads", {}, payload, 0, 0)
    sink.discard()  # a run that failed after its sinks were closed leaves nothing behind
    assert not (tmp_path / "busy.mcap").exists()
