"""Per-run telemetry: an append-only JSONL file, a bounded in-memory ring, a sparse offset index.

Memory stays bounded however long a run is: the ring holds the last `ring` encoded records, the
index one file offset every `index_every` records (8 bytes per 64 steps, 12 KB for 10^5 steps).
A page `read(since, limit)` comes from the ring when it can, otherwise from the file: seek to the
indexed offset at or before `since`, skip at most `index_every - 1` lines, read `limit` lines.

Records are numbered by arrival (0, 1, ...); for a run this is its step `t`. Each record is encoded
once, to strict JSON (non-finite floats become null), and the same string is what the HTTP API
and the SSE stream send. One writer thread calls `append`; any thread may call `read`.
"""

from __future__ import annotations

import errno
import os
import threading
import time
from array import array
from collections import deque
from typing import Any

from ..core.records import StepRecord, encode_record


def encode_bytes(record: Any) -> bytes:
    """Strict, compact JSON as bytes (msgspec; a `StepRecord` or plain JSON-able objects, numpy
    scalars included); NaN and inf (which JSON cannot carry) become null."""
    return encode_record(record)


def encode(record: Any) -> str:
    """Strict, compact JSON; NaN and inf (which JSON cannot carry) become null."""
    return encode_bytes(record).decode()


class TelemetryStore:
    """Append-only JSONL telemetry of one run with bounded memory.

    Args:
        path: the JSONL file (created or truncated).
        ring: how many of the newest encoded records stay in memory.
        index_every: one file offset is kept every this many records.
        flush_sec: the file buffer is flushed at least this often, so a killed process loses at
            most about this much (and a reader of the file sees complete lines only).
    """

    def __init__(self, path: str, ring: int = 1024, index_every: int = 64, flush_sec: float = 0.2):
        if ring < 1 or index_every < 1:
            raise ValueError(f"ring and index_every must be >= 1, got {ring}, {index_every}")
        self.path = path
        self.index_every = index_every
        self.flush_sec = flush_sec
        self._f: Any = open(path, "wb")  # lives as long as the run
        self._ring: deque[str] = deque(maxlen=ring)
        self._index = array("q")
        self._count = 0
        self._pos = 0
        self._flushed_count = 0
        self._last_flush = time.monotonic()
        self._lock = threading.Lock()
        self._closed = False

    @classmethod
    def reopen(cls, path: str, index_every: int = 64) -> TelemetryStore:
        """A read-only store over an existing file (a run of an earlier service process). Only
        complete lines count: a process killed mid-write leaves at most a partial last line."""
        st = cls.__new__(cls)
        st.path, st.index_every, st.flush_sec = path, index_every, 0.0
        st._f = None
        st._ring = deque(maxlen=1)
        st._index = array("q")
        st._lock = threading.Lock()
        st._closed = True
        count = pos = 0
        with open(path, "rb") as f:
            for line in f:
                if not line.endswith(b"\n"):
                    break
                if count % index_every == 0:
                    st._index.append(pos)
                pos += len(line)
                count += 1
        st._count = st._flushed_count = count
        st._pos = pos
        st._last_flush = 0.0
        return st

    def __len__(self) -> int:
        return self._count

    def append(self, record: StepRecord | dict) -> str:
        """Encode, keep in the ring, write to the file; returns the encoded JSON (no newline)."""
        data = encode_bytes(record)
        line = data.decode()
        data += b"\n"
        with self._lock:
            if self._closed:
                return line
            if self._count % self.index_every == 0:
                self._index.append(self._pos)
            self._f.write(data)
            self._pos += len(data)
            self._ring.append(line)
            self._count += 1
            if time.monotonic() - self._last_flush >= self.flush_sec:
                self._flush_locked()
        return line

    def _flush_locked(self) -> None:
        if not self._closed:
            self._f.flush()
            # On Linux a removed file (or data dir) still takes writes, into nothing: say so instead.
            if os.fstat(self._f.fileno()).st_nlink == 0:
                raise FileNotFoundError(errno.ENOENT, "the telemetry file was removed (was the data dir removed?)",
                                        self.path)
        self._flushed_count = self._count
        self._last_flush = time.monotonic()

    def read(self, since: int = 0, limit: int = 1000) -> list[str]:
        """Encoded records number since .. since + limit - 1 (fewer at the end)."""
        since = max(0, int(since))
        limit = max(0, int(limit))
        with self._lock:
            count = self._count
            end = min(count, since + limit)
            if since >= end:
                return []
            ring_start = count - len(self._ring)
            if since >= ring_start:
                ring = self._ring
                return [ring[i - ring_start] for i in range(since, end)]
            if self._flushed_count < end:
                self._flush_locked()
            blk = since // self.index_every
            offset = self._index[blk]
        out: list[str] = []
        with open(self.path, "rb") as f:
            f.seek(offset)
            n = blk * self.index_every
            for raw in f:
                if n >= end:
                    break
                if n >= since:
                    out.append(raw.decode().rstrip("\n"))
                n += 1
        return out

    def close(self) -> None:
        """Flush and close the file; reads keep working from the file. Idempotent.

        The file is closed even when the last write fails (a full disk): the error is raised after,
        and the records that could not be written are no longer counted."""
        with self._lock:
            if self._closed:
                return
            err: OSError | None = None
            try:
                self._f.flush()
            except OSError as e:
                err = e
            else:
                try:
                    os.fsync(self._f.fileno())
                except OSError as e:   # a file that cannot be synced (EINVAL) is still written
                    if e.errno not in (errno.EINVAL, errno.EOPNOTSUPP):
                        err = e
            try:
                self._f.close()
            except OSError as e:
                err = err or e
            self._closed = True
            self._ring.clear()
            if err is not None:   # count what the file holds: whole lines only
                self._recount_locked()
            self._flushed_count = self._count
        if err is not None:
            raise err

    def _recount_locked(self) -> None:
        count = pos = 0
        index = array("q")
        try:
            with open(self.path, "rb") as f:
                for line in f:
                    if not line.endswith(b"\n"):
                        break
                    if count % self.index_every == 0:
                        index.append(pos)
                    pos += len(line)
                    count += 1
        except OSError:
            pass
        self._count, self._pos, self._index = min(count, self._count), pos, index
