"""The serial trainer for ``--variant sac``: SB3's SAC loop on ppor's collector and run folder.

Contract: the loop is SB3's ``OffPolicyAlgorithm.learn`` with one env: while fewer than
``learning_starts`` transitions have been collected the actions are uniform in the env's box;
after every ``train_freq`` transitions, once more than ``learning_starts`` are stored,
``gradient_steps`` updates run on uniform minibatches. An iteration is ``batch_size``
transitions: one progress row (the PPO columns where they mean the same thing, plus SAC's
own), one TensorBoard point and one checkpoint, which holds the networks, the target
critics, the temperature, the optimisers' moments, the replay's stored rows and every RNG.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ppor.envs.collector import Collector
from ppor.learner.sac.presets import SACConfig
from ppor.learner.sac.updater import SACLearner
from ppor.learner.serial import SerialTrainer
from ppor.policy.sac_networks import ActionScale, ScaledActor

SAC_FIELDS = ["alpha", "alpha_loss", "q_mean", "updates", "replay_size"]


class SACTrainer(SerialTrainer):
    EXTRA_FIELDS = SAC_FIELDS
    cfg: SACConfig

    def _build(self, obs_dim: int, act_dim: int) -> None:
        space = self.env.action_space
        self.agent = self.cfg.build_agent(obs_dim, act_dim)
        self.variant = SACLearner(self.agent, self.cfg, self.spec.seed)
        self.scale = ActionScale(space.low, space.high)
        self.actor = ScaledActor(self.agent, self.scale)
        self.collector = Collector(self.env, self.actor, self.spec.seed)

    def _learner_state(self) -> dict[str, Any]:
        return {"variant": self.variant.state_dict(), "buffer": self.variant.replay.state_dict()}

    def gradient_steps(self) -> tuple[int, int]:
        """Each gradient step trains the actor and both critics once."""
        n = self.variant.updater.updates
        return n, n

    def _load_learner_state(self, st: dict[str, Any]) -> None:
        self.variant.load_state_dict(st["variant"])
        buf = {k: v.numpy() if hasattr(v, "numpy") else v for k, v in st["buffer"].items()}
        self.variant.replay.load_state_dict(buf)

    def _next_chunk(self) -> int:
        return min(self.cfg.batch_size, self.spec.total_steps - self.collector.total_steps)

    def _iterate(self, n: int) -> dict[str, float]:
        cfg, c, learner = self.cfg, self.collector, self.variant
        for _ in range(n):
            self.actor.uniform = c.total_steps < cfg.learning_starts
            batch, _ = c.collect(1, policy_version=self.iteration)
            learner.replay.add(
                batch.obs,
                batch.next_obs,
                self.scale.from_env(batch.actions),
                batch.rewards,
                batch.terminated.astype(np.float32),
            )
            t = c.total_steps
            if t > cfg.learning_starts and t % cfg.train_freq == 0:
                t0 = time.perf_counter()
                learner.train(cfg.gradient_steps)
                self.learn_s += time.perf_counter() - t0
        stats = learner.updater.take_stats()
        stats.update(
            lr=cfg.lr,
            updates=float(learner.updater.updates),
            replay_size=float(len(learner.replay)),
        )
        return stats
