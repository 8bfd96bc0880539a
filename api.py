"""ppor from Python (a notebook, a script), as Stable-Baselines3 is used: train a run,
evaluate it, load its policy and act. The command line calls the same functions (``ppor
train`` → :func:`train`, ``ppor eval`` → :func:`evaluate`), so a run made either way is the
same run folder.

    import ppor
    folder = ppor.train("ur5-sim", variant="replay", steps=8000, out="runs/demo", lr=3e-4)
    print(ppor.evaluate(folder, episodes=10, deterministic=True).mean_return)
    policy = ppor.load_policy(folder)
    action = policy.act(obs)                      # obs: the env's raw observation
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ppor.errors import PporError

__all__ = ["Policy", "evaluate", "load_policy", "train"]


def train(
    env: str = "fetchreach-dense",
    variant: str | None = None,
    steps: int = 150_000,
    *,
    seed: int = 0,
    out: str | Path | None = None,
    preset: str | None = None,
    resume: bool = False,
    threads: int = 1,
    progress: bool = False,
    keep_every: int | None = None,
    **knobs: Any,
) -> Path:
    """Train in this process (serial mode) and return the run folder. ``knobs`` are the
    learner flags of ``ppor train`` by their Python names: ``lr=1e-4``, ``off_minibatches=4``,
    ``vf_clip="off"``, ``hidden=(256, 256)`` for SAC. An unknown name is refused.
    ``keep_every``: ``ppor train --keep-every``."""
    from ppor.learner.commands import run_training
    from ppor.learner.knobs import KNOBS, SAC_KNOBS

    known = {k.dest: k for k in KNOBS + SAC_KNOBS}
    unknown = sorted(set(knobs) - set(known))
    if unknown:
        raise PporError(f"unknown learner option(s) {', '.join(unknown)} (see ppor train --help)")
    given = {k: (",".join(map(str, v)) if isinstance(v, tuple | list) else v)
             for k, v in knobs.items()}  # fmt: skip
    folder, _ = run_training(
        env, variant, steps, seed, Path(out) if out else None, preset, resume, threads,
        not progress, given, keep_every,
    )  # fmt: skip
    return folder


def evaluate(run: str | Path, episodes: int = 10, deterministic: bool = False, **options: Any):
    """``ppor eval``: the run's policy for ``episodes`` episodes; an ``EvalResult`` with
    ``mean_return``, ``std_return``, ``success_rate`` and the per-episode figures.
    ``options``: ``seed``, ``video`` (a .gif or .mp4 path), ``width``, ``height``,
    ``max_steps``."""
    from ppor.experiments.evaluate import ensure_offscreen_gl

    if options.get("video") is not None:
        ensure_offscreen_gl()
    from ppor.experiments.evaluate import evaluate as run_episodes

    video = options.pop("video", None)
    return run_episodes(
        Path(run), episodes, deterministic, video=None if video is None else Path(video), **options
    )


@dataclass
class Policy:
    """A run's trained policy, with its observation normaliser: raw observation in, the
    action to send out (in the env's box)."""

    env: str
    agent: Any
    low: np.ndarray
    high: np.ndarray
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The action for one observation: the mean action, or a sample when not
        ``deterministic``; clipped to the env's box, as training and ``ppor eval`` do."""
        action, _ = self.agent.act(np.asarray(obs), self._rng, deterministic=deterministic)
        return np.clip(action, self.low, self.high)


def load_policy(run: str | Path, seed: int = 0) -> Policy:
    """The policy of a serial (``checkpoint.pt``) or service (``learner.pt``) run folder."""
    from ppor.envs.registry import make_env
    from ppor.experiments.evaluate import build_agent, load_run

    loaded = load_run(Path(run))
    env = make_env(loaded.env, seed=seed)
    try:
        space = env.action_space
        agent = build_agent(loaded, env.observation_space.shape[0], space.shape[0], space)
        return Policy(loaded.env, agent, space.low.copy(), space.high.copy(), seed)
    finally:
        env.close()
