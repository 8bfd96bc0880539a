"""PPO's serial trainer (PPO and PPO with Replay): the shared loop (``learner.serial``) with
the replay buffer R and its recompute in this process (``learner.variants.Variant``).

It runs the same Agent, Variant and replay code as the service's learner and replay server.
"""

from __future__ import annotations

import time
from typing import Any

from ppor.envs.collector import Collector
from ppor.learner.checkpoint import buffer_from_state, buffer_to_state
from ppor.learner.presets import PPOConfig
from ppor.learner.serial import SerialTrainer
from ppor.learner.variants import Variant


class PPOTrainer(SerialTrainer):
    cfg: PPOConfig

    def _build(self, obs_dim: int, act_dim: int) -> None:
        """The agent, its learner (``variant``) and the collector that acts with it."""
        self.agent = self.cfg.build_agent(obs_dim, act_dim)
        self.variant = Variant(self.agent, self.cfg, self.spec.seed)
        self.collector = Collector(self.env, self.agent, self.spec.seed)

    def _learner_state(self) -> dict[str, Any]:
        return {
            "variant": self.variant.state_dict(),
            "buffer": buffer_to_state(self.variant.buffer),
        }

    def _load_learner_state(self, st: dict[str, Any]) -> None:
        self.variant.load_state_dict(st["variant"])
        buffer_from_state(self.variant.buffer, st["buffer"])

    def _next_chunk(self) -> int:
        """Transitions of the next iteration; 0 ends the run (a tail shorter than a
        minibatch is not collected)."""
        n = min(self.cfg.batch_size, self.spec.total_steps - self.collector.total_steps)
        return n if n >= self.cfg.minibatch_size else 0

    def _iterate(self, n: int) -> dict[str, float]:
        """Collect ``n`` transitions and learn from them; the iteration's statistics."""
        progress = self.cfg.schedule_progress(self.collector.total_steps, self.spec.total_steps)
        batch, _ = self.collector.collect(n, policy_version=self.iteration)
        t0 = time.perf_counter()
        stats = self.variant.iterate(batch, progress)
        self.learn_s += time.perf_counter() - t0
        return stats

    def gradient_steps(self) -> tuple[int, int]:
        """Gradient steps so far of the policy and of the value function."""
        policy, value = self.variant.updater.opt.steps
        return policy, value
