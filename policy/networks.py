"""Policy and value networks: separate 64×64 tanh MLPs with orthogonal init (baselines PPO).

The policy is a diagonal Gaussian whose log-std is a state-independent parameter. Log-probs
are written out by hand instead of torch.distributions: the learner evaluates them hundreds
of times per iteration and the actor once per control cycle, and the distribution objects'
validation and allocation dominate at these sizes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ppor.policy.normalizer import ObsNormalizer

_LOG_2PI = math.log(2.0 * math.pi)


def mlp(sizes: Sequence[int], out_gain: float) -> nn.Sequential:
    """tanh MLP; hidden layers with gain √2, the output layer with ``out_gain``, zero biases."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, gain=out_gain if last else math.sqrt(2.0))
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def tanh_(h: torch.Tensor) -> torch.Tensor:
    """tanh in place, by NumPy's kernel: on torch 2.13's CPU build torch's float32 tanh costs
    4-7 ns an element on this machine, NumPy's SIMD one 0.4 (both within 1 ulp of the exact
    value). ``h`` must be a contiguous CPU tensor that needs no gradient."""
    a = h.numpy()
    np.tanh(a, out=a)
    return h


def linear_layers(net: nn.Sequential) -> list[nn.Linear]:
    """The Linear layers of an ``mlp`` (a tanh follows every one but the last)."""
    return [m for m in net if isinstance(m, nn.Linear)]


def forward_inference(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """The MLP's forward without autograd bookkeeping: fused addmm and in-place tanh.

    Used by the buffer-wide recompute, where the activations of 10^4 to 10^6 rows make the
    temporaries of the module call path a measurable cost.
    """
    layers = linear_layers(net)
    h = x
    with torch.no_grad():
        for i, lin in enumerate(layers):
            h = torch.addmm(lin.bias, h, lin.weight.t())
            if i < len(layers) - 1:
                tanh_(h)
    return h


class GaussianPolicy(nn.Module):
    """π(a|s) = N(μ_θ(s), diag(exp(2·log_std))).

    The log-std is a free parameter (baselines), or with ``state_std`` a second head of the
    network (the paper's Appendix, item 3). ``log_std_min`` is a floor on it: the learner
    also projects the free parameter back onto it after every step, so it never sinks below
    the floor where the clamp would hide its gradient.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (64, 64),
        state_std: bool = False,
        log_std_min: float | None = None,
        log_std_init: float = 0.0,
    ) -> None:
        """``log_std_init``: the spread the policy starts from (0: σ = 1, baselines'),
        never below the floor."""
        super().__init__()
        self.act_dim = act_dim
        self.state_std = bool(state_std)
        self.log_std_min = None if log_std_min is None else float(log_std_min)
        out = 2 * act_dim if self.state_std else act_dim
        self.mean_net = mlp([obs_dim, *hidden, out], out_gain=0.01)
        init = float(log_std_init)
        if self.log_std_min is not None:
            init = max(init, self.log_std_min)
        if self.state_std:
            with torch.no_grad():
                self.mean_net[-1].bias[act_dim:] = init
        else:
            self.log_std = nn.Parameter(torch.full((act_dim,), init))

    def dist(self, obs_n: torch.Tensor, inference: bool = False) -> tuple[torch.Tensor, ...]:
        """(μ, log σ); log σ is (act_dim,) for the free parameter, per row otherwise."""
        h = forward_inference(self.mean_net, obs_n) if inference else self.mean_net(obs_n)
        if self.state_std:
            return h[..., : self.act_dim], self._floor(h[..., self.act_dim :])
        return h, self._floor(self.log_std)

    def _floor(self, log_std: torch.Tensor) -> torch.Tensor:
        if self.log_std_min is None:
            return log_std
        return torch.clamp(log_std, min=self.log_std_min)

    def forward(self, obs_n: torch.Tensor) -> torch.Tensor:
        return self.dist(obs_n)[0]

    def log_prob(self, obs_n: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mu, log_std = self.dist(obs_n)
        z = (actions - mu) * torch.exp(-log_std)
        return -0.5 * z.square().sum(-1) - log_std.sum(-1) - 0.5 * _LOG_2PI * self.act_dim

    def entropy(self, obs_n: torch.Tensor | None = None) -> torch.Tensor:
        """Mean entropy over ``obs_n`` (which a state-dependent std needs)."""
        if self.state_std:
            if obs_n is None:
                raise ValueError("a state-dependent std needs observations for its entropy")
            log_std = self.dist(obs_n)[1]
        else:
            log_std = self._floor(self.log_std)
        return log_std.sum(-1).mean() + 0.5 * (1.0 + _LOG_2PI) * self.act_dim

    @torch.no_grad()
    def project(self) -> None:
        """Put the free log-std back on its floor after an optimiser step."""
        if not self.state_std and self.log_std_min is not None:
            self.log_std.clamp_(min=self.log_std_min)


class ValueNet(nn.Module):
    """V_w(s)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (64, 64)) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden, 1], out_gain=1.0)

    def forward(self, obs_n: torch.Tensor) -> torch.Tensor:
        return self.net(obs_n).squeeze(-1)


class Agent(nn.Module):
    """Normaliser + policy + value: the whole learnable state of one run."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (64, 64),
        state_std: bool = False,
        log_std_min: float | None = None,
        vf_hidden: Sequence[int] | None = None,
        log_std_init: float = 0.0,
    ) -> None:
        """``vf_hidden``: the value network's widths, when not the policy's ``hidden``;
        ``log_std_init``: the policy's starting log-std."""
        super().__init__()
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.vf_hidden = self.hidden if vf_hidden is None else tuple(int(h) for h in vf_hidden)
        self.normalizer = ObsNormalizer(obs_dim)
        self.pi = GaussianPolicy(obs_dim, act_dim, hidden, state_std, log_std_min, log_std_init)
        self.v = ValueNet(obs_dim, self.vf_hidden)

    @torch.no_grad()
    def act(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[np.ndarray, float]:
        """One action for one raw observation, and its log-prob under the current policy."""
        x = torch.from_numpy(np.asarray(obs, dtype=np.float32)).unsqueeze(0)
        mu_t, log_std_t = self.pi.dist(self.normalizer(x))
        mu = mu_t[0].numpy().astype(np.float64)
        log_std = log_std_t.reshape(-1, self.act_dim)[0].numpy().astype(np.float64)
        if deterministic:
            eps = np.zeros_like(mu)
        else:
            eps = rng.standard_normal(mu.shape[0])
        action = mu + np.exp(log_std) * eps
        logp = -0.5 * float(eps @ eps) - float(log_std.sum()) - 0.5 * _LOG_2PI * mu.shape[0]
        return action.astype(np.float32), logp

    @torch.no_grad()
    def evaluate(
        self, obs: np.ndarray, actions: np.ndarray, chunk: int = 65536
    ) -> tuple[np.ndarray, np.ndarray]:
        """log π(a|s) and V(s) for many raw rows, in chunks to bound memory."""
        n = obs.shape[0]
        logp = np.empty(n, dtype=np.float32)
        values = np.empty(n, dtype=np.float32)
        const = 0.5 * _LOG_2PI * self.act_dim
        for i in range(0, n, chunk):
            x = self.normalizer(torch.from_numpy(np.ascontiguousarray(obs[i : i + chunk])))
            a = torch.from_numpy(np.ascontiguousarray(actions[i : i + chunk]))
            mu, log_std = self.pi.dist(x, inference=True)
            z = mu.sub_(a).mul_(torch.exp(-log_std))
            lp = z.square_().sum(-1).mul_(-0.5).sub_(log_std.sum(-1)).sub_(const)
            logp[i : i + chunk] = lp.numpy()
            values[i : i + chunk] = forward_inference(self.v.net, x).squeeze(-1).numpy()
        return logp, values

    @torch.no_grad()
    def value(self, obs: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """V(s) for many raw rows."""
        n = obs.shape[0]
        out = np.empty(n, dtype=np.float32)
        for i in range(0, n, chunk):
            x = self.normalizer(torch.from_numpy(np.ascontiguousarray(obs[i : i + chunk])))
            out[i : i + chunk] = forward_inference(self.v.net, x).squeeze(-1).numpy()
        return out
