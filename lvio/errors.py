"""Errors a user can act on.

Every error lvio raises on purpose is an :class:`LvioError` carrying *what* went wrong, *where*
(a file, topic, key or message index) and *what to do*. The CLI prints it as one line and exits
non-zero; ``--debug`` adds the traceback.
"""

from __future__ import annotations


class LvioError(Exception):
    """A problem with the user's input or setup, reported as one actionable line."""

    def __init__(self, what: str, where: str | None = None, fix: str | None = None):
        self.what = what
        self.where = where
        self.fix = fix
        super().__init__(self.line())

    def line(self) -> str:
        parts = [self.what]
        if self.where:
            parts.append(f"in {self.where}")
        text = " ".join(parts)
        if self.fix:
            text += f" -> {self.fix}"
        return text


class DataError(LvioError):
    """Input data is missing, malformed, truncated or inconsistent."""


class CalibrationError(LvioError):
    """A calibration file or value is invalid; ``where`` names the key."""


class ConfigError(LvioError):
    """A configuration key or override is invalid; ``where`` names the key."""
