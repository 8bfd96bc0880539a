"""The actor process: the RT loop on the main thread, everything networked beside it.

Threads, SenseAct-style, so the control loop never waits on the network:

- main: `ActorLoop` (env step, policy inference on one torch thread, pacing);
- outbox: `ReliableOutbox` publishes chunks and resends until the replay server acks;
- weights: `WeightsFeeder` decodes Weights and builds the Agent, then offers it to the
  loop's `PolicySlot` (the loop swaps it in between cycles);
- stats: `Stats` (role "actor") about once a second, for `ppor status` and benchmarks;
- zenoh's own threads run the subscription callbacks (decode + enqueue only).

`sys.setswitchinterval` is lowered so that a background thread holding the GIL delays the
loop by at most about half a millisecond instead of Python's default 5 ms.

Stop (Control "stop", SIGINT, SIGTERM, `--max-steps`): the loop hands off its partial
chunk, the env is closed (the reacher stops the arm), the outbox waits up to `flush_s`
for outstanding acks, a last Stats goes out, and the process exits 0.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ppor.actor.loop import (
    ActorLoop,
    EnvPaced,
    LoopConfig,
    Pacer,
    PolicyHandle,
    PolicySlot,
)
from ppor.actor.outbox import ReliableOutbox
from ppor.clock import (
    REALTIME_SWITCH_INTERVAL_S,
    FastClock,
    RealtimeClock,
    set_realtime_priority,
)
from ppor.errors import PporError
from ppor.policy.networks import Agent
from ppor.protocol import keys
from ppor.protocol.messages import Control, Inbox, Received, Receiver, Weights
from ppor.protocol.node import Node
from ppor.protocol.run_folder import DEFAULT_RUN
from ppor.protocol.transport import Transport, TransportError

log = logging.getLogger("ppor.actor")

ROBOTS = ("sim", "ur5")
CLOCKS = ("realtime", "fast")
UR5_DT = 0.04
POOL_SIZE = 4  # agents the weights thread recycles (3 can be in use, see PolicySlot.in_use)


@dataclass
class ActorOptions:
    """Everything `ppor actor` takes (see `actor.commands` for the flags)."""

    robot: str = "sim"
    env: str = "ur5-sim"
    clock: str = "realtime"
    host: str | None = None
    port: int = 30003
    dashboard_port: int = 29999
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

    def resolved_id(self) -> str:
        return self.actor_id or f"{self.robot}-{os.getpid()}"


# --------------------------------------------------------------------------------------
# pieces


def open_transport(opts: ActorOptions, stop: threading.Event, what: str = "actor") -> Transport:
    """A zenoh session: a client of the hub by default, retried until the hub is up (or a
    stop); with `--listen` this process is the hub."""
    from ppor.protocol.node import open_transport as open_bus

    return open_bus(
        opts.listen,
        opts.connect,
        opts.zenoh_config,
        retry_s=None,
        every_s=opts.connect_retry_s,
        stop=stop,
        what=what,
    )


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
            opts.host, opts.port, opts.dashboard_port, seed=opts.seed, link_priority=link_rt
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


class WeightsFeeder:
    """Weights off the RT thread: receive, keep the newest, build the Agent, offer it.

    Until the first weights arrive it also asks `keys.weights_latest(run)` every
    `query_every_s`, so an actor that starts after the learner does not wait for the
    next publication. Latency is timed only for published weights (a stored reply's
    timestamp says when it was made, not when it was sent).
    """

    def __init__(
        self,
        transport: Transport,
        run: str,
        slot: PolicySlot,
        obs_dim: int,
        act_dim: int,
        stop: threading.Event,
        *,
        query_every_s: float = 2.0,
        priority: int = 0,
    ) -> None:
        self.transport, self.run, self.slot = transport, run, slot
        self.priority = priority
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.stop = stop
        self.query_every_s = query_every_s
        self.receiver: Receiver[Weights] = Receiver(Weights, run=run, logger=log)
        self.inbox: Inbox[Weights] = Inbox(self.receiver, maxsize=8)
        self.version = -1
        self.received = 0
        self.stale = 0
        self.unfit = 0
        self._pool: list[Agent] = []
        self._pool_arch: tuple = ()
        self._sub = transport.subscribe(keys.weights(run), self.inbox.on_sample)
        self._thread = threading.Thread(target=self._run, name="ppor-actor-weights", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self.priority:
            log.debug("weights thread: %s", set_realtime_priority(self.priority))
        next_query = 0.0
        while not self.stop.is_set():
            got = self.inbox.get(timeout=0.05)
            timed = True
            if got is not None:
                newer = self.inbox.latest()
                got = newer or got
            elif self.version < 0 and time.monotonic() >= next_query:
                next_query = time.monotonic() + self.query_every_s
                got, timed = self._query(), False
            if got is not None:
                try:
                    self._consider(got, timed)
                except Exception:
                    log.exception("weights v%d could not be loaded", got.msg.version)

    def _query(self) -> Received[Weights] | None:
        key = keys.weights_latest(self.run)
        try:
            payload = self.transport.get(key, timeout=1.0)
        except TransportError as e:
            log.debug("get %s: %s", key, e)
            return None
        return None if payload is None else self.receiver.receive(payload, key)

    def _consider(self, got: Received[Weights], timed: bool) -> None:
        w = got.msg
        self.received += 1
        if w.version <= self.version:
            self.stale += 1
            return
        if (w.obs_dim, w.act_dim) != (self.obs_dim, self.act_dim):
            self.unfit += 1
            log.error(
                "weights v%d are for obs %d / act %d; this env has %d / %d: ignored",
                w.version,
                w.obs_dim,
                w.act_dim,
                self.obs_dim,
                self.act_dim,
            )
            return
        agent = self._agent_with(w)
        iteration = w.meta.get("iteration", w.version)
        iteration = int(iteration) if isinstance(iteration, (int, float)) else w.version
        self.version = w.version
        self.slot.offer(PolicyHandle(agent, w.version, iteration, got.env.t_ns if timed else None))

    def _agent_with(self, w: Weights) -> Agent:
        """An Agent holding `w`: a pooled one the loop no longer uses, refilled in place
        (0.1 ms) rather than a new one (3 ms of GIL-holding init), once the pool is full."""
        from ppor.policy.weights import architecture_of, load_weights, weights_to_agent

        arch = architecture_of(w)
        if arch != self._pool_arch:
            self._pool, self._pool_arch = [], arch
        busy = self.slot.in_use()
        free = next((a for a in self._pool if all(a is not b for b in busy)), None)
        if free is None:
            agent = weights_to_agent(w)
            if len(self._pool) < POOL_SIZE:
                self._pool.append(agent)
            return agent
        load_weights(free, w)
        return free

    def stats(self) -> dict[str, int]:
        return {
            "weights_received": self.received,
            "weights_stale": self.stale,
            "weights_unfit": self.unfit,
        }

    def close(self) -> None:
        self._sub.close()
        self._thread.join(timeout=3.0)


def refusal_counts(receivers: dict[str, Receiver[Any]]) -> dict[str, int]:
    """`refused` in all, and `refused.<what>.<reason>` for each receiver's refusals."""
    out = {"refused": 0}
    for name, r in receivers.items():
        for reason, n in r.counts().items():
            if reason.startswith("refused."):
                out[f"refused.{name}.{reason[8:]}"] = n
            elif reason == "refused":
                out["refused"] += n
    return out


# --------------------------------------------------------------------------------------
# the process


class ActorProcess:
    """Wires env, loop, outbox, weights, stats and control; `run()` returns the exit code."""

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
        self.node: Node | None = None  # stats and liveliness; they go on while the outbox flushes
        self.loop: ActorLoop | None = None
        self.outbox: ReliableOutbox | None = None
        self.feeder: WeightsFeeder | None = None
        self.transport: Transport | None = None
        self.env: Any = None
        self.control: Receiver[Control] = Receiver(Control, run=opts.run, logger=log)
        self.started = time.monotonic()
        self.helper_priority = 0

    # signals and control ------------------------------------------------------------------
    def _on_signal(self, signum: int, frame: object) -> None:
        log.info("actor %s: %s, stopping", self.actor_id, signal.Signals(signum).name)
        self.request_stop()

    def request_stop(self) -> None:
        self.stop.set()

    def _on_control(self, key: str, payload: bytes) -> None:
        got = self.control.receive(payload, key)
        if got is None:
            return
        cmd = got.msg.command
        log.info("actor %s: control %r from %s", self.actor_id, cmd, got.env.sender)
        if cmd == "stop":
            self.request_stop()
        elif cmd == "pause" and self.loop is not None:
            self.loop.pause()
        elif cmd == "resume" and self.loop is not None:
            self.loop.resume()

    # stats --------------------------------------------------------------------------------
    def values(self) -> dict[str, float | int | str]:
        """Every number the actor reports (loop, outbox, weights, refusals)."""
        out: dict[str, float | int | str] = {"robot": self.opts.robot, "env": self.env_name}
        if self.loop is not None:
            out.update(self.loop.stats())
        if self.outbox is not None:
            out.update(self.outbox.stats())
        if self.feeder is not None:
            out.update(self.feeder.stats())
        receivers: dict[str, Receiver[Any]] = {"control": self.control}
        if self.feeder is not None:
            receivers["weights"] = self.feeder.receiver
        if self.outbox is not None:
            receivers["ack"] = self.outbox.acks.receiver
        out.update(refusal_counts(receivers))
        out["uptime_s"] = time.monotonic() - self.started
        return out

    @property
    def env_name(self) -> str:
        return "ur5" if self.opts.robot == "ur5" else self.opts.env

    def _stats(self) -> tuple[int, dict]:
        version = self.loop.policy.version if self.loop and self.loop.policy else -1
        return version, self.values()

    def _helper_priority(self) -> None:
        if self.helper_priority:
            set_realtime_priority(self.helper_priority)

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
        self.transport = open_transport(opts, self.stop)
        try:
            return self._run_connected()
        finally:
            self._shutdown()

    def _run_connected(self) -> int:
        opts, t = self.opts, self.transport
        assert t is not None
        self.node = Node(
            t,
            opts.run,
            "actor",
            self.actor_id,
            self._stats,
            period_s=opts.stats_s,
            on_thread_start=self._helper_priority,
        )
        t.subscribe(keys.control(opts.run, "actor", self.actor_id), self._on_control)
        self.env, pacer, dt = build_env(opts)
        obs_dim = int(self.env.observation_space.shape[0])
        act_dim = int(self.env.action_space.shape[0])
        slot = PolicySlot()
        paced = opts.robot == "ur5" or opts.clock == "realtime"  # never FIFO a busy loop
        rt = opts.rt_priority if paced else 0
        self.helper_priority = max(1, rt - 1) if rt else 0
        self.outbox = ReliableOutbox(
            t,
            opts.run,
            self.actor_id,
            capacity=opts.outbox_capacity,
            resend_s=opts.resend_s,
            priority=self.helper_priority,
        )
        self.feeder = WeightsFeeder(
            t, opts.run, slot, obs_dim, act_dim, self.stop, priority=self.helper_priority
        )
        base = time.time_ns() // 1000  # µs since the epoch: a restart never reuses a seq
        self.loop = ActorLoop(
            self.env,
            pacer,
            slot,
            self.outbox,
            actor_id=self.actor_id,
            config=LoopConfig(
                chunk_max=opts.chunk_max, lockstep_batch=opts.lockstep_batch, dt=dt, seed=opts.seed
            ),
            seq_base=base,
            episode_base=base,
            stop=self.stop,
        )
        log.info(
            "actor %s: waiting for weights on %s (rollouts to %s)",
            self.actor_id,
            keys.weights(opts.run),
            keys.rollouts(opts.run, self.actor_id),
        )
        log.info("actor %s: %s", self.actor_id, set_realtime_priority(rt))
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
        loop, outbox = self.loop, self.outbox
        if loop is not None and outbox is not None:
            deadline = time.monotonic() + self.opts.flush_s
            while loop.held and time.monotonic() < deadline:
                loop.flush_held()
                time.sleep(0.01)
            ok = outbox.flush(max(0.0, deadline - time.monotonic()))
            left = len(outbox) + len(loop.held)
            if ok and not loop.held:
                log.info("actor %s: every chunk acknowledged", self.actor_id)
            else:
                log.warning("actor %s: %d chunks not acknowledged at exit", self.actor_id, left)
        if self.node is not None:
            self.node.publish_stats()
            self.node.close()
        self._write_run_dir()
        if self.feeder is not None:
            self.feeder.close()
        if outbox is not None:
            outbox.close()
        if self.transport is not None:
            self.transport.close()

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
            doc["overrun_events_ns"] = self.loop.overrun_events()
        path = self.opts.run_dir / f"actor-{self.actor_id}.json"
        path.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")


def run_actor(opts: ActorOptions) -> int:
    """Build and run an actor process; the exit code."""
    return ActorProcess(opts).run()
