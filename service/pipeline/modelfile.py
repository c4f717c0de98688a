"""Reading model files: the one place the core's model descriptions meet the file system."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from moorwatch.model.errors import ModelError
from moorwatch.model.spec import ModelSpec, parse_model_toml
from moorwatch.service.pipeline.errors import ConfigError

DEFAULT_MODEL = "aerostat_50m"


def default_model_text() -> str:
    """The TOML text of the embedded default model, the paper's 50 m aerostat."""
    return (resources.files("moorwatch.model") / "data" / f"{DEFAULT_MODEL}.toml").read_text(encoding="utf-8")


#: the largest model file read (the default model is 40 kB)
MAX_MODEL_BYTES = 4 * 1024 * 1024


def model_text(path: str | Path | None = None) -> str:
    """The text of a model file (``None``: the embedded default). Raises :class:`ModelError`."""
    if path is None:
        return default_model_text()
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = fh.read(MAX_MODEL_BYTES + 1)  # bounded: a path may name a device (/dev/zero)
        if len(data) > MAX_MODEL_BYTES:
            raise ModelError(f"model file {str(p)!r} is over {MAX_MODEL_BYTES} bytes: expected a model description")
        return data.decode("utf-8")
    except FileNotFoundError as exc:
        raise ModelError(f"model file {str(p)!r} does not exist") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(f"model file {str(p)!r} cannot be read: {exc}") from exc


def load_model(path: str | Path | None = None) -> ModelSpec:
    """Load and validate a model file (TOML); ``None`` gives the embedded default model.
    Raises :class:`ModelError` naming the file and the problem."""
    if path is None:
        return parse_model_toml(default_model_text(), f"<embedded {DEFAULT_MODEL}>")
    return parse_model_toml(model_text(path), str(path))


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Read a TOML file; ``what`` names it in errors ('configuration file', 'scenario file').
    Both are configuration: raises :class:`moorwatch.service.pipeline.errors.ConfigError` when
    it is missing, unreadable or not TOML."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{what} {str(p)!r} does not exist")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {str(p)!r} cannot be read: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {str(p)!r} is not valid TOML: {exc}") from exc
