"""SAC's networks: a tanh-squashed Gaussian policy and twin Q-networks, fused in one module.

Contract: actions inside the networks live in [-1, 1]^act_dim (the squashed space); an env's
Box bounds are applied only by ``ActionScale`` on the way to the env, and taken off again
before a transition is stored. The architecture and initialisation are SB3's SAC defaults:
ReLU MLPs of [256, 256] for the actor and for each critic, PyTorch's default ``nn.Linear``
initialisation, a state-dependent log-std clamped to [-20, 2]. Log-probs are written out by
hand (no torch.distributions), as in ``policy.networks``, because the learner calls them
once per gradient step and the distribution objects' bookkeeping is a measurable cost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ppor.errors import PporError

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3 SAC's clamp of the policy's log-std
_LOG_2PI = math.log(2.0 * math.pi)


SQUASH_EPS = 1e-6  # SB3's epsilon in log(1 − tanh(u)² + ε)


def squash_correction(a: torch.Tensor) -> torch.Tensor:
    """log(1 − a² + ε) per element for a = tanh(u): the log of the tanh Jacobian, as SB3 writes
    it (the reference implementation). The epsilon bounds the penalty on a saturated action at
    log ε (in float32 tanh(u) is exactly ±1 beyond |u| ≈ 9), where the exact log(1 − tanh²u)
    keeps growing with |u|; they agree to 1e-4 for |u| < 3."""
    return torch.log(1.0 - a.square() + SQUASH_EPS)


def squashed_gaussian_log_prob(
    eps: torch.Tensor, log_std: torch.Tensor, a: torch.Tensor
) -> torch.Tensor:
    """log π(a|s) for a = tanh(μ + σ·ε): the Gaussian's log-density of u = μ + σ·ε minus the
    log of the tanh Jacobian, summed over action dimensions (change of variables a = tanh(u))."""
    gauss = -0.5 * eps.square() - log_std - 0.5 * _LOG_2PI
    return (gauss - squash_correction(a)).sum(-1)


def _default_linear_init(weight: torch.Tensor, bias: torch.Tensor, fan_in: int) -> None:
    """nn.Linear's default init (kaiming-uniform with a = √5, i.e. U(±1/√fan_in) for both)."""
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        weight.uniform_(-bound, bound)
        bias.uniform_(-bound, bound)


class SquashedGaussianActor(nn.Module):
    """π(·|s): u ~ N(μ(s), σ(s)²), a = tanh(u); one ReLU trunk, one linear head for (μ, log σ)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.act_dim = act_dim
        sizes = [obs_dim, *hidden]
        pairs = zip(sizes[:-1], sizes[1:], strict=True)
        self.trunk = nn.ModuleList(nn.Linear(a, b) for a, b in pairs)
        self.head = nn.Linear(sizes[-1], 2 * act_dim)

    def dist(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(μ, log σ) of the pre-squash Gaussian, log σ clamped to [LOG_STD_MIN, LOG_STD_MAX]."""
        h = obs
        for lin in self.trunk:
            h = torch.relu_(lin(h))
        out = self.head(h)
        mu, log_std = out[..., : self.act_dim], out[..., self.act_dim :]
        return mu, torch.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised (a, log π(a|s)) with standard-normal ``noise``: gradients reach θ."""
        mu, log_std = self.dist(obs)
        a = torch.tanh(mu + log_std.exp() * noise)
        return a, squashed_gaussian_log_prob(noise, log_std, a)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(μ(s))."""
        return torch.tanh(self.dist(obs)[0])


class TwinQ(nn.Module):
    """Q_1(s, a) and Q_2(s, a) as one module: each layer's weights of both critics are stacked
    on a leading dimension of 2 and evaluated with one batched matmul, so the twin critics cost
    one kernel per layer instead of two. Each critic is initialised as its own nn.Linear would
    be."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256), n: int = 2
    ) -> None:
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden, 1]
        self.n = n
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            w = nn.Parameter(torch.empty(n, fan_in, fan_out))
            b = nn.Parameter(torch.empty(n, 1, fan_out))
            for i in range(n):
                _default_linear_init(w.data[i], b.data[i], fan_in)
            self.weights.append(w)
            self.biases.append(b)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """(n, batch) Q-values of the n critics."""
        x = torch.cat([obs, act], dim=-1)
        h = x.expand(self.n, *x.shape)  # a view: every critic reads the same rows
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if i < last:
                h = torch.relu_(torch.baddbmm(b, h, w))
        # The one-output layer as a product and a row sum: a batched matmul with one output
        # column (and its backward's outer products) takes torch's slow small-matrix path,
        # 5-15x the time of these element-wise kernels at batch 256.
        return (h * w.transpose(1, 2)).sum(-1) + b.squeeze(-1)


class SACAgent(nn.Module):
    """Actor, twin critics, their Polyak target and the log-temperature: the learnable state of
    one SAC run (a checkpoint's ``agent`` entry)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (256, 256),
        alpha_init: float = 1.0,
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden)
        self.critic = TwinQ(obs_dim, act_dim, hidden)
        self.critic_target = TwinQ(obs_dim, act_dim, hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha_init)))

    @torch.no_grad()
    def act(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[np.ndarray, float]:
        """One squashed action in [-1, 1] for one observation, and its log-prob."""
        x = torch.from_numpy(np.asarray(obs, dtype=np.float32)).unsqueeze(0)
        if deterministic:
            return self.actor(x)[0].numpy(), float("nan")
        noise = torch.from_numpy(rng.standard_normal((1, self.act_dim)).astype(np.float32))
        a, logp = self.actor.sample(x, noise)
        return a[0].numpy(), float(logp[0])


class ActionScale:
    """The affine map between the squashed space [-1, 1] and an env's Box [low, high]."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low = np.asarray(low, dtype=np.float32)
        self.high = np.asarray(high, dtype=np.float32)
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            raise PporError(f"SAC needs a bounded action space, not [{low}, {high}]")
        self.half = 0.5 * (self.high - self.low)
        self.mid = 0.5 * (self.high + self.low)

    def to_env(self, a: np.ndarray) -> np.ndarray:
        return (self.mid + self.half * a).astype(np.float32)

    def from_env(self, action: np.ndarray) -> np.ndarray:
        return ((action - self.mid) / self.half).astype(np.float32)


class ScaledActor:
    """What the collector acts with: the agent's squashed action mapped to the env's bounds,
    or, while ``uniform`` is set (SB3's ``learning_starts`` warm-up), a uniform action."""

    def __init__(self, agent: SACAgent, scale: ActionScale) -> None:
        self.agent = agent
        self.scale = scale
        self.uniform = False

    def act(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[np.ndarray, float]:
        if self.uniform and not deterministic:
            a = rng.uniform(-1.0, 1.0, self.agent.act_dim).astype(np.float32)
            return self.scale.to_env(a), float("nan")
        a, logp = self.agent.act(obs, rng, deterministic)
        return self.scale.to_env(a), logp


class RawObservations:
    """The normaliser slot of a SAC acting policy: SAC acts on raw observations (SB3's SAC has
    no normaliser), so the statistics a weights message carries are not applied."""

    def load_arrays(self, mean: np.ndarray, var: np.ndarray, count: float) -> None:
        """Nothing to adopt (the SAC learner sends mean 0, variance 1, count 0)."""


class SACActingPolicy(nn.Module):
    """What an actor acts with under SAC weights: the squashed actor and the env's Box scale,
    with the acting interface of ``policy.networks.Agent`` (``act``, ``normalizer``,
    ``obs_dim``/``act_dim``), so the actor's loop and safety path are the same for PPO and SAC.
    Its parameters are the actor's, named ``actor.*``: exactly what ``sac_to_weights`` sends.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int],
        low: np.ndarray,
        high: np.ndarray,
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden)
        self.scale = ActionScale(low, high)
        self.normalizer = RawObservations()

    @torch.no_grad()
    def act(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[np.ndarray, float]:
        """One action in the env's units, and log π of its squashed form. Deterministic:
        tanh(μ), with the log-prob at zero noise (finite, as a rollout row needs)."""
        x = torch.from_numpy(np.asarray(obs, dtype=np.float32)).unsqueeze(0)
        if deterministic:
            noise = torch.zeros((1, self.act_dim))
        else:
            noise = torch.from_numpy(rng.standard_normal((1, self.act_dim)).astype(np.float32))
        a, logp = self.actor.sample(x, noise)
        return self.scale.to_env(a[0].numpy()), float(logp[0])
