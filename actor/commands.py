"""CLI registration of ``ppor actor`` (the real-time actor process of the service)."""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from ppor.errors import PporError
from ppor.protocol.run_folder import DEFAULT_RUN


def actor(
    robot: str = typer.Option("sim", "--robot", help="sim (MuJoCo) or ur5 (a real UR5/emulator)."),
    host: str | None = typer.Option(None, "--host", help="UR controller address (--robot ur5)."),
    port: int = typer.Option(30003, "--port", help="UR controller realtime port (--robot ur5)."),
    dashboard_port: int = typer.Option(
        29999, "--dashboard-port", help="UR dashboard port, for unlocking protective stops."
    ),
    state: str = typer.Option(
        "realtime", "--state", help="UR state source: realtime, rtde or auto (RTDE if there)."
    ),
    rtde_port: int = typer.Option(30004, "--rtde-port", help="UR controller RTDE port."),
    firmware: str | None = typer.Option(
        None, "--firmware", help="UR software, e.g. 3.15 or 5.12: overrides what it reports."
    ),
    env: str = typer.Option(
        "ur5-sim", "--env", help="ur5-sim, fetchreach, fetchreach-dense or gym:<id> (sim)."
    ),
    clock: str = typer.Option(
        "realtime", "--clock", help="realtime (paced to dt) or fast (as fast as possible)."
    ),
    run: str = typer.Option(DEFAULT_RUN, "--run", help="Run id: the key prefix ppor/<run>/v1."),
    actor_id: str | None = typer.Option(
        None, "--actor-id", help="Id of this actor (default <robot>-<pid>); unique per run."
    ),
    listen: list[str] = typer.Option(
        [], "--listen", help="Zenoh endpoint to listen on (makes this a peer hub); repeatable."
    ),
    connect: list[str] = typer.Option(
        [], "--connect", help="Zenoh endpoint to connect to (default tcp/127.0.0.1:7447)."
    ),
    zenoh_config: str | None = typer.Option(
        None, "--zenoh-config", help="Zenoh config file (routers, TLS, auth)."
    ),
    lockstep_batch: int | None = typer.Option(
        None, "--lockstep-batch", min=1, help="After every N steps wait for the learner."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the env and of action sampling."),
    max_steps: int | None = typer.Option(
        None, "--max-steps", min=1, help="Stop cleanly after this many transitions."
    ),
    run_dir: Path | None = typer.Option(
        None, "--run-dir", help="Write actor-<id>.log and .json (final stats) here."
    ),
    chunk_max: int = typer.Option(256, "--chunk-max", min=1, help="Most rows per chunk."),
    resend: float = typer.Option(1.0, "--resend", min=0.01, help="Resend unacked chunks after s."),
    flush: float = typer.Option(5.0, "--flush", min=0.0, help="At stop, wait s for acks."),
    rt_priority: int = typer.Option(
        10,
        "--rt-priority",
        min=0,
        max=99,
        help="SCHED_FIFO priority of the paced loop (needs CAP_SYS_NICE); 0: off.",
    ),  # fmt: skip
    audit: bool = typer.Option(
        False, "--audit", help="Record every chunk made and acked in RUN_DIR/audit (chaos)."
    ),
) -> None:
    """Run the real-time actor: act with the newest weights, stream rollouts to the replay
    server, publish cycle-time stats; Ctrl-C or a stop command stops the arm cleanly."""
    from ppor.actor.loop_side.process import ActorOptions, run_actor

    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    opts = ActorOptions(
        robot=robot,
        env=env,
        clock=clock,
        host=host,
        port=port,
        dashboard_port=dashboard_port,
        state=state,
        rtde_port=rtde_port,
        firmware=firmware,
        run=run,
        actor_id=actor_id,
        listen=list(listen),
        connect=list(connect),
        zenoh_config=zenoh_config,
        lockstep_batch=lockstep_batch,
        seed=seed,
        max_steps=max_steps,
        run_dir=run_dir,
        chunk_max=chunk_max,
        resend_s=resend,
        flush_s=flush,
        rt_priority=rt_priority,
        audit=audit,
    )
    if audit and run_dir is None:
        raise PporError("--audit writes into --run-dir: give one")
    check_link_flags(state, firmware)
    code = run_actor(opts)
    if code:
        raise typer.Exit(code)


def check_link_flags(state: str, firmware: str | None) -> None:
    """Refuse a bad ``--state`` or ``--firmware`` before anything connects (one line, exit 2).

    The version stays text here: the link keys it as a tuple, since 3.10 is no float 3.1."""
    from ppor.ur5.link.faults import STATE_SOURCES
    from ppor.ur5.link.versions import VersionError, parse_version

    if state not in STATE_SOURCES:
        raise PporError(f"--state {state!r}: choose from {', '.join(STATE_SOURCES)}")
    if firmware is not None:
        try:
            parse_version(firmware)
        except VersionError as exc:
            raise PporError(f"--firmware: {exc}") from None


def register(app: typer.Typer) -> None:
    """Add ``ppor actor`` to ``app``."""
    app.command(help="Run the real-time actor process (sim or a real UR5).")(actor)
