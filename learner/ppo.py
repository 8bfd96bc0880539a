"""PPO losses and the minibatch step, shared by the on- and off-policy stages.

The step keeps diagnostics as tensors and reads them out once per stage: a ``.item()`` per
minibatch would cost more than the tiny networks' forward pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ppor.learner.optim import GroupAdam
from ppor.learner.presets import PPOConfig
from ppor.learner.return_normalizer import ReturnNormalizer
from ppor.policy.networks import Agent
from ppor.replaymath.buffer import Batch


def normalize_advantages(adv: torch.Tensor) -> torch.Tensor:
    """Per-minibatch advantage normalisation (baselines)."""
    if adv.numel() < 2:
        return adv - adv.mean()
    return (adv - adv.mean()) / (adv.std() + 1e-8)


def clipped_surrogate(
    logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, clip: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PPO-clip loss −E[min(r·A, clip(r, 1±ε)·A)], with approx KL and the clip fraction.

    approx_kl is the low-variance estimator E[(r − 1) − log r] of KL(π_old ‖ π).
    """
    log_ratio = logp - logp_old
    ratio = torch.exp(log_ratio)
    unclipped = ratio * adv
    clipped = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * adv
    loss = -torch.minimum(unclipped, clipped).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_frac = ((ratio - 1.0).abs() > clip).float().mean()
    return loss, approx_kl, clip_frac


def clipped_value_loss(
    v: torch.Tensor, v_old: torch.Tensor, target: torch.Tensor, clip: float | None
) -> torch.Tensor:
    """0.5·E[max((V − R)², (V_old + clip(V − V_old, ±c) − R)²)] (baselines value clipping)."""
    err = (v - target).square()
    if clip is None:
        return 0.5 * err.mean()
    v_clipped = v_old + torch.clamp(v - v_old, -clip, clip)
    return 0.5 * torch.maximum(err, (v_clipped - target).square()).mean()


@dataclass
class Minibatch:
    """Tensors of one minibatch; ``obs_n`` is already normalised."""

    obs_n: torch.Tensor
    actions: torch.Tensor
    logp_old: torch.Tensor
    adv: torch.Tensor
    value_target: torch.Tensor
    value_old: torch.Tensor


class StatAccumulator:
    """Collects named scalar tensors over steps; averaged and converted to floats once."""

    def __init__(self) -> None:
        self._values: dict[str, list[torch.Tensor]] = {}

    def add(self, name: str, value: torch.Tensor) -> None:
        self._values.setdefault(name, []).append(value.detach())

    def merge(self, other: StatAccumulator) -> None:
        for k, v in other._values.items():
            self._values.setdefault(k, []).extend(v)

    def means(self, prefix: str = "") -> dict[str, float]:
        return {prefix + k: float(torch.stack(v).mean()) for k, v in self._values.items()}


class PPOUpdater:
    """Optimises the agent: Adam, with the gradient norm clipped per network.

    The off-policy stage's value and policy steps each touch one network; the optimiser
    keeps a step count per network so the other one, and its moments, stay untouched, as
    with two separate optimisers. It also owns what the learner, and only the learner,
    adapts from the data: the reward scale and the learning-rate schedule.
    """

    def __init__(self, agent: Agent, cfg: PPOConfig) -> None:
        self.agent = agent
        self.cfg = cfg
        self.pi_params = list(agent.pi.parameters())
        self.v_params = list(agent.v.parameters())
        self.opt = GroupAdam([self.pi_params, self.v_params], lr=cfg.lr, eps=cfg.adam_eps)
        self.returns = ReturnNormalizer(cfg.gamma)

    def observe(self, batch: Batch, progress: float) -> None:
        """Take in a new batch before learning from it: normalisers, and the learning rate
        for ``progress`` (the fraction of the run's transitions collected before it)."""
        if self.cfg.obs_norm:
            self.agent.normalizer.update(batch.obs)
        if self.cfg.reward_scale:
            self.returns.update(batch.rewards, batch.seg_end)
        if self.cfg.lr_schedule == "linear":
            self.opt.lr = self.cfg.lr * max(0.0, 1.0 - float(progress))

    @property
    def reward_scale(self) -> float:
        """What rewards are multiplied by before returns and values are computed."""
        return self.returns.scale if self.cfg.reward_scale else 1.0

    def step(
        self,
        mb: Minibatch,
        stats: StatAccumulator,
        policy: bool = True,
        value: bool = True,
        scale: float = 1.0,
    ) -> None:
        """One gradient step on the policy loss, the value loss, or both."""
        cfg = self.cfg
        loss = None
        if policy:
            logp = self.agent.pi.log_prob(mb.obs_n, mb.actions)
            pg_loss, kl, clip_frac = clipped_surrogate(
                logp, mb.logp_old, normalize_advantages(mb.adv), cfg.clip_range
            )
            entropy = self.agent.pi.entropy(mb.obs_n)
            loss = pg_loss - cfg.ent_coef * entropy if cfg.ent_coef else pg_loss
            stats.add("policy_loss", pg_loss)
            stats.add("approx_kl", kl)
            stats.add("clip_fraction", clip_frac)
            stats.add("entropy", entropy)
        if value:
            v = self.agent.v(mb.obs_n)
            v_loss = clipped_value_loss(v, mb.value_old, mb.value_target, cfg.vf_clip)
            loss = cfg.vf_coef * v_loss if loss is None else loss + cfg.vf_coef * v_loss
            stats.add("value_loss", v_loss)
        if loss is None:
            return
        if scale != 1.0:
            loss = loss * scale
        self.opt.zero_grad()
        loss.backward()
        which = ([0] if policy else []) + ([1] if value else [])
        self.opt.clip_and_step(which, cfg.max_grad_norm)
        if policy:
            self.agent.pi.project()

    def state_dict(self) -> dict:
        return {
            "opt": self.opt.state_dict(),
            "lr": self.opt.lr,
            "returns": self.returns.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.opt.load_state_dict(state["opt"])
        self.opt.lr = float(state.get("lr", self.cfg.lr))
        if "returns" in state:
            self.returns.load_state_dict(state["returns"])
