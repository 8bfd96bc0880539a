"""SAC's maths against hand-computed values and slow references: the squashed log-prob, the
soft Bellman target, the critic, policy and temperature losses, the Polyak update, and one
whole gradient step against SB3's recipe written with torch.optim and plain modules."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch import nn

from ppor.errors import PporError
from ppor.learner.sac.losses import (
    critic_loss,
    policy_loss,
    polyak_update,
    soft_bellman_target,
    temperature_loss,
)
from ppor.learner.sac.presets import SACConfig
from ppor.learner.sac.updater import SACUpdater
from ppor.policy.sac_networks import (
    SQUASH_EPS,
    ActionScale,
    SACAgent,
    TwinQ,
    squash_correction,
    squashed_gaussian_log_prob,
)
from ppor.replaymath.uniform import TransitionBatch, UniformReplay


def test_squashed_log_prob_matches_a_per_element_float64_loop() -> None:
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(5, 3, generator=g) * 2.0
    log_std = torch.randn(5, 3, generator=g) * 0.5
    eps = torch.randn(5, 3, generator=g)
    u = mu + log_std.exp() * eps
    got = squashed_gaussian_log_prob(eps, log_std, torch.tanh(u))
    for i in range(5):
        want = 0.0
        for j in range(3):
            m, s, x = float(mu[i, j]), math.exp(float(log_std[i, j])), float(u[i, j])
            gauss = -0.5 * ((x - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)
            want += gauss - math.log(1.0 - math.tanh(x) ** 2 + 1e-6)
        assert float(got[i]) == pytest.approx(want, rel=1e-4, abs=1e-4)


def test_squash_correction_is_the_jacobian_and_bounded_when_saturated() -> None:
    u = torch.tensor([0.0, 1.0, -2.0])
    exact = torch.log(1.0 - torch.tanh(u).square())
    assert torch.allclose(squash_correction(torch.tanh(u)), exact, atol=1e-5)
    # a saturated float32 action (tanh(12) == 1.0): the penalty stops at log ε, not -inf
    assert torch.tanh(torch.tensor(12.0)) == 1.0
    assert float(squash_correction(torch.tanh(torch.tensor(12.0)))) == pytest.approx(
        math.log(SQUASH_EPS)
    )


def test_soft_bellman_target_by_hand() -> None:
    rewards = torch.tensor([1.0, 0.5, -1.0])
    terminated = torch.tensor([0.0, 1.0, 0.0])
    next_q = torch.tensor([[2.0, 3.0, -1.0], [1.5, 4.0, -2.0]])  # (critics, batch)
    next_logp = torch.tensor([-1.0, 0.2, 0.5])
    y = soft_bellman_target(rewards, terminated, next_q, next_logp, alpha=0.1, gamma=0.9)
    # row 0: min(2, 1.5) = 1.5, minus α·logp = +0.1 -> 1 + 0.9·1.6
    # row 1: terminated, the reward only
    # row 2: min(-1, -2) = -2, minus 0.05 -> -1 + 0.9·(-2.05)
    assert y.tolist() == pytest.approx([2.44, 0.5, -2.845])


def test_critic_loss_by_hand() -> None:
    q = torch.tensor([[1.0, 2.0, 3.0], [0.0, 2.0, 5.0]])
    y = torch.ones(3)
    # ½·(mean(0, 1, 4) + mean(1, 1, 16)) = ½·(5/3 + 18/3)
    assert float(critic_loss(q, y)) == pytest.approx(0.5 * 23.0 / 3.0)


def test_policy_loss_takes_the_smaller_critic_by_hand() -> None:
    q_pi = torch.tensor([[1.0, 2.0], [0.5, 3.0]])
    logp = torch.tensor([-1.0, 2.0])
    # mins 0.5 and 2: mean(0.2·(-1) - 0.5, 0.2·2 - 2) = mean(-0.7, -1.6)
    assert float(policy_loss(q_pi, logp, 0.2)) == pytest.approx(-1.15)


def test_temperature_loss_value_gradient_and_direction() -> None:
    log_alpha = torch.tensor(math.log(0.5), requires_grad=True)
    logp = torch.tensor([-1.0, 0.5], requires_grad=True)
    loss = temperature_loss(log_alpha, logp, target_entropy=-2.0)
    # -(log 0.5 · mean(-3, -1.5)) = -(log 0.5 · -2.25)
    assert float(loss.detach()) == pytest.approx(-(math.log(0.5) * -2.25))
    loss.backward()
    # entropy mean(1, -0.5) = 0.25 is above the target -2: the gradient lowers log α
    assert float(log_alpha.grad) == pytest.approx(2.25)
    assert logp.grad is None  # the log-probs are constants of this loss


def test_polyak_update_by_hand_and_against_a_loop() -> None:
    target, source = [torch.tensor([1.0, 2.0])], [torch.tensor([3.0, 4.0])]
    polyak_update(target, source, tau=0.25)
    assert target[0].tolist() == [1.5, 2.5]
    g = torch.Generator().manual_seed(1)
    tgt = [torch.randn(4, 3, generator=g), torch.randn(7, generator=g)]
    src = [torch.randn(4, 3, generator=g), torch.randn(7, generator=g)]
    want = [t.clone() for t in tgt]
    for w, s in zip(want, src, strict=True):
        for i in range(w.numel()):
            w.view(-1)[i] = 0.995 * float(w.view(-1)[i]) + 0.005 * float(s.view(-1)[i])
    polyak_update(tgt, src, 0.005)
    for t, w in zip(tgt, want, strict=True):
        assert torch.allclose(t, w, atol=1e-7)


def test_twin_q_is_two_independent_mlps() -> None:
    torch.manual_seed(0)
    tq = TwinQ(3, 2, (8, 8))
    obs, act = torch.randn(5, 3), torch.randn(5, 2)
    q = tq(obs, act)
    assert q.shape == (2, 5)
    x = torch.cat([obs, act], -1)
    for i in range(2):
        h = x
        for k, (w, b) in enumerate(zip(tq.weights, tq.biases, strict=True)):
            h = h @ w[i] + b[i, 0]
            if k < 2:
                h = torch.relu(h)
        assert torch.allclose(q[i], h[:, 0], atol=1e-6)
    assert not torch.allclose(q[0], q[1])  # each critic has its own initialisation


def test_action_scale_round_trips_and_maps_the_box() -> None:
    scale = ActionScale(np.array([-2.0, 0.0]), np.array([2.0, 1.0]))
    assert scale.to_env(np.array([-1.0, 1.0], np.float32)).tolist() == [-2.0, 1.0]
    a = np.array([0.3, -0.7], np.float32)
    assert np.allclose(scale.from_env(scale.to_env(a)), a, atol=1e-6)
    with pytest.raises(PporError, match="bounded action space"):
        ActionScale(np.array([-np.inf]), np.array([np.inf]))


def test_uniform_replay_is_fifo_and_samples_only_stored_rows() -> None:
    rb = UniformReplay(5, 2, 1)
    for start in (0, 3):  # 3 rows, then 3 more: the first one is overwritten
        n = np.arange(start, start + 3, dtype=np.float32)
        rb.add(np.stack([n, n], 1), np.stack([n, n], 1) + 1, n[:, None], n, np.zeros(3, np.float32))
    assert len(rb) == 5 and rb.pos == 1 and rb.added == 6
    assert sorted(rb.rewards.tolist()) == [1.0, 2.0, 3.0, 4.0, 5.0]
    sample = rb.sample(200, np.random.default_rng(0))
    assert set(sample.rewards.tolist()) == {1.0, 2.0, 3.0, 4.0, 5.0}
    assert np.array_equal(sample.obs[:, 0], sample.rewards)  # rows stay together
    state = rb.state_dict()
    again = UniformReplay(5, 2, 1)
    again.load_state_dict(state)
    assert np.array_equal(again.obs, rb.obs) and again.pos == rb.pos


# -- one whole gradient step against SB3's recipe ---------------------------------------------


def _sequential_critics(tq: TwinQ) -> list[nn.Sequential]:
    """The twin critics as two plain nn.Sequential MLPs with the same weights."""
    nets = []
    for i in range(tq.n):
        layers: list[nn.Module] = []
        for k, (w, b) in enumerate(zip(tq.weights, tq.biases, strict=True)):
            lin = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[i].t())
                lin.bias.copy_(b[i, 0])
            layers.append(lin)
            if k < len(tq.weights) - 1:
                layers.append(nn.ReLU())
        nets.append(nn.Sequential(*layers))
    return nets


def _reference_sample(actor, obs, noise):
    mu, log_std = actor.dist(obs)
    u = mu + log_std.exp() * noise
    a = torch.tanh(u)
    normal = torch.distributions.Normal(mu, log_std.exp())
    # SB3's SquashedDiagGaussianDistribution.log_prob
    logp = normal.log_prob(u).sum(-1) - torch.log(1 - a.square() + 1e-6).sum(-1)
    return a, logp


def test_update_equals_sb3s_recipe_with_torch_adam() -> None:
    """Three SACUpdater steps against SB3's SAC.train order, written plainly: temperature,
    then critics (torch Adam, zero_grad/backward/step), then the actor through the updated
    critics, then a per-tensor Polyak update. Same weights, batches and noise."""
    torch.manual_seed(0)
    cfg = SACConfig(hidden=(32, 32), lr=1e-2, tau=0.1)  # large steps: differences would show
    agent = SACAgent(3, 2, cfg.hidden)
    ref_actor = copy.deepcopy(agent.actor)
    critics = _sequential_critics(agent.critic)
    targets = _sequential_critics(agent.critic_target)
    log_alpha = torch.zeros((), requires_grad=True)
    adam = dict(lr=cfg.lr, eps=cfg.adam_eps)
    actor_opt = torch.optim.Adam(ref_actor.parameters(), **adam)
    critic_opt = torch.optim.Adam([p for c in critics for p in c.parameters()], **adam)
    alpha_opt = torch.optim.Adam([log_alpha], **adam)

    updater = SACUpdater(agent, cfg, seed=5)
    rng = np.random.default_rng(0)
    for _ in range(3):
        n = 16
        batch = TransitionBatch(
            obs=rng.standard_normal((n, 3)).astype(np.float32),
            next_obs=rng.standard_normal((n, 3)).astype(np.float32),
            actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
            rewards=rng.standard_normal(n).astype(np.float32),
            terminated=(rng.random(n) < 0.3).astype(np.float32),
        )
        gen = torch.Generator()
        gen.set_state(updater.gen.get_state())
        noise = torch.randn((2, n, 2), generator=gen)
        updater.update(batch)

        obs, nxt = torch.from_numpy(batch.obs), torch.from_numpy(batch.next_obs)
        act, rew = torch.from_numpy(batch.actions), torch.from_numpy(batch.rewards)
        done = torch.from_numpy(batch.terminated)
        a_pi, logp_pi = _reference_sample(ref_actor, obs, noise[0])
        alpha = log_alpha.detach().exp()
        alpha_loss = -(log_alpha * (logp_pi + -2.0).detach()).mean()
        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()
        with torch.no_grad():
            a_next, logp_next = _reference_sample(ref_actor, nxt, noise[1])
            xn = torch.cat([nxt, a_next], -1)
            q_next = torch.minimum(targets[0](xn), targets[1](xn)).squeeze(-1)
            y = rew + (1 - done) * cfg.gamma * (q_next - alpha * logp_next)
        x = torch.cat([obs, act], -1)
        loss_q = 0.5 * sum(nn.functional.mse_loss(c(x).squeeze(-1), y) for c in critics)
        critic_opt.zero_grad()
        loss_q.backward()
        critic_opt.step()
        xp = torch.cat([obs, a_pi], -1)
        q_pi = torch.minimum(critics[0](xp), critics[1](xp)).squeeze(-1)
        actor_loss = (alpha * logp_pi - q_pi).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        with torch.no_grad():
            for t, c in zip(targets, critics, strict=True):
                for tp, p in zip(t.parameters(), c.parameters(), strict=True):
                    tp.mul_(1 - cfg.tau).add_(cfg.tau * p)

    def close(a: torch.Tensor, b: torch.Tensor) -> bool:
        return torch.allclose(a, b, rtol=1e-4, atol=1e-5)

    assert close(agent.log_alpha.detach(), log_alpha.detach())
    assert float(agent.log_alpha.detach()) != 0.0
    for p, q in zip(agent.actor.parameters(), ref_actor.parameters(), strict=True):
        assert close(p.detach(), q.detach())
    for mine, theirs in ((agent.critic, critics), (agent.critic_target, targets)):
        for i, net in enumerate(theirs):
            lins = [m for m in net if isinstance(m, nn.Linear)]
            for w, b, lin in zip(mine.weights, mine.biases, lins, strict=True):
                assert close(w[i].detach(), lin.weight.detach().t())
                assert close(b[i, 0].detach(), lin.bias.detach())


@pytest.mark.parametrize("fused", [True, False])
def test_flat_adam_is_torch_adam_on_the_flat_buffer(fused: bool) -> None:
    from ppor.learner.optim import FlatAdam, flatten_parameters

    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2))
    ref = copy.deepcopy(net)
    params = list(net.parameters())
    opt = FlatAdam(flatten_parameters(params), lr=1e-2, fused=fused)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
    for _ in range(4):
        x = torch.randn(5, 3)
        opt.step(torch.autograd.grad(net(x).square().sum(), params))
        ref_opt.zero_grad()
        ref(x).square().sum().backward()
        ref_opt.step()
    for p, q in zip(net.parameters(), ref.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-6)
    assert opt.steps == 4
    again = FlatAdam(torch.zeros_like(opt.flat), lr=1e-2, fused=fused)
    again.load_state_dict(opt.state_dict())
    assert again.steps == 4 and torch.equal(again.exp_avg_sq, opt.exp_avg_sq)
