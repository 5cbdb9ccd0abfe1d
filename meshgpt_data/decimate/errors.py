"""The decimate stage's error, apart so that the stage driver and its Ray backend both raise it."""

from __future__ import annotations

from ..formats.writer import OutputError


class DecimateError(OutputError):
    """A run that cannot start (bad output directory, config mismatch on resume, ...)."""
