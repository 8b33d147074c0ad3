"""One exception root for rtforce; user-input errors map to exit code 2 in the CLI."""

from __future__ import annotations

__all__ = ["ConfigError", "RtforceError", "UsageError"]


class RtforceError(Exception):
    """Root of rtforce's own exceptions."""


class UsageError(RtforceError, ValueError):
    """Bad user input (CLI argument, file contents): the CLI prints it and exits with 2."""


class ConfigError(UsageError):
    """An invalid configuration value; the message names the section and field."""
