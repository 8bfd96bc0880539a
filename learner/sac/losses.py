"""SAC's losses and target update as pure functions of tensors (Haarnoja et al. 2018, with
SB3's SAC as the reference for every convention).

Contract: Q-values come as (n_critics, batch); log-probs, rewards and done flags as (batch,).
``terminated`` is 1.0 only for a true termination: a time-limit truncation is bootstrapped,
as everywhere in ppor. Temperatures α enter the targets and the policy loss as plain numbers
(no gradient), and the temperature loss is written in log α, as SB3 optimises it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def soft_bellman_target(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    next_q: torch.Tensor,
    next_logp: torch.Tensor,
    alpha: float | torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """y = r + γ·(1 − terminated)·(min_i Q'_i(s', a') − α·log π(a'|s')), a' ~ π(·|s').

    The minimum over the target critics curbs Q's overestimation (clipped double Q); the
    entropy term makes it the soft value of s'.
    """
    soft_v = next_q.min(dim=0).values - alpha * next_logp
    return rewards + gamma * (1.0 - terminated) * soft_v


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """½·Σ_i mean((Q_i(s, a) − y)²): SB3's sum of the critics' halved MSEs."""
    return 0.5 * (q - target.unsqueeze(0)).square().mean(dim=1).sum()


def policy_loss(q_pi: torch.Tensor, logp_pi: torch.Tensor, alpha: float | torch.Tensor):
    """mean(α·log π(ã|s) − min_i Q_i(s, ã)) with ã ~ π(·|s) reparameterised."""
    return (alpha * logp_pi - q_pi.min(dim=0).values).mean()


def temperature_loss(
    log_alpha: torch.Tensor, logp_pi: torch.Tensor, target_entropy: float
) -> torch.Tensor:
    """−mean(log α · (log π(ã|s) + H̄)): raises α while the policy's entropy −log π is below the
    target H̄ (default −act_dim) and lowers it above. The log-probs carry no gradient."""
    return -(log_alpha * (logp_pi.detach() + target_entropy)).mean()


@torch.no_grad()
def polyak_update(
    target: Sequence[torch.Tensor], source: Sequence[torch.Tensor], tau: float
) -> None:
    """θ' ← (1 − τ)·θ' + τ·θ for every pair, in place and in one foreach kernel."""
    torch._foreach_lerp_(list(target), list(source), tau)
