"""CLI registration of ``ppor status`` (the live console of a run) and ``ppor hub``."""

from __future__ import annotations

import typer

from ppor.protocol.run_folder import DEFAULT_RUN


def status(
    run: str = typer.Option(DEFAULT_RUN, "--run", help="Run id to attach to (ppor/<run>/v1)."),
    connect: list[str] = typer.Option(
        [], "--connect", help="Zenoh endpoint of the hub (default tcp/127.0.0.1:7447)."
    ),
    zenoh_config: str | None = typer.Option(
        None, "--zenoh-config", help="Zenoh config file (routers, TLS, auth)."
    ),
    once: float | None = typer.Option(
        None, "--once", min=0.0, help="Print one snapshot after this many seconds and exit."
    ),
) -> None:
    """Show every process of a run live: cycle times, returns, replay size, ESS, losses,
    weights versions and liveness (DEAD: token gone, SILENT: no stats for 5 s)."""
    from ppor.service.status import run_status

    code = run_status(run, list(connect), zenoh_config, once)
    if code:
        raise typer.Exit(code)


def hub(
    listen: list[str] = typer.Option(
        [], "--listen", help="Endpoint to listen on (default tcp/127.0.0.1:7447); repeatable."
    ),
    zenoh_config: str | None = typer.Option(
        None, "--zenoh-config", help="Zenoh config file (LAN endpoints, TLS, auth); mode router."
    ),
) -> None:
    """Run the Zenoh router every process of a run connects to, until Ctrl-C: the replay
    server, the learner and any number of actors then start and restart in any order."""
    from ppor.service.hub import run_hub

    raise typer.Exit(run_hub(listen, zenoh_config))


def register(app: typer.Typer) -> None:
    """Add ``ppor status`` and ``ppor hub`` to ``app``."""
    app.command(help="Live console of a run: every process's stats and liveness.")(status)
    app.command(help="The Zenoh router of a run (fleet): every process connects to it.")(hub)
