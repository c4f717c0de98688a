"""Another recorder's messages (``moorwatch.replay.sources.foreign_inputs``): a second's
one-sample messages are validated together when the second is complete; the inputs and
rejections are those of validating each message on arrival, in the same order."""

from __future__ import annotations

import json

import numpy as np
import pydantic_core
from pydantic import ValidationError

from moorwatch.model.timebase import NS
from moorwatch.replay.reader import Record
from moorwatch.replay.sources import FieldMapping, RejectInput, WindInput, foreign_inputs, time_ns_of
from moorwatch.service.pipeline.protocol import SonicSample

T0 = 1_800_000_000 * NS
TOPIC = "/anemometer"
MAPPING = FieldMapping.parse("u=Ux,v=Uy,w=Uz,time=header.stamp")


def _on_arrival(records: list[Record]) -> list:
    """The reference: every sample validated as its message arrives, consecutive valid
    one-sample messages grouped by second (received at the group's last log time)."""
    out: list = []
    held: list[SonicSample] = []
    recv, sec = 0, None

    def release():
        nonlocal held, sec
        if held:
            out.append(WindInput("s", held, recv))
        held, sec = [], None

    for rec in records:
        try:
            d = pydantic_core.from_json(rec.data, allow_inf_nan=True)
        except ValueError as exc:
            release()
            out.append(RejectInput("s", "malformed_json", f"{TOPIC}: not JSON: {exc}", None, rec.data[:2048],
                                   rec.log_time))
            continue
        if "Ux" not in d:
            release()
            out.append(RejectInput("s", "invalid_sample", f"{TOPIC}: field 'Ux' missing (mapping u=Ux,v=Uy,w=Uz,"
                                   "time=header.stamp)", None, rec.data[:2048], rec.log_time))
            continue
        try:
            s = SonicSample.model_validate({"time_ns": time_ns_of(d["header"]["stamp"]), "u_m_s": d["Ux"],
                                            "v_m_s": d["Uy"], "w_m_s": d["Uz"], "temperature_k": None})
        except (ValueError, TypeError, ValidationError) as exc:
            release()
            out.append(RejectInput("s", "invalid_sample", f"{TOPIC}: {exc}".replace("\n", " ")[:500], None,
                                   rec.data[:2048], rec.log_time))
            continue
        if sec is not None and s.time_ns // NS != sec:
            release()
        held.append(s)
        recv, sec = rec.log_time, s.time_ns // NS
    release()
    return out


def _records(seed: int) -> list[Record]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(400):
        t = T0 + k * 50_000_000
        msg = {"header": {"stamp": {"sec": t // NS, "nanosec": t % NS}}, "Ux": float(rng.normal(10, 1)),
               "Uy": float(rng.normal(0, 1)), "Uz": float(rng.normal(0, 0.5))}
        fault = rng.random()
        data = json.dumps(msg).encode()
        if fault < 0.02:
            msg["Ux"] = "fast"  # a string for a speed
        elif fault < 0.03:
            msg["Uy"] = True
        elif fault < 0.04:
            msg["header"]["stamp"] = {"sec": "soon"}  # a time stamp that is no time stamp
        elif fault < 0.05:
            msg["header"]["stamp"] = {"sec": -5, "nanosec": 0}  # before the epoch
        elif fault < 0.06:
            del msg["Ux"]
        if fault < 0.06:
            data = json.dumps(msg).encode()
        elif fault < 0.07:
            data = b'{"header": '
        out.append(Record(TOPIC, "acme/Sonic", t + 7_000_000, t, data))
    return out


def _key(item) -> tuple:
    if isinstance(item, WindInput):
        return ("wind", item.site, [s.model_dump() for s in item.samples], item.recv_ns)
    return ("reject", item.site, item.reason, item.detail, item.payload, item.recv_ns)


def test_a_seconds_samples_validated_together_give_what_validating_each_on_arrival_gives():
    for seed in range(6):
        records = _records(seed)
        got = [_key(x) for x in foreign_inputs(records, TOPIC, "s", MAPPING)]
        want = [_key(x) for x in _on_arrival(records)]
        assert got == want
        assert any(k[0] == "reject" for k in got) and any(k[0] == "wind" for k in got)


def test_field_paths_through_lists_and_missing_levels():
    """A path through a list index (``wind.0``) and one whose middle level is missing or of
    another type: the same values, and the same rejection naming the path, as field by field."""
    mapping = FieldMapping.parse("u=wind.0,v=wind.1,w=wind.2,time=header.stamp")
    msgs = [{"header": {"stamp": T0 // NS + k}, "wind": [10.0 + k, 1.0, 0.5]} for k in range(3)]
    msgs.append({"header": "no stamp object", "wind": [1.0, 2.0, 3.0]})  # header.stamp on a string
    msgs.append({"header": {"stamp": T0 // NS + 9}, "wind": [1.0, 2.0]})  # wind.2 past the list's end
    msgs.append({"header": {"stamp": T0 // NS + 10}})  # no wind at all
    recs = [Record(TOPIC, "acme/Sonic", T0 + k, T0 + k, json.dumps(m).encode()) for k, m in enumerate(msgs)]
    got = list(foreign_inputs(recs, TOPIC, "s", mapping))
    winds = [x for x in got if isinstance(x, WindInput)]
    assert [s.u_m_s for w in winds for s in w.samples] == [10.0, 11.0, 12.0]
    assert [s.time_ns for w in winds for s in w.samples] == [T0 + k * NS for k in range(3)]
    rejects = [x for x in got if isinstance(x, RejectInput)]
    assert [r.reason for r in rejects] == ["invalid_sample"] * 3
    assert ["'header.stamp' missing" in r.detail for r in rejects] == [True, False, False]
    assert ["'wind.2' missing" in r.detail for r in rejects] == [False, True, False]
    assert "'wind.0' missing" in rejects[2].detail
