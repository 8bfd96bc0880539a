"""Stable-Baselines3 PPO and SAC as experiment variants, on ppor's own wrapped envs.

A peer run writes the same ``progress.csv`` columns as ``ppor train`` (the 100-episode
average of training episodes, logged every ``log_every`` transitions), so the report treats
both alike. Its compute columns are counted, not inferred from SB3's settings: every
``step()`` of the actor's and the critic's optimisers (PPO's one optimiser steps both), and
the seconds spent inside SB3's ``train()``, collection left out, as ``ppor train`` counts its
own. SB3 comes with the ``[peers]`` extra; ``require_sb3`` refuses a peer variant in
one line without it. Peer runs do not resume: an interrupted one starts again.

Run as ``python -m ppor.experiments.peers ALGO ENV STEPS SEED OUT LOG_EVERY``.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from ppor.errors import PporError

PEERS = {"sb3-ppo": "ppo", "sb3-sac": "sac"}
FIELDS = [
    "iteration", "steps", "episodes", "mean_return_100", "success_rate_100", "wall_s",
    "policy_steps", "value_steps", "learn_s",
]  # fmt: skip


class LearnCost:
    """Gradient steps and learner seconds of an SB3 model, counted as they happen."""

    def __init__(self, model: Any) -> None:
        self.policy_steps = 0
        self.value_steps = 0
        self.learn_s = 0.0
        policy = model.policy
        if hasattr(policy, "actor") and hasattr(policy, "critic"):  # SAC: two optimisers
            self._count(policy.actor.optimizer, "policy_steps")
            self._count(policy.critic.optimizer, "value_steps")
        else:  # PPO: one optimiser, one loss for the policy and the value function
            self._count(policy.optimizer, "policy_steps", "value_steps")
        train = model.train

        def timed_train(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return train(*args, **kwargs)
            finally:
                self.learn_s += time.perf_counter() - t0

        model.train = timed_train

    def _count(self, optimizer: Any, *names: str) -> None:
        def hook(*_: Any) -> None:
            for name in names:
                setattr(self, name, getattr(self, name) + 1)

        optimizer.register_step_post_hook(hook)


def require_sb3(variant: str) -> None:
    """Refuse a peer variant, in one line, when Stable-Baselines3 cannot be imported."""
    try:
        import stable_baselines3  # noqa: F401
    except ImportError as exc:
        raise PporError(
            f"variant {variant} needs Stable-Baselines3 ({exc}); install it with "
            "pip install 'ppor[peers]'"
        ) from None


def run_peer(algo: str, env_name: str, steps: int, seed: int, out: Path, log_every: int) -> None:
    """Train SB3 ``algo`` (ppo or sac) with its defaults for ``steps`` transitions."""
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import BaseCallback

    from ppor.envs.registry import make_env

    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(env_name, seed=seed)
    env.reset(seed=seed)
    cls = {"ppo": PPO, "sac": SAC}[algo]
    model = cls("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    cost = LearnCost(model)
    (out / "config.json").write_text(
        json.dumps(
            {"peer": f"sb3-{algo}", "env": env_name, "total_steps": steps, "seed": seed,
             "sb3_defaults": True, "policy": str(model.policy_kwargs or "default")},
            indent=2,
        ) + "\n"
    )  # fmt: skip

    class Progress(BaseCallback):
        """Episode returns from the training rollouts, as ppor's collector records them."""

        def __init__(self, writer: csv.DictWriter, fh) -> None:
            super().__init__()
            self.writer, self.fh = writer, fh
            self.returns: deque[float] = deque(maxlen=100)
            self.success: deque[float] = deque(maxlen=100)
            self.ep_ret = 0.0
            self.episodes = 0
            self.t0 = time.perf_counter()
            self.rows = 0

        def _on_step(self) -> bool:
            self.ep_ret += float(self.locals["rewards"][0])
            if self.locals["dones"][0]:
                info = self.locals["infos"][0]
                self.returns.append(self.ep_ret)
                if "is_success" in info:
                    self.success.append(float(info["is_success"]))
                self.ep_ret = 0.0
                self.episodes += 1
            # and at the last transition, as `ppor train` logs its last partial batch, so
            # the report has a row at --steps
            if self.num_timesteps % log_every == 0 or self.num_timesteps == steps:
                self.rows += 1
                self.writer.writerow(
                    {
                        "iteration": self.rows,
                        "steps": self.num_timesteps,
                        "episodes": self.episodes,
                        "mean_return_100": _fmt(_mean(self.returns)),
                        "success_rate_100": _fmt(_mean(self.success)),
                        "wall_s": f"{time.perf_counter() - self.t0:.3f}",
                        "policy_steps": cost.policy_steps,
                        "value_steps": cost.value_steps,
                        "learn_s": f"{cost.learn_s:.3f}",
                    }
                )
                self.fh.flush()
            return True

    with open(out / "progress.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=FIELDS)
        writer.writeheader()
        model.learn(total_timesteps=steps, callback=Progress(writer, fh))
    env.close()


def _mean(xs: deque[float]) -> float:
    return float(np.mean(xs)) if xs else float("nan")


def _fmt(v: float) -> str:
    return "" if not np.isfinite(v) else f"{v:.6g}"


def main(argv: list[str]) -> int:
    algo, env_name, steps, seed, out, log_every = argv
    run_peer(algo, env_name, int(steps), int(seed), Path(out), int(log_every))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
