"""An MCAP log file as :class:`moorwatch.service.pipeline.sinks.McapSink` writes it: records in,
files out, here or in a child process.

:class:`McapFile` is the file itself: numbered files (rotation by size or age), channels and
schemas registered on first use, a sequence number per topic, zstd chunks flushed at least every
``flush_s`` of wall time, and a write that fails (a full disk) ending the file at its last complete
chunk. :class:`BackgroundFile` is the same file written by a child process: the records are handed
over in batches and the mcap writer's per-record Python and the chunks' compression run on
another core. This module imports no more than mcap, so that the child starts in a fraction of
a second.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from multiprocessing.connection import Connection
from pathlib import Path

from mcap.writer import CompressionType, Writer

log = logging.getLogger("moorwatch.service")


def numbered(base: Path, n: int) -> Path:
    """The n-th file of a log at ``base``: ``base`` itself, then ``<stem>.001<suffix>``..."""
    return base if n == 0 else base.with_name(f"{base.stem}.{n:03d}{base.suffix}")


class McapFile:
    """One MCAP log, written here: ``write(topic, schema name, schema JSON, payload, log time,
    publish time)`` per record (times in ns). Rotated to a new numbered file
    (``<stem>.001<suffix>``...) past ``rotate_bytes`` or ``rotate_s``; finished on :meth:`close`.
    A write that fails ends the file at its last complete chunk (it reads, as a log cut off
    there; ``moorwatch recover`` gives it a footer) and is logged once; until a new numbered file
    can be opened (tried every ``retry_s``) the records are counted in ``records_lost`` and
    dropped. ``opener``: how files are opened (``open``; tests pass one whose disk fills up)."""

    def __init__(self, path: str | Path, metadata: dict[str, dict[str, str]] | None = None,
                 flush_s: float = 1.0, rotate_bytes: int | None = None, rotate_s: float | None = None,
                 chunk_size: int = 256 * 1024, retry_s: float = 5.0, opener=open):
        self.base = Path(path)
        self.base.parent.mkdir(parents=True, exist_ok=True)
        self.metadata = metadata or {}
        self.flush_s = flush_s
        self.rotate_bytes = rotate_bytes
        self.rotate_s = rotate_s
        self.chunk_size = chunk_size
        self.retry_s = retry_s
        self._opener = opener
        self.files: list[Path] = []
        self.counts: dict[str, int] = {}
        self.write_failures = 0  # failure episodes (each ends a file)
        self.records_lost = 0
        self._broken_since: float | None = None  # time.monotonic() of the failure, while no file is open
        self._good_bytes = 0  # the file's length at its last complete flush
        self._open()

    def _open(self) -> None:
        path = numbered(self.base, len(self.files))
        self.files.append(path)
        self._good_bytes = 0
        self._fh = self._opener(path, "wb")
        self._w = Writer(self._fh, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="moorwatch")
        for name, data in self.metadata.items():
            self._w.add_metadata(name, data)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._opened = time.monotonic()
        self._last_flush = time.monotonic()

    def write(self, topic: str, schema_name: str, schema: bytes, payload: bytes, log_ns: int, pub_ns: int) -> None:
        """One record; ``schema``: the JSON Schema of ``schema_name``, encoded."""
        if self._broken_since is not None and not self._reopen():
            self.records_lost += 1
            return
        try:
            self._write_record(topic, schema_name, schema, payload, log_ns, pub_ns)
        except OSError as exc:
            self._fail(exc)
            self.records_lost += 1

    def _fail(self, exc: OSError) -> None:
        """End the file at its last complete chunk and stop writing until :meth:`_reopen`."""
        self.write_failures += 1
        log.error("MCAP log %s: write failed (%s); the file ends at its last complete chunk (%d bytes); "
                  "dropping records until a new file can be opened (retried every %.0f s)",
                  self.files[-1], exc, self._good_bytes, self.retry_s)
        try:
            self._fh.close()
        except OSError:
            pass  # its buffer could not be written either: the truncation below removes what did
        try:
            os.truncate(self.files[-1], self._good_bytes)
        except OSError:
            log.exception("MCAP log %s could not be truncated; `moorwatch recover` reads past its tail",
                          self.files[-1])
        self._broken_since = time.monotonic()

    def _reopen(self) -> bool:
        if time.monotonic() - self._broken_since < self.retry_s:
            return False
        try:
            self._open()
            self._w.flush()  # the header and metadata on disk, or the disk is still full
            self._fh.flush()
        except OSError as exc:
            # nothing of the new file is usable: remove it (a file with no header is no log)
            path = self.files.pop()
            try:
                self._fh.close()
            except (OSError, AttributeError):
                pass
            try:
                path.unlink(missing_ok=True)
            except OSError:
                log.exception("MCAP log %s could not be removed", path)
            log.warning("MCAP log: still cannot write (%s); retrying in %.0f s", exc, self.retry_s)
            self._broken_since = time.monotonic()
            return False
        self._good_bytes = self._fh.tell()
        self._last_flush = time.monotonic()
        log.warning("MCAP log: writing again, to %s (%d records lost meanwhile)", self.files[-1], self.records_lost)
        self._broken_since = None
        return True

    def _write_record(self, topic: str, schema_name: str, schema: bytes, payload: bytes, log_ns: int,
                      pub_ns: int) -> None:
        if topic not in self._channels:
            if schema_name not in self._schemas:
                self._schemas[schema_name] = self._w.register_schema(schema_name, "jsonschema", schema)
            self._channels[topic] = self._w.register_channel(topic, "json", self._schemas[schema_name])
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.add_message(self._channels[topic], log_time=log_ns, data=payload, publish_time=pub_ns, sequence=seq)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self._maybe_flush_or_rotate()

    def _maybe_flush_or_rotate(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_s:
            self.flush()
        if self._broken_since is not None:
            return
        if (self.rotate_bytes is not None and self._fh.tell() >= self.rotate_bytes) or (
                self.rotate_s is not None and now - self._opened >= self.rotate_s):
            self._finish()
            if self._broken_since is None:
                self._open()

    def flush(self) -> None:
        """End the open chunk and write it out, so a crash loses nothing written so far."""
        if self._broken_since is not None:
            return
        try:
            self._w.flush()  # mcap 1.6: finalises the open chunk
            self._fh.flush()
        except OSError as exc:
            self._fail(exc)
            return
        self._good_bytes = self._fh.tell()
        self._last_flush = time.monotonic()

    def _finish(self) -> None:
        if self._broken_since is not None:
            return
        try:
            self._w.finish()
            self._fh.close()
        except OSError as exc:
            self._fail(exc)

    def close(self) -> None:
        self._finish()

    def discard(self) -> None:
        """Remove every file written (a run that failed leaves nothing behind)."""
        try:
            self._fh.close()
        except OSError:
            pass
        for f in self.files:
            f.unlink(missing_ok=True)


#: records handed to the child at once (or sooner: at a flush, or once flush_s has passed)
BATCH = 512
#: how long close() waits for the child to finish the file (s)
CLOSE_S = 120.0


class BackgroundFile:
    """:class:`McapFile` written by a child process: the same arguments (but ``opener``), the same
    methods and attributes. The child is a new interpreter (``python -c``: not a fork, since
    Zenoh is not fork-safe, and not multiprocessing's spawn, which would run the parent's main
    script again) that runs a McapFile; the records reach it over a socket pair, in batches of
    multiprocessing's framed pickles, each schema sent once. The socket is the back-pressure: a
    child that falls behind holds the sender at its next batch, so nothing queues without bound.
    The child sends back, after each flush, its counts and files (``counts``, ``files``,
    ``write_failures``, ``records_lost`` take them: final after :meth:`close`) and every warning it
    logs (logged again here, under this process's handlers). If the child dies, the records it
    had not taken are counted lost and the rest is written here, in process, to a new numbered
    file: the service runs on and keeps its log. If this process dies, the child finishes the
    file when its socket ends."""

    def __init__(self, path: str | Path, metadata: dict[str, dict[str, str]] | None = None,
                 flush_s: float = 1.0, rotate_bytes: int | None = None, rotate_s: float | None = None,
                 chunk_size: int = 256 * 1024, retry_s: float = 5.0):
        self.base = Path(path)
        self.base.parent.mkdir(parents=True, exist_ok=True)
        self.flush_s = flush_s
        self.kwargs = dict(metadata=metadata or {}, flush_s=flush_s, rotate_bytes=rotate_bytes, rotate_s=rotate_s,
                           chunk_size=chunk_size, retry_s=retry_s)
        self.files: list[Path] = [self.base]
        self.counts: dict[str, int] = {}
        self.write_failures = 0
        self.records_lost = 0
        self._buf: list[tuple] = []
        self._since = time.monotonic()
        self._schemas: set[str] = set()
        self._inline: McapFile | None = None  # where the records go once the child has died
        self._closed = False
        with open(self.base, "wb"):  # a path that cannot be written fails here, at start
            pass
        mine, theirs = socket.socketpair()
        self._conn = Connection(os.dup(mine.fileno()))
        fd = theirs.fileno()
        code = "from moorwatch.service.pipeline.mcapfile import _child_main; _child_main()"
        self._proc = subprocess.Popen([sys.executable, "-c", code, str(fd)], pass_fds=(fd,),
                                      stdin=subprocess.DEVNULL)
        mine.close()
        theirs.close()
        self._send(("open", str(self.base), self.kwargs))

    # ---- records in ---------------------------------------------------------------------------
    def write(self, topic: str, schema_name: str, schema: bytes, payload: bytes, log_ns: int, pub_ns: int) -> None:
        if self._closed:
            raise ValueError(f"MCAP log {self.base}: a record written after the log was closed")
        if self._inline is not None:
            self._inline.write(topic, schema_name, schema, payload, log_ns, pub_ns)
            return
        if schema_name not in self._schemas:
            self._schemas.add(schema_name)
            self._buf.append((None, schema_name, schema))
        self._buf.append((topic, schema_name, payload, log_ns, pub_ns))
        if len(self._buf) >= BATCH or time.monotonic() - self._since >= self.flush_s:
            self._ship()

    def _ship(self) -> None:
        """Hand the buffered records to the child."""
        buf, self._buf = self._buf, []
        self._since = time.monotonic()
        if buf:
            self._send(("R", buf), buf)

    def _send(self, msg: tuple, records: list | None = None) -> bool:
        """Send ``msg`` to the child after taking what it has sent; False (and the records of
        ``msg`` counted lost, everything from now on written here) if it has died."""
        self._replies()
        try:
            self._conn.send(msg)
            return True
        except OSError as exc:
            self._died(exc, records or [])
            return False

    def _replies(self) -> None:
        """What the child has sent (its warnings, its counts), without waiting."""
        try:
            while self._conn.poll():
                self._handle(self._conn.recv())
        except (EOFError, OSError):
            pass  # found dead at the next send

    def _handle(self, msg: tuple) -> None:
        if msg[0] == "log":
            log.log(msg[1], "MCAP writer process: %s", msg[2])
        elif msg[0] == "stats":
            self.files = [Path(f) for f in msg[1]["files"]]
            self.counts = msg[1]["counts"]
            self.write_failures, self.records_lost = msg[1]["write_failures"], msg[1]["records_lost"]

    def _died(self, exc: BaseException, unsent: list) -> None:
        lost = sum(1 for r in unsent if r[0] is not None)
        self.records_lost += lost
        n = len(self.files)
        while numbered(self.base, n).exists():
            n += 1
        path = numbered(self.base, n)
        log.error("MCAP log %s: the background writer process died (%s); %d records lost; writing on in this "
                  "process, to %s (the child's last file may need `moorwatch recover`)", self.base, exc, lost, path)
        self._inline = McapFile(path, **self.kwargs)
        self.files.append(path)

    # ---- flush and end --------------------------------------------------------------------------
    def flush(self) -> None:
        """Hand over what is buffered and have the child end its open chunk."""
        if self._closed:
            return
        if self._inline is not None:
            self._inline.flush()
            return
        self._ship()
        if self._inline is None:
            self._send(("F",))

    def close(self) -> None:
        self._end("close")

    def discard(self) -> None:
        self._end("discard")

    def _end(self, how: str) -> None:
        """Hand over the rest, have the child finish the file and wait for it (at most
        :data:`CLOSE_S`); ``how`` 'discard': then remove every file (also after a close)."""
        if not self._closed:
            self._closed = True
            if self._inline is None:
                self._ship()
            if self._inline is None and self._send(("close",)):
                self._await_close()
            if self._inline is not None:
                before = [f for f in self.files if f not in self._inline.files]
                self._inline.close()
                self.files = [*before, *self._inline.files]
            try:
                self._proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._conn.close()
        if how == "discard":
            for f in self.files:
                f.unlink(missing_ok=True)

    def _await_close(self) -> None:
        """The child's answer to 'close' (its final counts), taking what comes before it."""
        end = time.monotonic() + CLOSE_S
        try:
            while True:
                left = end - time.monotonic()
                if left <= 0 or not self._conn.poll(left):
                    log.error("MCAP log %s: the background writer did not finish within %.0f s", self.base, CLOSE_S)
                    return
                msg = self._conn.recv()
                self._handle(msg)
                if msg[0] == "stats" and msg[2:] == ("close",):  # not a flush's answer, still on its way
                    return
        except (EOFError, OSError) as exc:
            log.error("MCAP log %s: the background writer process ended before finishing its file (%s); "
                      "`moorwatch recover` gives it a footer", self.base, exc)


class _PipeLog(logging.Handler):
    """The child's warnings and errors, sent to the parent to be logged there."""

    def __init__(self, conn: Connection):
        super().__init__(logging.WARNING)
        self.conn = conn

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.conn.send(("log", record.levelno, record.getMessage()))
        except OSError:
            pass


def _stats(f: McapFile) -> dict:
    return {"files": [str(p) for p in f.files], "counts": dict(f.counts), "write_failures": f.write_failures,
            "records_lost": f.records_lost}


def _child_main() -> None:
    """The child of :class:`BackgroundFile` (its socket's descriptor the last argument): a
    McapFile fed from the socket; the socket's end (the parent gone without closing) finishes
    the file."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # an interrupt is the parent's: it closes the log
    conn = Connection(int(sys.argv[-1]))
    root = logging.getLogger("moorwatch")
    root.addHandler(_PipeLog(conn))
    root.setLevel(logging.WARNING)
    root.propagate = False
    try:
        msg = conn.recv()
    except (EOFError, OSError):
        return
    f = McapFile(msg[1], **msg[2])
    schemas: dict[str, bytes] = {}
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            f.close()
            return
        kind = msg[0]
        if kind == "R":
            write = f.write
            for rec in msg[1]:
                if rec[0] is None:
                    schemas[rec[1]] = rec[2]
                else:
                    write(rec[0], rec[1], schemas[rec[1]], rec[2], rec[3], rec[4])
        elif kind == "F":
            f.flush()
            conn.send(("stats", _stats(f)))
        else:  # 'close'
            f.close()
            conn.send(("stats", _stats(f), kind))
            return
