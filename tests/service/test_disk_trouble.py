"""The replay log on a failing disk: a file-size limit, a full filesystem, a read-only folder.

The server stops acknowledging, says why once, keeps every record it acknowledged whole,
and acknowledges again when the disk takes records; the actor keeps its unacknowledged
chunks meanwhile (up to the outbox capacity it reports) and resends them.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
from service_support import SMALL, StatsWatch, plan

from ppor.protocol.chunk_log import ChunkLog
from ppor.service.run import Service

_LIMITED_APPEND = textwrap.dedent(
    """
    import json, os, resource, sys
    from ppor.protocol.chunk_log import ChunkLog
    log = ChunkLog(sys.argv[1], fsync=True)
    for i in range(3):
        log.append(bytes([i]) * 1000)
    size = os.path.getsize(sys.argv[1])
    resource.setrlimit(resource.RLIMIT_FSIZE, (size + 500, resource.RLIM_INFINITY))
    errors = []
    for i in range(2):  # each would cross the limit halfway
        try:
            log.append(b"x" * 1000)
        except OSError as exc:
            errors.append(exc.errno)
    after_fail = os.path.getsize(sys.argv[1])
    resource.setrlimit(resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    log.append(b"y" * 1000)
    print(json.dumps({"size": size, "after_fail": after_fail, "errors": errors,
                      "records": log.records}))
    """
)


def test_a_failed_append_leaves_no_torn_record_and_the_next_one_follows(tmp_path) -> None:
    path = tmp_path / "chunks.log"
    # in a child: the file-size limit (EFBIG: Python ignores SIGXFSZ) must not reach pytest
    out = subprocess.run(
        [sys.executable, "-c", _LIMITED_APPEND, str(path)], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["errors"] == [27, 27]  # EFBIG, twice
    assert got["after_fail"] == got["size"]  # cut back to the last whole record
    log = ChunkLog(path, fsync=False)
    assert log.torn_bytes == 0 and log.records == got["records"] == 4
    assert [p[:1] for p in log.replay()] == [b"\x00", b"\x01", b"\x02", b"y"]
    log.close()


def _mount(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["mount", *args], capture_output=True, text=True)


@pytest.mark.slow
@pytest.mark.promise
def test_a_full_disk_stops_acks_once_loses_nothing_and_read_only_is_refused(tmp_path) -> None:
    p = plan(tmp_path, clock="fast", steps=10**6, batch_size=500, extra_learner=SMALL)
    where = p.out / "replay"
    where.mkdir(parents=True)
    mounted = _mount("-t", "tmpfs", "-o", "size=400k", "tmpfs", str(where))
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.strip()}")
    svc = None
    try:
        svc = Service(p, 500)
        watch = StatsWatch(svc)
        errors = lambda: watch.get("replay", "log_write_errors", 0) or 0  # noqa: E731
        watch.wait(lambda: errors() > 0, 90, "the replay log to fill its 400 kB")
        watch.wait(lambda: (watch.get("actor", "unacked", 0) or 0) > 5, 30, "unacked chunks")
        assert watch.get("replay", "disk_error") == "No space left on device"
        assert svc.procs["actor"].poll() is None and svc.procs["replay"].poll() is None
        capacity = watch.get("actor", "outbox_capacity")
        assert capacity == 4096 and watch.get("actor", "unacked") < capacity
        acked = watch.get("actor", "acked")
        records, end = ChunkLog.scan(where / "chunks.log")  # reading only: the server writes
        assert end == (where / "chunks.log").stat().st_size  # whole records, none torn
        assert records >= acked > 0

        assert _mount("-o", "remount,size=64m", str(where)).returncode == 0  # room again
        watch.wait(lambda: watch.get("replay", "disk_error") == "none", 30, "acks again")
        accepted = watch.get("replay", "chunks_accepted")
        watch.wait(lambda: watch.get("replay", "chunks_accepted") > accepted + 5, 30, "ingest")

        watch.close()
        codes = svc.stop_all()
        svc = None
        assert codes["actor"] == 0 and codes["replay"] == 0
        text = (p.out / "replay.log").read_text()
        # said once, not once per refused chunk
        assert text.count("cannot be written") == 1 and text.count("is written again") == 1
        final = json.loads((p.out / "actor-a0.json").read_text())["stats"]
        log = ChunkLog(where / "chunks.log", fsync=False)
        # every chunk the actor made was stored once: nothing lost, no duplicate
        assert final["unacked"] == 0 and log.torn_bytes == 0 and log.records == final["acked"]
        log.close()

        # a read-only folder (remounted once nothing holds the log open): the replay server
        # refuses to start, in one line, and the log it holds is intact
        assert _mount("-o", "remount,ro", str(where)).returncode == 0
        out = subprocess.run(
            [sys.executable, "-m", "ppor.cli", "replay", "--run", p.run, "--run-dir",
             str(p.out), "--connect", p.endpoint, "--no-fsync"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert out.returncode == 2, out.stderr
        lines = [x for x in out.stderr.splitlines() if x.strip()]
        assert "Traceback" not in out.stderr and "Read-only file system" in lines[-1]
        assert ChunkLog.scan(where / "chunks.log")[0] == final["acked"]
    finally:
        if svc is not None:
            svc.stop_all()
        _mount("-o", "remount,rw", str(where))
        subprocess.run(["umount", str(where)], capture_output=True)
