"""The refusals of the run manager; `server.app` maps each to one HTTP status."""

from __future__ import annotations


class UnknownRun(KeyError):
    """No run with this id (404)."""

    def __str__(self) -> str:
        return f"unknown run {self.args[0]!r}" if self.args else "unknown run"


class ConflictError(Exception):
    """The command is not allowed in the run's current state (409)."""


class RunLimitError(ConflictError):
    """Too many concurrent runs, or streams of one run (429)."""
