"""``ppor learner``: the learner process of the service.

It pulls on-policy batches from the replay server, runs the same on-policy stage as the
serial trainer, publishes the weights, waits until the server has recomputed the buffer with
them, runs the off-policy stage on minibatches it pulls from the server, and publishes again.
Every iteration ends with a checkpoint, so a killed learner resumes where it stopped.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppor.learner.bus import LearnerBus
from ppor.learner.checkpoint import (
    load_agent_state,
    load_checkpoint,
    refuse_config_change,
    save_checkpoint,
)
from ppor.learner.ppo import Minibatch, PPOUpdater
from ppor.learner.presets import PPOConfig
from ppor.learner.progress import SERVICE_FIELDS
from ppor.learner.variants import iterate, minibatch_from_rows
from ppor.policy.networks import Agent
from ppor.policy.weights import agent_to_weights
from ppor.protocol import keys
from ppor.protocol.messages import (
    BatchRequest,
    Message,
    OnPolicyBatch,
    Receiver,
    SampleReply,
    SampleRequest,
    new_request_id,
)
from ppor.protocol.transport import Transport
from ppor.replaymath.episodes import EpisodeReturns
from ppor.replaymath.recompute import recompute_to_meta
from ppor.replaymath.resampling import WeightStats
from ppor.replaymath.wire import batch_from_message

log = logging.getLogger("ppor.learner")

Query = Callable[[str, Message, float], bytes | None]  # key, request, timeout -> reply


class RemoteReplaySource:
    """The off-policy stage's MinibatchSource, served by the replay server.

    One request fetches a whole epoch's worth of draws of one kind (resampling is with
    replacement, so one draw of m·k rows is k draws of m), which keeps the round trips to
    two per epoch instead of two per minibatch.
    """

    def __init__(
        self,
        query: Query,
        run: str,
        agent: Agent,
        cfg: PPOConfig,
        rng: np.random.Generator,
        stopping: Callable[[], bool],
    ) -> None:
        self.query = query
        self.run = run
        self.agent = agent
        self.cfg = cfg
        self.rng = rng
        self.stopping = stopping
        self.version = -1
        self.rx = Receiver(SampleReply, run=run, name="sample reply")
        self._cache: dict[str, list[Minibatch]] = {"value": [], "policy": []}
        self._stats: dict[str, WeightStats] = {}
        self.wait_s = 0.0

    def prepare(self, version: int) -> None:
        """Wait until the server has recomputed R with weights ``version``."""
        self.version = version
        self._cache = {"value": [], "policy": []}
        self._fetch("value", self.cfg.minibatch_size)

    def _fetch(self, kind: str, size: int) -> None:
        per = self.cfg.minibatches_per_off_epoch
        t0 = time.monotonic()
        while not self.stopping():
            req = SampleRequest(
                request_id=new_request_id(),
                kind=kind,
                batch_size=size * per,
                weights_version=self.version,
                seed=int(self.rng.integers(2**31)),
            )
            raw = self.query(keys.sample(self.run), req, 5.0)
            got = None if raw is None else self.rx.receive(raw)
            if got is not None and got.msg.error is None:
                break
            time.sleep(0.005)  # server busy recomputing, or not up: ask again
        else:
            raise InterruptedError("learner stopping")
        self.wait_s += time.monotonic() - t0
        r = got.msg
        self._stats[kind] = WeightStats(r.ess, r.ess_frac, r.mean_weight)
        with torch.no_grad():
            obs_n = self.agent.normalizer(torch.from_numpy(np.array(r.obs)))
        rows = {
            "obs": obs_n,
            **{
                k: torch.from_numpy(np.array(getattr(r, k)))
                for k in ("action", "logp_old", "adv", "value_target", "value_old")
            },
        }
        self._cache[kind] = [
            minibatch_from_rows({k: v[i : i + size] for k, v in rows.items()})
            for i in range(0, size * per, size)
        ]

    def draw(self, kind: str, size: int) -> Minibatch:
        if not self._cache[kind]:
            self._fetch(kind, size)
        return self._cache[kind].pop(0)

    def weight_stats(self, kind: str) -> WeightStats:
        if kind not in self._stats:
            self._fetch(kind, self.cfg.minibatch_size)
        return self._stats[kind]


@dataclass(frozen=True)
class LearnerSpec:
    cfg: PPOConfig
    obs_dim: int
    act_dim: int
    total_steps: int
    seed: int
    run_dir: Path
    max_policy_lag: int | None = None  # iterations; older rows sit out the on-policy stage
    env: str = ""  # for config.json: what `ppor eval` rebuilds the env from
    preset: str = ""

    def to_dict(self, run: str) -> dict[str, Any]:
        """``config.json`` of a service run folder (``ppor train``'s keys where they apply)."""
        return {
            "kind": "service", "run": run, "env": self.env, "total_steps": self.total_steps,
            "seed": self.seed, "preset": self.preset, "max_policy_lag": self.max_policy_lag,
            "obs_dim": self.obs_dim, "act_dim": self.act_dim, "config": self.cfg.to_dict(),
        }  # fmt: skip


class LearnerProcess(LearnerBus):
    def __init__(
        self,
        transport: Transport,
        run: str,
        spec: LearnerSpec,
        resume: bool = False,
        process_id: str = "learner",
    ) -> None:
        self.spec = spec
        self.cfg = spec.cfg.validate()
        torch.manual_seed(spec.seed)
        self.agent = self.cfg.build_agent(spec.obs_dim, spec.act_dim)
        self.updater = PPOUpdater(self.agent, self.cfg)
        self.gen = torch.Generator().manual_seed(spec.seed)
        self.rng = np.random.default_rng(spec.seed + 1)
        self.version = 0
        self.iteration = 0
        self.last_batch = -1
        self.steps = 0
        self.state = "starting"
        self.last_stats: dict[str, float] = {}
        self.updates = 0
        self.episodes = EpisodeReturns()
        self.batch_rx = Receiver(OnPolicyBatch, run=run, name="batch")
        self.source = RemoteReplaySource(
            self.query, run, self.agent, self.cfg, self.rng, self.stopping
        )
        super().__init__(
            transport, run, spec.run_dir, spec.to_dict(run), resume, process_id, SERVICE_FIELDS
        )
        self.publish_weights(stage="final")

    # -- weights and checkpoints --------------------------------------------------------------
    def publish_weights(self, stage: str) -> None:
        # meta["iteration"] counts completed iterations: the weights after the on-policy
        # stage of iteration k still say k-1, so a lockstep actor waits for the final ones.
        w = agent_to_weights(
            self.agent,
            self.version,
            iteration=self.iteration,
            stage=stage,
            # What the replay server must recompute R with: this learner's settings.
            reward_scale=self.updater.reward_scale,
            recompute=recompute_to_meta(self.cfg.recompute),
        )
        self.publish_payload(self.node.encoder.encode(w))

    def _resume(self) -> None:
        st = load_checkpoint(self.ckpt)
        refuse_config_change(self.ckpt, st.get("config", {}), self.cfg.to_dict())
        load_agent_state(self.agent, st, self.ckpt)
        self.updater.load_state_dict(st["updater"])
        self.gen.set_state(st["gen"])
        self.rng.bit_generator.state = st["rng"]
        self.version, self.iteration = int(st["version"]), int(st["iteration"])
        self.last_batch, self.steps = int(st["last_batch"]), int(st["steps"])
        self.wall_offset = float(st.get("wall_s", 0.0))
        if "episodes" in st:
            self.episodes.load_state_dict(st["episodes"])
        log.info("resumed at iteration %d (weights v%d, batch %d)", *self._pos())

    def _pos(self) -> tuple[int, int, int]:
        return self.iteration, self.version, self.last_batch

    def save(self) -> None:
        save_checkpoint(
            self.ckpt,
            {
                "agent": self.agent.state_dict(),
                "updater": self.updater.state_dict(),
                "gen": self.gen.get_state(),
                "rng": self.rng.bit_generator.state,
                "version": self.version,
                "iteration": self.iteration,
                "last_batch": self.last_batch,
                "steps": self.steps,
                "wall_s": self.wall_s(),
                "episodes": self.episodes.state_dict(),
                "config": self.cfg.to_dict(),
            },
        )

    # -- loop ---------------------------------------------------------------------------------
    def next_batch(self, timeout: float = 0.5) -> OnPolicyBatch | None:
        req = BatchRequest(after=self.last_batch)
        raw = self.query(keys.batch_query(self.run), req, timeout)
        got = None if raw is None else self.batch_rx.receive(raw)
        return None if got is None else got.msg

    def iterate(self, msg: OnPolicyBatch) -> dict[str, Any]:
        batch = batch_from_message(msg)
        # versions per iteration: one per off-policy round's recompute, and the final one
        per_iteration = 1 + self.cfg.off_rounds if self.cfg.variant == "replay" else 1
        lag = row_policy_lag(self.version, batch.policy_version, per_iteration)
        # Rows acted by a policy more than max_policy_lag iterations old are in the replay
        # buffer already (the server keeps every row), but are not trained on as if they
        # were on-policy; the batch's other rows are.
        too_old = lag > self.spec.max_policy_lag if self.spec.max_policy_lag is not None else None
        young = None if too_old is None else ~too_old
        n_on = len(batch) if young is None else int(young.sum())
        skip_on = young is not None and n_on < self.cfg.minibatch_size

        rounds = 0

        def replay_ready() -> tuple[RemoteReplaySource, dict[str, float]]:
            nonlocal rounds
            # The server holds R: publish the weights of the stage before (the on-policy
            # stage, or the last off-policy round), and wait until the server has recomputed
            # R (the batch is in it already) with them.
            self.version += 1
            self.publish_weights(stage="on-policy" if rounds == 0 else "off-policy")
            rounds += 1
            self.state = "waiting for recompute"
            self.source.prepare(self.version)
            self.state = "off-policy"
            return self.source, {}

        self.state = "on-policy"
        before = max(0, msg.total_transitions - len(batch))
        progress = self.cfg.schedule_progress(before, self.spec.total_steps)
        stats: dict[str, Any] = iterate(
            self.updater,
            batch,
            self.cfg,
            self.gen,
            replay_ready,
            on_policy_rows=young,
            progress=progress,
        )
        stats.update(
            policy_lag=int(lag.max()),
            policy_lag_mean=float(lag.mean()),
            rows_too_old=0 if too_old is None else int(too_old.sum()),
            on_policy_skipped=int(skip_on),
            batch_digest=msg.rows_digest(),
            opt_steps=self.updater.opt.steps[0],
        )
        if not skip_on:
            self.updates += self.cfg.on_epochs * (n_on // self.cfg.minibatch_size)
        if self.cfg.variant == "replay":
            per_epoch = (
                self.cfg.minibatches_per_off_epoch + self.cfg.value_minibatches_per_off_epoch
            )
            self.updates += int(stats["off_epochs_run"]) * per_epoch
        self.iteration += 1
        self.version += 1
        self.publish_weights(stage="final")
        self.last_batch = msg.batch_id
        self.steps = msg.total_transitions
        done = np.asarray(msg.terminated) | np.asarray(msg.truncated)
        self.episodes.add(msg.actors, msg.actor_index, msg.episode_id, msg.reward, done)
        self.save()
        return stats

    def log_row(self, stats: dict[str, Any], iteration_s: float, rows: int) -> None:
        """One row per iteration in progress.csv and TensorBoard, like the serial trainer;
        success is not in the rollouts, so it stays empty."""
        self.progress.write(
            {
                **stats,
                "iteration": self.iteration, "steps": self.steps,
                "episodes": self.episodes.total, "mean_return_100": self.episodes.mean(),
                "iteration_s": iteration_s, "steps_per_s": rows / max(iteration_s, 1e-9),
                "wall_s": self.wall_s(), "version": self.version, "batch": self.last_batch,
            }
        )  # fmt: skip

    def run_forever(self) -> None:
        """Learn until ``total_steps`` transitions were consumed or a stop arrives."""
        log.info(
            "learner up on run %s: waiting for batch %d (%d transitions) from the replay server",
            self.run, self.last_batch + 1, self.cfg.batch_size,
        )  # fmt: skip
        while not self._stop.is_set() and self.steps < self.spec.total_steps:
            self.state = "waiting for batch"
            msg = self.next_batch()
            if msg is None:
                time.sleep(0.02)
                continue
            t0 = time.monotonic()
            try:
                stats = self.iterate(msg)
            except InterruptedError:
                break
            stats["iteration_s"] = time.monotonic() - t0
            self.log_row(stats, stats["iteration_s"], len(msg))
            self.last_stats = stats
            self.node.publish_stats()
            log.info(
                "iteration %d: %d transitions, kl %.4f, %.1fs",
                self.iteration,
                self.steps,
                stats.get("approx_kl", float("nan")),
                stats["iteration_s"],
            )
        self.state = "done" if self.steps >= self.spec.total_steps else "stopped"

    def _stats(self) -> tuple[int, dict]:
        elapsed = max(1e-9, time.monotonic() - self._t0)
        values = {
            "iteration": self.iteration,
            "steps": self.steps,
            "state": self.state,
            "weights_version": self.version,
            "updates_per_s": self.updates / elapsed,
            "sample_wait_s": self.source.wait_s,
            **{k: v for k, v in self.last_stats.items() if isinstance(v, (int, float))},
            **self.refusals(batch=self.batch_rx, sample=self.source.rx),
        }
        return self.version, values


def row_policy_lag(version: int, policy_version: np.ndarray, per_iteration: int) -> np.ndarray:
    """Per row, how many learner iterations older than ``version`` (the learner's newest
    weights) the weights that acted it are; ``per_iteration`` versions make an iteration.
    A row acted by weights this learner has not reached (published by an earlier session
    after its last checkpoint) counts as lag 0, not as negative."""
    diff = int(version) - np.asarray(policy_version, dtype=np.int64)
    return np.maximum(diff, 0) // per_iteration
