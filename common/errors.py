"""Domain exceptions, in one place."""

from __future__ import annotations


class TrackingError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(TrackingError, ValueError):
    """A scenario value is wrong. ``field`` names it (``section.key``), ``reason`` says why."""

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


class ProtocolError(TrackingError, ValueError):
    """A message that decodes but does not fit the receiver's state (wrong team size, ...)."""
