"""PPO losses on a tiny hand example, and the networks' log-probs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ppor.learner.ppo import clipped_surrogate, clipped_value_loss, normalize_advantages
from ppor.policy.networks import Agent


def test_clipped_surrogate_hand_example() -> None:
    logp_old = torch.zeros(2)
    logp = torch.log(torch.tensor([1.5, 0.5]))
    adv = torch.tensor([1.0, -1.0])
    loss, kl, clip_frac = clipped_surrogate(logp, logp_old, adv, 0.2)
    # ratios 1.5 and 0.5; min(r·A, clip(r)·A) = min(1.5, 1.2) and min(-0.5, -0.8)
    assert float(loss) == pytest.approx(-(1.2 - 0.8) / 2)
    assert float(clip_frac) == pytest.approx(1.0)
    expected_kl = ((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5))) / 2
    assert float(kl) == pytest.approx(expected_kl, rel=1e-6)


def test_surrogate_gradient_is_zero_where_clipped() -> None:
    logp = torch.log(torch.tensor([1.5, 1.1])).requires_grad_()
    loss, _, _ = clipped_surrogate(logp, torch.zeros(2), torch.tensor([1.0, 1.0]), 0.2)
    loss.backward()
    assert float(logp.grad[0]) == 0.0  # clipped: no push beyond 1 + ε
    assert float(logp.grad[1]) == pytest.approx(-1.1 / 2)


def test_clipped_value_loss_hand_example() -> None:
    v = torch.tensor([1.0, 0.0])
    v_old = torch.tensor([0.5, 0.5])
    target = torch.tensor([2.0, 0.0])
    # unclipped errors 1, 0; clipped predictions 0.7, 0.3 give 1.69, 0.09
    assert float(clipped_value_loss(v, v_old, target, 0.2)) == pytest.approx(
        0.5 * (1.69 + 0.09) / 2
    )
    assert float(clipped_value_loss(v, v_old, target, None)) == pytest.approx(0.5 * 1.0 / 2)


def test_advantage_normalisation() -> None:
    a = normalize_advantages(torch.tensor([1.0, 2.0, 3.0, 6.0]))
    assert float(a.mean()) == pytest.approx(0.0, abs=1e-6)
    assert float(a.std()) == pytest.approx(1.0, rel=1e-4)


def test_log_prob_matches_torch_distribution_and_act() -> None:
    torch.manual_seed(0)
    agent = Agent(5, 3)
    with torch.no_grad():
        agent.pi.log_std.copy_(torch.tensor([0.3, -0.5, 0.1]))
    obs = np.random.default_rng(0).standard_normal((64, 5)).astype(np.float32)
    act = np.random.default_rng(1).standard_normal((64, 3)).astype(np.float32)
    logp, _ = agent.evaluate(obs, act)
    with torch.no_grad():
        x = agent.normalizer(torch.from_numpy(obs))
        ref = torch.distributions.Normal(agent.pi(x), agent.pi.log_std.exp())
        ref_lp = ref.log_prob(torch.from_numpy(act)).sum(-1).numpy()
        ref_ent = float(ref.entropy().sum(-1)[0])
    np.testing.assert_allclose(logp, ref_lp, rtol=1e-5, atol=1e-5)
    assert float(agent.pi.entropy().detach()) == pytest.approx(ref_ent, rel=1e-6)
    a, lp = agent.act(obs[0], np.random.default_rng(3))
    lp_eval, _ = agent.evaluate(obs[:1], a[None])
    assert lp == pytest.approx(float(lp_eval[0]), abs=1e-4)
