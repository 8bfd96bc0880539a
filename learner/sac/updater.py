"""The SAC gradient step, and the learner state around it (optimisers, replay, RNGs).

Contract: one ``SACUpdater.update`` is one gradient step of SB3's ``SAC.train`` with
``gradient_steps=1``, in the same order: the temperature used is α before this step's
temperature update; the critics step first, and the policy loss is taken through the
critics *after* their step; the Polyak update of the target critics comes last. What differs
is only how it is computed: twin critics in one batched module, gradients by
``torch.autograd.grad`` for exactly the tensors that are stepped (the policy loss never
computes critic weight gradients), the policy and temperature in one backward pass (the
temperature loss does not depend on the policy's parameters), and each network's parameters
in one flat buffer, so that its Adam step and the Polyak update are a handful of kernels.
The policy's noise comes from the updater's own torch generator, so a resumed run draws the
noise the uninterrupted one would have.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ppor.learner.optim import FlatAdam, flatten_parameters
from ppor.learner.sac.losses import (
    critic_loss,
    policy_loss,
    polyak_update,
    soft_bellman_target,
    temperature_loss,
)
from ppor.learner.sac.presets import SACConfig
from ppor.policy.sac_networks import SACAgent
from ppor.replaymath.uniform import TransitionBatch, UniformReplay

# The diagnostics one update accumulates, in this order (progress.csv names).
STAT_NAMES = ("value_loss", "policy_loss", "alpha_loss", "alpha", "entropy", "q_mean")


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


class SACUpdater:
    """Gradient steps on an agent's actor, critics and temperature."""

    def __init__(self, agent: SACAgent, cfg: SACConfig, seed: int) -> None:
        self.agent = agent
        self.cfg = cfg
        self.target_entropy = cfg.target_entropy_for(agent.act_dim)
        self.critic_params = list(agent.critic.parameters())
        self.actor_params = list(agent.actor.parameters())
        self.critic_flat = flatten_parameters(self.critic_params)
        self.target_flat = flatten_parameters(list(agent.critic_target.parameters()))
        self.critic_opt = FlatAdam(self.critic_flat, cfg.lr, eps=cfg.adam_eps)
        self.actor_opt = FlatAdam(flatten_parameters(self.actor_params), cfg.lr, eps=cfg.adam_eps)
        self.alpha_opt = FlatAdam(flatten_parameters([agent.log_alpha]), cfg.lr, eps=cfg.adam_eps)
        self.gen = torch.Generator().manual_seed(seed)
        self.updates = 0
        self._stat_sum = torch.zeros(len(STAT_NAMES))
        self._stat_n = 0

    def update(self, batch: TransitionBatch) -> None:
        """One gradient step on a minibatch of transitions (actions in [-1, 1])."""
        agent, cfg = self.agent, self.cfg
        obs, actions, next_obs = _t(batch.obs), _t(batch.actions), _t(batch.next_obs)
        rewards, terminated = _t(batch.rewards), _t(batch.terminated)
        noise = torch.randn((2, obs.shape[0], agent.act_dim), generator=self.gen)
        alpha = agent.log_alpha.detach().exp()

        a_pi, logp_pi = agent.actor.sample(obs, noise[0])
        with torch.inference_mode():
            a_next, logp_next = agent.actor.sample(next_obs, noise[1])
            next_q = agent.critic_target(next_obs, a_next)
            target = soft_bellman_target(rewards, terminated, next_q, logp_next, alpha, cfg.gamma)

        # Gradients by autograd.grad of exactly the tensors each step updates: nothing else
        # is computed or accumulated, so there is no zero_grad.
        q = agent.critic(obs, actions)
        loss_q = critic_loss(q, target)
        self.critic_opt.step(torch.autograd.grad(loss_q, self.critic_params))

        loss_pi = policy_loss(agent.critic(obs, a_pi), logp_pi, alpha)
        if cfg.alpha_auto:
            loss_alpha = temperature_loss(agent.log_alpha, logp_pi, self.target_entropy)
            grads = torch.autograd.grad(loss_pi + loss_alpha, [*self.actor_params, agent.log_alpha])
            self.actor_opt.step(grads[:-1])
            self.alpha_opt.step(grads[-1:])
        else:
            loss_alpha = torch.zeros(())
            self.actor_opt.step(torch.autograd.grad(loss_pi, self.actor_params))

        self.updates += 1
        if self.updates % cfg.target_update_interval == 0:
            polyak_update([self.target_flat], [self.critic_flat], cfg.tau)
        with torch.no_grad():
            self._stat_sum += torch.stack(
                [loss_q, loss_pi, loss_alpha, alpha, -logp_pi.mean(), q.mean()]
            )
        self._stat_n += 1

    def take_stats(self) -> dict[str, float]:
        """Means of the diagnostics since the last call (NaN before any update)."""
        n = self._stat_n
        values = (self._stat_sum / n).tolist() if n else [float("nan")] * len(STAT_NAMES)
        self._stat_sum.zero_()
        self._stat_n = 0
        return dict(zip(STAT_NAMES, values, strict=True))

    def state_dict(self) -> dict[str, Any]:
        return {
            "critic_opt": self.critic_opt.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "gen": self.gen.get_state(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("critic_opt", "actor_opt", "alpha_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.gen.set_state(state["gen"])
        self.updates = int(state["updates"])


class SACLearner:
    """The serial trainer's SAC: the uniform replay in this process and its sampler."""

    def __init__(self, agent: SACAgent, cfg: SACConfig, seed: int) -> None:
        self.agent = agent
        self.cfg = cfg
        self.replay = UniformReplay(cfg.buffer_size, agent.obs_dim, agent.act_dim)
        self.updater = SACUpdater(agent, cfg, seed)
        self.rng = np.random.default_rng(seed + 1)

    def train(self, gradient_steps: int) -> None:
        for _ in range(gradient_steps):
            self.updater.update(self.replay.sample(self.cfg.minibatch_size, self.rng))

    def state_dict(self) -> dict[str, Any]:
        return {"updater": self.updater.state_dict(), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.updater.load_state_dict(state["updater"])
        self.rng.bit_generator.state = state["rng"]
