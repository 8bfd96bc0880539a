"""A user's mistakes end in one line and exit code 2, never a traceback (issue 9).

Every case runs the real command line as a subprocess, on the dependency versions a fresh
install resolves (typer without click).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ppor.protocol.transport import free_port


def ppor(*args: str, timeout: float = 120, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ppor.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


def assert_one_line_error(done: subprocess.CompletedProcess, phrase: str) -> str:
    """Exit 2, no traceback, and the last stderr line is the error, naming ``phrase``."""
    assert done.returncode == 2, (done.returncode, done.stdout[-500:], done.stderr[-2000:])
    assert "Traceback" not in done.stderr and "Traceback" not in done.stdout, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert "error" in last and phrase in last, last
    return last


USAGE = [
    (["train", "--steps", "-5"], "--steps"),
    (["train", "--steps", "abc"], "--steps"),
    (["train", "--no-such-option"], "No such option"),
    (["no-such-command"], "No such command"),
    (["status", "--once", "-1"], "--once"),
    (["train", "--vf-clip", "abc"], "--vf-clip"),
    (["bench", "nosuch"], "No such command"),
    (["train", "--env", "nosuchenv", "--steps", "10"], "unknown env"),
]


@pytest.mark.parametrize(("args", "phrase"), USAGE)
def test_usage_errors_are_one_line_and_exit_2(args: list[str], phrase: str) -> None:
    done = ppor(*args)
    assert_one_line_error(done, phrase)
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr


def test_bare_ppor_prints_the_help_and_exits_0() -> None:
    done = ppor()
    assert done.returncode == 0 and "Usage" in done.stdout and "train" in done.stdout
    assert done.stderr.strip() == ""


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "run"
    done = ppor(
        "train", "--env", "ur5-sim", "--variant", "ppo", "--steps", "500", "--batch-size",
        "250", "--minibatch-size", "50", "--epochs", "1", "--out", str(out), "--quiet",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return out


def test_resume_errors_name_the_folder_and_the_saved_value(small_run: Path, tmp_path) -> None:
    last = assert_one_line_error(
        ppor("train", "--resume", "--out", str(small_run), "--env", "fetchreach-dense"),
        "conflicts",
    )
    assert str(small_run) in last and "env='ur5-sim'" in last
    assert_one_line_error(
        ppor("train", "--resume", "--out", str(small_run), "--epochs", "30"), "on_epochs=1"
    )
    assert_one_line_error(ppor("train", "--resume", "--out", str(tmp_path / "x")), "no config")
    # a damaged checkpoint in a copy of the run
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text((small_run / "config.json").read_text())
    (broken / "checkpoint.pt").write_bytes((small_run / "checkpoint.pt").read_bytes()[:200])
    last = assert_one_line_error(
        ppor("train", "--resume", "--out", str(broken)), "cannot read checkpoint"
    )
    assert str(broken / "checkpoint.pt") in last and "damaged" in last


def test_resume_of_a_copied_run_uses_the_given_folder(small_run: Path, tmp_path) -> None:
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in ("config.json", "checkpoint.pt", "progress.csv"):
        (copy / f).write_bytes((small_run / f).read_bytes())
    before = (small_run / "config.json").read_text()
    done = ppor("train", "--resume", "--out", str(copy), "--steps", "1000", "--quiet")
    assert done.returncode == 0, done.stderr
    assert (small_run / "config.json").read_text() == before  # the original is untouched
    saved = json.loads((copy / "config.json").read_text())
    assert saved["out"] == str(copy) and saved["total_steps"] == 1000
    assert len((copy / "progress.csv").read_text().splitlines()) == 1 + 4  # 2 + 2 iterations


def test_busy_port_bad_config_and_foreign_run_folder(tmp_path) -> None:
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    t0 = time.monotonic()
    last = assert_one_line_error(
        ppor("replay", "--listen", f"tcp/127.0.0.1:{port}", "--run-dir", str(tmp_path / "a")),
        "cannot listen",
    )
    assert f"127.0.0.1:{port}" in last and time.monotonic() - t0 < 30
    busy.close()
    assert_one_line_error(
        ppor("replay", "--zenoh-config", str(tmp_path / "none.json5"), "--run-dir", str(tmp_path)),
        "bad zenoh config",
    )
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "run.json").write_text('{"run": "r1"}\n')
    last = assert_one_line_error(
        ppor("replay", "--run", "r2", "--run-dir", str(tmp_path / "b")), "belongs to run 'r1'"
    )
    assert "--run r1" in last


def test_damaged_learner_checkpoint_fails_at_once(tmp_path) -> None:
    (tmp_path / "learner.pt").write_bytes(b"\x00garbage" * 10)
    t0 = time.monotonic()
    assert_one_line_error(
        ppor("learner", "--resume", "--run-dir", str(tmp_path)), "cannot read checkpoint"
    )
    assert time.monotonic() - t0 < 30  # before waiting for any hub


def test_unreachable_controller_is_one_line(tmp_path) -> None:
    port = free_port()
    hub = subprocess.Popen(
        [sys.executable, "-m", "ppor.cli", "replay", "--listen", f"tcp/127.0.0.1:{port}",
         "--run-dir", str(tmp_path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        closed = free_port()
        done = ppor(
            "actor", "--robot", "ur5", "--host", "127.0.0.1", "--port", str(closed),
            "--dashboard-port", str(free_port()), "--connect", f"tcp/127.0.0.1:{port}",
            "--max-steps", "5", timeout=90,
        )  # fmt: skip
        last = assert_one_line_error(done, "UR controller")
        assert f"127.0.0.1:{closed}" in last
    finally:
        hub.terminate()
        hub.wait(30)


def test_report_only_on_a_missing_folder(tmp_path) -> None:
    assert_one_line_error(
        ppor("experiment", "--report-only", "--out", str(tmp_path / "none")), "does not exist"
    )
    assert not (tmp_path / "none").exists()
