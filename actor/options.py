"""What `ppor actor` takes, declared once: one picklable dataclass, whose fields are its flags.

Each field of `ActorOptions` is a setting of the actor, with its default; a field made with
`flag` is also a flag of ``ppor actor`` (``actor.commands`` builds the typer options from
these fields: name, type, default, help, bounds), and the others are settings only code
changes (tests, benchmarks). The loop's process and its bus process both get the same
instance. Where a default is not a plain constant, the help says where it comes from.

``ppor run`` takes the flags of `run_flag_fields` too and hands them to every actor it
starts; it sets `RUN_OWNED` itself, per actor or from its own flags, and `ARM_ONLY` has no
meaning for its simulated actors. `actor_argv` is the way back from an `ActorOptions` to
the command line that makes it.
"""

from __future__ import annotations

import os
from dataclasses import MISSING, Field, dataclass, field, fields
from pathlib import Path
from typing import Any

from ppor.protocol.run_folder import DEFAULT_RUN

RING_ROWS = 16_384  # rows between the loop and its bus: 11 min at 25 Hz before the loop holds
RT_PRIORITY = 10  # SCHED_FIFO priority of the paced loop: under the UR link's tick (+1)


@dataclass(frozen=True)
class Flag:
    """How one field of `ActorOptions` appears on the command line."""

    help: str
    name: str | None = None  # default: --field-with-dashes
    min: float | None = None
    max: float | None = None


def flag(default: Any, help: str, name: str | None = None, **bounds: float) -> Any:
    """A field of `ActorOptions` that is also a flag of ``ppor actor``."""
    meta = {"flag": Flag(help, name, bounds.get("min"), bounds.get("max"))}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class ActorOptions:
    """Everything the actor takes; the fields made with `flag` are its flags."""

    robot: str = flag("sim", "sim (MuJoCo) or ur5 (a real UR5/emulator).")
    host: str | None = flag(None, "UR controller address (--robot ur5).")
    port: int = flag(30003, "UR controller realtime port (--robot ur5).")
    dashboard_port: int = flag(29999, "UR dashboard port, for unlocking protective stops.")
    # the UR link's state source: realtime (30003), rtde (30004), auto
    state: str = flag("realtime", "UR state source: realtime, rtde or auto (RTDE if there).")
    rtde_port: int = flag(30004, "UR controller RTDE port.")
    # the controller's software, overriding what it reports
    firmware: str | None = flag(None, "UR software, e.g. 3.15 or 5.12: overrides what it reports.")
    env: str = flag("ur5-sim", "ur5-sim, fetchreach, fetchreach-dense or gym:<id> (sim).")
    clock: str = flag(
        "realtime",
        "realtime (paced to the env's dt: 40 ms for ur5-sim and the UR5) or fast (as fast as "
        "possible).",
    )
    run: str = flag(DEFAULT_RUN, "Run id: the key prefix ppor/<run>/v1.")
    actor_id: str | None = flag(None, "Id of this actor (default: <robot>-<pid>); unique per run.")
    listen: list[str] = flag([], "Zenoh endpoint to listen on (makes this a peer hub); repeatable.")
    connect: list[str] = flag(
        [], "Zenoh endpoint to connect to (default: the hub, tcp/127.0.0.1:7447)."
    )
    zenoh_config: str | None = flag(None, "Zenoh config file (routers, TLS, auth).")
    lockstep_batch: int | None = flag(None, "After every N steps wait for the learner.", min=1)
    seed: int = flag(0, "Seed of the env and of action sampling.")
    max_steps: int | None = flag(None, "Stop cleanly after this many transitions.", min=1)
    run_dir: Path | None = flag(None, "Write actor-<id>.log and .json (final stats) here.")
    chunk_max: int = flag(256, "Most rows per chunk.", min=1)
    resend_s: float = flag(1.0, "Resend unacked chunks after s.", "--resend", min=0.01)
    flush_s: float = flag(5.0, "At stop, wait s for acks.", "--flush", min=0.0)
    rt_priority: int = flag(
        RT_PRIORITY,
        "SCHED_FIFO priority of the paced loop (needs CAP_SYS_NICE); 0: off. The UR link's "
        "tick thread runs one above it.",
        min=0,
        max=99,
    )
    audit: bool = flag(False, "Record every chunk made and acked in RUN_DIR/audit (chaos).")
    bus_cores: str | None = flag(
        None,
        "Cores the bus process and the loop's helper threads keep to, e.g. 0-2 (with taskset "
        "-c 3 for the loop: off its core); default: the actor's own (its affinity).",
    )
    # settings without a flag
    outbox_capacity: int = 4096  # chunks queued or unacked before the ring fills
    stats_s: float = 1.0  # period of the Stats the bus publishes, and of the stats pump
    connect_retry_s: float = 1.0  # between two tries to reach the hub
    ring_rows: int = RING_ROWS

    def resolved_id(self) -> str:
        return self.actor_id or f"{self.robot}-{os.getpid()}"


# Set by ``ppor run`` for each actor it starts (id, seed, hub, run folder, its core split,
# lockstep share) or from its own flags of the same name (--env, --clock): not forwarded.
RUN_OWNED = frozenset(
    {"robot", "env", "clock", "run", "actor_id", "seed", "listen", "connect", "zenoh_config",
     "lockstep_batch", "run_dir", "bus_cores"}
)  # fmt: skip
# Only for a real arm (``--robot ur5``), never the main job's simulated actors.
ARM_ONLY = frozenset({"host", "port", "dashboard_port", "state", "rtde_port", "firmware"})


def flag_fields() -> list[Field]:
    """The fields of `ActorOptions` that are flags of ``ppor actor``, in declaration order."""
    return [f for f in fields(ActorOptions) if "flag" in f.metadata]


def run_flag_fields() -> list[Field]:
    """The actor's flags that ``ppor run`` takes and gives to each of its actors."""
    return [f for f in flag_fields() if f.name not in RUN_OWNED | ARM_ONLY]


def flag_name(f: Field) -> str:
    """The command-line spelling of a flagged field: ``--rt-priority``, ``--resend``."""
    spec: Flag = f.metadata["flag"]
    return spec.name or "--" + f.name.replace("_", "-")


def default_of(f: Field) -> Any:
    """A field's default value (a fresh list for a list field)."""
    return f.default_factory() if f.default is MISSING else f.default  # type: ignore[misc]


def changed_actor_flags(given: dict[str, Any]) -> dict[str, Any]:
    """Of the flags given (field -> value), the ones off their defaults."""
    defaults = {f.name: default_of(f) for f in flag_fields()}
    return {k: v for k, v in given.items() if v != defaults[k]}


def actor_argv(opts: ActorOptions) -> list[str]:
    """The ``ppor actor`` flags that make `opts`: each flagged field off its default, as a
    user would type it (a bool as ``--audit``/``--no-audit``, a list as a repeated flag)."""
    argv: list[str] = []
    for f in flag_fields():
        value = getattr(opts, f.name)
        if value == default_of(f):
            continue
        name = flag_name(f)
        if isinstance(value, bool):
            argv.append(name if value else "--no-" + name[2:])
        elif isinstance(value, list):
            for item in value:
                argv += [name, str(item)]
        elif value is None:
            raise ValueError(f"{name}: no flag unsets it to None")
        else:
            argv += [name, str(value)]
    return argv
