"""Stable-Baselines3 PPO and SAC as experiment variants, on ppor's own wrapped envs.

A peer run writes the same ``progress.csv`` columns as ``ppor train`` (the 100-episode
average of training episodes, logged every ``log_every`` transitions), so the report treats
both alike. SB3 comes with the ``[peers]`` extra; ``require_sb3`` refuses a peer variant in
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

import numpy as np

from ppor.errors import PporError

PEERS = {"sb3-ppo": "ppo", "sb3-sac": "sac"}
FIELDS = ["iteration", "steps", "episodes", "mean_return_100", "success_rate_100", "wall_s"]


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
