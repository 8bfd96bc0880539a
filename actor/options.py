"""What `ppor actor` takes, as one picklable dataclass: the actor and its bus process share it."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ppor.protocol.run_folder import DEFAULT_RUN

RING_ROWS = 16_384  # rows between the loop and its bus: 11 min at 25 Hz before the loop holds


@dataclass
class ActorOptions:
    """Everything `ppor actor` takes (see `actor.commands` for the flags)."""

    robot: str = "sim"
    env: str = "ur5-sim"
    clock: str = "realtime"
    host: str | None = None
    port: int = 30003
    dashboard_port: int = 29999
    state: str = "realtime"  # the UR link's state source: realtime (30003), rtde (30004), auto
    rtde_port: int = 30004
    firmware: str | None = None  # the controller's software, overriding what it reports
    run: str = DEFAULT_RUN
    actor_id: str | None = None  # default: "<robot>-<pid>"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    zenoh_config: str | None = None
    lockstep_batch: int | None = None
    seed: int = 0
    max_steps: int | None = None
    run_dir: Path | None = None
    chunk_max: int = 256
    outbox_capacity: int = 4096
    resend_s: float = 1.0
    flush_s: float = 5.0
    stats_s: float = 1.0
    connect_retry_s: float = 1.0
    rt_priority: int = 10  # SCHED_FIFO priority of the RT thread when paced; 0: off
    ring_rows: int = RING_ROWS
    audit: bool = False  # record made and acked chunks in run_dir/audit (bench chaos)

    def resolved_id(self) -> str:
        return self.actor_id or f"{self.robot}-{os.getpid()}"
