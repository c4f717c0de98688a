"""The command line's root error: a flag or argument that cannot be used. The command line
prints these (and the other packages' root errors: ModelError, ConfigError, LogError) as one
line and exits with 2; any other exception is a bug and shows its traceback."""

from __future__ import annotations


class UsageError(ValueError):
    """A command-line flag or argument is invalid."""
