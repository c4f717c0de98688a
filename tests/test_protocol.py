"""The wind message parser: the one-pass fast paths (msgspec's, pydantic's) give exactly what
the general path gives."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from moorwatch.service.pipeline.protocol import (
    SAMPLES,
    RejectedInput,
    WireSamples,
    _WindBlock,
    decode_wind_record,
    parse_wind,
    parse_wind_general,
)

NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**20, 10**20),
                    st.sampled_from(["1.5", "x", "", "NaN"]), st.booleans(), st.none())
FIELDS = {"time_ns": st.one_of(st.integers(-5, 2**64), st.floats(0, 1e19), st.sampled_from(["17", "t"])),
          "u_m_s": NUMBERS, "v_m_s": NUMBERS, "w_m_s": NUMBERS, "temperature_k": NUMBERS,
          "diagnostic": st.one_of(st.integers(-3, 3), st.floats(0, 3), st.none(), st.just("0")),
          "valid": st.one_of(st.booleans(), st.none(), st.integers(0, 2), st.sampled_from(["yes", "no", "maybe"])),
          "extra": st.integers()}


@st.composite
def samples(draw):
    keys = draw(st.sets(st.sampled_from(sorted(FIELDS))))
    keys |= draw(st.sampled_from([set(), {"time_ns", "u_m_s", "v_m_s", "w_m_s"}]))
    return {k: draw(FIELDS[k]) for k in sorted(keys)}


@st.composite
def messages(draw) -> bytes:
    kind = draw(st.sampled_from(["block", "block", "block", "single", "junk"]))
    if kind == "junk":
        return draw(st.sampled_from([b"", b"{", b"[]", b"null", b'{"v": 1}', b'{"samples": []}', b"\xff\xfe",
                                     b'{"v": 2, "samples": [{}]}', b'{"samples": {"a": 1}}']))
    if kind == "single":
        body = draw(samples())
    else:
        body = {"samples": draw(st.lists(samples(), min_size=0, max_size=6))}
        if draw(st.booleans()):
            body["v"] = draw(st.sampled_from([1, 2, "1"]))
        if draw(st.booleans()):
            body["sensor"] = draw(st.one_of(st.text(max_size=5), st.integers()))
    text = json.dumps(body, allow_nan=True)
    if draw(st.booleans()) and '"time_ns": ' in text:  # a duplicated key: the last one counts
        text = text.replace('"time_ns": ', '"time_ns": 5, "time_ns": ', 1)
    return text.encode()


def outcome(parse, payload: bytes):
    try:
        sensor, good, bad = parse(payload)
    except RejectedInput as exc:
        return ("rejected", exc.reason)
    # repr keeps NaN comparable (nan != nan)
    return (sensor, [repr(s) for s in good], [i for i, _ in bad])


@settings(max_examples=400, deadline=None)
@given(messages())
def test_fast_path_equals_general_path(payload):
    assert outcome(parse_wind, payload) == outcome(parse_wind_general, payload)


def _pydantic_fast(payload: bytes):
    """The pydantic one-pass path alone (what parse_wind takes where msgspec does not)."""
    try:
        block = _WindBlock.model_validate_json(payload)
    except Exception:  # noqa: BLE001 - not this path's message
        return None
    return block.sensor, list(block.samples)


@settings(max_examples=400, deadline=None)
@given(messages())
def test_msgspec_takes_a_subset_of_pydantics_fast_path_to_the_same_values_and_json(payload):
    """What msgspec's path takes, pydantic's takes too, to the same samples, and the JSON the
    log holds reads back to them (the same keys as pydantic writes, every value to the bit;
    msgspec writes 1e16 where pydantic writes 1e+16); what it does not take goes on to
    pydantic."""
    try:
        from moorwatch.service.pipeline.protocol import _WIRE_BLOCK
        wire = _WIRE_BLOCK.decode(payload)
    except Exception:  # noqa: BLE001 - msgspec refused it: parse_wind goes on (the test above covers it)
        return
    got = _pydantic_fast(payload)
    assert got is not None, payload
    samples = WireSamples(wire.samples)
    assert wire.sensor == got[0]
    assert [repr(s) for s in samples] == [repr(s) for s in got[1]]
    theirs = SAMPLES.dump_json(got[1], exclude_none=True)
    assert [list(d) for d in json.loads(samples.json())] == [list(d) for d in json.loads(theirs)]
    assert [repr(s) for s in SAMPLES.validate_json(samples.json())] == [repr(s) for s in got[1]]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.fixed_dictionaries(
    {"time_ns": st.integers(0, 2**63 - 1), "u_m_s": st.floats(allow_nan=False, allow_infinity=False),
     "v_m_s": st.floats(allow_nan=False, allow_infinity=False), "w_m_s": st.floats(width=32, allow_nan=False,
                                                                                   allow_infinity=False)},
    optional={"temperature_k": st.floats(allow_nan=False, allow_infinity=False),
              "diagnostic": st.integers(0, 2**63 - 1), "valid": st.booleans()}), min_size=1, max_size=8))
def test_msgspec_reads_every_finite_block_exactly(samples):
    """Every block of finite samples takes msgspec's path (a WireSamples), to every bit of every
    value; a logged wind record of them reads back the same way."""
    payload = json.dumps({"v": 1, "samples": samples}).encode()
    _, good, bad = parse_wind(payload)
    assert isinstance(good, WireSamples) and not bad
    assert [s.model_dump(exclude_none=True) for s in good] == samples
    assert [repr(s) for s in good] == [repr(s) for s in SAMPLES.validate_python(samples)]
    back = decode_wind_record(b'{"site": "a", "received_ns": 7, "samples": ' + good.json() + b"}")
    assert back is not None and back[1] == 7 and back[0] == good


def test_wire_samples_pickle_and_compare_as_their_samples():
    import pickle

    _, good, _ = parse_wind(b'{"samples": [{"time_ns": 5, "u_m_s": 1.5, "v_m_s": 0, "w_m_s": -2e-300}]}')
    assert isinstance(good, WireSamples)
    again = pickle.loads(pickle.dumps(good))
    assert again == good == list(good) and len(again) == 1 and again[0].w_m_s == -2e-300


def test_usual_block_takes_the_fast_path_and_keeps_every_value():
    samples = [{"time_ns": 10**18 + i, "u_m_s": 0.1 * i, "v_m_s": math.pi, "w_m_s": -1e-300,
                "temperature_k": 288.15} for i in range(20)]
    sensor, good, bad = parse_wind(json.dumps({"v": 1, "sensor": "sonic-1", "samples": samples}).encode())
    assert sensor == "sonic-1" and not bad
    assert [s.model_dump(exclude_none=True) for s in good] == samples


def test_a_time_beyond_int64_is_an_invalid_sample_not_an_internal_error():
    payload = json.dumps({"samples": [{"time_ns": 2**63, "u_m_s": 1, "v_m_s": 2, "w_m_s": 3},
                                      {"time_ns": 5, "u_m_s": 1, "v_m_s": 2, "w_m_s": 3}]}).encode()
    _, good, bad = parse_wind(payload)
    assert [s.time_ns for s in good] == [5]
    assert bad[0][0] == 0 and "samples[0].time_ns" in bad[0][1] and "9223372036854775807" in bad[0][1]


@pytest.mark.parametrize("payload, reason", [(b"{", "malformed_json"), (b'{"v": 1}', "invalid_message"),
                                             (b" " * 1_000_001, "oversized")])
def test_unusable_messages(payload, reason):
    with pytest.raises(RejectedInput) as exc:
        parse_wind(payload)
    assert exc.value.reason == reason


def _sample(**changes):
    s = {"time_ns": 5, "u_m_s": 15.0, "v_m_s": 0.0, "w_m_s": 0.0}
    s.update(changes)
    return s


@pytest.mark.parametrize("field, value", [("u_m_s", True), ("u_m_s", "15.0"), ("time_ns", "1797000000000000000"),
                                          ("time_ns", 5.0), ("valid", "yes"), ("valid", 1), ("diagnostic", 2**70),
                                          ("diagnostic", -1), ("temperature_k", "300")])
def test_a_wrong_type_is_an_invalid_sample_and_costs_no_other_sample(field, value):
    """Strict wire types (docs/protocol.md): true is not 1.0 m/s, "15.0" is not a number, "yes" is
    not a flag, a diagnostic word is an int64; the sample is invalid, its neighbour survives."""
    payload = json.dumps({"v": 1, "samples": [_sample(**{field: value}), _sample(time_ns=6)]}).encode()
    _, good, bad = parse_wind(payload)
    assert [s.time_ns for s in good] == [6]
    assert bad[0][0] == 0 and f"samples[0].{field}" in bad[0][1]


def test_integers_are_numbers_and_nan_is_allowed():
    _, good, bad = parse_wind(b'{"v": 1, "samples": [{"time_ns": 5, "u_m_s": 15, "v_m_s": NaN, "w_m_s": -Infinity}]}')
    assert not bad and good[0].u_m_s == 15.0 and math.isnan(good[0].v_m_s) and good[0].w_m_s == -math.inf


@pytest.mark.parametrize("payload, reason", [
    (b'{"v": true, "samples": [{"time_ns": 5, "u_m_s": 1, "v_m_s": 0, "w_m_s": 0}]}', "invalid_message"),
    (b'{"v": 1, "samples": [' + b"[" * 1000 + b"]" * 1000 + b"]}", "malformed_json"),
    (b'{"v": 1, "samples": [{"time_ns": 1' + b"0" * 5000 + b', "u_m_s": 1, "v_m_s": 0, "w_m_s": 0}]}',
     "malformed_json"),
])
def test_hostile_messages_get_their_reason_not_an_internal_error(payload, reason):
    with pytest.raises(RejectedInput) as exc:
        parse_wind(payload)
    assert exc.value.reason == reason


def test_message_records_are_their_messages_and_their_json_the_models():
    """Every loads record of a replay of the golden log (624 updates, light air to storm,
    lines slack and not), and every estimate record (719, and one of a window without data):
    its JSON, encoded from the plain values, is the validated message's model_dump_json byte
    for byte and validates back to the same message; the record compares
    equal to its message and reads its fields; a value pydantic writes as null (NaN, inf) is
    null in the record's JSON too."""
    from pathlib import Path

    from moorwatch.replay.run import replay
    from moorwatch.service.pipeline.events import Events
    from moorwatch.service.pipeline.protocol import EstimateMessage, EstimateRecord, LoadsMessage, LoadsRecord
    from moorwatch.service.pipeline.sinks import NullSink

    got: list[LoadsRecord] = []
    estimates: list = []

    class Keep(NullSink):
        def events(self, site, ev, recv_ns):
            got.extend(ev.loads)
            estimates.extend(ev.estimates)

    replay([Path(__file__).parent / "data" / "golden.mcap"], [Keep()])
    assert len(got) == 624 and len(estimates) == 719
    for rec in estimates:  # the estimates' records likewise (insufficient windows, NaN speeds as null among them)
        msg = rec.message
        assert type(rec) is EstimateRecord and type(msg) is EstimateMessage
        assert rec.json() == msg.model_dump_json().encode() == Events().encoded(rec)
        assert EstimateMessage.model_validate_json(rec.json()) == msg == rec
        assert (rec.time_ns, rec.site, rec.flags) == (msg.time_ns, msg.site, msg.flags)
    assert any(not r.sufficient for r in estimates)
    from moorwatch.model.wind import WindEstimate
    from moorwatch.service.pipeline.events import estimate_message

    empty = WindEstimate(  # a window without data, as the estimator publishes it: NaN where it has no value
        site="s", time_ns=10, start_ns=0, mean_speed_m_s=math.nan, direction_deg=math.nan, sigma_u_m_s=math.nan,
        sigma_v_m_s=math.nan, sigma_w_m_s=None, turbulence_intensity=math.nan, count=0, availability=0.0,
        integral_time_s=None, length_scale_u_m=None, length_scale_rel_uncertainty=None,
        sigma_u_rel_uncertainty=None, sufficient=False, flags=("no_data",), mean_sensor_m_s=(math.nan,) * 3,
        tilt_deg=math.nan)
    rec = estimate_message(empty)
    assert rec.json() == rec.message.model_dump_json().encode() and rec.mean_speed_m_s is None
    for rec in got:
        assert type(rec) is LoadsRecord
        msg = rec.message
        assert rec.json() == msg.model_dump_json().encode() == Events().encoded(rec)
        assert LoadsMessage.model_validate_json(rec.json()) == msg == rec
        assert (rec.time_ns, rec.site, rec.components) == (msg.time_ns, msg.site, msg.components)
    data = json.loads(got[0].json())
    data["components"][0]["expected_max"] = math.inf
    data["components"][0]["rms"] = math.nan
    odd = LoadsRecord(data)
    assert odd.json() == odd.message.model_dump_json().encode()
    assert b'"rms":null' in odd.json() and b'"expected_max":null' in odd.json()


def test_a_loads_records_data_is_made_once_and_only_when_read():
    """A record from a source: its site and time without the source; its data, message and
    JSON from one call of it, the same as a record given that data."""
    from moorwatch.service.pipeline.protocol import LoadsRecord

    data = {"v": 1, "site": "a", "time_ns": 5, "exposure_s": 600.0, "wind_m_s": 10.0, "sigma_u_m_s": 1.0,
            "sigma_v_m_s": 0.8, "sigma_w_m_s": 0.5, "method": "complex", "components": []}
    calls = []

    def source():
        calls.append(1)
        return dict(data)

    rec = LoadsRecord(site="a", time_ns=5, source=source)
    assert (rec.site, rec.time_ns, calls) == ("a", 5, [])
    assert rec.json() == LoadsRecord(data).json() and rec.message.wind_m_s == 10.0 and rec == LoadsRecord(data)
    assert rec.components == [] and calls == [1]
    with pytest.raises(ValueError, match="site, time_ns and source"):
        LoadsRecord(site="a")
