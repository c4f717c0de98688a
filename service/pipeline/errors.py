"""The pipeline package's root error: a configuration (a file, a section, an option) that cannot
be used. The message names the field, the value found and what was expected."""

from __future__ import annotations


class ConfigError(ValueError):
    """A service configuration, a site's settings or a simulator scenario is invalid."""
