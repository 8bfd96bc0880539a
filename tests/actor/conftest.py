"""Fixtures of the actor tests that start real processes on a loopback Zenoh hub."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator

import pytest

from ppor.protocol.transport import free_port, loopback_endpoint


@pytest.fixture
def endpoint() -> str:
    """A free loopback endpoint for this test's hub."""
    return loopback_endpoint(free_port())


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    """Processes a test started; any still running at its end are killed."""
    started: list[subprocess.Popen[str]] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
            p.wait()
