"""Reading MCAP logs by a linear scan: constant memory, and logs whose writer died included.

:func:`scan` walks a file's records in the order they were written (the order the service
handled its inputs), decompressing one chunk at a time, so memory stays that of one chunk
whatever the file's length. A file without its footer (the writer was killed) is read up to
its last complete chunk: :attr:`Scan.truncated` then says so and :attr:`Scan.error` why. A chunk
that cannot be decompressed or fails its CRC (a disk that filled up mid-write) is counted in
:attr:`Scan.corrupt_chunks` and skipped; the scan goes on with the next record. Metadata records
over :data:`MAX_METADATA_BYTES` (an untrusted log's) are refused.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

import pydantic_core
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream

from moorwatch.replay.errors import LogError

#: the largest record a scan reads (moorwatch writes chunks of 0.25 to 1 MB)
MAX_RECORD_BYTES = 64 * 1024 * 1024
#: the largest metadata record taken from a log (the configuration and model texts it recorded)
MAX_METADATA_BYTES = 4 * 1024 * 1024


_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time: 22 bytes


def chunk_records(chunk: Chunk, raw: bool = False) -> list[McapRecord | tuple[int, int, int, bytes]]:
    """The Schema, Channel and Message records of ``chunk``, as mcap's ``breakup_chunk``
    (validate_crc=True) gives them: decompressed and CRC-checked by mcap
    (``get_chunk_data_stream``), the records' framing and each Message's fixed fields read with
    one ``struct`` call each (MCAP spec: opcode u8, length u64; channel_id u16, sequence u32,
    log_time u64, publish_time u64, data). mcap reads every field through a stream object, about
    10 us a message, the cost of a log of one sample per message; this takes about 1.5 us.
    Schema and Channel records (a few per file) are read by mcap. Raises EOFError for a record
    that runs past the chunk's end (mcap would cut its data short) and struct.error for a
    Message shorter than its fixed fields. ``raw``: each Message as the tuple (channel id,
    log time, publish time, data) instead (what a scan reads of it, without the object)."""
    stream, n = get_chunk_data_stream(chunk, validate_crc=True)
    buf = stream.read(n)
    head, mhead = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    out: list[McapRecord] = []
    off = 0
    while off < n:
        opcode, length = head(buf, off)
        start = off + 9
        off = start + length
        if off > n:
            raise EOFError(f"a record of {length} bytes at byte {start - 9} runs past the chunk's {n}")
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise struct.error(f"a message record of {length} bytes, shorter than its 22 bytes of fields")
            ch, seq, log_time, pub_time = mhead(buf, start)
            if raw:
                out.append((ch, log_time, pub_time, buf[start + 22 : off]))
            else:
                out.append(Message(channel_id=ch, log_time=log_time, data=buf[start + 22 : off],
                                   publish_time=pub_time, sequence=seq))
        elif opcode == Opcode.CHANNEL:
            out.append(Channel.read(ReadDataStream(BytesIO(buf[start:off]))))
        elif opcode == Opcode.SCHEMA:
            out.append(Schema.read(ReadDataStream(BytesIO(buf[start:off]))))
    return out


class _LinearReader(StreamReader):
    """mcap's StreamReader with the message indexes skipped unread: a linear scan never uses
    them, and MCAP writes one per channel after each chunk, 16 bytes per message, which mcap
    reads field by field (half a second of a 3-hour log of one sample per message)."""

    def _read_record(self, opcode: int, length: int) -> McapRecord | None:
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


@dataclass(slots=True)
class Record:
    """One message: its channel's ``topic`` and schema name, ``log_time`` and ``publish_time``
    (ns since the Unix epoch) and the raw ``data``. (Slots, not frozen: a scan makes one per
    message, and a frozen dataclass's construction costs four times as much.)"""

    topic: str
    schema: str
    log_time: int
    publish_time: int
    data: bytes

    def json(self) -> Any:
        """The data parsed as JSON (pydantic's parser in Rust: the same values as ``json.loads``,
        NaN and Infinity included, at a fifth of the cost; raises ValueError as it does)."""
        return pydantic_core.from_json(self.data, allow_inf_nan=True)


@dataclass
class Scan:
    """A linear scan of one file (see the module docstring). Iterate it for :class:`Record`;
    ``metadata`` fills as metadata records pass; ``position`` is the bytes read so far."""

    path: Path
    topics: set[str] | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    error: str | None = None
    messages: int = 0
    metadata_only: bool = False
    topics_seen: set[str] = field(default_factory=set)
    corrupt_chunks: int = 0
    _fh: Any = None

    @property
    def size(self) -> int:
        return self.path.stat().st_size

    @property
    def position(self) -> int:
        return self._fh.tell() if self._fh is not None and not self._fh.closed else self.size

    def records(self, raw: bool = False) -> Iterator[McapRecord | tuple[int, int, int, bytes]]:
        """The file's Schema, Channel, Message and Metadata records in the order written (chunks
        opened one at a time; a corrupt chunk counted and skipped; a cut-off tail ends the scan
        with :attr:`truncated` set). ``raw``: every Message as a tuple (see
        :func:`chunk_records`). Raises :class:`LogError` for a file that is not MCAP or a
        metadata record over :data:`MAX_METADATA_BYTES`."""
        seen_any = False
        try:
            self._fh = open(self.path, "rb")
        except OSError as exc:
            raise LogError(f"log {str(self.path)!r} cannot be opened: {exc}") from exc
        try:
            try:
                reader = _LinearReader(self._fh, skip_magic=False, emit_chunks=True,
                                      record_size_limit=MAX_RECORD_BYTES)
                for outer in reader.records:
                    seen_any = True
                    if isinstance(outer, Chunk):
                        try:
                            inner = chunk_records(outer, raw)
                        except (McapError, zstandard.ZstdError, RuntimeError, ValueError, EOFError,
                                struct.error) as exc:  # zstd, lz4 (RuntimeError), CRC, a record cut short
                            self.corrupt_chunks += 1
                            self.error = f"chunk before byte {self._fh.tell()} unreadable ({type(exc).__name__}: " \
                                         f"{exc}); skipped"
                            continue
                    else:
                        inner = [outer]
                    if raw and isinstance(outer, Chunk):  # the chunk's records, with no check to make
                        yield from inner
                        continue
                    if raw and isinstance(outer, Message):  # a message outside a chunk, in the same form
                        yield (outer.channel_id, outer.log_time, outer.publish_time, outer.data)
                        continue
                    for rec in inner:
                        if isinstance(rec, Metadata):
                            size = sum(len(k) + len(v) for k, v in rec.metadata.items())
                            if size > MAX_METADATA_BYTES:
                                raise LogError(f"log {str(self.path)!r}: metadata record {rec.name!r} holds {size} "
                                               f"bytes, expected at most {MAX_METADATA_BYTES}")
                        if isinstance(rec, Message | Channel | Schema | Metadata):
                            yield rec
            except (McapError, EOFError, ValueError, OSError, struct.error) as exc:
                if isinstance(exc, LogError):
                    raise
                if self._fh.tell() <= 8 or not seen_any:
                    size = self.size
                    why = ("it is empty" if size == 0 else
                           f"it is {size} bytes long, shorter than MCAP's 8-byte magic" if size < 8 else
                           f"{type(exc).__name__}: {exc}" if str(exc) else
                           f"it does not start with MCAP's magic ({type(exc).__name__})")
                    raise LogError(f"log {str(self.path)!r} is not an MCAP file: {why}") from exc
                self.truncated = True
                self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self._fh.close()

    def __iter__(self) -> Iterator[Record]:
        channels: dict[int, tuple[str, str]] = {}
        schemas: dict[int, str] = {}
        topics = self.topics
        for rec in self.records(raw=True):
            if type(rec) is tuple:  # a message: (channel, log time, publish time, data)
                if self.metadata_only:
                    return
                ch = channels.get(rec[0])
                if ch is None or (topics is not None and ch[0] not in topics):
                    continue
                self.messages += 1
                yield Record(ch[0], ch[1], rec[1], rec[2], rec[3])
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                self.topics_seen.add(rec.topic)
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Metadata):
                self.metadata[rec.name] = dict(rec.metadata)


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of a log, by a scan that stops at the first message's chunk (the
    service writes its metadata before any message)."""
    s = Scan(Path(path), metadata_only=True)
    for _ in s:
        pass
    return s.metadata
