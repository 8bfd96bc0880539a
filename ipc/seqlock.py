"""A fixed-size record in shared memory that one writer updates and any reader copies,
neither ever waiting for the other.

Layout (all 8-byte words): ``newest`` (the number of the last complete record), then two
slots of ``[version, number, crc, payload x n]``. Record ``k`` goes to slot ``k % 2``, so a
write never touches the slot ``newest`` points at; a reader copying that slot is only
overtaken if two whole writes land during its copy.

Writing is a seqlock per slot: the version goes odd, the number, payload and a CRC-32 of
both are stored, the version goes even, then ``newest`` moves. A reader takes the slot
``newest`` names, copies it between two version reads, and keeps the copy only if the
version was even and unchanged and the CRC matches. The CRC is what makes this hold on
any CPU: Python has no memory fences, and on a weakly ordered core (ARM) a reader could
otherwise see the new version with part of the old payload. A failed copy is retried a few
times; then :meth:`SeqlockRecord.read` returns None and the caller keeps what it had. A
writer killed mid-write leaves its slot odd, and readers go on getting the other one.

One writer per record: a process with several writing threads serialises them itself.
The payload is float64 values, or with ``dtype=np.uint64`` raw 8-byte words (bit-exact:
packed float32 parameters, counters), copied and checked the same way.
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["SeqlockRecord"]

_HEAD = 3  # version, number, crc


class SeqlockRecord:
    """``n`` float64 values (or 8-byte words of ``dtype``) at ``offset`` in ``buf``; see the
    module docstring."""

    def __init__(
        self, buf: memoryview, offset: int, n: int, *, tries: int = 8, dtype: type = np.float64
    ) -> None:
        if offset % 8:
            raise ValueError("a seqlock record must be 8-byte aligned")
        if np.dtype(dtype).itemsize != 8:
            raise ValueError("a seqlock record holds 8-byte values")
        self.n = n
        self.tries = tries
        self.dtype = np.dtype(dtype)
        words = self.words(n)
        self._u: NDArray[np.uint64] = np.frombuffer(buf, np.uint64, words, offset)
        self._f: NDArray[Any] = np.frombuffer(buf, self.dtype, words, offset)
        self._slot = _HEAD + n
        self._written = int(self._u[0])  # a writer continues the numbering it finds

    @staticmethod
    def words(n: int) -> int:
        """8-byte words a record of ``n`` values takes."""
        return 1 + 2 * (_HEAD + n)

    @classmethod
    def nbytes(cls, n: int) -> int:
        return 8 * cls.words(n)

    @property
    def newest(self) -> int:
        """Number of the last complete record (0: none yet); one aligned load."""
        return int(self._u[0])

    def write(self, values: NDArray[Any]) -> int:
        """Publish ``values`` (length ``n``) as the next record; its number."""
        number = self._written + 1
        base = 1 + (number & 1) * self._slot
        u, f = self._u, self._f
        version = int(u[base])
        version += version & 1  # a writer killed mid-write leaves it odd
        u[base] = version + 1  # odd: being written
        u[base + 1] = number
        payload = f[base + _HEAD : base + _HEAD + self.n]
        payload[:] = values
        u[base + 2] = _crc(u[base + 1 : base + 2], payload)
        u[base] = version + 2  # even: complete
        u[0] = number
        self._written = number
        return number

    def read(self) -> tuple[int, NDArray[Any]] | None:
        """(number, a private copy of the values) of the newest record, or None."""
        u = self._u
        for _ in range(self.tries):
            newest = int(u[0])
            if newest == 0:
                return None
            base = 1 + (newest & 1) * self._slot
            before = int(u[base])
            if before & 1:
                continue  # the writer lapped this slot; look again
            copy = u[base + 1 : base + _HEAD + self.n].copy()
            if int(u[base]) != before:
                continue
            payload = copy[_HEAD - 1 :].view(self.dtype)
            if int(copy[1]) != _crc(copy[:1], payload):
                continue
            return int(copy[0]), payload
        return None


def _crc(number: NDArray[np.uint64], payload: NDArray[Any]) -> int:
    return zlib.crc32(payload, zlib.crc32(number))
