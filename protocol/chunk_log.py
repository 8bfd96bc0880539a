"""An append-only log of chunk payloads: the replay server's durable store of accepted
chunks, and the actors' audit of the chunks they made (``bench chaos``).

Each record is ``MAGIC | u32 length | u32 crc32 | payload`` where the payload is the chunk's
validated wire message exactly as received. A chunk is acknowledged only after its record is
written and fsynced, so an acknowledged transition survives a crash; replaying the log
through the same assembler rebuilds the same batches and buffer. A torn last record (a crash
mid-write) is cut off on open and reported.

A write that fails (a full disk, a file-size limit, an I/O error) raises ``OSError`` after the
file is cut back to its last whole record, so the log never holds a torn record in its middle
(which would make the next open cut every record after it) and the next append, once the
disk has room again, follows the last good one.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

from ppor.errors import PporError

log = logging.getLogger("ppor.protocol.chunk_log")

MAGIC = b"PPRC"
_HEAD = struct.Struct("<4sII")


class ChunkLog:
    def __init__(self, path: Path, fsync: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self.records = 0
        self.torn_bytes = self._check_tail()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self.size = os.fstat(self._fd).st_size  # the end of the last whole record

    @staticmethod
    def scan(path: Path) -> tuple[int, int]:
        """(whole records, the byte offset where they end), reading only: safe on a log that
        a server is writing, for an audit or a test."""
        records = good = 0
        if not Path(path).exists():
            return 0, 0
        with open(path, "rb") as fh:
            while True:
                head = fh.read(_HEAD.size)
                if len(head) < _HEAD.size:
                    break
                magic, n, crc = _HEAD.unpack(head)
                body = fh.read(n)
                if magic != MAGIC or len(body) < n or zlib.crc32(body) != crc:
                    break
                good = fh.tell()
                records += 1
        return records, good

    def _check_tail(self) -> int:
        """Count whole records; truncate a torn or corrupt tail. Returns bytes removed."""
        if not self.path.exists():
            return 0
        size = self.path.stat().st_size
        self.records, good = self.scan(self.path)
        if good < size:
            log.warning("replay log %s: cut %d bytes of a torn tail record", self.path, size - good)
            with open(self.path, "r+b") as fh:
                fh.truncate(good)
        return size - good

    def append(self, payload: bytes) -> None:
        """Durably append one record (returns after fsync when enabled); OSError, with the
        file cut back to its last whole record, when it cannot be written."""
        record = memoryview(_HEAD.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload)
        try:
            done = 0
            while done < len(record):
                done += os.write(self._fd, record[done:])
            if self.fsync:
                os.fsync(self._fd)
        except OSError:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self.size)
            raise
        self.size += len(record)
        self.records += 1

    def replay(self) -> Iterator[bytes]:
        """Every stored payload, oldest first."""
        with open(self.path, "rb") as fh:
            while True:
                head = fh.read(_HEAD.size)
                if len(head) < _HEAD.size:
                    return
                _, n, _ = _HEAD.unpack(head)
                yield fh.read(n)

    def close(self) -> None:
        os.close(self._fd)


def check_log_writable(path: Path) -> None:
    """PporError, in one line, when the log cannot be opened for appending (a read-only or
    unwritable folder): a server started there could never acknowledge a chunk."""
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        os.close(os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644))
    except OSError as exc:
        raise PporError(f"cannot open the replay log {path}: {exc.strerror or exc}") from None
