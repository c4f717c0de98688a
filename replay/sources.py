"""What a log holds, as the inputs the service received: moorwatch logs and foreign logs.

A moorwatch log (written by :class:`moorwatch.service.pipeline.sinks.McapSink`) keeps, per site, the accepted
samples of each received message on ``/<site>/wind`` and every rejection on ``/<site>/rejected``;
a sample the estimator rejected carries its JSON and its position among the message's valid
samples. :func:`moorwatch_inputs` rebuilds each message's valid samples in their original
order (so the estimator sees exactly what it saw live) and passes the other rejections
through. :func:`foreign_inputs` maps JSON messages of another recorder's topic onto samples
through a :class:`FieldMapping`.
"""

from __future__ import annotations

import functools
import json
import math
import operator
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from moorwatch.model.timebase import NS
from moorwatch.model.wind import REASONS
from moorwatch.replay.errors import LogError
from moorwatch.replay.reader import Record
from moorwatch.service.pipeline.protocol import SAMPLES, SilenceMessage, SonicSample, decode_wind_record

ESTIMATOR_REASONS = frozenset(REASONS)


@dataclass(frozen=True)
class WindInput:
    """One received message's valid samples, in the order received; ``recv_ns`` its log time."""

    site: str
    samples: list[SonicSample]
    recv_ns: int


@dataclass(frozen=True)
class RejectInput:
    """A rejection that never reached the estimator (malformed message, invalid sample...)."""

    site: str
    reason: str
    detail: str
    time_ns: int | None
    payload: bytes | None
    recv_ns: int
    count: int = 1


@dataclass(frozen=True)
class RecordedOutput:
    """An output the recording service published: ``kind`` estimate, loads or alerts."""

    site: str
    kind: str
    data: bytes
    time_ns: int


@dataclass(frozen=True)
class SilenceInput:
    """A silence, acknowledgement or expiry the recording service applied, at its log time:
    replay applies it again at the same point of the stream."""

    site: str
    message: SilenceMessage
    recv_ns: int


Input = WindInput | RejectInput | RecordedOutput | SilenceInput


def _site_kind(topic: str) -> tuple[str, str] | None:
    parts = topic.strip("/").split("/")
    if len(parts) != 2:
        return None
    return parts[0], parts[1]


def moorwatch_inputs(records: Iterable[Record]) -> Iterator[Input]:
    """See the module docstring. Records must come in the order written (a linear scan)."""
    pending: dict[str, tuple[int, list[tuple[int, SonicSample]]]] = {}

    def flush(site: str, accepted: list[SonicSample] | None = None) -> WindInput | None:
        recv, rejected = pending.pop(site, (None, []))
        accepted = accepted or []
        if not rejected and not accepted:
            return None
        n = len(accepted) + len(rejected)
        out: list[SonicSample | None] = [None] * n
        for pos, s in rejected:
            if pos < n:
                out[pos] = s
        it = iter(accepted)
        merged = [s if s is not None else next(it, None) for s in out]
        return WindInput(site, [s for s in merged if s is not None], recv)

    for rec in records:
        sk = _site_kind(rec.topic)
        if sk is None:
            continue
        site, kind = sk
        try:
            items = list(_one(rec, site, kind, pending, flush))
        except (ValueError, KeyError, TypeError, ValidationError) as exc:
            detail = f"{rec.topic} record at log time {rec.log_time} cannot be read: {exc}".replace("\n", " ")
            items = [RejectInput(site, "unreadable_record", detail[:500], None, rec.data[:2048], rec.log_time)]
        yield from items
    for site in list(pending):
        done = flush(site)
        if done:
            yield done


class _WindRecord(BaseModel):
    """A ``moorwatch.WindRecord`` as replay reads it: its samples validated as the wire's
    (:class:`SonicSample`), its receive time (absent in older logs: the log time then)."""

    model_config = ConfigDict(extra="ignore")
    samples: list[SonicSample]
    received_ns: int | None = None


def _one(rec: Record, site: str, kind: str, pending: dict, flush) -> Iterator[Input]:
    """The inputs one record completes (see :func:`moorwatch_inputs`)."""
    if kind == "rejected" and rec.schema == "moorwatch.Rejected":
        d = rec.json()
        recv = int(d.get("received_ns", rec.log_time))  # older logs: the log time was the receive time
        pos = d.get("position")
        if d.get("reason") in ESTIMATOR_REASONS and pos is not None and d.get("payload"):
            group = pending.get(site)
            if group is not None and (group[0] != recv or any(p == pos for p, _ in group[1])):
                done = flush(site)
                if done:
                    yield done
                group = None
            if group is None:
                group = pending.setdefault(site, (recv, []))
            group[1].append((int(pos), SonicSample.model_validate(json.loads(d["payload"]))))
            return
        payload = d.get("payload")
        yield RejectInput(site, d.get("reason", "?"), d.get("detail", ""), d.get("time_ns"),
                          None if payload is None else payload.encode(), recv, int(d.get("count", 1)))
    elif kind == "wind" and rec.schema == "moorwatch.WindRecord":
        fast = decode_wind_record(rec.data)  # one call for the record, by msgspec
        if fast is not None:
            samples, received = fast
        else:  # NaN in a sample, or something wrong: pydantic says what
            d = _WindRecord.model_validate_json(rec.data)
            samples, received = d.samples, d.received_ns
        recv = rec.log_time if received is None else received
        group = pending.get(site)
        if group is not None and group[0] != recv:
            done = flush(site)
            if done:
                yield done
        done = flush(site, samples) if site in pending else WindInput(site, samples, recv)
        if done:
            yield done
    elif kind == "silences" and rec.schema == "moorwatch.Silence":
        if site in pending:
            done = flush(site)
            if done:
                yield done
        yield SilenceInput(site, SilenceMessage.model_validate_json(rec.data), rec.log_time)
    elif kind in ("estimate", "loads", "alerts"):
        if site in pending:  # every sample of that message was rejected
            done = flush(site)
            if done:
                yield done
        yield RecordedOutput(site, kind, rec.data, rec.publish_time)


# ---- foreign logs -------------------------------------------------------------------------
FIELDS = ("u", "v", "w", "time", "temperature")


@dataclass(frozen=True)
class FieldMapping:
    """Where a foreign JSON message keeps each quantity: dotted paths such as ``header.stamp``.
    ``u``, ``v``, ``w``: wind components (m/s, sensor frame, z up); ``time``: the sample time,
    an integer in ``time_unit`` (ns, us, ms, s), a float in seconds, or an object with
    ``sec``/``secs`` and ``nsec``/``nsecs`` or ``nanosec``; ``temperature``: optional (K)."""

    u: str = "u"
    v: str = "v"
    w: str = "w"
    time: str = "time"
    temperature: str | None = None
    time_unit: str = "auto"

    @classmethod
    def parse(cls, text: str | None, time_unit: str = "auto") -> FieldMapping:
        """From ``u=Ux,v=Uy,w=Uz,time=header.stamp`` (the names not given keep their defaults)."""
        if time_unit not in ("auto", "ns", "us", "ms", "s"):
            raise LogError(f"--time-unit {time_unit!r}: expected auto, ns, us, ms or s")
        vals: dict[str, Any] = {}
        for part in (text or "").split(","):
            if not part.strip():
                continue
            key, sep, path = part.partition("=")
            key = key.strip()
            if not sep or key not in FIELDS or not path.strip():
                raise LogError(f"--fields {text!r}: item {part!r}: expected NAME=PATH with NAME one of "
                                 f"{', '.join(FIELDS)}, for example u=Ux,v=Uy,w=Uz,time=header.stamp")
            vals[key] = path.strip()
        return cls(**vals, time_unit=time_unit)


def _get(obj: Any, path: str, parts: tuple[str, ...] | None = None) -> Any:
    """The value at dotted ``path`` (its ``parts`` when split already); KeyError naming the path."""
    for part in parts or path.split("."):
        if isinstance(obj, dict) and part in obj:
            obj = obj[part]
        elif isinstance(obj, list) and part.isdigit() and int(part) < len(obj):
            obj = obj[int(part)]
        else:
            raise KeyError(path)
    return obj


_UNITS = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": NS}


def time_ns_of(value: Any, unit: str = "auto") -> int:
    """A time stamp (see :class:`FieldMapping`) in integer ns since the Unix epoch."""
    if isinstance(value, dict):  # the first of the names present (each looked up only if needed)
        sec = value["sec"] if "sec" in value else value.get("secs")
        nsec = (value["nsec"] if "nsec" in value else value["nsecs"] if "nsecs" in value
                else value.get("nanosec", 0))
        if not isinstance(sec, int) or not isinstance(nsec, int):
            raise ValueError(f"time stamp {value!r}: expected integer sec/secs and nsec/nsecs/nanosec")
        return sec * NS + nsec
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"time {value!r}: expected a number or a {{sec, nsec}} object")
    if not math.isfinite(value):
        raise ValueError(f"time {value!r}: expected a finite number")
    if unit == "auto":
        if isinstance(value, float) or abs(value) < 1e11:
            unit = "s"  # seconds, as floats usually are (until year 5138)
        elif abs(value) < 1e14:
            unit = "ms"
        elif abs(value) < 1e17:
            unit = "us"
        else:
            unit = "ns"
    if isinstance(value, float):
        return round(value * _UNITS[unit])
    return value * _UNITS[unit]


def foreign_inputs(records: Iterable[Record], topic: str, site: str, mapping: FieldMapping) -> Iterator[Input]:
    """Each JSON message on ``topic`` as one sample, or a batch where the mapped fields are
    arrays; a message that does not fit the mapping becomes an ``invalid_sample`` rejection
    naming the field. Consecutive one-sample messages are grouped into one input per second of
    their event time (received at the group's last log time), as a logger's block would be:
    the estimator takes a block as it takes the same samples one by one in time order, at a
    fraction of the cost. A group's samples are validated together when it is complete (one
    call for the second's 20 samples); where one of them is invalid they are validated one by
    one, and the inputs and rejections come out in the order of the messages, as if each had
    been validated on arrival."""
    held: list[tuple[dict, Record]] = []  # the open second's samples, not yet validated
    held_sec: int | None = None
    keys = ("u", "v", "w", "time") + (("temperature",) if mapping.temperature else ())
    paths = [(k, getattr(mapping, k), tuple(getattr(mapping, k).split("."))) for k in keys]  # split once
    # each path's lookup in C (an itemgetter, or getitem folded over the parts): the value _get
    # gives wherever it succeeds; any failure (a list index, a missing field) takes _get, which
    # says which field
    getters = [(k, operator.itemgetter(parts[0]) if len(parts) == 1 else
                functools.partial(functools.reduce, operator.getitem, parts)) for k, _, parts in paths]

    def invalid(rec: Record, exc: Exception) -> RejectInput:
        return RejectInput(site, "invalid_sample", f"{topic}: {exc}".replace("\n", " ")[:500], None,
                           rec.data[:2048], rec.log_time)

    def release() -> Iterator[Input]:
        nonlocal held, held_sec
        group, held, held_sec = held, [], None
        if not group:
            return
        try:
            yield WindInput(site, SAMPLES.validate_python([raw for raw, _ in group]), group[-1][1].log_time)
            return
        except ValidationError:
            pass
        good: list[SonicSample] = []
        recv = 0
        for raw, rec in group:  # one by one: the inputs before an invalid sample, its rejection, the rest
            try:
                good.append(SonicSample.model_validate(raw))
                recv = rec.log_time
            except (ValueError, TypeError, ValidationError) as exc:
                if good:
                    yield WindInput(site, good, recv)
                    good = []
                yield invalid(rec, exc)
        if good:
            yield WindInput(site, good, recv)

    get_u, get_v, get_w, get_time = (g for _, g in getters[:4])
    unit = mapping.time_unit
    for rec in records:
        if rec.topic != topic:
            continue
        try:
            data = rec.json()
        except ValueError as exc:
            yield from release()
            yield RejectInput(site, "malformed_json", f"{topic}: not JSON: {exc}", None, rec.data[:2048],
                              rec.log_time)
            continue
        one = False  # one sample: u, v, w, tv (its time as given) and temp
        if len(getters) == 4:  # the usual message: one sample, each field where mapped (looked up in C)
            try:
                u, v, w, tv = get_u(data), get_v(data), get_w(data), get_time(data)
                temp, one = None, type(u) is not list
            except (KeyError, TypeError, IndexError):
                pass
        if not one:
            try:
                try:
                    vals = {k: get(data) for k, get in getters}
                except (KeyError, TypeError, IndexError):
                    vals = {k: _get(data, path, parts) for k, path, parts in paths}
            except KeyError as exc:
                yield from release()
                yield RejectInput(site, "invalid_sample", f"{topic}: field {exc.args[0]!r} missing (mapping "
                                  f"u={mapping.u},v={mapping.v},w={mapping.w},time={mapping.time})", None,
                                  rec.data[:2048], rec.log_time)
                continue
            if isinstance(vals["u"], list):
                n = len(vals["u"])
                rows = ([{k: v[i] for k, v in vals.items()} for i in range(n)]
                        if all(isinstance(v, list) and len(v) == n for v in vals.values()) else [vals])
            else:  # one sample (the usual message of such a recorder)
                rows = [vals]
            if len(rows) == 1:
                row = rows[0]
                u, v, w, tv, temp, one = row["u"], row["v"], row["w"], row["time"], row.get("temperature"), True
        if one:  # held for its second, validated with it
            try:
                t = time_ns_of(tv, unit)
            except (ValueError, TypeError) as exc:
                yield from release()
                yield invalid(rec, exc)
                continue
            sec = t // NS
            if held_sec is not None and sec != held_sec:
                yield from release()
            held.append(({"time_ns": t, "u_m_s": u, "v_m_s": v, "w_m_s": w, "temperature_k": temp}, rec))
            held_sec = sec
            continue
        good = []
        for row in rows:
            try:
                good.append(SonicSample.model_validate({
                    "time_ns": time_ns_of(row["time"], mapping.time_unit), "u_m_s": row["u"], "v_m_s": row["v"],
                    "w_m_s": row["w"], "temperature_k": row.get("temperature")}))
            except (ValueError, TypeError, ValidationError) as exc:
                yield from release()
                yield invalid(rec, exc)
        if good:
            yield from release()
            yield WindInput(site, good, rec.log_time)
    yield from release()
