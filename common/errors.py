"""Domain exceptions, in one place."""

from __future__ import annotations


class TrackingError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(TrackingError, ValueError):
    """A scenario value is wrong. ``field`` names it (``section.key``), ``reason`` says why."""

    #: a reason longer than this (a refused value of thousands of digits, a whole file pasted into
    #: a field) keeps its start and its end, and says how much of the middle it left out
    MAX_REASON = 1000

    def __init__(self, field: str, reason: str):
        self.field = field
        if len(reason) > self.MAX_REASON:
            head, tail = reason[:700], reason[-200:]
            reason = f"{head} ... [{len(reason) - len(head) - len(tail)} characters left out] ... {tail}"
        self.reason = reason
        super().__init__(f"{field}: {reason}")

    def __reduce__(self):
        # rebuilt from (field, reason), not from Exception.args (the one joined message): a study
        # worker's error crosses the process pool pickled, and must arrive as itself
        return type(self), (self.field, self.reason), self.__dict__


class UsageError(ConfigError):
    """A command-line option is wrong: ``field`` names the flag (``--port``), ``reason`` says why.
    The launcher and the node shells exit with code 2 on it."""


class StorageError(TrackingError):
    """The run database cannot be written (disk full, read-only, file size limit): the run cannot
    go on. What was committed before stays consistent (the launcher exits with code 3)."""
