"""Sinks: where the pipeline's inputs and outputs are written (MCAP; Zenoh in moorwatch.service.live).

A sink takes: accepted raw samples, rejected inputs with their reasons, and the pipeline's
events (estimates, loads, alert transitions). Every MCAP record carries publish_time = its event
time and log_time = either when the service received (or produced) it, wall clock (``log_time =
"received"``, the live service's default: a viewer's timeline then shows what the crew saw when,
lags included) or its event time (``"event"``: replays and the demo, so that a replayed day
spans a day on Foxglove's timeline, not the minute it took to replay).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Literal, Protocol

from moorwatch.model.timebase import NS
from moorwatch.service.pipeline.events import Events
from moorwatch.service.pipeline.mcapfile import BackgroundFile, McapFile
from moorwatch.service.pipeline.protocol import (
    SAMPLES,
    AlertMessage,
    EncodedSamples,
    EstimateMessage,
    LoadsMessage,
    SonicSample,
    WireSamples,
    schemas,
)
from moorwatch.service.pipeline.scene import SCENE_UPDATE_SCHEMA, SceneState, scene_update

log = logging.getLogger("moorwatch.service")

FOXGLOVE_LOG_SCHEMA = {
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer"},
    },
}
REJECTED_SCHEMA = {
    "title": "moorwatch.Rejected",
    "type": "object",
    "properties": {"site": {"type": "string"}, "reason": {"type": "string"}, "detail": {"type": "string"},
                   "time_ns": {"type": ["integer", "null"]}, "payload": {"type": ["string", "null"]},
                   "received_ns": {"type": "integer", "description": "when the service received the message "
                                   "(wall clock, ns since the Unix epoch)"},
                   "position": {"type": "integer", "description": "a sample the estimator rejected: its index "
                                "among the message's valid samples (its JSON is the payload)"},
                   "count": {"type": "integer", "description": "how many rejections of this reason the record "
                             "stands for (a message's invalid samples past the first few; 1 when absent)"}},
    "required": ["site", "reason", "detail"],
}
WIND_RECORD_SCHEMA = {
    "title": "moorwatch.WindRecord",
    "type": "object",
    "properties": {"site": {"type": "string"}, "samples": {"type": "array", "items": schemas()["SonicSample"]},
                   "received_ns": {"type": "integer", "description": "when the service received the message, ns "
                                   "since the Unix epoch (wall clock): what replay feeds the pipeline as the "
                                   "receive time, whatever the record's log_time"}},
    "required": ["site", "samples"],
}


_SCHEMAS = schemas()


class Sink(Protocol):
    def samples(self, site: str, samples: list[SonicSample], recv_ns: int) -> None: ...
    def rejected(self, site: str, reason: str, detail: str, time_ns: int | None, payload: bytes | None,
                 recv_ns: int, position: int | None = None, count: int = 1) -> None: ...
    def events(self, site: str, ev: Events, recv_ns: int) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...


class NullSink:
    """A sink that writes nothing: the base of sinks that take only some of the calls.
    ``wants_samples``: whether :meth:`samples` uses the samples (a replay keeps them for the
    sinks that do; a sink without the attribute is taken to want them)."""

    wants_samples = False

    def samples(self, site: str, samples: list[SonicSample], recv_ns: int) -> None:
        pass

    def rejected(self, site: str, reason: str, detail: str, time_ns: int | None, payload: bytes | None,
                 recv_ns: int, position: int | None = None, count: int = 1) -> None:
        pass

    def events(self, site: str, ev: Events, recv_ns: int) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


class McapSink:
    """An MCAP log: per site the channels ``/<site>/wind`` (accepted raw samples),
    ``/<site>/rejected`` (rejected inputs with reason), ``/<site>/estimate``, ``/<site>/loads``,
    ``/<site>/alerts``, ``/<site>/log`` (alerts as foxglove.Log) and, for the sites of
    ``structures`` (site -> Structure), ``/<site>/scene`` (the structure as a foxglove.SceneUpdate,
    whole at the first loads, then each element whose state changes); JSON schemas on every
    channel; a metadata record with the configuration and the model; zstd chunks; flushed at
    least every ``flush_s`` of wall time; rotated to a new numbered file past ``rotate_bytes``
    or ``rotate_s``; finished on :meth:`close`.

    A write that fails (a full disk) ends the file at its last complete chunk (it reads, as a
    log cut off there; ``moorwatch recover`` gives it a footer) and is logged once; until a new
    numbered file can be opened (tried every ``retry_s``) the records are counted in
    ``records_lost`` and dropped, so the service runs on. ``opener``: how files are opened
    (``open``; tests pass one whose disk fills up). The records are encoded here and the file is
    written by a :class:`~moorwatch.service.pipeline.mcapfile.McapFile`; with ``background`` by
    a child process (:class:`~moorwatch.service.pipeline.mcapfile.BackgroundFile`: the mcap
    writer's per-record work and the compression on another core; ``counts``, ``files``,
    ``write_failures`` and ``records_lost`` then as of the child's last flush, final after
    :meth:`close`)."""

    wants_samples = True

    def __init__(self, path: str | Path, metadata: dict[str, dict[str, str]] | None = None,
                 flush_s: float = 1.0, rotate_bytes: int | None = None, rotate_s: float | None = None,
                 chunk_size: int = 256 * 1024, retry_s: float = 5.0, opener=open,
                 log_time: Literal["received", "event"] = "received", structures: dict | None = None,
                 background: bool = False):
        self.structures = dict(structures or {})
        self._scenes = {site: SceneState.of(st) for site, st in self.structures.items()}
        if log_time not in ("received", "event"):
            raise ValueError(f"log_time {log_time!r}: expected 'received' or 'event'")
        self.event_log_time = log_time == "event"
        args = dict(metadata=metadata, flush_s=flush_s, rotate_bytes=rotate_bytes, rotate_s=rotate_s,
                    chunk_size=chunk_size, retry_s=retry_s)
        if background and opener is not open:
            raise ValueError("background: the child process opens its files with open(); no other opener")
        self._file: McapFile | BackgroundFile = BackgroundFile(path, **args) if background else McapFile(
            path, opener=opener, **args)
        self._schema_json: dict[str, bytes] = {}

    @property
    def files(self) -> list[Path]:
        return self._file.files

    @property
    def counts(self) -> dict[str, int]:
        return self._file.counts

    @property
    def write_failures(self) -> int:
        return self._file.write_failures

    @property
    def records_lost(self) -> int:
        return self._file.records_lost

    def _write(self, topic: str, schema_name: str, schema: dict[str, Any], payload: bytes, log_ns: int,
               pub_ns: int) -> None:
        if self.event_log_time:
            log_ns = pub_ns
        body = self._schema_json.get(schema_name)
        if body is None:
            body = self._schema_json[schema_name] = json.dumps(schema).encode()
        self._file.write(topic, schema_name, body, payload, log_ns, pub_ns)

    # ---- the sink interface --------------------------------------------------------------
    def samples(self, site: str, samples: list[SonicSample], recv_ns: int) -> None:
        if not samples:
            return
        # the samples are finite (the estimator accepted them): pydantic's JSON is exact
        if isinstance(samples, EncodedSamples) and samples.json is not None:  # that JSON, made by the replay's front
            enc, first = samples.json, samples.first_ns
        elif isinstance(samples, WireSamples):  # as decoded: the same JSON, from the structs
            enc, first = samples.json(), samples.raw[0].time_ns
        else:
            enc, first = SAMPLES.dump_json(samples, exclude_none=True), samples[0].time_ns
        body = b'{"site": ' + json.dumps(site).encode() + b', "received_ns": ' + str(int(recv_ns)).encode() + \
            b', "samples": ' + enc + b"}"
        self._write(f"/{site}/wind", "moorwatch.WindRecord", WIND_RECORD_SCHEMA, body, recv_ns, first)

    def rejected(self, site: str, reason: str, detail: str, time_ns: int | None, payload: bytes | None,
                 recv_ns: int, position: int | None = None, count: int = 1) -> None:
        text = None if payload is None else payload[:2048].decode("utf-8", errors="replace")
        rec = {"site": site, "reason": reason, "detail": detail, "time_ns": time_ns, "payload": text,
               "received_ns": int(recv_ns)}
        if position is not None:
            rec["position"] = position
        if count != 1:
            rec["count"] = count
        body = json.dumps(rec).encode()
        self._write(f"/{site}/rejected", "moorwatch.Rejected", REJECTED_SCHEMA, body, recv_ns,
                    time_ns if time_ns is not None else recv_ns)

    def events(self, site: str, ev: Events, recv_ns: int) -> None:
        sch = _SCHEMAS
        for e in ev.estimates:
            self._write(f"/{site}/estimate", "moorwatch.Estimate", sch["EstimateMessage"], ev.encoded(e), recv_ns,
                        e.time_ns)
        for ld in ev.loads:
            self._write(f"/{site}/loads", "moorwatch.Loads", sch["LoadsMessage"], ev.encoded(ld), recv_ns, ld.time_ns)
        for a in ev.alerts:
            self._write(f"/{site}/alerts", "moorwatch.Alert", sch["AlertMessage"], ev.encoded(a), recv_ns, a.time_ns)
            self._write(f"/{site}/log", "foxglove.Log", FOXGLOVE_LOG_SCHEMA, json.dumps(foxglove_log(a)).encode(),
                        recv_ns, a.time_ns)
        for m in ev.silences:
            self._write(f"/{site}/silences", "moorwatch.Silence", sch["SilenceMessage"], ev.encoded(m), recv_ns,
                        m.time_ns)
        scene = self._scenes.get(site)
        if scene is not None and (ev.loads or ev.alerts):
            full = not scene.states
            changed = scene.update(ev)
            if changed or full:
                t = ev.loads[-1].time_ns if ev.loads else ev.alerts[-1].time_ns
                body = json.dumps(scene_update(site, self.structures[site], t, changed, full)).encode()
                self._write(f"/{site}/scene", "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA, body, recv_ns, t)

    def flush(self) -> None:
        """End the open chunk and write it out, so a crash loses nothing written so far."""
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def discard(self) -> None:
        """Remove every file this sink wrote (a run that failed leaves nothing behind)."""
        self._file.discard()


def foxglove_log(a: AlertMessage) -> dict[str, Any]:
    level = {"firing": 4 if a.severity == "critical" else 3, "pending": 2, "recovering": 2, "normal": 2,
             "no_data": 3}[a.to_state]
    p = "-" if a.probability is None else f"{a.probability:.3g}"
    return {"timestamp": {"sec": a.time_ns // NS, "nsec": a.time_ns % NS}, "level": level, "name": a.identity,
            "message": f"{a.identity}: {a.from_state} -> {a.to_state} (p = {p}, peak {a.peak_probability:.3g})",
            "file": "", "line": 0}


class MemorySink:
    """Keeps everything in lists (tests, the demo's summary)."""

    wants_samples = True

    def __init__(self) -> None:
        self.samples_in: list[tuple[str, SonicSample]] = []
        self.rejections: list[tuple[str, str, str]] = []
        self.estimates: list[EstimateMessage] = []
        self.loads: list[LoadsMessage] = []
        self.alerts: list[AlertMessage] = []
        self.silences: list = []

    def samples(self, site, samples, recv_ns) -> None:
        self.samples_in += [(site, s) for s in samples]

    def rejected(self, site, reason, detail, time_ns, payload, recv_ns, position=None, count=1) -> None:
        self.rejections.append((site, reason, detail))

    def events(self, site, ev, recv_ns) -> None:
        self.estimates += [e.message for e in ev.estimates]
        self.loads += [ld.message for ld in ev.loads]
        self.alerts += ev.alerts
        self.silences += ev.silences

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


class AlertLogSink(NullSink):
    """A structured log line (JSON, logger ``moorwatch.alerts``) for every alert transition: what
    changed, the condition's event (``fired``, ``escalated``, ``de-escalated``, ``cleared``: one
    alert per condition at its highest severity), the probability, its band and whether the
    linear model holds. WARNING for a condition that fires or escalates, INFO for the rest."""

    def __init__(self) -> None:
        from moorwatch.model.alerts import Conditions

        self.conditions = Conditions()
        self.log = logging.getLogger("moorwatch.alerts")

    def events(self, site: str, ev: Events, recv_ns: int) -> None:
        for a in ev.alerts:
            if a.current or a.from_state == a.to_state:
                continue
            event = self.conditions.update(a.condition, a.severity, a.from_state, a.to_state)
            rec = {"event": event or "transition", "site": site, "condition": a.condition, "severity": a.severity,
                   "from": a.from_state, "to": a.to_state, "time_ns": a.time_ns, "probability": a.probability,
                   "band": a.band, "basis": a.basis, "linear_valid": a.linear_valid, "inhibited": a.inhibited,
                   "silenced": a.silenced, "acknowledged_by": a.acknowledged_by, "summary": a.summary}
            loud = event in ("fired", "escalated") and not a.silenced
            self.log.log(logging.WARNING if loud else logging.INFO, json.dumps(rec))
        for m in ev.silences:
            self.log.warning(json.dumps({"event": m.action, **m.model_dump()}))
