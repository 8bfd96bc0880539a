"""The realtime layout from the controller's own version (dashboard ``PolyscopeVersion``),
checked against the first packet; ``firmware`` overrides; the actor's --state/--firmware.

A dashboard that lies is a real DashboardServer on its own loopback port, beside a real
emulator: the link cannot tell it from a controller's."""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator

import pytest
from ur5_link_support import emulator, link

from ppor.actor.loop_side.process import build_env
from ppor.actor.options import ActorOptions
from ppor.ur5.link.communicator import LinkConfig, LinkError, UR5Communicator
from ppor.ur5.link.dashboard import DashboardServer
from ppor.ur5.link.versions import VersionError, parse_polyscope_reply


@contextlib.contextmanager
def dashboard(reply: str) -> Iterator[tuple[DashboardServer, list[str]]]:
    """A dashboard answering ``reply`` to PolyscopeVersion; yields it and the lines it got."""
    heard: list[str] = []

    def handle(text: str) -> str:
        heard.append(text)
        return reply if text.lower() == "polyscopeversion" else "ok"

    server = DashboardServer(handle, "127.0.0.1", 0).start()
    try:
        yield server, heard
    finally:
        server.close()


def test_polyscope_replies_are_read_as_tuples() -> None:
    assert parse_polyscope_reply("URSoftware 3.10.0.106 (Feb 10 2020)") == (3, 10, 0, 106)
    assert parse_polyscope_reply("URSoftware 3.1.18024") == (3, 1, 18024)
    assert parse_polyscope_reply("URSoftware 5.12.2.1101534 (Jul 14 2022)")[:2] == (5, 12)
    with pytest.raises(VersionError, match="names no version"):
        parse_polyscope_reply("could not understand: 'PolyscopeVersion'")


@pytest.mark.parametrize(("firmware", "size"), [("3.15", 1116), ("5.12", 1196)])
def test_the_dashboard_version_chooses_the_layout(firmware: str, size: int) -> None:
    with link({"firmware": firmware}) as (emu, comm):
        assert comm.controller_version == (*emu.version, 0, 0)
        assert comm.stats.packet_size == size


def test_a_newer_minor_versions_longer_packet_is_still_read() -> None:
    with link({"firmware": "5.12", "packet_extra": 40}) as (emu, comm):
        assert comm.controller_version is not None and comm.controller_version[:2] == (5, 12)
        assert comm.stats.packet_size == 1236


def test_a_version_that_does_not_match_the_packets_is_one_line_naming_both() -> None:
    with (
        emulator(firmware="3.5") as emu,
        dashboard("URSoftware 3.15.0.0 (Jan 01 2024)") as (fake, _),
    ):
        config = LinkConfig(port=emu.port, dashboard_port=fake.port, reconnect=False)
        with pytest.raises(LinkError) as err:
            UR5Communicator(config).start(wait=2.0)
    message = str(err.value)
    assert "\n" not in message
    assert "sends 1108-byte packets" in message
    assert "software 3.15.0.0, which streams 1116-byte packets" in message


def test_a_configured_firmware_overrides_the_dashboard() -> None:
    with (
        emulator(firmware="3.5") as emu,
        dashboard("URSoftware 3.15.0.0 (Jan 01 2024)") as (fake, heard),
    ):
        config = LinkConfig(port=emu.port, dashboard_port=fake.port, firmware="3.5")
        with UR5Communicator(config).start(wait=2.0) as comm:
            assert comm.stats.packet_size == 1108
        assert not any(line.lower() == "polyscopeversion" for line in heard)


def test_a_dashboard_that_cannot_tell_leaves_it_to_the_first_packet() -> None:
    with (
        emulator(firmware="3.15") as emu,
        dashboard("could not understand: 'PolyscopeVersion'") as (fake, heard),
    ):
        config = LinkConfig(port=emu.port, dashboard_port=fake.port)
        with UR5Communicator(config).start(wait=2.0) as comm:
            assert comm.stats.packet_size == 1116
            assert comm.controller_version is None
        assert any(line.lower() == "polyscopeversion" for line in heard)


def _ur5_options(emu: object, **extra: object) -> ActorOptions:
    return ActorOptions(
        robot="ur5",
        host="127.0.0.1",
        port=emu.port,  # type: ignore[attr-defined]
        dashboard_port=emu.dashboard_port,  # type: ignore[attr-defined]
        rtde_port=emu.rtde_port,  # type: ignore[attr-defined]
        rt_priority=0,
        **extra,  # type: ignore[arg-type]
    )


def test_the_actor_passes_state_and_firmware_to_the_link() -> None:
    with emulator(firmware="5.12") as emu:
        env, _, _ = build_env(_ur5_options(emu, state="rtde", firmware="5.12"))
        try:
            assert emu.rtde is not None and emu.rtde.streaming
            assert env.link.communicator.config.state == "rtde"
        finally:
            env.close()
        # RTDE's version against the configured one: only the RTDE path says it this way
        with pytest.raises(LinkError, match="runs software 5.12.0.0, but firmware 3.15 was"):
            build_env(_ur5_options(emu, state="rtde", firmware="3.15"))


@pytest.mark.parametrize(
    ("flags", "said"),
    [
        (["--state", "serial"], "--state 'serial': choose from realtime, rtde, auto"),
        (["--firmware", "5.x"], "--firmware: cannot read a UR software version from '5.x'"),
    ],
)
def test_the_actor_refuses_a_bad_state_or_firmware(flags: list[str], said: str) -> None:
    cmd = [sys.executable, "-m", "ppor.cli", "actor", "--robot", "ur5", "--host", "127.0.0.1"]
    done = subprocess.run(cmd + flags, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and said in lines[0], done.stderr
