"""The loop's own row count, kept in a file by the bus: what a SIGKILL of the actor takes.

The loop counts every row it makes in the block's ``ROWS_MADE`` word
(``actor.shared_memory``). The block does not outlive the actor's processes, so with
``--audit`` the bus appends that word, with where the rows are, to
``<id>-<bus pid>.rows.log`` beside `outbox.ChunkAudit`'s logs (same stem: one actor
session), in the chunk log's record format, not fsynced (as the audit's other logs):

- while it runs: a record whenever the word moved, at most every `RECORD_S`, from the bus's
  main loop (never the loop's time). Such a record is a lower bound on the rows made: it
  lags by the rows made since it was written, about `RECORD_S` at the loop's rate plus the
  bus's own scheduling delay (it is not real-time), so ``bench chaos`` reports it as
  "rows made ≥ N";
- one final record, after the bus has cut every complete chunk out of the ring and before it
  waits for acks: ``FINISH`` (the actor asked: its loop had stopped) or ``ORPHANED`` (the
  actor's process died: a SIGKILL) or ``GAVE_UP`` (no finish after SIGTERM). The loop has
  stopped or is dead by then, so the word is final and the record exact.

A record: the rows made (the word), the rows of the chunks handed to the outbox (the
assembler's count), the rows left in the ring (read or not, in no chunk the outbox took:
a partial chunk, or chunks a full outbox refused), and the reason (0 while running).
Rows made but neither handed nor in the ring were in the loop's own held list (a full ring).
"""

from __future__ import annotations

import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path

from ppor.protocol.chunk_log import ChunkLog

RECORD_S = 0.1  # the most often a running record is written
RUNNING, FINISH, ORPHANED, GAVE_UP = range(4)
REASONS = {RUNNING: "running", FINISH: "finish", ORPHANED: "orphaned", GAVE_UP: "gave_up"}
_RECORD = struct.Struct("<qqqB")


@dataclass(frozen=True)
class LoopRows:
    """One record (see the module docstring)."""

    made: int
    to_outbox: int
    in_ring: int
    reason: int

    @property
    def final(self) -> bool:
        return self.reason != RUNNING


class LoopRowsLog:
    """The bus's writer of ``<id>-<pid>.rows.log`` (see the module docstring)."""

    def __init__(self, folder: Path, actor_id: str) -> None:
        self.path = Path(folder) / f"{actor_id}-{os.getpid()}.rows.log"
        self._log = ChunkLog(self.path, fsync=False)
        self._last: tuple[int, int, int] | None = None
        self._due = 0.0

    def note(self, made: int, to_outbox: int, in_ring: int) -> None:
        """A running record, if the counts moved and `RECORD_S` has passed."""
        now = time.monotonic()
        if now < self._due or self._last == (made, to_outbox, in_ring):
            return
        self._due = now + RECORD_S
        self._write(LoopRows(made, to_outbox, in_ring, RUNNING))

    def final(self, made: int, to_outbox: int, in_ring: int, reason: int) -> None:
        self._write(LoopRows(made, to_outbox, in_ring, reason))

    def _write(self, r: LoopRows) -> None:
        self._last = (r.made, r.to_outbox, r.in_ring)
        self._log.append(_RECORD.pack(r.made, r.to_outbox, r.in_ring, r.reason))

    def close(self) -> None:
        self._log.close()


def last_record(path: Path) -> LoopRows | None:
    """The newest record of a rows log (None if it has none)."""
    log = ChunkLog(path, fsync=False)
    try:
        last = None
        for payload in log.replay():
            last = payload
    finally:
        log.close()
    return None if last is None else LoopRows(*_RECORD.unpack(last))
