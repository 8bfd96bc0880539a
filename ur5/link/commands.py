"""CLI registration of the UR5 link: ``ppor ur5-emulator``.

Also runnable as ``python -m ppor.ur5.link.commands ur5-emulator ...``, which the benchmark
uses to put the emulator in its own process (its own GIL, as a real controller would be).
"""

from __future__ import annotations

import json
import sys

import typer

from ppor.errors import PporError


def ur5_emulator(
    host: str = typer.Option("127.0.0.1", "--host", help="Interface to listen on (loopback)."),
    port: int = typer.Option(30003, "--port", help="Realtime port (0: any free port)."),
    dashboard_port: int = typer.Option(29999, "--dashboard-port", help="Dashboard port (0: any)."),
    firmware: str = typer.Option(
        "3.5",
        "--firmware",
        help="3.0-3.1: 1044 B, 3.2-3.4: 1060, 3.5-3.9: 1108, 3.10-3.15 and 5.4-5.9: 1116, "
        "5.10+: 1196; 5.x streams at 500 Hz.",
    ),
    rtde_port: int = typer.Option(30004, "--rtde-port", help="RTDE port (0: any, -1: none)."),
    packet_extra: int = typer.Option(
        0, "--packet-extra", help="Zero bytes after the layout (a newer version's longer packet)."
    ),
    starve_limit: float = typer.Option(
        0.2, "--starve-limit", help="Protective stop after this long without commands while moving."
    ),
    joint_limits: str = typer.Option(
        "physical", "--joint-limits", help="physical (+-2 pi) or ur5-default (reacher joints)."
    ),
    seed: int | None = typer.Option(None, "--seed", help="Seed of the emulator's randomness."),
    fault: list[str] = typer.Option(
        [], "--fault", help="Scheduled fault KIND[:ARG]@SECONDS, e.g. stall:0.5@10 (repeatable)."
    ),
    duration: float | None = typer.Option(None, "--duration", help="Exit after this many s."),
    rt_priority: int = typer.Option(
        20, "--rt-priority", min=0, max=99, help="SCHED_FIFO priority of the state stream."
    ),
) -> None:
    """Serve a MuJoCo UR5 as a UR controller (realtime, RTDE and dashboard ports) until Ctrl-C.

    Faults can also be injected live: send `emulator drop|latency S|truncate|garbage|stall
    [S]|resume|pstop|estop|clear-estop|stats` lines to the dashboard port.
    """
    import logging

    from ppor.ur5.link.emulator import EmulatorConfig, UR5Emulator, parse_fault_spec, serve
    from ppor.ur5.link.versions import format_version

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"ur5-emulator: listening on {host}, not only loopback", file=sys.stderr)
    try:
        schedule = [parse_fault_spec(s) for s in fault]
        config = EmulatorConfig(
            host=host,
            port=port,
            dashboard_port=dashboard_port,
            firmware=firmware,
            starve_limit=starve_limit,
            limits=joint_limits,
            seed=seed,
            rt_priority=rt_priority,
            packet_extra=packet_extra,
            rtde_port=None if rtde_port < 0 else rtde_port,
        )
        emu = UR5Emulator(config)
    except (ValueError, OSError, PporError) as exc:
        raise PporError(f"ur5-emulator: {exc}") from exc
    emu.start()
    ready = {
        "realtime_port": emu.port,
        "dashboard_port": emu.dashboard_port,
        "rtde_port": emu.rtde_port,
        "firmware": format_version(emu.version),
        "packet_size": emu.packet_size,
        "stream_hz": round(1.0 / emu.period),
    }
    print(json.dumps(ready), flush=True)
    try:
        serve(emu, schedule, duration)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()


def register(app: typer.Typer) -> None:
    """Add ``ur5-emulator`` to ``app``."""
    app.command("ur5-emulator")(ur5_emulator)


if __name__ == "__main__":
    _app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

    @_app.callback()
    def _group() -> None:
        """Keep ``ur5-emulator`` a subcommand name, as under ``ppor``."""

    register(_app)
    _app()
