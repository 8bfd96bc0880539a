"""The rows a SIGKILL of the actor takes with it, counted from the loop's own row count.

This test is the hub, the learner (it serves weights) and the replay server: it logs every
chunk it gets in a replay log of the server's format and acknowledges it. The actor runs
with ``--audit`` on the realtime clock (25 Hz, a chunk per 100-step episode) and is killed
mid-episode, so its partial chunk is in the ring: rows no outbox ever saw.
"""

from __future__ import annotations

import queue
import subprocess
import time
from pathlib import Path

import numpy as np
from test_actor_process import RUN, Hub, start_actor, wait_for

from ppor.actor.bus_side.loop_rows import last_record
from ppor.bench.chaos import audit_rows
from ppor.protocol import keys
from ppor.protocol.chunk_log import ChunkLog
from ppor.protocol.messages import RolloutAck, RolloutChunk, decode


def test_a_sigkill_mid_chunk_is_counted_from_the_loops_own_rows(
    endpoint: str, procs: list[subprocess.Popen[str]], tmp_path: Path
) -> None:
    hub = Hub(endpoint, "r1")
    store = ChunkLog(tmp_path / "replay" / "chunks.log", fsync=False)
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    hub.t.subscribe(keys.rollouts(RUN, "r1"), lambda _k, p: got.put(p))
    seqs: set[int] = set()

    def serve() -> None:  # the replay server: store once, ack every copy
        while not got.empty():
            payload = got.get()
            chunk = decode(payload, RolloutChunk, run=RUN).msg
            if chunk.chunk_seq not in seqs:
                store.append(payload)
                seqs.add(chunk.chunk_seq)
            ack = RolloutAck(actor_id="r1", seqs=np.array([chunk.chunk_seq], np.int64), through=-1)
            hub.t.publish(keys.acks(RUN, "r1"), hub.replay.encode(ack))

    try:
        served = hub.weights(1, 1)
        hub.t.queryable(keys.weights_latest(RUN), lambda _: served)
        p = start_actor(endpoint, "r1", "--clock", "realtime", "--audit", "--flush", "2",
                        "--run-dir", str(tmp_path))  # fmt: skip
        procs.append(p)

        def chunks(n: int) -> bool:
            serve()
            return len(seqs) >= n

        def mid_episode() -> bool:  # 10-60 rows into a 100-row episode (Stats lag <= 1 s)
            hub.poll()
            steps = int(hub.last_stats.values.get("steps", 0)) if hub.last_stats else 0
            return chunks(2) and steps >= 200 and 10 <= steps % 100 <= 60

        assert wait_for(mid_episode, 120), ("never mid-episode after two chunks", seqs)
        p.kill()  # SIGKILL of the loop's process; its bus sends what was complete and exits
        p.wait()
        audit = tmp_path / "audit"

        def final() -> bool:
            serve()
            logs = list(audit.glob("*.rows.log"))
            return len(logs) == 1 and (r := last_record(logs[0])) is not None and r.final

        assert wait_for(final, 30), "the bus wrote no final count"
        time.sleep(0.5)
        serve()
    finally:
        hub.close()
        store.close()

    rows = audit_rows(tmp_path, RUN)
    (s,) = rows["actor_sessions"]
    assert s["end"] == "orphaned" and s["made_exact"], s
    # the partial chunk: in the ring at the kill, never in the outbox, counted from the loop
    assert 0 < s["taken_by_kill"] < 100, s
    assert s["taken_by_kill_in_ring"] == s["taken_by_kill"] and s["handed_not_sent"] == 0, s
    assert s["reached_outbox"] >= 200 and s["acked"] == s["reached_outbox"], s
    assert s["made"] == (
        s["acked"] + s["stored_without_ack"] + s["lost_in_flight"] + s["taken_by_kill"]
    )
    assert rows["rows_made_by_loop"] == s["made"] > rows["rows_acked"]
    assert rows["rows_taken_by_kill"] == s["taken_by_kill"] and rows["acked_rows_lost"] == 0
    assert rows["actor_sessions_killed"] == 1 and rows["rows_reached_outbox_not_made"] == 0
