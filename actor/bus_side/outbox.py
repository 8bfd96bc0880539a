"""At-least-once delivery of rollout chunks, on a thread of the bus process.

The bus's `ChunkAssembler` calls `put`, which only appends to a bounded queue (no I/O,
no waiting), so a full outbox is known at once and leaves the rows in the ring. The sender
thread encodes and publishes each chunk on `keys.rollouts(run, actor_id)` and keeps its
payload until a `RolloutAck` that covers its `chunk_seq` arrives; chunks unacked for
`resend_s` are published again, backing off (x2 per resend, at most `max_resend_s`) so a
replay server that is down is not flooded. Receivers de-duplicate by `chunk_seq`. The
capacity bounds the chunks queued plus those unacked, so a replay server that is down for
long makes `put` say "full" (the ring fills, and the loop then holds) instead of growing
memory without bound.
"""

from __future__ import annotations

import collections
import logging
import os
import struct
import threading
import time
from pathlib import Path

from ppor.protocol import keys
from ppor.protocol.chunk_log import ChunkLog
from ppor.protocol.codec import MessageError
from ppor.protocol.messages import Encoder, Inbox, Receiver, RolloutAck, RolloutChunk
from ppor.protocol.transport import Transport, TransportError

log = logging.getLogger("ppor.actor.outbox")


class ChunkAudit:
    """What one actor session made and had acknowledged, for ``ppor bench chaos`` to check
    against the replay server's log, row by row: ``<id>-<pid>.made.log`` holds every chunk's
    payload as first sent, ``<id>-<pid>.acked.log`` the chunk_seq of every ack, in the
    replay log's record format. Not fsynced: a killed actor's writes are in the kernel
    already, and only a host crash could lose them."""

    def __init__(self, folder: Path, actor_id: str) -> None:
        stem = Path(folder) / f"{actor_id}-{os.getpid()}"
        self._made = ChunkLog(stem.with_suffix(".made.log"), fsync=False)
        self._acked = ChunkLog(stem.with_suffix(".acked.log"), fsync=False)

    def made(self, payload: bytes) -> None:
        self._made.append(payload)

    def acked(self, seq: int) -> None:
        self._acked.append(_SEQ.pack(seq))

    def close(self) -> None:
        self._made.close()
        self._acked.close()


_SEQ = struct.Struct("<q")


class ReliableOutbox:
    """Publish chunks, resend until acked; `put` never blocks, on any thread."""

    def __init__(
        self,
        transport: Transport,
        run: str,
        actor_id: str,
        *,
        capacity: int = 4096,
        resend_s: float = 1.0,
        max_resend_s: float = 8.0,
        poll_s: float = 0.02,
        resend_batch: int = 64,
        audit: ChunkAudit | None = None,
    ) -> None:
        self.transport = transport
        self.run = run
        self.actor_id = actor_id
        self.capacity = capacity
        self.resend_s = resend_s
        self.max_resend_s = max_resend_s
        self.poll_s = poll_s
        self.resend_batch = resend_batch  # most resends per round, so acks keep flowing
        self.audit = audit
        self.key = keys.rollouts(run, actor_id)
        self.encoder = Encoder(run, f"actor/{actor_id}")
        self.acks: Inbox[RolloutAck] = Inbox(Receiver(RolloutAck, run=run, logger=log))
        self._queue: collections.deque[RolloutChunk] = collections.deque()
        # seq -> (payload, when to resend, current resend interval)
        self._unacked: dict[int, tuple[bytes, float, float]] = {}
        self._rows: dict[int, int] = {}  # seq -> rows, of the unacked chunks
        self._count = 0  # queued + unacked, the quantity bounded by capacity
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._idle = threading.Condition()
        self.sent = 0
        self.resent = 0
        self.acked = 0
        self.acked_rows = 0  # rows of the acked chunks: what a fleet bench checks stored
        self.refused_puts = 0
        self.encode_errors = 0
        self.publish_errors = 0
        self._ack_sub = transport.subscribe(keys.acks(run, actor_id), self.acks.on_sample)
        self._thread = threading.Thread(target=self._run, name="ppor-actor-outbox", daemon=True)
        self._thread.start()

    # ---- producer side ---------------------------------------------------------------------------
    def put(self, chunk: RolloutChunk) -> bool:
        """Queue a chunk for sending; False (nothing queued) when at capacity."""
        with self._lock:
            if self._count >= self.capacity:
                self.refused_puts += 1
                return False
            self._count += 1
            self._queue.append(chunk)
        self._wake.set()
        return True

    # ---- state -------------------------------------------------------------------------------
    def __len__(self) -> int:
        """Chunks queued or awaiting their ack."""
        return self._count

    @property
    def unacked(self) -> int:
        return len(self._unacked)

    def stats(self) -> dict[str, int]:
        return {
            "outbox_len": self._count,
            "unacked": len(self._unacked),
            "sent": self.sent,
            "resent": self.resent,
            "acked": self.acked,
            "acked_rows": self.acked_rows,
            "outbox_full": self.refused_puts,
            "outbox_capacity": self.capacity,  # the chunks it keeps while none are acked
            "encode_errors": self.encode_errors,
        }

    def flush(self, timeout: float) -> bool:
        """Wait until every chunk put so far is acked; False if some are not after `timeout`."""
        self._wake.set()
        with self._idle:
            return self._idle.wait_for(lambda: self._count == 0, timeout)

    def close(self) -> None:
        """Stop the sender thread (unacked chunks are dropped: flush first)."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)
        self._ack_sub.close()

    # ---- sender thread -----------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.poll_s)
            self._wake.clear()
            try:
                self._send_new()
                self._take_acks()
                self._resend_old()
            except Exception:  # keep delivering whatever one round did wrong
                log.exception("outbox round failed")

    def _publish(self, payload: bytes) -> bool:
        try:
            self.transport.publish(self.key, payload)
            return True
        except TransportError as e:
            self.publish_errors += 1
            log.warning("publishing a chunk failed (will resend): %s", e)
            return False

    def _send_new(self) -> None:
        while True:
            with self._lock:
                if not self._queue:
                    return
                chunk = self._queue.popleft()
            try:
                payload = self.encoder.encode(chunk)
            except MessageError as e:  # a bad row (e.g. NaN from the env): never deliverable
                self.encode_errors += 1
                log.error("chunk %d cannot be encoded, dropped: %s", chunk.chunk_seq, e)
                self._release(1)
                continue
            due = time.monotonic() + self.resend_s
            if self.audit is not None:
                self.audit.made(payload)
            self._unacked[chunk.chunk_seq] = (payload, due, self.resend_s)
            self._rows[chunk.chunk_seq] = len(chunk)
            self._publish(payload)
            self.sent += 1

    def _take_acks(self) -> None:
        done = 0
        for got in self.acks.drain():
            ack = got.msg
            if ack.actor_id != self.actor_id:
                continue
            acked = []
            if ack.through >= 0:
                for seq in [s for s in self._unacked if s <= ack.through]:
                    del self._unacked[seq]
                    acked.append(seq)
            for seq in ack.seqs.tolist():
                if self._unacked.pop(int(seq), None) is not None:
                    acked.append(int(seq))
            done += len(acked)
            for seq in acked:
                self.acked_rows += self._rows.pop(seq, 0)
            if self.audit is not None:
                for seq in acked:
                    self.audit.acked(seq)
        if done:
            self.acked += done
            self._release(done)

    def _resend_old(self) -> None:
        if not self._unacked:
            return
        now = time.monotonic()
        n = 0
        for seq, (payload, due, interval) in list(self._unacked.items()):
            if now < due:
                continue
            if n >= self.resend_batch:
                break
            if self._publish(payload):
                self.resent += 1
            wait = min(2.0 * interval, self.max_resend_s)
            self._unacked[seq] = (payload, now + wait, wait)
            n += 1

    def _release(self, n: int) -> None:
        with self._lock:
            self._count -= n
        with self._idle:
            self._idle.notify_all()
