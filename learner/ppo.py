"""PPO losses and the minibatch step, shared by the on- and off-policy stages.

The step keeps diagnostics as tensors and reads them out once per stage: a ``.item()`` per
minibatch would cost more than the tiny networks' forward pass. Its gradients are written
out by hand (``TanhMLPGrad`` and the ``*_with_grad`` losses), with no autograd graph: at 40
rows the graph's bookkeeping costs more than the arithmetic. The autograd losses
(``clipped_surrogate``, ``clipped_value_loss``) stay as the definition the hand-written
gradients are tested against, ties included (torch's rule for min/max: half to each side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from ppor.learner.optim import GroupAdam
from ppor.learner.presets import PPOConfig
from ppor.learner.return_normalizer import ReturnNormalizer
from ppor.policy.networks import _LOG_2PI, Agent, linear_layers, tanh_
from ppor.replaymath.buffer import Batch

# GePPO's adaptive learning rate stays within these factors of the schedule's
_LR_MULTIPLIER_MIN, _LR_MULTIPLIER_MAX = 0.01, 10.0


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


def clipped_surrogate_with_grad(
    logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, clip: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``clipped_surrogate``'s loss, approx KL and clip fraction, and d loss / d logp.

    The gradient reaches a row where the unclipped term is the minimum: inside the clip
    range the two terms are equal (torch's minimum gives each half, and the clamp passes
    its half), outside it the clamp's term carries no gradient.
    """
    log_ratio = logp - logp_old
    ratio = torch.exp(log_ratio)
    unclipped = ratio * adv
    clipped = torch.clamp(ratio, 1.0 - clip, 1.0 + clip).mul_(adv)
    loss = -torch.minimum(unclipped, clipped).mean()
    approx_kl = (ratio - 1.0).sub_(log_ratio).mean()
    clip_frac = ((ratio - 1.0).abs_() > clip).float().mean()
    dlogp = (unclipped <= clipped).float().mul_(unclipped).mul_(-1.0 / logp.shape[0])
    return loss, approx_kl, clip_frac, dlogp


def clipped_value_loss_with_grad(
    v: torch.Tensor, v_old: torch.Tensor, target: torch.Tensor, clip: float | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``clipped_value_loss`` and d loss / d v (ties of the max split half and half)."""
    n = v.shape[0]
    e = v - target
    if clip is None:
        return 0.5 * e.square().mean(), e.mul_(1.0 / n)
    dv = v - v_old
    ec = torch.clamp(dv, -clip, clip).add_(v_old).sub_(target)
    err, errc = e.square(), ec.square()
    loss = 0.5 * torch.maximum(err, errc).mean()
    w = torch.sign(err - errc).add_(1.0).mul_(0.5)  # 1 where err is the max, ½ at a tie
    inside = dv.abs_() <= clip  # where the clamp passes its gradient
    grad = e.mul_(w).add_(ec.mul_(1.0 - w).mul_(inside)).mul_(1.0 / n)
    return loss, grad


class TanhMLPGrad:
    """An ``mlp``'s forward that keeps its activations, and the backward that writes the
    weights' gradients into given tensors (views of the optimiser's flat buffer)."""

    def __init__(self, net: nn.Sequential, grads: dict[int, torch.Tensor]) -> None:
        self.layers = linear_layers(net)
        self.grads = [(grads[id(m.weight)], grads[id(m.bias)]) for m in self.layers]
        self.acts: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.layers) - 1
        acts, h = [x], x
        for i, lin in enumerate(self.layers):
            h = torch.addmm(lin.bias, h, lin.weight.t())
            if i < last:
                acts.append(tanh_(h))
        self.acts = acts
        return h

    def backward(self, d: torch.Tensor) -> None:
        """Gradients for d loss / d output ``d`` of the last ``forward``."""
        for i in range(len(self.layers) - 1, -1, -1):
            gw, gb = self.grads[i]
            h = self.acts[i]
            torch.mm(d.t(), h, out=gw)
            torch.sum(d, 0, out=gb)
            if i:
                d = torch.mm(d, self.layers[i].weight)
                d = torch.addcmul(d, d * h, h, value=-1.0)  # through tanh: d·(1 − h²)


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
        self.lr_multiplier = 1.0  # GePPO's adaptive factor (``tv_adapt``); 1 when off
        grads = {
            id(p): g
            for group, views in zip(self.opt.groups, self.opt.grad_views, strict=True)
            for p, g in zip(group, views, strict=True)
        }
        self._pi_net = TanhMLPGrad(agent.pi.mean_net, grads)
        self._v_net = TanhMLPGrad(agent.v.net, grads)
        self._log_std_grad = None if agent.pi.state_std else grads[id(agent.pi.log_std)]

    def observe(self, batch: Batch, progress: float) -> None:
        """Take in a new batch before learning from it: normalisers, and the learning rate
        for ``progress`` (the fraction of the run's transitions collected before it)."""
        if self.cfg.obs_norm:
            self.agent.normalizer.update(batch.obs)
        if self.cfg.reward_scale:
            self.returns.update(batch.rewards, batch.seg_end)
        lr = self.cfg.lr
        if self.cfg.lr_schedule == "linear":
            lr *= max(0.0, 1.0 - float(progress))
        self.opt.lr = lr * self.lr_multiplier

    def adapt_lr(self, tv: float) -> None:
        """GePPO's rule on the iteration's total variation ``tv`` (``tv_adapt`` = ε): the
        learning rate of the next iterations ÷1.03 above ε/2, ×1.03 below ε/4."""
        eps = self.cfg.tv_adapt
        if eps is None or not math.isfinite(tv):
            return
        if tv > eps / 2:
            self.lr_multiplier /= 1.03
        elif tv < eps / 4:
            self.lr_multiplier *= 1.03
        self.lr_multiplier = min(max(self.lr_multiplier, _LR_MULTIPLIER_MIN), _LR_MULTIPLIER_MAX)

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
        """One gradient step on the policy loss, the value loss, or both (each scaled by
        ``scale``; the value loss by ``vf_coef`` as well)."""
        if not (policy or value):
            return
        with torch.no_grad():
            if policy:
                self._policy_grad(mb, stats, scale)
            if value:
                self._value_grad(mb, stats, scale)
            which = ([0] if policy else []) + ([1] if value else [])
            self.opt.clip_and_step(which, self.cfg.max_grad_norm)
        if policy:
            self.agent.pi.project()

    def _policy_grad(self, mb: Minibatch, stats: StatAccumulator, scale: float) -> None:
        """The policy loss pg − ent_coef·H and its gradients (log π as ``log_prob``'s)."""
        cfg, pi = self.cfg, self.agent.pi
        k = pi.act_dim
        out = self._pi_net.forward(mb.obs_n)
        mu, raw = (out[:, :k], out[:, k:]) if pi.state_std else (out, pi.log_std)
        ls = raw if pi.log_std_min is None else torch.clamp(raw, min=pi.log_std_min)
        inv_std = torch.exp(-ls)
        z = (mb.actions - mu).mul_(inv_std)
        z2 = z.square()
        ls_sum = ls.sum(-1)
        logp = z2.sum(-1).mul_(-0.5).sub_(ls_sum).sub_(0.5 * _LOG_2PI * k)
        pg_loss, kl, clip_frac, dlogp = clipped_surrogate_with_grad(
            logp, mb.logp_old, normalize_advantages(mb.adv), cfg.clip_range
        )
        entropy = ls_sum.mean() + 0.5 * (1.0 + _LOG_2PI) * k
        # total variation to the policy the ratio is taken against, ½ E|r − 1| (GePPO)
        stats.add("tv", (logp - mb.logp_old).exp_().sub_(1.0).abs_().mean().mul_(0.5))
        stats.add("policy_loss", pg_loss)
        stats.add("approx_kl", kl)
        stats.add("clip_fraction", clip_frac)
        stats.add("entropy", entropy)
        g = dlogp.mul_(scale).unsqueeze(-1)
        dmu = z.mul_(inv_std).mul_(g)  # d logp / d μ = z / σ
        # d logp / d log σ = z² − 1; the entropy adds −ent_coef per row's mean (or once)
        ent = cfg.ent_coef * scale
        if pi.state_std:
            dls = z2.sub_(1.0).mul_(g)
            if ent:
                dls.sub_(ent / out.shape[0])
        else:
            dls = torch.mm(g.t(), z2).squeeze(0).sub_(g.sum())
            if ent:
                dls.sub_(ent)
        if pi.log_std_min is not None:
            dls.mul_(raw >= pi.log_std_min)  # the floor's clamp passes no gradient below it
        if pi.state_std:
            self._pi_net.backward(torch.cat([dmu, dls], dim=1))
        else:
            self._pi_net.backward(dmu)
            self._log_std_grad.copy_(dls)

    def _value_grad(self, mb: Minibatch, stats: StatAccumulator, scale: float) -> None:
        cfg = self.cfg
        v = self._v_net.forward(mb.obs_n).squeeze(-1)
        v_loss, dv = clipped_value_loss_with_grad(v, mb.value_old, mb.value_target, cfg.vf_clip)
        stats.add("value_loss", v_loss)
        self._v_net.backward(dv.mul_(cfg.vf_coef * scale).unsqueeze(-1))

    def state_dict(self) -> dict:
        return {
            "opt": self.opt.state_dict(),
            "lr": self.opt.lr,
            "returns": self.returns.state_dict(),
            "lr_multiplier": self.lr_multiplier,
        }

    def load_state_dict(self, state: dict) -> None:
        self.opt.load_state_dict(state["opt"])
        self.opt.lr = float(state.get("lr", self.cfg.lr))
        if "returns" in state:
            self.returns.load_state_dict(state["returns"])
        self.lr_multiplier = float(state.get("lr_multiplier", 1.0))
