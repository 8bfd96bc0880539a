"""``bench fleet``'s row accounting by row identities (``bench.chaos.audit_rows``): a lost
acknowledged chunk is seen even where another chunk, stored unacknowledged, makes the row
totals agree, and an actor without its final record is an error, never 0 rows lost."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ppor.actor.bus_side.outbox import ChunkAudit
from ppor.bench.fleet import row_accounting
from ppor.errors import PporError
from ppor.protocol.chunk_log import ChunkLog
from ppor.protocol.messages import Encoder, RolloutChunk

RUN = "fleet-rows"


def chunk(seq: int, t: int = 4) -> RolloutChunk:
    rng = np.random.default_rng(seq)
    return RolloutChunk(
        actor_id="a0", chunk_seq=seq, obs=rng.standard_normal((t, 3), dtype=np.float32),
        next_obs=rng.standard_normal((t, 3), dtype=np.float32),
        action=rng.standard_normal((t, 2), dtype=np.float32), reward=np.zeros(t, np.float32),
        terminated=np.zeros(t, bool), truncated=np.zeros(t, bool),
        logp_mu=np.zeros(t, np.float32), policy_version=np.zeros(t, np.int64),
        episode_id=np.full(t, seq, np.int64),
    )  # fmt: skip


def a_run(folder: Path, stored: list[int], steps: int = 12) -> None:
    """Actor a0 made chunks 0-2 of 4 rows and had 0 and 1 acknowledged; the server's log
    holds ``stored``."""
    enc = Encoder(RUN, "actor/a0")
    payloads = [enc.encode(chunk(s)) for s in range(3)]
    (folder / "audit").mkdir(parents=True)
    audit = ChunkAudit(folder / "audit", "a0")
    for p in payloads:
        audit.made(p)
    audit.acked(0)
    audit.acked(1)
    audit.close()
    (folder / "replay").mkdir()
    log = ChunkLog(folder / "replay" / "chunks.log", fsync=False)
    for s in stored:
        log.append(payloads[s])
    log.close()
    stats = {"steps": steps, "acked_rows": 8, "wall_s": 1.0}
    (folder / "actor-a0.json").write_text(json.dumps({"stats": stats}))


def test_every_acknowledged_row_stored_once_is_0_lost(tmp_path: Path) -> None:
    a_run(tmp_path, [0, 1, 2])
    got = row_accounting(tmp_path, RUN, ["a0"])
    assert (got["rows_lost"], got["rows_duplicated"], got["rows_stored"]) == (0, 0, 12)
    assert got["rows_acked"] == 8 and got["rows_unacked_at_exit"] == 4


def test_a_lost_acked_chunk_is_lost_though_the_totals_agree(tmp_path: Path) -> None:
    # chunk 1 (acknowledged) lost, chunk 2 (never acknowledged) stored, chunk 0 twice: 8
    # rows acked, 8 distinct rows stored; by totals nothing was lost
    a_run(tmp_path, [0, 2, 0])
    got = row_accounting(tmp_path, RUN, ["a0"])
    assert got["rows_lost"] == 4 and got["rows_duplicated"] == 4
    assert got["by_actor"]["a0"]["stored_rows"] == got["by_actor"]["a0"]["acked_rows"] == 8


def test_an_actor_without_its_final_record_is_an_error(tmp_path: Path) -> None:
    a_run(tmp_path, [0, 1, 2])
    (tmp_path / "actor-a0.json").unlink()
    with pytest.raises(PporError, match="actor a0 left no final record"):
        row_accounting(tmp_path, RUN, ["a0"])
