"""The wire contract: versioned JSON messages as frozen pydantic models (see docs/protocol.md).

Keys, under a configurable prefix (default ``moorwatch``):
``<prefix>/<site>/wind`` (input), ``<prefix>/<site>/estimate``, ``<prefix>/<site>/loads``,
``<prefix>/<site>/alerts`` and the queryables ``<prefix>/<site>/status``, ``<prefix>/status``.
Units are in the field names; times are integer nanoseconds since the Unix epoch (event time,
the sensor's own sample time).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Iterator, Sequence
from typing import Annotated, Any, ClassVar, Generic, Literal, TypeVar

import msgspec
import pydantic_core
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from moorwatch.model.alerts import Kind, Severity, StateName
from moorwatch.model.methods import Method
from moorwatch.model.rules import Basis, Bound
from moorwatch.model.wind import SampleBatch

VERSION = 1
MAX_MESSAGE_BYTES = 1_000_000
MAX_SAMPLES = 20_000
#: a message's invalid samples explained one by one; past these the detail is '' (and the
#: monitor writes one record for the rest)
EXPLAINED_SAMPLES = 10

Finite = Annotated[float, Field(allow_inf_nan=True)]
INT64_MAX = 2**63 - 1


#: the protocol version, the number 1, in the strict input models: a strict int (JSON true is not
#: 1 here, where Literal[1] would take it), bounded to 1 (a validator function would cost a Python
#: call per message on the hot path)
Version = Annotated[int, Field(ge=1, le=1, json_schema_extra={"const": 1})]


class _Msg(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class _Input(BaseModel):
    """What sensors send: strict types (a number for a number, true/false for a flag: "15.0",
    true for a speed or "yes" for a flag are invalid samples, not converted)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)


class SonicSample(_Input):
    """One sonic sample: time (ns, event time), u, v, w (m/s, sensor frame: x at the sensor's
    heading, z up, y to the left of x), optional sonic temperature (K), the vendor's diagnostic
    word (0 = good) and validity flag. NaN and infinities are allowed on the wire: the estimator
    rejects them and counts them as 'non_finite'."""

    time_ns: int = Field(ge=0, le=INT64_MAX)  # int64 nanoseconds
    u_m_s: Finite
    v_m_s: Finite
    w_m_s: Finite
    temperature_k: Finite | None = None
    diagnostic: int | None = Field(None, ge=0, le=INT64_MAX)  # the vendor's word, as an int64
    valid: bool | None = None


class WindMessage(_Input):
    """Input on ``<prefix>/<site>/wind``: one sample or a batch (a logger's block)."""

    v: Version = VERSION
    sensor: str | None = None
    samples: list[dict[str, Any]] = Field(min_length=1, max_length=MAX_SAMPLES)


class EstimateMessage(_Msg):
    """Each published wind estimate with its quality (``<prefix>/<site>/estimate``)."""

    v: Literal[1] = VERSION
    site: str
    time_ns: int
    window_start_ns: int
    mean_speed_m_s: float | None
    direction_deg: float | None
    sigma_u_m_s: float | None
    sigma_v_m_s: float | None
    sigma_w_m_s: float | None
    turbulence_intensity: float | None
    count: int
    availability: float
    integral_time_s: float | None
    length_scale_u_m: float | None
    length_scale_rel_uncertainty: float | None
    sigma_u_rel_uncertainty: float | None
    sufficient: bool
    flags: list[str]


Band = tuple[float, float]


class ComponentLoad(_Msg):
    """One load component's statistics and probabilities at the current wind state."""

    component: str
    unit: str
    static: float
    rms: float
    design: float
    upcrossing_rate_hz: float
    limit: float | None
    p_overload: float | None
    p_slack: float | None
    p_overload_now: float | None
    p_slack_now: float | None
    expected_max: float
    linear_valid: bool = Field(description="False where a line's static tension is less than k_design RMS: the "
                               "line goes slack and the linear model no longer holds")
    validity: str | None = Field(None, description="why the linear model does not hold (None where it does)")
    p_overload_band: Band | None = Field(None, description="5 to 95 % band of p_overload from the estimate's "
                                         "uncertainty of sigma")
    p_slack_band: Band | None = None
    p_overload_now_band: Band | None = None
    p_slack_now_band: Band | None = None


class LoadsMessage(_Msg):
    """The modal random response at the estimated wind (``<prefix>/<site>/loads``)."""

    v: Literal[1] = VERSION
    site: str
    time_ns: int
    exposure_s: float
    wind_m_s: float
    sigma_u_m_s: float
    sigma_v_m_s: float
    sigma_w_m_s: float
    method: Method
    components: list[ComponentLoad]


M = TypeVar("M", bound=BaseModel)


class MessageRecord(Generic[M]):
    """An output message as the pipeline makes it, built, validated and encoded only where read
    (the base of :class:`LoadsRecord` and :class:`EstimateRecord`; :attr:`model` the message's
    pydantic model).

    :attr:`data`: the message's fields as plain Python values (floats, ints, bools, None,
    tuples, lists), keys in the model's field order, from the pipeline's own results (trusted:
    no other input reaches it); given, or made on first use by ``source()``. :attr:`message` is
    the model validated from it, built on first use; :meth:`json` its JSON, encoded from
    :attr:`data` on first use by pydantic's serializer with the model's settings (NaN and
    infinities as null): the bytes of ``message.model_dump_json()`` (tests/test_protocol.py
    checks both on every message of the golden log). ``site`` and ``time_ns`` are kept on the
    record; any other field of the model read on it is read on :attr:`message`, and records
    compare as their data. An update whose messages nobody reads (a replay counting its
    outputs) costs none of it."""

    __slots__ = ("site", "time_ns", "_data", "_source", "_message", "_json", "_encoder")
    model: ClassVar[type[BaseModel]]

    def __init__(self, data: dict[str, Any] | None = None, *, site: str | None = None, time_ns: int | None = None,
                 source: Callable[[], dict[str, Any]] | None = None, encoder: Callable[[], bytes] | None = None):
        """``data``, or ``site``, ``time_ns`` and the ``source`` that makes the data;
        ``encoder``: what makes the JSON without the data (the same bytes), if anything."""
        if data is not None:
            site, time_ns = data["site"], data["time_ns"]
        elif source is None or site is None or time_ns is None:
            raise ValueError(f"a {type(self).__name__} takes its data, or its site, time_ns and source")
        self.site: str = site  # type: ignore[assignment]
        self.time_ns: int = time_ns  # type: ignore[assignment]
        self._data = data
        self._source = source
        self._message: M | None = None
        self._json: bytes | None = None
        self._encoder = encoder

    @property
    def data(self) -> dict[str, Any]:
        """The plain values (made once)."""
        if self._data is None:
            self._data = self._source()  # type: ignore[misc]
            self._source = None
        return self._data

    @property
    def message(self) -> M:
        """The validated message (built once)."""
        if self._message is None:
            self._message = self.model.model_validate(self.data)  # type: ignore[assignment]
        return self._message  # type: ignore[return-value]

    def json(self) -> bytes:
        """The message's JSON (encoded once: by the encoder where there is one)."""
        if self._json is None:
            if self._encoder is not None:
                self._json = self._encoder()
                self._encoder = None
            else:
                self._json = pydantic_core.to_json(self.data, inf_nan_mode="null")
        return self._json

    def __getattr__(self, name: str) -> Any:  # only for names not found on the record itself
        if name.startswith("__") or name in MessageRecord.__slots__:
            raise AttributeError(name)
        return getattr(self.message, name)

    def __eq__(self, other: object) -> bool:
        if type(other) is type(self):
            return self.data == other.data  # type: ignore[attr-defined]
        return self.message == other if isinstance(other, self.model) else NotImplemented

    __hash__ = None  # type: ignore[assignment]  # as the message's dict, not hashable

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.data!r})"


class LoadsRecord(MessageRecord[LoadsMessage]):
    """A :class:`LoadsMessage` as a :class:`MessageRecord` (nine components' dicts cost about 25
    us, their validation 26 us, their JSON 20 us: none of it where nothing reads them).
    ``validity``: what gives :meth:`valid_by_component` without the data, if anything;
    ``component``: what gives :meth:`component` without the data (a component's name in, its
    dict out), if anything."""

    __slots__ = ("_validity", "_component")
    model = LoadsMessage

    def __init__(self, data: dict[str, Any] | None = None, *, site: str | None = None, time_ns: int | None = None,
                 source: Callable[[], dict[str, Any]] | None = None, encoder: Callable[[], bytes] | None = None,
                 validity: Callable[[], dict[str, bool]] | None = None,
                 component: Callable[[str], dict[str, Any]] | None = None):
        super().__init__(data, site=site, time_ns=time_ns, source=source, encoder=encoder)
        self._validity = validity
        self._component = component

    def component(self, name: str) -> dict[str, Any] | None:
        """The component ``name``'s entry of the data's ``components`` (a :class:`ComponentLoad`'s
        fields as plain values; None where the message has no such component), from the data
        where it is made, else without it."""
        if self._data is None and self._component is not None:
            return self._component(name)
        return next((c for c in self.data["components"] if c["component"] == name), None)

    def valid_by_component(self) -> dict[str, bool]:
        """Each component's ``linear_valid`` by its name (what the scene colours by), from the
        data where it is made, else without it."""
        if self._data is None and self._validity is not None:
            return self._validity()
        return {c["component"]: c["linear_valid"] for c in self.data["components"]}


class EstimateRecord(MessageRecord[EstimateMessage]):
    """An :class:`EstimateMessage` as a :class:`MessageRecord`."""

    __slots__ = ()
    model = EstimateMessage


class AlertMessage(_Msg):
    """An alert transition (``<prefix>/<site>/alerts``); ``current`` True marks a state
    published for late joiners rather than a change."""

    v: Literal[1] = VERSION
    site: str
    identity: str
    component: str
    kind: Kind
    severity: Severity
    from_state: StateName
    to_state: StateName
    time_ns: int
    probability: float | None
    peak_probability: float
    started_ns: int | None
    ended_ns: int | None
    current: bool = False
    condition: str = Field("", description="site/component/kind: one alert per condition at its highest severity")
    inhibited: bool = Field(False, description="a warning whose condition's critical alert is active")
    basis: Basis = "exposure"
    bound: Bound = "central"
    band: Band | None = Field(None, description="5 to 95 % band of the probability the rule reads")
    linear_valid: bool | None = Field(None, description="the component's linear model holds at this update "
                                      "(None: no loads)")
    validity: str | None = None
    summary: str = ""
    labels: dict[str, str] = Field(default_factory=dict)
    runbook: str | None = None
    silenced: bool = Field(False, description="a silence holds it: published, not routed to the Alertmanager")
    silence_id: str | None = None
    silenced_until_ns: int | None = None
    acknowledged_by: str | None = None


#: the longest a silence or an acknowledgement may last (s)
MAX_SILENCE_S = 7 * 86_400.0
#: the most silences and acknowledgements a site keeps at once
MAX_SILENCES = 100


class SilenceRequest(_Input):
    """A request on ``<prefix>/<site>/silence`` (a put) or a query with this payload on
    ``<prefix>/<site>/alerts``: ``silence`` marks the matching alerts silenced (computed and
    published as ever, not routed to the Alertmanager) until ``until_ns`` or for
    ``duration_s``; ``acknowledge`` marks one condition's alerts acknowledged by ``by`` until the
    condition clears or the time is up; ``expire`` ends the silence or acknowledgement ``id``.
    Times in ns since the epoch (UTC)."""

    v: Version = 1
    action: Literal["silence", "acknowledge", "expire"]
    component: str = Field("*", min_length=1, max_length=64, pattern=r"^(\*|[A-Za-z0-9_]+)$")
    kind: Literal["overload", "slack", "*"] = "*"
    severity: Literal["warning", "critical", "*"] = "*"
    by: str = Field(min_length=1, max_length=100, description="who: a name a crew can call")
    reason: str = Field("", max_length=500)
    until_ns: int | None = Field(None, ge=0, le=2**63 - 1)
    duration_s: float | None = Field(None, gt=0, le=MAX_SILENCE_S)
    id: str | None = Field(None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")

    @model_validator(mode="after")
    def _complete(self) -> SilenceRequest:
        if self.action == "expire":
            if self.id is None:
                raise ValueError("action 'expire' needs the id of the silence or acknowledgement to end")
            return self
        if self.action == "silence":
            if (self.until_ns is None) == (self.duration_s is None):
                raise ValueError("a silence needs exactly one of until_ns or duration_s: silences are time-bounded")
            if not self.reason:
                raise ValueError("a silence needs a reason (why the crew will not be told)")
        if self.action == "acknowledge" and (self.component == "*" or self.kind == "*"):
            raise ValueError("an acknowledgement names one condition: a component and a kind, not '*'")
        return self


class SilenceMessage(_Msg):
    """A silence, acknowledgement or expiry as applied (``<prefix>/<site>/silences`` and the MCAP
    channel ``/<site>/silences``, which replay applies again at the same point of the stream).
    ``starts_ns``, ``ends_ns``: when it holds (event time, ns); ``time_ns``: when it was received."""

    v: Literal[1] = VERSION
    site: str
    id: str
    action: Literal["silence", "acknowledge", "expire"]
    component: str
    kind: Literal["overload", "slack", "*"]
    severity: Literal["warning", "critical", "*"]
    by: str
    reason: str
    starts_ns: int
    ends_ns: int
    time_ns: int


def parse_silence(payload: bytes) -> SilenceRequest:
    """A silence request; raises :class:`RejectedInput` ('invalid_silence') naming the field,
    the value and what was expected."""
    if len(payload) > 8192:
        raise RejectedInput("invalid_silence", f"request of {len(payload)} bytes, expected at most 8192")
    try:
        return SilenceRequest.model_validate_json(payload)
    except ValidationError as exc:
        raise RejectedInput("invalid_silence", _explain(exc)) from None


def none_if_nan(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def dumps(msg: BaseModel) -> bytes:
    """Encode a message as compact JSON bytes."""
    return msg.model_dump_json().encode()


class RejectedInput(Exception):
    """A message or sample that cannot be used; ``reason`` is a short code, ``detail`` says
    the field, the value and what was expected."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


SAMPLES = TypeAdapter(list[SonicSample])


class EncodedSamples(Sequence[SonicSample]):
    """A message's valid samples, every one accepted by the estimator (so finite), held as
    their JSON: ``json`` the bytes of ``SAMPLES.dump_json(samples, exclude_none=True)``, or of
    :meth:`WireSamples.json` (either exact for finite numbers), with their count ``n``, the
    first sample's time ``first_ns`` and the ``span`` (earliest, latest) of their times (ns).
    What the replay's front process
    (:mod:`moorwatch.replay.front`) hands over instead of the objects: the sinks that log the
    samples take the JSON as it is, and the objects are made from it (validated again, the same
    values) only where something reads them. ``json`` None: not kept (no sink wanted the
    samples), and reading them is an error."""

    __slots__ = ("n", "json", "first_ns", "span", "_items")

    def __init__(self, n: int, json: bytes | None, first_ns: int, span: tuple[int, int]):
        self.n, self.json, self.first_ns, self.span = n, json, first_ns, span
        self._items: list[SonicSample] | None = None

    def items(self) -> list[SonicSample]:
        """The samples as objects (validated from the JSON on first use)."""
        if self._items is None:
            if self.json is None:
                raise RuntimeError(f"the {self.n} samples of this input were not kept (no sink wanted them)")
            self._items = SAMPLES.validate_json(self.json)
        return self._items

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):  # type: ignore[override]
        return self.items()[i]

    def __iter__(self) -> Iterator[SonicSample]:
        return iter(self.items())

    def __repr__(self) -> str:
        return f"EncodedSamples(n={self.n}, span={self.span}, kept={self.json is not None})"

    def __reduce__(self):
        return EncodedSamples, (self.n, self.json, self.first_ns, self.span)


class _WireSample(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True, gc=False):
    """:class:`SonicSample` as msgspec decodes it, for the fast path of :func:`parse_wind` and of
    replay's reading of wind records (:class:`WireSamples`). It takes a subset of what
    SonicSample takes, to the same values: standard JSON only (no NaN or Infinity token, no
    number beyond a double's range), an integer for an int, a number for a float, true or false
    for the flag, no unknown field. Anything else fails it and takes pydantic's path, which
    says what is wrong (tests/test_protocol.py checks the two on generated messages). Encoded,
    its JSON is what ``SAMPLES.dump_json([sample], exclude_none=True)`` writes (the same keys
    in the same order, None left out, the shortest digits that read back to the bit) but for
    an exponent's form (1e16 where pydantic writes 1e+16)."""

    time_ns: Annotated[int, msgspec.Meta(ge=0, le=INT64_MAX)]
    u_m_s: float
    v_m_s: float
    w_m_s: float
    temperature_k: float | None = None
    diagnostic: Annotated[int, msgspec.Meta(ge=0, le=INT64_MAX)] | None = None
    valid: bool | None = None


class _WireBlock(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """:class:`_WindBlock` as msgspec decodes it (see :class:`_WireSample`)."""

    v: Annotated[int, msgspec.Meta(ge=1, le=1)] = VERSION
    sensor: str | None = None
    samples: Annotated[list[_WireSample], msgspec.Meta(min_length=1, max_length=MAX_SAMPLES)]


class _WireRecord(msgspec.Struct, frozen=True):
    """A logged ``moorwatch.WindRecord`` as msgspec decodes it (see :class:`_WireSample`; its
    other fields, such as the site, left out)."""

    samples: list[_WireSample]
    received_ns: int | None = None


_WIRE_BLOCK = msgspec.json.Decoder(_WireBlock)
_WIRE_RECORD = msgspec.json.Decoder(_WireRecord)
_WIRE_ENCODER = msgspec.json.Encoder()


class WireSamples(Sequence[SonicSample]):
    """A message's valid samples as the fast path decoded them: ``raw``, :class:`_WireSample`
    structs (time ns, velocities m/s, temperature K, diagnostic word, flag, as SonicSample's).
    The estimator's arrays are made from them
    (:func:`moorwatch.service.pipeline.inputs.to_batch`) and the MCAP log's JSON encoded from
    them (:meth:`json`), neither through a pydantic object; an item read is the
    :class:`SonicSample` (validated once, from that JSON: the same values)."""

    __slots__ = ("raw", "_json", "_items")

    def __init__(self, raw: list[_WireSample]):
        self.raw = raw
        self._json: bytes | None = None
        self._items: list[SonicSample] | None = None

    def json(self) -> bytes:
        """The samples' JSON, as :class:`_WireSample` says (encoded once)."""
        if self._json is None:
            self._json = _WIRE_ENCODER.encode(self.raw)
        return self._json

    def items(self) -> list[SonicSample]:
        """The samples as :class:`SonicSample` objects (made on first use)."""
        if self._items is None:
            self._items = SAMPLES.validate_json(self.json())
        return self._items

    def __len__(self) -> int:
        return len(self.raw)

    def __getitem__(self, i):  # type: ignore[override]
        return self.items()[i]

    def __iter__(self) -> Iterator[SonicSample]:
        return iter(self.items())

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Sequence) and not isinstance(other, (str, bytes)):
            return list(self) == list(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"WireSamples(n={len(self.raw)})"

    def __reduce__(self):
        return WireSamples, (self.raw,)


def decode_wind_record(data: bytes) -> tuple[WireSamples, int | None] | None:
    """A logged wind record's samples and receive time (ns since the Unix epoch, None where the
    record has none) on the fast path of :class:`_WireSample`; None where that path does not
    take it (the caller then validates it with pydantic, which says what is wrong)."""
    try:
        rec = _WIRE_RECORD.decode(data)
    except msgspec.MsgspecError:
        return None
    return WireSamples(rec.samples), rec.received_ns


class _WindBlock(_Input):
    """The usual wind message, samples typed, for the one-pass fast path of :func:`parse_wind`."""

    v: Version = VERSION
    sensor: str | None = None
    samples: list[SonicSample] = Field(min_length=1, max_length=MAX_SAMPLES)


def parse_wind(payload: bytes) -> tuple[str | None, Sequence[SonicSample], list[tuple[int, str]]]:
    """Decode a wind message. Returns the sensor name (or None), the valid samples and, for
    each invalid sample, (index, detail) (the detail '' past the first
    :data:`EXPLAINED_SAMPLES`). Raises :class:`RejectedInput` for a message that is
    unusable as a whole (too large, not JSON, wrong envelope).

    A well-formed block in standard JSON is parsed and validated in one pass by msgspec
    (:class:`_WireSample`; the valid samples then as :class:`WireSamples`), one with NaN or
    infinities in one pass by pydantic's JSON parser; anything else takes the general path
    (:func:`parse_wind_general`), which gives the same result for it and finds out which
    sample is wrong and why (tests/test_protocol.py checks the three against each other on
    generated messages)."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise RejectedInput("oversized", f"message of {len(payload)} bytes, expected at most {MAX_MESSAGE_BYTES}")
    try:  # the usual block, in standard JSON: msgspec, 4 times as fast as pydantic's parser
        wire = _WIRE_BLOCK.decode(payload)
    except msgspec.MsgspecError:
        pass
    else:
        return wire.sensor, WireSamples(wire.samples), []
    try:
        block = _WindBlock.model_validate_json(payload)
    except ValidationError:
        return parse_wind_general(payload)
    return block.sensor, block.samples, []


def parse_wind_general(payload: bytes) -> tuple[str | None, list[SonicSample], list[tuple[int, str]]]:
    """:func:`parse_wind` for any message: Python's JSON decoder, the single-sample shorthand,
    the envelope, then the samples (all at once, or one by one to say which is wrong)."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise RejectedInput("oversized", f"message of {len(payload)} bytes, expected at most {MAX_MESSAGE_BYTES}")
    try:
        data = json.loads(payload)
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError, or an integer of over 4300 digits
        raise RejectedInput("malformed_json", f"not JSON: {str(exc)[:200]}") from exc
    except RecursionError as exc:
        raise RejectedInput("malformed_json", "not JSON: nested too deep") from exc
    if isinstance(data, dict) and "samples" not in data and "time_ns" in data:
        data = {"v": data.pop("v", VERSION), "sensor": data.pop("sensor", None), "samples": [data]}
    try:
        env = WindMessage.model_validate(data)
    except ValidationError as exc:
        raise RejectedInput("invalid_message", _explain(exc)) from exc
    try:  # one call for the whole block
        return env.sensor, SAMPLES.validate_python(env.samples), []
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
    # which samples are wrong, from that call's errors (a flood of 20,000 invalid samples costs
    # two validations, not 20,000); the good ones validated again together
    by_sample: dict[int, list] = {}
    for err in errors:
        by_sample.setdefault(int(err["loc"][0]), []).append(err)
    good = SAMPLES.validate_python([raw for i, raw in enumerate(env.samples) if i not in by_sample])
    bad = [(i, _explain_errors(errs, f"samples[{i}]", skip=1) if n < EXPLAINED_SAMPLES else "")
           for n, (i, errs) in enumerate(sorted(by_sample.items()))]
    return env.sensor, good, bad


def _explain(exc: ValidationError, prefix: str = "") -> str:
    return _explain_errors(exc.errors(include_url=False), prefix)


def _explain_errors(errors: list, prefix: str = "", skip: int = 0) -> str:
    """The first few errors on one line: where (``prefix`` and each error's location less its
    first ``skip`` parts), pydantic's message and the value found."""
    parts = []
    for err in errors[:5]:
        loc = ".".join(str(x) for x in err["loc"][skip:])
        where = f"{prefix}.{loc}" if prefix and loc else (prefix or loc or "message")
        value = err.get("input")
        shown = repr(value)
        if len(shown) > 60:
            shown = shown[:57] + "..."
        parts.append(f"{where}: {err['msg']} (got {shown})")
    return "; ".join(parts)


#: every message field's title (with its unit) and description, for the JSON Schemas that
#: Foxglove and other tools show (pydantic's automatic titles read "U M S", "Time Ns")
FIELDS: dict[str, tuple[str, str]] = {
    "v": ("Protocol version", "the message format's version: 1"),
    "site": ("Site", "the site's id, as in the configuration"),
    "sensor": ("Sensor", "the sender's name for the sonic (free text)"),
    "samples": ("Samples", "the sonic samples of the block, in time order"),
    "time_ns": ("Time (ns, UTC)", "event time: the sample's own timestamp, integer nanoseconds since the Unix "
                "epoch (UTC)"),
    "u_m_s": ("u (m/s)", "wind along the sensor's x axis (its heading), m/s"),
    "v_m_s": ("v (m/s)", "wind along the sensor's y axis (to the left of x), m/s"),
    "w_m_s": ("w (m/s)", "wind along the sensor's z axis (up), m/s"),
    "temperature_k": ("Sonic temperature (K)", "the sonic's virtual temperature, K"),
    "diagnostic": ("Diagnostic word", "the vendor's diagnostic word (0 = good)"),
    "valid": ("Valid", "the vendor's validity flag (false: the sample is rejected)"),
    "window_start_ns": ("Window start (ns, UTC)", "the first sample time of the estimation window, ns since the "
                        "Unix epoch (UTC)"),
    "mean_speed_m_s": ("Mean wind speed (m/s)", "the window's mean horizontal wind speed U, m/s"),
    "direction_deg": ("Wind direction (deg)", "where the mean wind comes from, degrees clockwise from north"),
    "sigma_u_m_s": ("sigma_u (m/s)", "RMS of the longitudinal turbulence (along the mean wind), m/s"),
    "sigma_v_m_s": ("sigma_v (m/s)", "RMS of the lateral turbulence, m/s"),
    "sigma_w_m_s": ("sigma_w (m/s)", "RMS of the vertical turbulence, m/s"),
    "turbulence_intensity": ("Turbulence intensity (-)", "sigma_u / U, dimensionless"),
    "count": ("Samples in the window", "accepted samples in the estimation window"),
    "availability": ("Availability (-)", "accepted samples over those expected in the window, 0 to 1"),
    "integral_time_s": ("Integral time scale (s)", "T_u of the longitudinal turbulence, s"),
    "length_scale_u_m": ("Length scale L_u (m)", "the longitudinal integral length scale U T_u, m"),
    "length_scale_rel_uncertainty": ("L_u relative uncertainty (-)", "one standard uncertainty of L_u over L_u"),
    "sigma_u_rel_uncertainty": ("sigma_u relative uncertainty (-)", "one standard uncertainty of sigma_u over "
                                "sigma_u, sqrt(T_u / 2 W)"),
    "sufficient": ("Sufficient", "the window holds enough good data for loads to be computed"),
    "flags": ("Flags", "why an estimate is not sufficient or what is doubtful about it"),
    "exposure_s": ("Exposure (s)", "the time the exposure probabilities refer to, s"),
    "wind_m_s": ("Mean wind speed (m/s)", "the mean wind speed the loads were computed at, m/s"),
    "method": ("Response method", "how the modal response was computed (complex or real modes)"),
    "components": ("Components", "one entry per load component of the model"),
    "component": ("Component", "the load component's name in the model file (line_1, nose_axial, ...)"),
    "unit": ("Unit", "the component's unit: N, or N m for a torque"),
    "static": ("Static load (N or N m)", "the static (mean-wind) load, in the component's unit"),
    "rms": ("Load RMS (N or N m)", "the RMS of the gust response, in the component's unit"),
    "design": ("Design value (N or N m)", "static + k_design RMS (the paper's design value), in the component's "
               "unit"),
    "upcrossing_rate_hz": ("Up-crossing rate (Hz)", "the mean rate of zero up-crossings of the dynamic load, Hz"),
    "limit": ("Limit (N or N m)", "the allowable |load|, in the component's unit; null: not monitored"),
    "p_overload": ("P(overload) within the exposure (-)", "probability that |load| exceeds the limit at least once "
                   "within the exposure"),
    "p_slack": ("P(slack) within the exposure (-)", "probability that a tension-only line goes slack at least "
                "once within the exposure"),
    "p_overload_now": ("P(overload) now (-)", "point-in-time probability that |load| exceeds the limit (the "
                       "fraction of time)"),
    "p_slack_now": ("P(slack) now (-)", "point-in-time probability that the line is slack (the fraction of time): "
                    "the paper's slack-line criterion"),
    "expected_max": ("Expected maximum (N or N m)", "the expected largest load within the exposure"),
    "linear_valid": ("Linear model valid", "false where a line's static tension is less than k_design RMS: the "
                     "line goes slack and the linear model no longer holds"),
    "validity": ("Validity", "why the linear model does not hold (null where it does)"),
    "p_overload_band": ("P(overload) band (-)", "5 to 95 % band of p_overload from the estimate's uncertainty"),
    "p_slack_band": ("P(slack) band (-)", "5 to 95 % band of p_slack from the estimate's uncertainty"),
    "p_overload_now_band": ("P(overload) now band (-)", "5 to 95 % band of p_overload_now"),
    "p_slack_now_band": ("P(slack) now band (-)", "5 to 95 % band of p_slack_now"),
    "identity": ("Alert identity", "site/component/kind/severity: stable across restarts"),
    "kind": ("Kind", "overload or slack"),
    "severity": ("Severity", "warning or critical"),
    "from_state": ("From state", "the alert's state before the transition"),
    "to_state": ("To state", "the alert's state after the transition"),
    "probability": ("Probability (-)", "the probability the rule read at the transition"),
    "peak_probability": ("Peak probability (-)", "the highest probability the rule read in this episode"),
    "started_ns": ("Episode start (ns, UTC)", "when the episode began (pending), ns since the Unix epoch (UTC)"),
    "ended_ns": ("Episode end (ns, UTC)", "when the episode cleared, ns since the Unix epoch (UTC)"),
    "current": ("Current", "a reply to a query of the current state, not a transition"),
    "condition": ("Condition", "site/component/kind: one alert per condition at its highest severity"),
    "inhibited": ("Inhibited", "a warning whose condition's critical alert is active"),
    "basis": ("Basis", "what the rule reads: exposure (within the exposure) or now (point in time)"),
    "bound": ("Bound", "central (the estimate) or upper (the top of its band)"),
    "band": ("Band (-)", "5 to 95 % band of the probability the rule reads"),
    "summary": ("Summary", "one line for a person"),
    "labels": ("Labels", "the rule's own labels, for routing"),
    "runbook": ("Runbook", "where the crew's instructions are"),
    "silenced": ("Silenced", "a silence holds it: published, not routed to the Alertmanager"),
    "silence_id": ("Silence id", "the silence or acknowledgement that holds it"),
    "silenced_until_ns": ("Silenced until (ns, UTC)", "when the silence ends, ns since the Unix epoch (UTC)"),
    "acknowledged_by": ("Acknowledged by", "who acknowledged it (until its condition clears)"),
    "action": ("Action", "silence, acknowledge or expire"),
    "by": ("By", "who: a name a crew can call"),
    "reason": ("Reason", "why (a silence needs one)"),
    "until_ns": ("Until (ns, UTC)", "the end, ns since the Unix epoch (UTC)"),
    "duration_s": ("Duration (s)", "how long, s (at most 7 days)"),
    "id": ("Id", "the silence's id"),
    "starts_ns": ("Starts (ns, UTC)", "ns since the Unix epoch (UTC)"),
    "ends_ns": ("Ends (ns, UTC)", "ns since the Unix epoch (UTC)"),
}
#: each message's schema name: the same in the MCAP log, the JSON Schema's title and docs/schemas
SCHEMA_NAMES = {"SonicSample": "moorwatch.SonicSample", "WindMessage": "moorwatch.Wind",
                "EstimateMessage": "moorwatch.Estimate", "LoadsMessage": "moorwatch.Loads",
                "AlertMessage": "moorwatch.Alert", "ComponentLoad": "moorwatch.ComponentLoad",
                "SilenceRequest": "moorwatch.SilenceRequest", "SilenceMessage": "moorwatch.Silence"}


def _annotate(schema: dict) -> dict:
    """Titles and descriptions from :data:`FIELDS` on every property (a model's own description
    of a field is kept), and the schema names of :data:`SCHEMA_NAMES` as titles."""
    for sub in [schema, *schema.get("$defs", {}).values()]:
        if sub.get("title") in SCHEMA_NAMES:
            sub["title"] = SCHEMA_NAMES[sub["title"]]
        for name, prop in sub.get("properties", {}).items():
            title, desc = FIELDS[name]  # a new field without an entry fails here, at the first schema
            prop["title"] = title
            prop.setdefault("description", desc)
    return schema


@functools.cache
def _schemas() -> str:
    return json.dumps({m.__name__: _annotate(m.model_json_schema()) for m in (
        SonicSample, WindMessage, EstimateMessage, LoadsMessage, AlertMessage, ComponentLoad, SilenceRequest,
        SilenceMessage)})


def schemas() -> dict[str, dict]:
    """JSON Schemas of every message, by name (generated once: pydantic takes about 1.5 ms each
    time, which the MCAP sink used to pay on every update)."""
    return json.loads(_schemas())


def batch_payload(b: SampleBatch, sensor: str | None = None) -> bytes:
    """One logger block as a wind message (see docs/protocol.md)."""
    samples = []
    for i in range(len(b)):
        s = {"time_ns": int(b.time_ns[i]), "u_m_s": float(b.u_m_s[i]), "v_m_s": float(b.v_m_s[i]),
             "w_m_s": float(b.w_m_s[i])}
        if b.temperature_k is not None:
            s["temperature_k"] = float(b.temperature_k[i])
        samples.append(s)
    body = {"v": 1, "samples": samples}
    if sensor:
        body["sensor"] = sensor
    return json.dumps(body).encode()
