"""``ppor replay`` and ``ppor learner``: the two server-side processes as commands.

Both build their configuration the same way as ``ppor train`` (preset for the env and
variant, plus overrides), so a service run and a serial run of the same flags agree.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path

import typer

from ppor.actor.commands import with_run_actor_flags
from ppor.actor.options import changed_actor_flags
from ppor.errors import PporError
from ppor.learner.knobs import (
    is_replay_knob,
    knob_args,
    with_replay_knobs,
    with_train_knobs,
)
from ppor.protocol.run_folder import DEFAULT_RUN, claim_run_folder

RUN_HELP = "run id: the key space ppor/<run>/v1/..."
LISTEN_HELP = "zenoh endpoint to listen on (makes this process the hub)"
CONNECT_HELP = "zenoh endpoint of the hub (default tcp/127.0.0.1:7447)"
CONFIG_HELP = "zenoh json5 config file (routers, TLS, auth)"


def _setup_logging(run_dir: Path, role: str) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    logging.basicConfig(
        level=logging.INFO,
        format=f"%(asctime)s {role} %(levelname)s %(name)s: %(message)s",
        handlers=[logging.StreamHandler(), logging.FileHandler(run_dir / f"{role}.log")],
    )


def _stop_on_signals(stop) -> None:
    def handler(signum, frame):  # noqa: ARG001
        stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def _env_space(env: str) -> tuple[int, int, tuple[float, ...], tuple[float, ...]]:
    """(obs_dim, act_dim, action low, action high) of the env."""
    from ppor.envs.registry import make_env

    e = make_env(env, seed=0)
    space = e.action_space
    out = (
        e.observation_space.shape[0],
        space.shape[0],
        tuple(float(x) for x in space.low),
        tuple(float(x) for x in space.high),
    )
    e.close()
    return out


@with_replay_knobs
def replay(
    env: str = typer.Option("ur5-sim", help="env family, for the preset"),
    variant: str = typer.Option("replay", help="ppo, replay or sac (the learner's)"),
    preset: str | None = typer.Option(None, help="hyper-parameter preset"),
    batch_size: int | None = typer.Option(None, min=1, help="on-policy batch size"),
    buffer_size: int | None = typer.Option(
        None, min=1, help="replay capacity in transitions (sac: the FIFO's, default 1M)"
    ),
    run: str = typer.Option(DEFAULT_RUN, help=RUN_HELP),
    run_dir: Path = typer.Option(Path("runs/service"), help="where the durable log lives"),
    listen: list[str] = typer.Option([], help=LISTEN_HELP),
    connect: list[str] = typer.Option([], help=CONNECT_HELP),
    zenoh_config: str | None = typer.Option(None, help=CONFIG_HELP),
    fsync: bool = typer.Option(
        True, "--fsync/--no-fsync", help="fsync the log before every ack (--no-fsync: tests)"
    ),
    knobs: dict | None = None,
) -> None:
    """The replay server: durable chunk log, batches, recompute, importance resampling.

    It recomputes for the learner, so it takes the learner's recompute flags (``--gamma``,
    ``--lam``, ``--lambda-decay``, ...): give both processes the same ones."""
    from ppor.learner.families import build_train_config, family_of
    from ppor.protocol.chunk_log import check_log_writable
    from ppor.protocol.node import open_transport
    from ppor.replay.server import ReplayServer, ReplayServerConfig

    variant, _, cfg = build_train_config(
        env, variant, preset, dict(knobs or {}, batch_size=batch_size, buffer_size=buffer_size)
    )
    family = family_of(variant)
    server_cfg = ReplayServerConfig(family.replay_store(cfg), fsync=fsync)
    claim_run_folder(run_dir, run)
    _setup_logging(run_dir, "replay")
    check_log_writable(run_dir / "replay" / "chunks.log")  # before the network: fail fast
    transport = open_transport(listen, connect, zenoh_config, what="replay server")
    server = ReplayServer(transport, run, run_dir, server_cfg)
    _stop_on_signals(server._stop.set)
    logging.getLogger("ppor.replay").info(
        "replay server up (%s): batch %d, capacity %d, log %s",
        family.replay_summary(cfg),
        cfg.batch_size,
        cfg.buffer_size,
        server.log.path,
    )
    server.wait()
    server.close()
    transport.close()


@with_train_knobs
def learner(
    env: str = typer.Option("ur5-sim", help="env (for observation/action sizes and preset)"),
    variant: str = typer.Option("replay", help="ppo, replay or sac"),
    preset: str | None = typer.Option(None, help="hyper-parameter preset"),
    steps: int = typer.Option(150_000, min=1, help="stop after this many transitions"),
    seed: int = typer.Option(0, help="seed of networks and sampling"),
    max_policy_lag: int | None = typer.Option(
        None,
        min=0,
        help="iterations a row's weights may lag and the row still train on-policy "
        "(older rows go to the replay buffer only)",
    ),
    publish_every: int | None = typer.Option(
        None, min=1, help="sac: gradient steps between weights published (default 10)"
    ),
    resume: bool = typer.Option(False, help="continue from run-dir/learner.pt"),
    run: str = typer.Option(DEFAULT_RUN, help=RUN_HELP),
    run_dir: Path = typer.Option(Path("runs/service"), help="checkpoint folder"),
    listen: list[str] = typer.Option([], help=LISTEN_HELP),
    connect: list[str] = typer.Option([], help=CONNECT_HELP),
    zenoh_config: str | None = typer.Option(None, help=CONFIG_HELP),
    knobs: dict | None = None,
) -> None:
    """The learner: PPO's on-policy and off-policy stages from the replay server, or SAC's
    gradient steps on its uniform draws; weights out."""
    from ppor.learner.bus import CHECKPOINT, LearnerSetup
    from ppor.learner.checkpoint import load_checkpoint
    from ppor.learner.families import build_train_config, family_of
    from ppor.protocol.node import open_transport

    variant, preset_name, cfg = build_train_config(env, variant, preset, knobs)
    family = family_of(variant)
    family.check_options(max_policy_lag=max_policy_lag, publish_every=publish_every, lockstep=False)
    if resume and (run_dir / CHECKPOINT).exists():
        load_checkpoint(run_dir / CHECKPOINT)  # a damaged one fails here, at once
    claim_run_folder(run_dir, run)
    _setup_logging(run_dir, "learner")
    import torch

    torch.set_num_threads(1)
    obs_dim, act_dim, low, high = _env_space(env)
    transport = open_transport(listen, connect, zenoh_config, what="learner")
    setup = LearnerSetup(
        cfg, obs_dim, act_dim, low, high, steps, seed, run_dir, env=env, preset=preset_name,
        max_policy_lag=max_policy_lag, publish_every=publish_every,
    )  # fmt: skip
    proc = family.learner_process(transport, run, setup, resume)
    _stop_on_signals(proc.stop)
    worker = threading.Thread(target=proc.run_forever, name="learner", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.2)
    proc.close()
    transport.close()
    if proc.state not in ("done", "stopped"):
        raise PporError(f"learner ended in state {proc.state}")


@with_run_actor_flags
@with_train_knobs
def run(
    env: str = typer.Option("ur5-sim", help="ur5-sim (simulated UR5-2D), fetchreach-dense, ..."),
    variant: str = typer.Option("replay", help="ppo, replay or sac"),
    preset: str | None = typer.Option(None, help="hyper-parameter preset (default: the paper's)"),
    steps: int = typer.Option(150_000, min=1, help="transitions to learn from"),
    seed: int = typer.Option(0, help="seed"),
    clock: str = typer.Option("realtime", help="realtime (paced like the robot) or fast"),
    out: Path = typer.Option(Path("runs/main"), help="run folder (log, checkpoints, logs/)"),
    lockstep: bool = typer.Option(False, help="actor waits for each iteration's weights"),
    port: int = typer.Option(7447, help="loopback port of the Zenoh hub (a router)"),
    actors: int = typer.Option(
        1, min=1, help="simulated actors a0..a{N-1}, seeds seed..seed+N-1 (lockstep: B/N each)"
    ),
    status: bool = typer.Option(True, "--status/--no-status", help="live status console"),
    loop_core: str = typer.Option(
        "auto",
        help="the core the actors' loops keep to and everything else keeps off: auto "
        "(the last one, for one realtime actor), off, or a core number",
    ),
    zenoh_config: str | None = typer.Option(
        None,
        help="zenoh json5 config of every process of the run (TLS, auth); it says where the "
        "hub is, so give the hub's with --hub-config",
    ),
    hub_config: str | None = typer.Option(
        None, help="zenoh json5 config of the hub (a router: TLS listener, auth)"
    ),
    knobs: dict | None = None,
    actor_flags: dict | None = None,
) -> None:
    """The main job: replay server, learner and N actors as processes, with the live status.

    Every learner flag of ``ppor train`` applies (the preset's value stands where one is not
    given); the replay server gets the ones it needs (batches, capacity, recompute). The
    actor's flags marked "Each actor's" go to every actor, with the defaults of ``ppor
    actor``, and each actor records them in RUN/actor-<id>.json. The others are ppor run's
    own: it sets --actor-id, --seed, --run-dir, --run, --connect/--zenoh-config, --env,
    --clock, --lockstep-batch and --bus-cores per actor (from --actors, --seed, --out,
    --port, --zenoh-config, --env, --clock, --lockstep and --loop-core), and a real arm's
    flags (--robot ur5, --host, ...) have no meaning for its simulated actors."""
    from ppor.learner.families import build_train_config, family_of
    from ppor.service.run import ServicePlan, resolve_loop_core, run_service

    if clock not in ("realtime", "fast"):
        raise PporError(f"unknown clock {clock!r} (choose realtime or fast)")
    knobs = knobs or {}
    variant, _, cfg = build_train_config(env, variant, preset, knobs)  # refused here, first
    family_of(variant).check_options(max_policy_lag=None, publish_every=None, lockstep=lockstep)
    for path in (zenoh_config, hub_config):
        if path is not None and not Path(path).is_file():
            raise PporError(f"zenoh config {path} is not a file")
    plan = ServicePlan(
        env, variant, preset, steps, seed, clock, out, lockstep, port, actors=actors,
        loop_cpu=resolve_loop_core(loop_core, clock, actors),
        extra_learner=knob_args(knobs), extra_replay=knob_args(knobs, is_replay_knob),
        zenoh_config=zenoh_config, hub_config=hub_config,
        actor_flags=changed_actor_flags(actor_flags or {}),
    )  # fmt: skip
    if lockstep:
        plan.lockstep_batch(cfg.batch_size)  # refused here, before anything starts
    raise typer.Exit(run_service(plan, cfg.batch_size, show_status=status))


def register(app: typer.Typer) -> None:
    app.command(help="The main job: all processes on this machine, with the live status.")(run)
    app.command(help="The replay server: durable log, batches, recompute, resampling.")(replay)
    app.command(help="The learner: PPO, PPO with Replay or SAC, weights published over Zenoh.")(
        learner
    )
