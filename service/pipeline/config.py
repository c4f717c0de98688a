"""Service configuration: TOML file plus environment variables (pydantic-settings).

Precedence: environment variables (``MOORWATCH_`` prefix, nested with ``__``, for example
``MOORWATCH_ZENOH__ENDPOINTS='["tcp/10.0.0.2:7447"]'``), then the TOML file, then defaults.
Unknown keys are rejected at every level. See docs/operations.md for the reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.modelfile import read_toml
from moorwatch.service.pipeline.site import ResponseMode, Scales

DEFAULT_LIMITS_N = {
    # allowable magnitudes for the default model (N, N m): lines 120 kN breaking strength over a
    # safety factor of 3; spring line 30 kN / 3; nose structure and boom torque: assumed allowables
    "line_1": 40_000.0, "line_2": 40_000.0, "line_3": 40_000.0, "line_4": 40_000.0, "spring_line": 10_000.0,
    "nose_axial": 30_000.0, "nose_vertical": 30_000.0, "nose_lateral": 30_000.0, "boom_torque": 300_000.0,
}


#: the most samples a site's window may hold (window_s x rate_hz)
MAX_WINDOW_SAMPLES = 2_000_000


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AlertConfig(_Strict):
    overload_warning: float = Field(0.01, gt=0, le=1)
    overload_critical: float = Field(0.10, gt=0, le=1)
    slack_warning: float = Field(0.05, gt=0, le=1)
    slack_critical: float = Field(0.30, gt=0, le=1)
    for_s: float = Field(10.0, ge=0)
    clear_s: float = Field(60.0, ge=0)
    hysteresis: float = Field(0.5, gt=0, le=1)


class SiteConfig(_Strict):
    """One site: its sonic, its model and its limits."""

    id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    model: str | None = Field(None, description="model file (TOML); default the embedded aerostat_50m")
    rate_hz: float = Field(20.0, gt=0, le=1000)
    heading_deg: float = Field(0.0, ge=-360, le=360)
    window_s: float = Field(600.0, gt=0, le=3600)
    cadence_s: float = Field(1.0, ge=0.05, le=60)
    exposure_s: float = Field(600.0, gt=0, le=86_400)
    limits: dict[str, float] | None = Field(None, description="component -> allowable |load| (N, N m)")
    alerts: AlertConfig = AlertConfig()
    max_future_s: float = Field(5.0, gt=0, description="samples stamped more than this after they were received "
                                "are rejected as 'future' (a sensor clock gone wrong); inf: no check (a "
                                "simulation running faster than real time)")
    scales: Scales = "paper"
    response: ResponseMode = Field(
        "table", description="'table' reuses the response across wind states (within 1e-4 of 'exact', which reruns "
                             "the analysis at every update)")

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
    rotate_mb: float | None = Field(None, gt=0)
    rotate_s: float | None = Field(None, gt=0)


class RerunConfig(_Strict):
    mode: Literal["off", "spawn", "connect", "save"] = "off"
    url: str | None = None
    path: str | None = None


class ServiceConfig(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MOORWATCH_", env_nested_delimiter="__", extra="forbid")

    sites: list[SiteConfig] = [SiteConfig(id="site-a")]
    zenoh: ZenohConfig = ZenohConfig()
    mcap: McapConfig = McapConfig()
    rerun: RerunConfig = RerunConfig()

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings)


def explain(exc: ValidationError) -> str:
    """A configuration's validation errors on one line: each field's path, message and value."""
    lines = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(x) for x in err["loc"])
        shown = repr(err.get("input"))
        lines.append(f"{loc}: {err['msg']} (got {shown[:80] + '...' if len(shown) > 80 else shown})")
    return "; ".join(lines)


def load_config(path: str | Path | None = None, **overrides: Any) -> ServiceConfig:
    """Read a configuration file (TOML) and the environment. Raises :class:`ModelError` with the
    field, the value and what was expected."""
    data: dict[str, Any] = {}
    if path is not None:
        data = read_toml(path, "configuration file")
    data.update(overrides)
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
