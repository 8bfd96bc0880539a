"""Every row, in order, from one writer to one reader through shared memory; neither waits.

Layout: a 128-byte header, then ``capacity`` rows of one numpy structured dtype. The header
holds the capacity and row size (checked on attach), ``head`` (rows written, moved only by
the writer) and ``tail`` (rows released, moved only by the reader), on cache lines of their
own. Row ``k`` (counting from 0, never wrapping) lives in slot ``k % capacity``.

Writing: the caller fills :attr:`RowRing.scratch` (one row, outside the ring), and
:meth:`RowRing.push` stamps it with its number ``k + 1`` and a CRC-32 of everything before
the CRC, copies it into its slot and then moves ``head``. It refuses (returns False) when
``head - tail == capacity``: a slot is reused only after the reader released it, so a row is
never overwritten, never lost. The caller keeps refused rows (:meth:`saved`) and pushes them
again later, in order.

Reading: :meth:`RowRing.read_new` copies the rows between its cursor and ``head`` out of the
ring, and keeps only the leading run whose number and CRC match; :meth:`release` then moves
``tail``. On x86 (stores become visible in program order) the check never fails; on a
weakly ordered CPU (ARM) a row can be seen before its bytes are, or a slot still holding the
previous lap's row: the number and CRC catch both, and the reader takes the row at its next
look. The reader releases rows only after it is done with its copy of them.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["RowRing", "Field"]

Field = tuple[str, Any, tuple[int, ...]]  # (name, dtype, shape); shape () for a scalar

_MAGIC = 0x31_67_6E_69_72_72_6F_70  # b"porring1", little-endian
_HEADER = 128
_HEAD_WORD = 8  # byte 64: a cache line of its own
_TAIL_WORD = 12  # byte 96


def row_dtype(fields: Sequence[Field]) -> np.dtype:
    """The ring's row: ``_n`` (the row's number), the fields, ``_crc`` last."""
    spec: list[tuple[Any, ...]] = [("_n", "<u8")]
    for name, dtype, shape in fields:
        if name.startswith("_"):
            raise ValueError(f"field names starting with '_' are the ring's own: {name!r}")
        spec.append((name, dtype, shape) if shape else (name, dtype))
    spec.append(("_crc", "<u4"))
    return np.dtype(spec, align=True)


class RowRing:
    """A ring of ``capacity`` rows of ``fields`` at ``offset`` in ``buf``; see the module
    docstring. ``create`` writes a fresh header (the owner does); otherwise it is checked."""

    def __init__(
        self,
        buf: memoryview,
        offset: int,
        capacity: int,
        fields: Sequence[Field],
        *,
        create: bool = False,
    ) -> None:
        if offset % 64:
            raise ValueError("a ring must be 64-byte aligned")
        if capacity < 1:
            raise ValueError("a ring needs at least one row")
        self.dtype = row_dtype(fields)
        self.capacity = capacity
        self._crc_at = self.dtype.fields["_crc"][1]
        self._words: NDArray[np.uint64] = np.frombuffer(buf, np.uint64, _HEADER // 8, offset)
        rows_at = offset + _HEADER
        self.rows: NDArray[Any] = np.frombuffer(buf, self.dtype, capacity, rows_at)
        self._raw: NDArray[np.uint8] = np.frombuffer(
            buf, np.uint8, capacity * self.dtype.itemsize, rows_at
        ).reshape(capacity, self.dtype.itemsize)
        w = self._words
        if create:
            w[:] = 0
            w[0], w[1], w[2] = _MAGIC, capacity, self.dtype.itemsize
        elif (int(w[0]), int(w[1]), int(w[2])) != (_MAGIC, capacity, self.dtype.itemsize):
            raise ValueError("this memory does not hold a ring of this capacity and row layout")
        self.scratch: NDArray[Any] = np.zeros(1, self.dtype)
        # the writer's hot path: views made once, the slot copied as bytes
        self._item = self.dtype.itemsize
        self._rows_mv = buf[rows_at : rows_at + capacity * self._item]
        self._scratch_mv = memoryview(self.scratch.view(np.uint8))
        self._scratch_body = self._scratch_mv[: self._crc_at]
        self._head = int(w[_HEAD_WORD])  # the writer's: it alone moves head
        self._tail_seen = int(w[_TAIL_WORD])
        self._cursor = int(w[_TAIL_WORD])  # the reader's: rows read (released or not)

    @classmethod
    def nbytes(cls, capacity: int, fields: Sequence[Field]) -> int:
        return _HEADER + capacity * row_dtype(fields).itemsize

    # ---- both sides
    @property
    def head(self) -> int:
        """Rows written so far."""
        return int(self._words[_HEAD_WORD])

    @property
    def tail(self) -> int:
        """Rows the reader has released."""
        return int(self._words[_TAIL_WORD])

    def room(self) -> int:
        """Rows the writer may push now."""
        return self.capacity - (self.head - self.tail)

    # ---- writer
    def push(self, row: NDArray[Any] | None = None) -> bool:
        """Publish :attr:`scratch` (or a ``row`` from :meth:`saved`); False, and nothing
        written, if the ring is full."""
        head = self._head
        if head - self._tail_seen >= self.capacity:
            self._tail_seen = int(self._words[_TAIL_WORD])
            if head - self._tail_seen >= self.capacity:
                return False
        if row is None:  # struct, not numpy: a third of the time, cold or warm
            body = self._scratch_mv
            struct.pack_into("<Q", body, 0, head + 1)
            struct.pack_into("<I", body, self._crc_at, zlib.crc32(self._scratch_body))
        else:
            row["_n"] = head + 1
            raw = row.view(np.uint8)
            row["_crc"] = zlib.crc32(raw[: self._crc_at])
            body = memoryview(raw)
        at = (head % self.capacity) * self._item
        self._rows_mv[at : at + self._item] = body
        self._head = head + 1
        self._words[_HEAD_WORD] = head + 1  # after the row: never seen half written
        return True

    def saved(self) -> NDArray[Any]:
        """A private copy of :attr:`scratch`, for pushing later when the ring was full."""
        return self.scratch.copy()

    # ---- reader
    def read_new(self, max_rows: int | None = None) -> NDArray[Any]:
        """Copies of the complete rows after the last read (in order; maybe none)."""
        start = self._cursor
        n = self.head - start
        if max_rows is not None:
            n = min(n, max_rows)
        if n <= 0:
            return np.zeros(0, self.dtype)
        i = start % self.capacity
        first = min(n, self.capacity - i)
        # Raw bytes, not a structured copy: numpy does not copy a row's padding bytes,
        # which the CRC covers.
        raw = np.concatenate([self._raw[i : i + first], self._raw[: n - first]])
        got = raw.view(self.dtype).reshape(n)
        numbers, crcs = got["_n"].tolist(), got["_crc"].tolist()
        good = 0
        for k in range(n):
            if numbers[k] != start + k + 1 or crcs[k] != zlib.crc32(raw[k, : self._crc_at]):
                break
            good += 1
        self._cursor = start + good
        return got[:good]

    def release(self, n: int) -> None:
        """Give the oldest ``n`` rows read back to the writer."""
        tail = int(self._words[_TAIL_WORD])
        if tail + n > self._cursor:
            raise ValueError(f"releasing {n} rows, only {self._cursor - tail} were read")
        self._words[_TAIL_WORD] = tail + n

    @property
    def unreleased(self) -> int:
        """Rows read but not yet released."""
        return self._cursor - self.tail
