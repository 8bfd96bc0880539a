"""Shared helpers for the UR5 link tests: an emulator and a communicator on free ports."""

from __future__ import annotations

import contextlib
import socket
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

from ppor.clock import REALTIME_SWITCH_INTERVAL_S
from ppor.ur5.link.communicator import LinkConfig, UR5Communicator
from ppor.ur5.link.emulator import EmulatorConfig, UR5Emulator

TICK = 0.008


def free_port() -> int:
    """A loopback port nobody listens on (bound then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], bool], timeout: float, interval: float = 0.002) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


@contextlib.contextmanager
def emulator(**options: Any) -> Iterator[UR5Emulator]:
    options = {"rtde_port": 0, **options}
    emu = UR5Emulator(EmulatorConfig(port=0, dashboard_port=0, **options)).start()
    try:
        yield emu
    finally:
        emu.close()


@contextlib.contextmanager
def link(
    emu_options: dict[str, Any] | None = None, **link_options: Any
) -> Iterator[tuple[UR5Emulator, UR5Communicator]]:
    """A running emulator and a started communicator connected to it, under the switch
    interval of the actor that runs a communicator thread (the emulator's threads share this
    process's GIL; at Python's default 5 ms one of them can hold a fault's stopj past a tick).
    """
    switch = sys.getswitchinterval()
    sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    try:
        with emulator(**(emu_options or {})) as emu:
            options = {"port": emu.port, "dashboard_port": emu.dashboard_port, **link_options}
            config = LinkConfig(**options)
            comm = UR5Communicator(config).start(wait=2.0)
            try:
                yield emu, comm
            finally:
                comm.close()
    finally:
        sys.setswitchinterval(switch)


def fault_packet_time(emu: UR5Emulator, safety_mode: int, since: float) -> float:
    """When the emulator sent its first packet in ``safety_mode`` after ``since``."""
    for _, t, mode in emu.packets_sent():
        if t >= since and mode == safety_mode:
            return t
    raise AssertionError(f"no packet with safety mode {safety_mode} sent")
