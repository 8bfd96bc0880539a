"""Agent ⇄ Weights message: what the learner publishes and actors and the replay server adopt.

The message carries the acting policy's parameters and the normaliser statistics, so a
receiver rebuilds exactly the function the learner had; the architecture travels in
``meta`` (see ``policy.architecture``).
"""

from __future__ import annotations

import numpy as np
import torch

from ppor.policy.architecture import SAC, Architecture, architecture_of
from ppor.policy.networks import Agent
from ppor.policy.sac_networks import SACActingPolicy, SACAgent
from ppor.protocol.messages import Weights

ActingPolicy = Agent | SACActingPolicy


def _floats(values: np.ndarray) -> str:
    return ",".join(repr(float(x)) for x in np.asarray(values).ravel())


def agent_to_weights(agent: Agent, version: int, **meta: int | float | str | bool) -> Weights:
    """A Weights message of the agent's current parameters (copies, safe to keep)."""
    params = {
        name: t.detach().to(torch.float32).numpy().copy() for name, t in agent.named_parameters()
    }
    norm = agent.normalizer.state_arrays()
    arch: dict[str, int | float | str | bool] = {
        "hidden": ",".join(map(str, agent.hidden)),
        "state_std": agent.pi.state_std,
    }
    if agent.pi.log_std_min is not None:
        arch["log_std_min"] = agent.pi.log_std_min
    if agent.vf_hidden != agent.hidden:
        arch["vf_hidden"] = ",".join(map(str, agent.vf_hidden))
    return Weights(
        version=version,
        obs_dim=agent.obs_dim,
        act_dim=agent.act_dim,
        params=params,
        norm_mean=norm["mean"],
        norm_var=norm["var"],
        norm_count=float(norm["count"]),
        meta={**arch, **meta},
    )


def sac_to_weights(
    agent: SACAgent,
    low: np.ndarray,
    high: np.ndarray,
    version: int,
    **meta: int | float | str | bool,
) -> Weights:
    """A Weights message of a SAC agent's actor (the critics stay with the learner), for an
    env whose Box is [low, high]; the normaliser fields are the identity (SAC acts on raw
    observations)."""
    params = {
        f"actor.{name}": t.detach().to(torch.float32).numpy().copy()
        for name, t in agent.actor.named_parameters()
    }
    arch: dict[str, int | float | str | bool] = {
        "family": SAC,
        "hidden": ",".join(map(str, agent.hidden)),
        "action_low": _floats(low),
        "action_high": _floats(high),
    }
    return Weights(
        version=version,
        obs_dim=agent.obs_dim,
        act_dim=agent.act_dim,
        params=params,
        norm_mean=np.zeros(agent.obs_dim),
        norm_var=np.ones(agent.obs_dim),
        norm_count=0.0,
        meta={**arch, **meta},
    )


def build_policy(arch: Architecture, obs_dim: int, act_dim: int) -> ActingPolicy:
    """A fresh policy of ``arch`` (ValueError when it cannot fit ``act_dim``)."""
    if arch.family == SAC:
        if not (len(arch.action_low) == len(arch.action_high) == act_dim):
            raise ValueError(
                f"sac weights: action bounds of {len(arch.action_low)} and "
                f"{len(arch.action_high)} values for act_dim {act_dim}"
            )
        low, high = np.array(arch.action_low), np.array(arch.action_high)
        return SACActingPolicy(obs_dim, act_dim, arch.hidden, low, high)
    return Agent(obs_dim, act_dim, arch.hidden, arch.state_std, arch.log_std_min, arch.vf_hidden)


def load_weights(agent: ActingPolicy, w: Weights) -> None:
    """Copy a Weights message into an existing policy of the same architecture."""
    own = dict(agent.named_parameters())
    if set(own) != set(w.params):
        missing = sorted(set(own) ^ set(w.params))
        raise ValueError(f"weights v{w.version} do not fit this agent: {missing[:4]}")
    with torch.no_grad():
        for name, arr in w.params.items():
            p = own[name]
            if tuple(p.shape) != arr.shape:
                raise ValueError(f"weights v{w.version}: {name} has shape {arr.shape}")
            p.copy_(torch.from_numpy(np.array(arr, dtype=np.float32)))
    agent.normalizer.load_arrays(w.norm_mean, w.norm_var, w.norm_count)


def weights_to_agent(w: Weights) -> ActingPolicy:
    """A fresh policy built from a Weights message (for actors and the replay server)."""
    agent = build_policy(architecture_of(w), w.obs_dim, w.act_dim)
    load_weights(agent, w)
    agent.eval()
    return agent


def _probe_rows(obs_dim: int) -> torch.Tensor:
    """Observations a policy is tried on before it may act: the origin, ±3 in every
    coordinate, and two seeded draws of scale 10 (past the normaliser's clip)."""
    g = torch.Generator().manual_seed(0)
    rows = [torch.zeros(obs_dim), torch.full((obs_dim,), 3.0), torch.full((obs_dim,), -3.0)]
    rows += list(10.0 * torch.randn((2, obs_dim), generator=g))
    return torch.stack(rows)


_PROBES: dict[int, torch.Tensor] = {}


@torch.no_grad()
def acts_finitely(policy: ActingPolicy) -> bool:
    """Whether the policy's action distribution is finite on the probe observations: weights
    whose parameters are finite can still overflow (a log-std of 100, a 1e30 weight), and
    such a policy must be refused, never act (one batched forward, about 0.1 ms)."""
    x = _PROBES.get(policy.obs_dim)
    if x is None:
        x = _PROBES[policy.obs_dim] = _probe_rows(policy.obs_dim)
    if isinstance(policy, SACActingPolicy):
        mu, log_std = policy.actor.dist(x)
    else:
        mu, log_std = policy.pi.dist(policy.normalizer(x))
    return bool(torch.isfinite(mu).all() and torch.isfinite(log_std.double().exp()).all())
