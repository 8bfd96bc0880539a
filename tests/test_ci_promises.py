"""The suite's CI rule (tests/conftest.py): a skip of a ``promise`` test fails under CI=true,
and stays a skip elsewhere; other skips are untouched."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

CASES = """
import pytest

@pytest.mark.promise
@pytest.mark.skipif(True, reason="no tmpfs here")
def test_marked_skipif():
    pass

@pytest.mark.promise
def test_marked_runtime_skip():
    pytest.skip("no SCHED_FIFO here")

def test_unmarked_skip():
    pytest.skip("optional extra missing")
"""


def run(folder: Path, ci: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:xdist", "-p", "no:cacheprovider",
         str(folder)],
        capture_output=True, text=True, timeout=120, env=env, cwd=folder,
    )  # fmt: skip


def test_a_promise_skip_fails_in_ci_only(tmp_path: Path) -> None:
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "test_cases.py").write_text(CASES)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")  # not the project's addopts
    here = run(tmp_path, None)
    assert here.returncode == 0 and "3 skipped" in here.stdout, here.stdout
    ci = run(tmp_path, "true")
    assert ci.returncode == 1, ci.stdout
    assert "1 skipped" in ci.stdout and "1 failed" in ci.stdout and "1 error" in ci.stdout
    assert ci.stdout.count("would hide a README promise") >= 2, ci.stdout
    assert "no tmpfs here" in ci.stdout and "no SCHED_FIFO here" in ci.stdout
