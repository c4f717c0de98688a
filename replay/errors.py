"""The replay package's root error: a log that cannot be read or replayed as asked (missing,
not MCAP, no recorded configuration, nothing usable, a field mapping that does not fit). The
message names the file or option, what was found and what was expected."""

from __future__ import annotations


class LogError(ValueError):
    """A log, or a request to read or replay one, cannot be carried out."""
