"""The replay's front half: the logs' inputs as the pipeline takes them, and where a log is
long, their first step (the estimator) in a child process on the other core.

:func:`events` turns the scan of the logs into the replay's stream (recorded outputs for the
comparison, silences, rejections, wind inputs), filtered by site and time; :func:`batched`
gathers consecutive wind inputs into the batches the monitor takes together. Both run either
in the replaying process (:func:`moorwatch.replay.run.replay` then feeds each batch to
:meth:`Monitor.feed <moorwatch.service.pipeline.monitor.Monitor.feed>`) or in a child
(:class:`Front`): the child scans and decodes the logs, runs each site's estimator over each
batch (:func:`moorwatch.service.pipeline.inputs.estimate_inputs`, the monitor's own step 1)
with copies of the replay's estimators made before any input, and sends the batches with their
estimates, in order, to the parent, which computes the loads, the alerts and the sinks
(:meth:`Monitor.feed_estimated <moorwatch.service.pipeline.monitor.Monitor.feed_estimated>`)
while the child reads on. The outputs are the same either way (``tests/test_replay_front.py``):
the same code on the same inputs in the same order, in two processes instead of one.

The child is a new interpreter (``python -c``, as the MCAP writer's: not a fork, not
multiprocessing's spawn). It sends from a thread of its own, through a queue of at most
``SEND_AHEAD`` messages and ``SEND_AHEAD_BYTES`` (a full queue holds it: the back-pressure), so that it scans and
estimates on while the parent computes. A message whose every sample passed every check
crosses as its samples' count, span and the JSON the log's wind record will hold
(:class:`EncodedSamples`: the JSON made only where a sink writes the samples); anything else
crosses as the objects. Unpaced logs of ``FRONT_MIN_BYTES`` or more take the child by default.
"""

from __future__ import annotations

import gc
import logging
import os
import pickle
import queue
import signal
import socket
import subprocess
import sys
import threading
import traceback
from collections.abc import Iterator
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler
from pathlib import Path
from typing import Any

from moorwatch.replay.errors import LogError
from moorwatch.replay.reader import Scan
from moorwatch.replay.sources import (
    FieldMapping,
    Input,
    RecordedOutput,
    RejectInput,
    SilenceInput,
    foreign_inputs,
    moorwatch_inputs,
)
from moorwatch.service.pipeline.inputs import SiteInput, accepted_span, estimate_inputs
from moorwatch.service.pipeline.protocol import SAMPLES, EncodedSamples, WireSamples

log = logging.getLogger("moorwatch.replay")

#: logs of at least this many bytes in all are replayed with the front in a child process (an
#: unpaced replay): about 45 minutes of one site at 20 Hz; below it the child's start (half a
#: second of imports, on the other core) is not worth its while
FRONT_MIN_BYTES = 2_000_000
#: the child's estimator batches hold up to this many of the parent's batches (with several
#: sites; one site's are taken one by one): 20 sites' blocks then hold about 50 messages each,
#: where a block's fixed cost is already small, and the child's memory stays near a site's
#: (a log of 20 sites: 100 MB at this, 124 MB at 32, for the same speed)
ESTIMATE_SITES = 8
#: messages (parent batches) the child may have sent ahead of the parent
SEND_AHEAD = 48
#: and their pickled bytes at most (one message is always let through): with the samples' JSON
#: for an output log a message of 128 one-second blocks is about 0.4 MB, and 48 of them held
#: 15 MB more of the child's memory (73 against 58 MB at this bound), for no speed. Five such
#: messages are about 75 ms of the parent's work (some 0.12 ms an input: docs/performance.md's
#: profile of a day's replay), far more than a response-table node (4 ms) holds it up
SEND_AHEAD_BYTES = 2 << 20


def iter_inputs(paths: list[Path], scans: list[Scan], topic: str | None, site: str | None,
                mapping: FieldMapping | None) -> Iterator[Input]:
    """The inputs of each log in turn (its :class:`Scan` appended to ``scans`` as it starts):
    the service's own channels, or with ``topic`` another recorder's messages mapped by
    ``mapping`` to ``site``."""
    for p in paths:
        if topic is not None:
            scan = Scan(p, topics={topic})
            scans.append(scan)
            yield from foreign_inputs(scan, topic, site or "replay", mapping or FieldMapping())
        else:
            scan = Scan(p)
            scans.append(scan)
            yield from moorwatch_inputs(scan)


def in_range(t: int, start_ns: int | None, end_ns: int | None) -> bool:
    """start <= t < end, either bound optional (ns)."""
    return (start_ns is None or t >= start_ns) and (end_ns is None or t < end_ns)


def events(files: list[Path], scans: list[Scan], topic: str | None, mapping: FieldMapping | None,
           wanted: set[str], sites: list[str] | None, start_ns: int | None, end_ns: int | None,
           recorded: bool) -> Iterator[tuple[str, Any]]:
    """The replay's stream, in the logs' order: ``('recorded', RecordedOutput)`` (only with
    ``recorded``: the comparison's), ``('silence', SilenceInput)``, ``('reject', RejectInput)``,
    ``('wind', SiteInput)``, and ``('empty', None)`` for a wind input with no sample in
    [start_ns, end_ns). ``wanted``: the sites replayed; with ``sites`` (``--site``) the others'
    inputs are left out, else they go on (the monitor rejects them as ``unknown_site``)."""
    site = (sites or [None])[0]
    for item in iter_inputs(files, scans, topic, site, mapping):
        if isinstance(item, RecordedOutput):
            if recorded and item.site in wanted and in_range(item.time_ns, start_ns, end_ns):
                yield "recorded", item
            continue
        if item.site not in wanted and topic is None and sites:
            continue  # filtered out on purpose
        if isinstance(item, SilenceInput):
            if item.site in wanted:
                yield "silence", item
            continue
        if isinstance(item, RejectInput):
            if in_range(item.time_ns if item.time_ns is not None else item.recv_ns, start_ns, end_ns):
                yield "reject", item  # a rejection without an event time is placed by its log time
            continue
        samples = item.samples if start_ns is None and end_ns is None else \
            [s for s in item.samples if in_range(s.time_ns, start_ns, end_ns)]
        yield ("wind", SiteInput(item.site, samples, item.recv_ns)) if samples else ("empty", None)


def batched(stream: Iterator[tuple[str, Any]], batch_max: int) -> Iterator[tuple[str, Any]]:
    """:func:`events` with the wind inputs gathered into ``('batch', [SiteInput, ...])`` of at
    most ``batch_max`` consecutive ones: a silence or a rejection ends the batch before it (so
    that the monitor takes them in order with the samples around them), as does the end;
    recorded outputs and empty inputs pass as they come."""
    batch: list[SiteInput] = []
    for kind, x in stream:
        if kind == "wind":
            batch.append(x)
            if len(batch) >= batch_max:
                yield "batch", batch
                batch = []
            continue
        if batch and kind in ("silence", "reject"):
            yield "batch", batch
            batch = []
        yield kind, x
    if batch:
        yield "batch", batch


def position(scans: list[Scan], files: list[Path]) -> int:
    """Bytes of the logs scanned so far."""
    if not scans:
        return 0
    return sum(p.stat().st_size for p in files[:len(scans) - 1]) + scans[-1].position


#: the youngest generation's threshold during a replay (Python's default is 700): a replay
#: allocates and frees millions of small objects, nearly none of them in cycles, and a collection
#: every 700 net allocations cost about a tenth of a 2-hour replay's time
GC_YOUNG_THRESHOLD = 50_000


def quiet_collector() -> tuple[tuple[int, int, int], bool]:
    """What exists before a replay (modules, models, pipelines) out of the garbage collector's
    passes, and its youngest generation collected less often (``GC_YOUNG_THRESHOLD``), as the
    live service does for its bursts. A caller that froze objects itself keeps them frozen and
    its own freeze stands. Returns what :func:`restore_collector` restores."""
    old = gc.get_threshold()
    froze = gc.get_freeze_count() == 0
    if froze:
        gc.collect()
        gc.freeze()
    gc.set_threshold(max(old[0], GC_YOUNG_THRESHOLD), *old[1:])
    return old, froze


def restore_collector(state: tuple[tuple[int, int, int], bool]) -> None:
    """The collector as it was before :func:`quiet_collector` (its ``state``)."""
    old, froze = state
    gc.set_threshold(*old)
    if froze:
        gc.unfreeze()


# ---- the child ------------------------------------------------------------------------------

def _portable(exc: BaseException) -> BaseException:
    """An exception that pickles: itself where it does (the replay's LogError), else a
    RuntimeError with its type, message and traceback as text."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - whatever fails to pickle crosses as text
        return RuntimeError("".join(traceback.format_exception(exc)).rstrip())


def _handover(samples: list, fed: Any, keep: bool) -> Any:
    """What crosses to the parent of an input's samples: where every one was accepted, their
    count, span and (``keep``: a sink writes them) JSON; else the objects."""
    if samples and fed is not None and not isinstance(fed, BaseException) and not fed.verdicts.any():
        if isinstance(samples, WireSamples):  # as decoded: the JSON and the first time from the structs
            return EncodedSamples(len(samples), samples.json() if keep else None, samples.raw[0].time_ns,
                                  accepted_span(samples, ()))
        return EncodedSamples(len(samples), SAMPLES.dump_json(samples, exclude_none=True) if keep else None,
                              samples[0].time_ns, accepted_span(samples, ()))
    return samples


class _Relay(logging.Handler):
    """The child's warnings and errors, sent in order with its stream and logged by the parent."""

    def __init__(self, out: list):
        super().__init__(logging.WARNING)
        self.out = out

    def emit(self, record: logging.LogRecord) -> None:
        self.out.append(("log", record.levelno, record.getMessage()))


class _Sender:
    """The child's messages to the parent, each pickled by the caller and written by a thread of
    its own, at most :data:`SEND_AHEAD` messages and :data:`SEND_AHEAD_BYTES` ahead: the child
    scans and estimates on while the parent takes what it sent (a socket's buffer holds a few
    batches only). A write that fails (the parent gone) ends the writing; what follows is
    dropped and :meth:`send` raises."""

    def __init__(self, conn: Connection):
        self.conn = conn
        self.queue: queue.Queue = queue.Queue()  # bounded by _room: messages and bytes
        self._room = threading.Condition()
        self._ahead = [0, 0]  # messages and bytes pickled and not yet written
        self.error: OSError | None = None
        self.thread = threading.Thread(target=self._write, name="replay-front-sender", daemon=True)
        self.thread.start()

    def send(self, obj: Any) -> None:
        if self.error is not None:
            raise self.error
        data = ForkingPickler.dumps(obj)
        size = len(data)
        with self._room:
            while self._ahead[0] and (self._ahead[0] >= SEND_AHEAD or self._ahead[1] + size > SEND_AHEAD_BYTES):
                self._room.wait()
            self._ahead[0] += 1
            self._ahead[1] += size
        self.queue.put(data)

    def _write(self) -> None:
        while True:
            data = self.queue.get()
            if data is None:
                return
            if self.error is None:
                try:
                    self.conn.send_bytes(data)
                except OSError as exc:
                    self.error = exc  # and go on taking the queue, so that no send waits for ever
            with self._room:
                self._ahead[0] -= 1
                self._ahead[1] -= len(data)
                self._room.notify()

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join()


def _run(sender: _Sender, job: dict) -> None:
    files = [Path(p) for p in job["files"]]
    estimators = job["estimators"]
    keep = job["keep_samples"]
    scans: list[Scan] = []
    out: list = []
    root = logging.getLogger("moorwatch")
    root.addHandler(_Relay(out))
    root.setLevel(logging.WARNING)
    root.propagate = False
    quiet_collector()  # as the replaying process runs it
    stream = events(files, scans, job["topic"], job["mapping"], job["wanted"], job["sites"], job["start_ns"],
                    job["end_ns"], job["recorded"])
    batch_max = job["batch_max"]
    # the estimators take a site's inputs of several of the parent's batches together, so that
    # with several sites each site's messages still go through in long blocks (the estimator's
    # results do not depend on the grouping, and nothing else in the stream touches an estimator)
    est_max = batch_max * max(1, min(len(estimators), ESTIMATE_SITES))
    seq: list[tuple] = []  # the stream's events, in order, their batches not yet estimated
    pending = 0

    def flush() -> None:
        nonlocal pending
        inputs = [inp for ev in seq if ev[0] == "batch" for inp in ev[1]]
        estimated = estimate_inputs(estimators, inputs) if inputs else []
        at = position(scans, files)
        k = 0
        for ev in seq:
            if ev[0] != "batch":
                out.append(ev)
                continue
            n = len(ev[1])
            mine = estimated[k:k + n]
            light = [SiteInput(inp.site, _handover(inp.samples, fed, keep), inp.recv_ns)
                     for inp, fed in zip(ev[1], mine, strict=True)]
            out.append(("batch", light, [_portable(r) if isinstance(r, BaseException) else r for r in mine], at))
            k += n
            sender.send(out)
            out.clear()
        if out:
            sender.send(out)
            out.clear()
        seq.clear()
        pending = 0

    try:
        for ev in batched(stream, batch_max):
            seq.append(ev)
            if ev[0] == "batch":
                pending += len(ev[1])
            if pending >= est_max or len(seq) >= 256:
                flush()
    except Exception as exc:  # noqa: BLE001 - the scan's error (a log that is not MCAP...), at its place in the stream
        flush()  # the batches before it, as the replaying process would have fed them
        out.append(("error", _portable(exc)))
        sender.send(out)
        return
    flush()
    summary = [dict(path=str(s.path), truncated=s.truncated, error=s.error, messages=s.messages,
                    topics_seen=set(s.topics_seen), corrupt_chunks=s.corrupt_chunks) for s in scans]
    out.append(("end", summary, _peak_rss_mb()))
    sender.send(out)


def _peak_rss_mb() -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _child_main() -> None:
    """The child of :class:`Front` (its socket's descriptor the last argument)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # an interrupt is the parent's: it ends the replay
    conn = Connection(int(sys.argv[-1]))
    try:
        job = conn.recv()
        sender = _Sender(conn)
        try:
            _run(sender, job)
        finally:
            sender.close()
    except (EOFError, OSError):
        pass  # the parent has gone
    finally:
        conn.close()


class Front:
    """The child process of the replay's front half (see the module docstring): started at
    once (its imports overlap the parent's set-up), given its job by :meth:`start`, read by
    iterating (the stream of :func:`events` with each batch as ``('batch', inputs, estimated,
    position)``, the child's warnings as ``('log', level, text)``); ``scans`` (the
    logs' scan summaries as :class:`Scan` objects) and ``peak_rss_mb`` (the child's) are set at
    the end. Raises there what the scan raised. :meth:`close` ends the child."""

    def __init__(self) -> None:
        mine, theirs = socket.socketpair()
        self._conn = Connection(os.dup(mine.fileno()))
        fd = theirs.fileno()
        code = "from moorwatch.replay.front import _child_main; _child_main()"
        env = dict(os.environ)
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        self._proc = subprocess.Popen([sys.executable, "-c", code, str(fd)], pass_fds=(fd,),
                                      stdin=subprocess.DEVNULL, env=env)
        mine.close()
        theirs.close()
        self.scans: list[Scan] = []
        self.peak_rss_mb: float | None = None
        self._ended = False

    def start(self, **job: Any) -> None:
        self._conn.send(job)

    def __iter__(self) -> Iterator[tuple]:
        while True:
            try:
                msgs = self._conn.recv()
            except (EOFError, OSError) as exc:
                code = self._proc.poll()
                raise LogError(f"the replay's reader process ended before the logs did (exit code {code}: "
                               f"{type(exc).__name__})") from exc
            for m in msgs:
                kind = m[0]
                if kind == "log":
                    log.log(m[1], "replay reader process: %s", m[2])
                elif kind == "error":
                    raise m[1]
                elif kind == "end":
                    self.scans = [Scan(Path(d["path"]), truncated=d["truncated"], error=d["error"],
                                       messages=d["messages"], topics_seen=d["topics_seen"],
                                       corrupt_chunks=d["corrupt_chunks"]) for d in m[1]]
                    self.peak_rss_mb = m[2]
                    self._ended = True
                    return
                else:
                    yield m

    def close(self) -> None:
        self._conn.close()
        if not self._ended:  # stopped early (an error, an interrupt): nothing more is wanted of it
            self._proc.kill()
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
