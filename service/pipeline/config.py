"""Service configuration: TOML file plus environment variables (pydantic-settings).

Precedence (:func:`load_config`): a command's own options, then environment variables
(``MOORWATCH_`` prefix, nested with ``__``, for example
``MOORWATCH_ZENOH__ENDPOINTS='["tcp/10.0.0.2:7447"]'``), then the TOML file, then defaults.
Unknown keys are rejected at every level. See docs/operations.md for the reference.

:class:`ServiceConfig` itself is a plain pydantic model: a configuration read back from a log
(a replay's) takes nothing from the environment, and pydantic-settings (14 MB of resident
memory with the asyncio it imports) is imported only where :func:`load_config` reads the
environment.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from moorwatch.model.rules import Limit, RuleSettings, check_limits
from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.modelfile import read_toml
from moorwatch.service.pipeline.site import ResponseMode, Scales

#: the most samples a site's window may hold (window_s x rate_hz)
MAX_WINDOW_SAMPLES = 2_000_000


class _Strict(BaseModel):
    # inf (max_future_s: no check) written as the string "Infinity" in JSON, which reads back
    # (the default writes null, so that a log's recorded configuration did not)
    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_inf_nan="strings")


class AlertConfig(_Strict):
    """A site's ``[sites.alerts]``: shorthand for the thresholds and hold times of all its rules
    (a field left out is inherited from the model file's rules and the built-in defaults);
    ``[[sites.rules]]`` sets them per component and kind (moorwatch.model.rules)."""

    overload_warning: float | None = Field(None, gt=0, lt=1)
    overload_critical: float | None = Field(None, gt=0, lt=1)
    slack_warning: float | None = Field(None, gt=0, lt=1)
    slack_critical: float | None = Field(None, gt=0, lt=1)
    for_s: float | None = Field(None, ge=0, le=86_400)
    clear_s: float | None = Field(None, ge=0, le=86_400)
    hysteresis: float | None = Field(None, gt=0, le=1)

    def layer(self) -> tuple[RuleSettings, ...]:
        """The same as rule settings (for every component: overload, slack, both kinds)."""
        return (RuleSettings(kind="overload", warning=self.overload_warning, critical=self.overload_critical),
                RuleSettings(kind="slack", warning=self.slack_warning, critical=self.slack_critical),
                RuleSettings(for_s=self.for_s, clear_s=self.clear_s, hysteresis=self.hysteresis))


class SiteConfig(_Strict):
    """One site: its sonic, its model and its limits."""

    id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    model: str | None = Field(None, description="model file (TOML); default the embedded aerostat_50m")
    rate_hz: float = Field(20.0, gt=0, le=1000)
    heading_deg: float = Field(0.0, ge=-360, le=360)
    window_s: float = Field(600.0, gt=0, le=3600)
    cadence_s: float = Field(1.0, ge=0.05, le=60)
    exposure_s: float = Field(600.0, gt=0, le=86_400)
    limits: dict[str, Limit] | None = Field(None, description="component -> allowable |load| (N, N m) or 'none' "
                                            "(no overload monitoring); overrides the model file's per component")
    alerts: AlertConfig = AlertConfig()
    rules: tuple[RuleSettings, ...] = Field((), description="per component and kind: enabled, thresholds, hold "
                                            "times, labels, summary, runbook (moorwatch.model.rules.RuleSettings)")
    max_future_s: float = Field(5.0, gt=0, description="samples stamped more than this after they were received "
                                "are rejected as 'future' (a sensor clock gone wrong); inf: no check (a "
                                "simulation running faster than real time)")
    scales: Scales = "paper"
    response: ResponseMode = Field(
        "table", description="'table' reuses the response across wind states (within 1e-4 of 'exact', which reruns "
                             "the analysis at every update)")

    @field_validator("limits")
    @classmethod
    def _limits(cls, v: dict[str, Limit] | None) -> dict[str, Limit] | None:
        return None if v is None else check_limits(v)

    @model_validator(mode="after")
    def _bounded(self) -> SiteConfig:
        """What a site may cost (a recorded configuration in an untrusted log included): the raw
        window holds 1.5 window x rate samples of 32 bytes, at most 96 MB at MAX_WINDOW_SAMPLES."""
        if self.window_s * self.rate_hz > MAX_WINDOW_SAMPLES:
            raise ValueError(f"window_s x rate_hz = {self.window_s * self.rate_hz:.0f} samples: expected at most "
                             f"{MAX_WINDOW_SAMPLES}")
        ratio = self.window_s / self.cadence_s
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"window_s = {self.window_s} is not a whole number of cadences ({self.cadence_s} s)")
        return self


class ZenohConfig(_Strict):
    mode: Literal["client", "peer"] = "client"
    endpoints: list[str] = ["tcp/127.0.0.1:7447"]
    config_file: str | None = Field(None, description="a Zenoh json5 file (TLS, authentication); overrides the rest")
    prefix: str = Field("moorwatch", pattern=r"^[A-Za-z0-9_./-]+$")
    queue_size: int = Field(10_000, gt=0)


class McapConfig(_Strict):
    path: str | None = "logs/moorwatch.mcap"
    log_time: Literal["received", "event"] = Field(
        "received", description="each record's MCAP log_time: when the service received it (wall clock) or its "
        "event time (the samples' own); publish_time is always the event time")
    rotate_mb: float | None = Field(None, gt=0)
    rotate_s: float | None = Field(None, gt=0)
    background: bool = Field(True, description="write the log in a child process (the mcap writer's per-record "
                             "work and its compression on another core); false: in the service's worker")


class RerunConfig(_Strict):
    mode: Literal["off", "spawn", "connect", "save"] = "off"
    url: str | None = None
    path: str | None = None


class AlertmanagerConfig(_Strict):
    """``[alertmanager]``: post alerts to a Prometheus Alertmanager (moorwatch.service.alertmanager)."""

    url: str | None = Field(None, pattern=r"^https?://[^\s/]+", description="its base URL, http://host:9093")
    resend_s: float = Field(60.0, gt=0, le=3600, description="active alerts are posted again this often (s)")
    timeout_s: float = Field(5.0, gt=0, le=60)


class MetricsConfig(_Strict):
    """``[metrics]``: Prometheus /metrics and /healthz (moorwatch.service.metrics)."""

    listen: str | None = Field(None, pattern=r"^[A-Za-z0-9_.:\[\]-]+:[0-9]{1,5}$",
                               description="host:port to serve on, e.g. 127.0.0.1:9464 (None: off)")

    def address(self) -> tuple[str, int]:
        host, _, port = (self.listen or "").rpartition(":")
        if not 0 <= int(port) <= 65535:
            raise ConfigError(f"metrics.listen = {self.listen!r}: port {port} is not in 0..65535")
        return host.strip("[]"), int(port)


class FleetConfig(_Strict):
    """``[fleet]``: instances sharing the sites over Zenoh (docs/operations.md, "Running several
    instances"). Every instance takes the same configuration; each site is computed by
    ``replicas`` of them and published by one."""

    enabled: bool = Field(False, description="share the sites with the other instances on the prefix")
    instance: str | None = Field(None, pattern=r"^[A-Za-z0-9_.-]{1,64}$",
                                 description="this instance's id, unique among the live ones (default: the host name)")
    replicas: int = Field(2, ge=1, le=8, description="instances that hold each site: 2 keeps a warm replica")
    heartbeat_s: float = Field(1.0, gt=0, le=10, description="seconds between heartbeats")
    lease_s: float = Field(2.0, ge=0.5, le=60, description="Zenoh's transport lease (s): how soon a host that "
                           "drops off the network is seen gone (a killed process is seen at once)")

    def instance_id(self) -> str:
        import socket

        name = self.instance or "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname())[:64]
        return name or "moorwatch"


class ServiceConfig(BaseModel):
    """The whole configuration (see the module's docstring; :func:`load_config` reads it)."""

    # what pydantic-settings' BaseSettings gave it: defaults validated, unknown keys rejected
    model_config = ConfigDict(extra="forbid", validate_default=True, arbitrary_types_allowed=True)

    sites: list[SiteConfig] = [SiteConfig(id="site-a")]
    zenoh: ZenohConfig = ZenohConfig()
    mcap: McapConfig = McapConfig()
    rerun: RerunConfig = RerunConfig()
    alertmanager: AlertmanagerConfig = AlertmanagerConfig()
    metrics: MetricsConfig = MetricsConfig()
    fleet: FleetConfig = FleetConfig()


#: the environment variables' prefix and nesting (``MOORWATCH_ZENOH__PREFIX``: zenoh.prefix)
ENV_PREFIX, ENV_NESTING = "MOORWATCH_", "__"


@functools.cache
def _settings_class() -> type:
    """:class:`ServiceConfig`'s fields as a pydantic-settings class that reads the ``MOORWATCH_``
    variables (made, and pydantic-settings imported, on first use)."""
    from pydantic_settings import BaseSettings, SettingsConfigDict

    class FromEnvironment(BaseSettings, ServiceConfig):
        model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, env_nested_delimiter=ENV_NESTING, extra="forbid")

    return FromEnvironment


def _environment() -> dict[str, Any]:
    """The configuration's values the environment sets, as nested dicts (pydantic-settings'
    reader); :class:`ConfigError` for a variable that does not parse."""
    from pydantic_settings import EnvSettingsSource, SettingsError

    try:
        return EnvSettingsSource(_settings_class())()
    except SettingsError as exc:  # a variable that does not parse (JSON of a list or table)
        raise ConfigError(f"configuration: the environment's {ENV_PREFIX} variables: {exc}") from exc


def _merged(*layers: dict[str, Any]) -> dict[str, Any]:
    """The layers' keys, each later one's over the earlier ones', tables merged key by key
    (a list or a value replaces the earlier one whole)."""
    out: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            if isinstance(value, dict) and isinstance(out.get(key), dict):
                out[key] = _merged(out[key], value)
            else:
                out[key] = value
    return out


def explain(exc: ValidationError, model: type[BaseModel] | None = None) -> str:
    """A configuration's validation errors on one line: each field's path (list positions from
    1: ``sites[2].rules[1].warning``), message and value; a key that is not allowed gets the
    closest allowed one as a suggestion (``model``: the configuration's class, default
    :class:`ServiceConfig`)."""
    import difflib

    lines = []
    for err in exc.errors(include_url=False):
        loc = err["loc"]
        path = "".join(f"[{x + 1}]" if isinstance(x, int) else (f".{x}" if i else str(x)) for i, x in enumerate(loc))
        shown = repr(err.get("input"))
        line = f"{path or 'configuration'}: {err['msg']} (got {shown[:80] + '...' if len(shown) > 80 else shown})"
        if err["type"] == "extra_forbidden" and loc:
            allowed = _fields_at(model or ServiceConfig, loc[:-1])
            close = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
            line += f"; did you mean {close[0]!r}?" if close else (f"; expected one of {allowed}" if allowed else "")
        lines.append(line)
    return "; ".join(lines)


def _fields_at(model: type[BaseModel], loc: tuple) -> list[str]:
    """The field names of the model found by following ``loc`` from ``model`` (list positions
    and dict keys skipped); [] where the path leaves the models."""
    import typing

    cls: object = model
    for part in loc:
        if isinstance(part, int):
            continue
        fields = getattr(cls, "model_fields", None)
        if not fields or part not in fields:
            return []
        ann = fields[part].annotation
        nested = None
        for cand in (ann, *typing.get_args(ann), *(a for x in typing.get_args(ann) for a in typing.get_args(x))):
            if isinstance(cand, type) and issubclass(cand, BaseModel):
                nested = cand
                break
        if nested is None:
            return []
        cls = nested
    return sorted(getattr(cls, "model_fields", {}))


def load_config(path: str | Path | None = None, **overrides: Any) -> ServiceConfig:
    """Read a configuration file (TOML) and the environment: ``overrides`` (a command's own
    options, by top-level key) over the environment's ``MOORWATCH_`` variables over the file
    over the defaults, tables merged key by key. Raises :class:`ConfigError` with the field,
    the value and what was expected."""
    data: dict[str, Any] = {}
    if path is not None:
        data = read_toml(path, "configuration file")
    data = _merged(data, _environment(), overrides)
    try:
        cfg = ServiceConfig(**data)
    except ValidationError as exc:
        raise ConfigError(f"configuration {str(path) if path else '(defaults)'}: {explain(exc)}") from exc
    ids = [s.id for s in cfg.sites]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"configuration: duplicate site ids in {ids}")
    return cfg


def rerun_override(words: list[str] | None) -> dict | None:
    """The ``--rerun`` words of ``serve`` and ``replay`` as a ``[rerun]`` table (None: no words)."""
    if not words:
        return None
    mode, rest = words[0], words[1:]
    if mode in ("spawn", "off") and not rest:
        return {"mode": mode}
    if mode == "connect" and len(rest) <= 1:
        return {"mode": mode, "url": rest[0] if rest else None}
    if mode == "save" and len(rest) == 1:
        return {"mode": mode, "path": rest[0]}
    raise ConfigError(f"--rerun {' '.join(words)!r}: expected spawn, connect [URL], save FILE or off")
