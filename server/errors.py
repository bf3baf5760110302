"""The refusals of the run manager; `server.app` maps each to one HTTP status."""

from __future__ import annotations

import errno


class UnknownRun(KeyError):
    """No run with this id (404)."""

    def __str__(self) -> str:
        return f"unknown run {self.args[0]!r}" if self.args else "unknown run"


class ConflictError(Exception):
    """The command is not allowed in the run's current state (409)."""


class RunLimitError(ConflictError):
    """Too many concurrent runs, or streams of one run (429)."""


class StorageError(Exception):
    """The data dir cannot take what the request needs (503 unavailable, 507 full)."""

    status = 503


class StorageFull(StorageError):
    """No space left for the data dir (507 Insufficient Storage)."""

    status = 507


class StorageUnavailable(StorageError):
    """The data dir or a run's file is gone, unreadable or read-only (503)."""

    status = 503


FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def is_full(e: BaseException) -> bool:
    return isinstance(e, StorageFull) or (isinstance(e, OSError) and e.errno in FULL_ERRNOS)


def storage_error(e: OSError, what: str) -> StorageError:
    """An OSError met while reading or writing `what` (a file of the data dir), as the refusal it is."""
    if isinstance(e, StorageError):
        return e
    reason = e.strerror or str(e)
    if is_full(e):
        return StorageFull(f"data_dir: disk full, {what} cannot be written ({reason})")
    if e.errno in (errno.ENOENT, errno.ENOTDIR):
        return StorageUnavailable(f"data_dir: {what} is missing (was the data dir removed?) ({reason})")
    return StorageUnavailable(f"data_dir: {what} is unavailable ({reason})")


def describe(e: BaseException) -> str:
    """The error a failed run shows: storage faults said plainly, anything else as `Type: message`."""
    if isinstance(e, StorageError):
        return str(e).removeprefix("data_dir: ")
    if isinstance(e, OSError) and is_full(e):
        return f"disk full: {e}"
    if isinstance(e, OSError) and e.errno in (errno.ENOENT, errno.ENOTDIR):
        return f"data dir gone: {e}"
    return f"{type(e).__name__}: {e}"
