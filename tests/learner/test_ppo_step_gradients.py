"""The PPO step's hand-written gradients against autograd through the losses' definitions."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ppor.learner.ppo import (
    Minibatch,
    PPOUpdater,
    StatAccumulator,
    clipped_surrogate,
    clipped_surrogate_with_grad,
    clipped_value_loss,
    clipped_value_loss_with_grad,
    normalize_advantages,
)
from ppor.learner.presets import PPOConfig
from ppor.policy.networks import Agent


def reference_step(up: PPOUpdater, mb: Minibatch, policy: bool, value: bool, scale: float) -> None:
    """The step as autograd computes it from the loss definitions (the code before the
    hand-written gradients)."""
    cfg, agent = up.cfg, up.agent
    loss = None
    if policy:
        logp = agent.pi.log_prob(mb.obs_n, mb.actions)
        pg, _, _ = clipped_surrogate(
            logp, mb.logp_old, normalize_advantages(mb.adv), cfg.clip_range
        )
        loss = pg - cfg.ent_coef * agent.pi.entropy(mb.obs_n) if cfg.ent_coef else pg
    if value:
        v_loss = clipped_value_loss(agent.v(mb.obs_n), mb.value_old, mb.value_target, cfg.vf_clip)
        loss = cfg.vf_coef * v_loss if loss is None else loss + cfg.vf_coef * v_loss
    up.opt.zero_grad()
    (loss * scale).backward()
    up.opt.clip_and_step(([0] if policy else []) + ([1] if value else []), cfg.max_grad_norm)
    if policy:
        agent.pi.project()


def minibatch(gen: torch.Generator, n: int = 40, obs: int = 7, act: int = 3) -> Minibatch:
    return Minibatch(
        torch.randn(n, obs, generator=gen),
        torch.randn(n, act, generator=gen),
        torch.randn(n, generator=gen) * 0.3 - 3.0,
        torch.randn(n, generator=gen),
        torch.randn(n, generator=gen),
        torch.randn(n, generator=gen) * 0.3,
    )


CONFIGS = [
    {},
    {"vf_clip": None, "max_grad_norm": None},
    {"ent_coef": 0.01, "log_std_min": -0.05},
    {"state_std": True, "ent_coef": 0.02},
    {"state_std": True, "log_std_min": 0.0, "vf_coef": 1.0, "clip_range": 0.1},
]


@pytest.mark.parametrize("knobs", CONFIGS)
def test_hand_written_step_follows_autograd(knobs: dict) -> None:
    cfg = dataclasses.replace(PPOConfig(lr=3e-3), **knobs)
    agents = []
    for _ in range(2):
        torch.manual_seed(0)
        agents.append(cfg.build_agent(7, 3))
    ours, ref = PPOUpdater(agents[0], cfg), PPOUpdater(agents[1], cfg)
    gen = torch.Generator().manual_seed(1)
    for i, (policy, value, scale) in enumerate(
        [(True, True, 1.0), (True, False, 0.7), (False, True, 1.3)] * 6
    ):
        mb = minibatch(gen)
        if i == 0:  # the first on-policy step of an iteration: ratio exactly 1
            with torch.no_grad():
                mb.logp_old.copy_(agents[0].pi.log_prob(mb.obs_n, mb.actions))
        ours.step(mb, StatAccumulator(), policy, value, scale)
        reference_step(ref, mb, policy, value, scale)
        for p, q in zip(agents[0].parameters(), agents[1].parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)
    assert ours.opt.steps == ref.opt.steps == [12, 12]


def test_surrogate_and_value_gradients_match_autograd_at_ties_and_clips() -> None:
    gen = torch.Generator().manual_seed(3)
    logp_old = torch.randn(64, generator=gen)
    # ratios inside, outside and exactly 1 and on the clip boundary
    log_ratio = torch.cat([torch.zeros(8), torch.randn(56, generator=gen) * 0.4])
    logp = (logp_old + log_ratio).requires_grad_()
    adv = torch.randn(64, generator=gen)
    adv[3] = 0.0
    loss, kl, frac = clipped_surrogate(logp, logp_old, adv, 0.2)
    loss.backward()
    loss2, kl2, frac2, grad = clipped_surrogate_with_grad(logp.detach(), logp_old, adv, 0.2)
    torch.testing.assert_close(grad, logp.grad)
    torch.testing.assert_close((loss2, kl2, frac2), (loss, kl, frac))
    for clip in (0.2, None):
        v_old = torch.randn(64, generator=gen)
        v = (v_old + torch.cat([torch.zeros(8), torch.randn(56, generator=gen)])).requires_grad_()
        target = torch.randn(64, generator=gen)
        target[:4] = v_old[:4]  # err and the clipped err tie
        ref = clipped_value_loss(v, v_old, target, clip)
        ref.backward()
        ours, grad = clipped_value_loss_with_grad(v.detach(), v_old, target, clip)
        torch.testing.assert_close(ours, ref)
        torch.testing.assert_close(grad, v.grad)


def test_agent_parameters_stay_usable_after_flattening() -> None:
    torch.manual_seed(0)
    agent = Agent(5, 2)
    state = {k: v.clone() for k, v in agent.state_dict().items()}
    up = PPOUpdater(agent, PPOConfig())
    for k, v in agent.state_dict().items():
        torch.testing.assert_close(v, state[k])
    fresh = Agent(5, 2)
    agent.load_state_dict(fresh.state_dict())  # copies into the flat buffers' views
    for net, flat in ((fresh.pi, up.opt.flat[0]), (fresh.v, up.opt.flat[1])):
        torch.testing.assert_close(flat, torch.cat([p.reshape(-1) for p in net.parameters()]))
