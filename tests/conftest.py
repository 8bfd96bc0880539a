"""Suite-wide rules: under ``CI=true`` a skip may not hide a promise.

A test marked ``promise`` checks what a README row promises, and the machine can make it
skip (no small tmpfs, no private network namespace, no SCHED_FIFO). On a user's machine
that skip is right; in CI it would let the row stand unchecked, so there it fails instead.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

PROMISE = "promise"


def in_ci() -> bool:
    """Whether the suite runs as CI (``.ci/run`` sets ``CI=true``)."""
    return os.environ.get("CI", "").lower() == "true"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{PROMISE}: checks a README promise; a skip fails under CI=true"
    )


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    outcome = yield
    report = outcome.get_result()
    if report.skipped and in_ci() and item.get_closest_marker(PROMISE) is not None:
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.outcome = "failed"
        report.longrepr = f"CI=true: this skip would hide a README promise: {reason}"
