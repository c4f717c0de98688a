"""Reading MCAP logs by a linear scan: constant memory, and logs whose writer died included.

:func:`scan` walks a file's records in the order they were written (the order the service
handled its inputs), decompressing one chunk at a time, so memory stays that of one chunk
whatever the file's length. A file without its footer (the writer was killed) is read up to
its last complete chunk: :attr:`Scan.truncated` then says so and :attr:`Scan.error` why.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from moorwatch.replay.errors import LogError


@dataclass(frozen=True)
class Record:
    """One message: its channel's ``topic`` and schema name, ``log_time`` and ``publish_time``
    (ns since the Unix epoch) and the raw ``data``."""

    topic: str
    schema: str
    log_time: int
    publish_time: int
    data: bytes

    def json(self) -> Any:
        return json.loads(self.data)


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
    _fh: Any = None

    @property
    def size(self) -> int:
        return self.path.stat().st_size

    @property
    def position(self) -> int:
        return self._fh.tell() if self._fh is not None and not self._fh.closed else self.size

    def __iter__(self) -> Iterator[Record]:
        channels: dict[int, tuple[str, str]] = {}
        schemas: dict[int, str] = {}
        try:
            self._fh = open(self.path, "rb")
        except OSError as exc:
            raise LogError(f"log {str(self.path)!r} cannot be opened: {exc}") from exc
        try:
            try:
                for rec in StreamReader(self._fh, skip_magic=False).records:
                    if isinstance(rec, Message):
                        if self.metadata_only:
                            return
                        ch = channels.get(rec.channel_id)
                        if ch is None or (self.topics is not None and ch[0] not in self.topics):
                            continue
                        self.messages += 1
                        yield Record(ch[0], ch[1], rec.log_time, rec.publish_time, rec.data)
                    elif isinstance(rec, Channel):
                        channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                        self.topics_seen.add(rec.topic)
                    elif isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, Metadata):
                        self.metadata[rec.name] = dict(rec.metadata)
            except (McapError, EOFError, ValueError, OSError) as exc:
                if self._fh.tell() <= 8 and self.messages == 0 and not channels:
                    raise LogError(f"log {str(self.path)!r} is not an MCAP file: {exc}") from exc
                self.truncated = True
                self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self._fh.close()


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of a log, by a scan that stops at the first message's chunk (the
    service writes its metadata before any message)."""
    s = Scan(Path(path), metadata_only=True)
    for _ in s:
        pass
    return s.metadata
