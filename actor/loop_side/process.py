"""The actor's loop process: the RT loop on the main thread, everything networked in a child.

Two processes, so that nothing networked runs on the control loop's time (no GIL, no
scheduler slot shared with it):

- this one (``actor.loop_side``): `ActorLoop` (env step, policy inference on one torch
  thread, pacing), at SCHED_FIFO when paced; beside it only a stats thread
  (`stats_pump.StatsPump`, the loop's percentiles about once a second) and a thread that
  sleeps until the bus logs something (`bus_handle.BusProcess`);
- the bus process (``actor.bus_side``): the Zenoh session, liveliness and Stats (`Node`),
  weights (`WeightsFeeder`: decode, validate), control, and the rollouts
  (`ReliableOutbox`: encode, publish, acks, resends, the backpressure bound).

They share one block of memory, laid out with who writes what in ``actor.shared_memory``:
rollout rows loop -> bus through a ring (`rollouts.RingRollouts` here,
`bus_side.assembler.ChunkAssembler` there), weights bus -> loop through seqlocked
per-architecture segments (`shared_policy_slot.SharedPolicySlot` copies a new version into
a spare pooled Agent at a cycle boundary), stop and pause as words, and the loop's stats
record.

If the bus process dies, the loop goes on with the weights it has and says so in its log;
rows wait in the ring (and then the loop holds at an episode end as for a full outbox). If
this process dies, the bus sends what was complete and exits.

Stop (Control "stop", SIGINT, SIGTERM, `--max-steps`): the loop closes its partial chunk,
the env is closed (the reacher stops the arm), the bus sends every row left and waits up to
`flush_s` for outstanding acks, a last Stats goes out, and the process exits 0.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ppor.actor.loop_side.bus_handle import BusProcess, SharedStop, bus_cores
from ppor.actor.loop_side.loop import ActorLoop, LoopConfig
from ppor.actor.loop_side.pacing import EnvPaced, Pacer
from ppor.actor.loop_side.rollouts import RingRollouts
from ppor.actor.loop_side.shared_policy_slot import SharedPolicySlot
from ppor.actor.loop_side.stats_pump import StatsPump
from ppor.actor.options import ActorOptions
from ppor.actor.shared_memory import PAUSED, ROWS_MADE, ActorBlock
from ppor.clock import (
    REALTIME_SWITCH_INTERVAL_S,
    FastClock,
    GcPauses,
    RealtimeClock,
    freeze_heap,
    set_realtime_priority,
)
from ppor.errors import PporError
from ppor.protocol import keys
from ppor.ur5.sim.reacher import DT as REACHER_DT

__all__ = ["ActorOptions", "ActorProcess", "build_env", "run_actor"]

log = logging.getLogger("ppor.actor")


ROBOTS = ("sim", "ur5")
CLOCKS = ("realtime", "fast")
UR5_DT = REACHER_DT  # the UR5 reacher's period, simulated or on the real arm's link


def build_env(opts: ActorOptions) -> tuple[Any, Pacer, float]:
    """(env, pacer, nominal dt) for `--robot`, `--env` and `--clock`."""
    if opts.robot not in ROBOTS:
        raise PporError(f"unknown robot {opts.robot!r} (choose from {', '.join(ROBOTS)})")
    if opts.clock not in CLOCKS:
        raise PporError(f"unknown clock {opts.clock!r} (choose from {', '.join(CLOCKS)})")
    if opts.robot == "ur5":
        if not opts.host:
            raise PporError("--robot ur5 needs --host (the controller, or the emulator)")
        from ppor.ur5.link.env import make_ur5_link_env

        link_rt = opts.rt_priority + 1 if opts.rt_priority > 0 else 0  # a tick outranks a step
        env = make_ur5_link_env(
            opts.host,
            opts.port,
            opts.dashboard_port,
            seed=opts.seed,
            firmware=opts.firmware,
            link_priority=link_rt,
            link_options={"state": opts.state, "rtde_port": opts.rtde_port},
        )
        return env, EnvPaced(None), UR5_DT  # the controller's 125 Hz stream paces steps
    from ppor.envs.registry import make_env

    if opts.env == "ur5-sim":
        env = make_env("ur5-sim", opts.seed, clock=opts.clock)
        if opts.clock == "realtime":
            return env, EnvPaced(env.unwrapped.clock), UR5_DT  # the reacher paces itself
        return env, FastClock(), 0.0
    env = make_env(opts.env, opts.seed)
    if opts.clock == "fast":
        return env, FastClock(), 0.0
    dt = float(getattr(env.unwrapped, "dt", UR5_DT))
    return env, RealtimeClock(dt), dt


# --------------------------------------------------------------------------------------
# the process


class ActorProcess:
    """Wires env, loop, bus process, shared block and stats; `run()` returns the exit code."""

    def __init__(self, opts: ActorOptions) -> None:
        self.opts = opts
        try:
            self.actor_id = keys.check_id(opts.resolved_id(), "actor id")
            keys.check_id(opts.run, "run id")
        except ValueError as e:
            raise PporError(str(e)) from None
        if opts.lockstep_batch is not None and opts.lockstep_batch < 1:
            raise PporError("--lockstep-batch must be >= 1")
        self.stop = threading.Event()
        self.loop: ActorLoop | None = None
        self.env: Any = None
        self.block: ActorBlock | None = None
        self.bus: BusProcess | None = None
        self.slot: SharedPolicySlot | None = None
        self.rollouts: RingRollouts | None = None
        self.pump: StatsPump | None = None
        self.gc: GcPauses | None = None
        self.bus_values: dict[str, Any] = {}
        self.started = time.monotonic()
        self.helper_priority = 0

    # signals ------------------------------------------------------------------------------
    def _on_signal(self, signum: int, frame: object) -> None:
        log.info("actor %s: %s, stopping", self.actor_id, signal.Signals(signum).name)
        self.request_stop()

    def request_stop(self) -> None:
        self.stop.set()

    # stats --------------------------------------------------------------------------------
    def loop_values(self) -> dict[str, Any]:
        """The loop's numbers (computed on the stats thread, or at the end)."""
        out: dict[str, Any] = {}
        if self.loop is not None:
            out.update(self.loop.stats())
        if self.rollouts is not None:
            out.update(self.rollouts.stats())
        if self.slot is not None:
            out.update(self.slot.stats())
        if self.gc is not None:
            out.update(self.gc.stats())
        return out

    def values(self) -> dict[str, float | int | str]:
        """Every number the actor reports: the bus's last (outbox, weights, refusals) and
        the loop's own, fresh."""
        out: dict[str, Any] = {"robot": self.opts.robot, "env": self.env_name}
        out.update(self.bus_values)
        out.update(self.loop_values())
        if self.pump is not None and self.pump.runs:
            out["stats_thread_ms_max"] = self.pump.cpu_ns_max / 1e6
            out["stats_thread_ms_mean"] = self.pump.cpu_ns_total / self.pump.runs / 1e6
        if self.bus is not None and self.bus.died is not None:
            out["bus"] = f"died: {self.bus.died}"
        out["uptime_s"] = time.monotonic() - self.started
        return out

    @property
    def env_name(self) -> str:
        return "ur5" if self.opts.robot == "ur5" else self.opts.env

    # main ---------------------------------------------------------------------------------
    def run(self) -> int:
        """Run until stopped; 0 after a clean stop (PporError for a setup problem)."""
        opts = self.opts
        import torch

        torch.set_num_threads(1)
        sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._on_signal)
            signal.signal(signal.SIGTERM, self._on_signal)
        self._log_to_run_dir()
        log.info(
            "actor %s: run %r, robot %s, env %s", self.actor_id, opts.run, opts.robot, self.env_name
        )
        try:
            return self._run()
        finally:
            self._shutdown()

    def _run(self) -> int:
        opts = self.opts
        self.env, pacer, dt = build_env(opts)
        obs_dim = int(self.env.observation_space.shape[0])
        act_dim = int(self.env.action_space.shape[0])
        paced = opts.robot == "ur5" or opts.clock == "realtime"  # never FIFO a busy loop
        rt = opts.rt_priority if paced else 0
        self.helper_priority = max(1, rt - 1) if rt else 0
        self.block = block = ActorBlock.create(obs_dim, act_dim, opts.ring_rows)
        # Started before this thread goes SCHED_FIFO, so the bus does not inherit it.
        self.bus = BusProcess(
            opts, self.actor_id, block, self.started, priority=self.helper_priority
        ).start()
        self.bus.wait_ready(self.stop)
        log.info("actor %s: bus process %d connected", self.actor_id, self.bus.pid)
        base = time.time_ns() // 1000  # µs since the epoch: a restart never reuses a seq
        self.slot = SharedPolicySlot(block)
        made = block.loop[ROWS_MADE : ROWS_MADE + 1]  # the rows made, for a kill's audit
        self.rollouts = RingRollouts(block.ring, seq_base=base, made=made)
        self.loop = ActorLoop(
            self.env,
            pacer,
            self.slot,
            self.rollouts,
            actor_id=self.actor_id,
            config=LoopConfig(
                chunk_max=opts.chunk_max, lockstep_batch=opts.lockstep_batch, dt=dt, seed=opts.seed
            ),
            episode_base=base,
            stop=SharedStop(block, self.stop),
            paused=lambda: bool(block.bus[PAUSED]),
        )
        self.pump = StatsPump(
            block, self.loop_values, opts.stats_s, self.helper_priority, bus_cores(opts)
        )
        self.pump.start()
        log.info(
            "actor %s: waiting for weights on %s (rollouts to %s)",
            self.actor_id,
            keys.weights(opts.run),
            keys.rollouts(opts.run, self.actor_id),
        )
        log.info("actor %s: %s", self.actor_id, set_realtime_priority(rt))
        freeze_heap()
        self.gc = GcPauses().install()
        self.loop.run(opts.max_steps)
        self.stop.set()
        return 0

    def _shutdown(self) -> None:
        self.stop.set()
        if self.env is not None:
            try:
                self.env.close()  # the reacher stops the arm
            except Exception:
                log.exception("closing the env failed")
        loop, bus = self.loop, self.bus
        deadline = time.monotonic() + self.opts.flush_s
        if loop is not None and bus is not None:
            while loop.held and bus.alive and time.monotonic() < deadline:
                loop.flush_held()
                time.sleep(0.01)
            if self.pump is not None:
                self.pump.close()
                self.pump.publish()  # the final numbers, for the bus's last Stats
            answer = bus.finish(deadline)
            if answer is None:
                rows = len(loop.held) + (
                    self.block.ring.head - self.block.ring.tail if self.block is not None else 0
                )
                log.warning(
                    "actor %s: the bus process is gone; %d rows not sent at exit",
                    self.actor_id,
                    rows,
                )
            else:
                ok, unacked, rows, self.bus_values = answer
                if ok and not loop.held:
                    log.info("actor %s: every chunk acknowledged", self.actor_id)
                else:
                    log.warning(
                        "actor %s: %d chunks not acknowledged, %d rows not sent at exit",
                        self.actor_id,
                        unacked,
                        rows + len(loop.held),
                    )
        elif self.pump is not None:
            self.pump.close()
        self._write_run_dir()
        if bus is not None:
            bus.close()
        if self.slot is not None:
            self.slot.close()
        if self.block is not None:
            self.rollouts = None
            self.block.close()
        if self.gc is not None:
            self.gc.remove()

    # run folder ---------------------------------------------------------------------------
    def _log_to_run_dir(self) -> None:
        if self.opts.run_dir is None:
            return
        self.opts.run_dir.mkdir(parents=True, exist_ok=True)
        h = logging.FileHandler(self.opts.run_dir / f"actor-{self.actor_id}.log")
        h.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
        logging.getLogger("ppor").addHandler(h)

    def _write_run_dir(self) -> None:
        if self.opts.run_dir is None:
            return
        opts = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self.opts).items()}
        doc = {"actor_id": self.actor_id, "options": opts, "stats": self.values()}
        if self.loop is not None:  # for stall attribution by `ppor bench service`
            doc["overrun_events_ns"] = self.loop.telemetry.overrun_events()
            doc["overrun_phases_ns"] = self.loop.telemetry.overrun_phases()
        if self.gc is not None:
            doc["gc_pause_events_ns"] = self.gc.events()
        path = self.opts.run_dir / f"actor-{self.actor_id}.json"
        path.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")


def run_actor(opts: ActorOptions) -> int:
    """Build and run an actor process; the exit code."""
    return ActorProcess(opts).run()
