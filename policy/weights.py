"""Agent ⇄ Weights message: what the learner publishes and actors and the replay server adopt.

The message carries the policy and value parameters and the normaliser statistics, so a
receiver rebuilds exactly the function the learner had; the architecture travels in
``meta``: ``hidden`` (the widths), ``state_std`` and ``log_std_min`` (absent: no floor).
"""

from __future__ import annotations

import numpy as np
import torch

from ppor.policy.networks import Agent
from ppor.protocol.messages import Weights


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


Architecture = tuple[tuple[int, ...], bool, float | None]


def architecture_of(w: Weights) -> Architecture:
    """(hidden widths, state-dependent std, log-std floor): what an agent must be built as."""
    text = str(w.meta.get("hidden", "64,64"))
    try:
        hidden = tuple(int(x) for x in text.split(",") if x)
    except ValueError:
        raise ValueError(f"weights v{w.version}: bad hidden widths {text!r}") from None
    floor = w.meta.get("log_std_min")
    if floor is not None and not isinstance(floor, (int, float)):
        raise ValueError(f"weights v{w.version}: bad log_std_min {floor!r}")
    return hidden, bool(w.meta.get("state_std", False)), None if floor is None else float(floor)


def load_weights(agent: Agent, w: Weights) -> None:
    """Copy a Weights message into an existing agent of the same shape."""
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


def weights_to_agent(w: Weights) -> Agent:
    """A fresh agent built from a Weights message (for actors and the replay server)."""
    hidden, state_std, floor = architecture_of(w)
    agent = Agent(w.obs_dim, w.act_dim, hidden, state_std, floor)
    load_weights(agent, w)
    agent.eval()
    return agent
