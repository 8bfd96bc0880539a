"""The serial trainer's shared part: collection and learning in one process, without Zenoh.

Contract: ``SerialTrainer`` owns a run's env, run folder, resume, counters and progress log,
and its loop: each iteration collects ``_next_chunk()`` transitions and learns from them
(``_iterate``), writes one progress row and a checkpoint. A family's trainer (PPO's in
``learner.trainer``, SAC's in ``learner.sac.trainer``) fills in the agent and what acts and
learns (``_build``), its part of the checkpoint, the iteration and its gradient-step counts.
A serial run is the reference an asynchronous run is compared with at equal transitions.
"""

from __future__ import annotations

import json
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch

from ppor.envs.collector import ActingPolicy, EpisodeRecord
from ppor.envs.registry import make_env
from ppor.errors import PporError
from ppor.learner.checkpoint import load_agent_state, load_checkpoint, save_checkpoint
from ppor.learner.progress import ProgressLog


class LearnerConfig(Protocol):
    """What the shared parts read of a family's config."""

    variant: str
    batch_size: int
    minibatch_size: int

    def validate(self) -> Any: ...

    def to_dict(self) -> dict: ...

    def build_agent(self, obs_dim: int, act_dim: int) -> Any: ...


@dataclass(frozen=True)
class RunSpec:
    """What ``ppor train`` was asked to do; saved as the run's resolved config."""

    env: str
    total_steps: int
    seed: int
    out: str
    config: LearnerConfig
    preset: str
    torch_threads: int = 1
    # keep the policy each time the run passes a multiple of this many transitions (0: off)
    keep_every: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "total_steps": self.total_steps,
            "seed": self.seed,
            "out": self.out,
            "preset": self.preset,
            "torch_threads": self.torch_threads,
            "keep_every": self.keep_every,
            "config": self.config.to_dict(),
        }

    @staticmethod
    def from_dict(d: dict[str, Any], config: LearnerConfig) -> RunSpec:
        """The spec ``to_dict`` saved, with its config as its family reads it
        (``learner.families.run_spec_from_dict``)."""
        return RunSpec(
            env=d["env"],
            total_steps=int(d["total_steps"]),
            seed=int(d["seed"]),
            out=d["out"],
            preset=d["preset"],
            torch_threads=int(d.get("torch_threads", 1)),
            keep_every=int(d.get("keep_every", 0)),
            config=config,
        )


ProgressFn = Callable[[int, dict[str, float]], None]
KEPT_POLICIES = "policies"  # the run folder's kept policies (``--keep-every``)


def kept_policy_path(out: Path, steps: int) -> Path:
    """Where a run keeps its policy after ``steps`` transitions."""
    return out / KEPT_POLICIES / f"steps-{steps:09d}.pt"


def kept_policies(out: Path) -> list[tuple[int, Path]]:
    """A run's kept policies as (transitions, file), in order."""
    found = []
    for path in (out / KEPT_POLICIES).glob("steps-*.pt"):
        try:
            found.append((int(path.stem.removeprefix("steps-")), path))
        except ValueError:
            continue  # not a name keep_policy writes
    return sorted(found)


class SerialTrainer(ABC):
    """Owns the env, agent and learner of one run, and its run folder (see the module)."""

    CHECKPOINT = "checkpoint.pt"
    EXTRA_FIELDS: list[str] = []

    def __init__(self, spec: RunSpec, resume: bool = False) -> None:
        self.spec = spec
        self.cfg = spec.config.validate()
        self.out = Path(spec.out)
        torch.set_num_threads(spec.torch_threads)
        torch.manual_seed(spec.seed)
        self.env = make_env(spec.env, seed=spec.seed)
        obs_dim = self.env.observation_space.shape[0]
        act_dim = self.env.action_space.shape[0]
        self._build(obs_dim, act_dim)
        self.iteration = 0
        self.wall_offset = 0.0
        self.learn_s = 0.0  # the learner's own seconds over every session of the run
        self._run_start: float | None = None
        if resume:
            self._resume()
        else:
            self.out.mkdir(parents=True, exist_ok=True)
            if (self.out / self.CHECKPOINT).exists():
                raise PporError(f"{self.out} already holds a run; pass --resume or another --out")
        (self.out / "config.json").write_text(json.dumps(spec.to_dict(), indent=2) + "\n")

    @abstractmethod
    def _build(self, obs_dim: int, act_dim: int) -> None:
        """``agent``, ``variant`` (what learns) and ``collector`` (what acts with it)."""

    # -- state ------------------------------------------------------------------------------
    @abstractmethod
    def _learner_state(self) -> dict[str, Any]:
        """The family's part of the checkpoint."""

    @abstractmethod
    def _load_learner_state(self, st: dict[str, Any]) -> None: ...

    def state(self) -> dict[str, Any]:
        c = self.collector
        return {
            "agent": self.agent.state_dict(),
            **self._learner_state(),
            "iteration": self.iteration,
            "steps": c.total_steps,
            "episodes": c.total_episodes,
            "recent_returns": [e.ret for e in c.episodes],
            "recent_lengths": [e.length for e in c.episodes],
            "recent_success": [-1.0 if e.success is None else e.success for e in c.episodes],
            "collector_rng": c.rng.bit_generator.state,
            "wall_s": self.wall_s(),
            "learn_s": self.learn_s,
            "spec": self.spec.to_dict(),
        }

    def _resume(self) -> None:
        st = load_checkpoint(self.out / self.CHECKPOINT)
        env = st["spec"]["env"]
        if env != self.spec.env:
            raise PporError(f"run in {self.out} is on env {env!r}, not {self.spec.env!r}")
        load_agent_state(self.agent, st, self.out / self.CHECKPOINT)
        self._load_learner_state(st)
        self.iteration = int(st["iteration"])
        c = self.collector
        c.total_steps, c.total_episodes = int(st["steps"]), int(st["episodes"])
        for r, n, s in zip(
            st["recent_returns"], st["recent_lengths"], st["recent_success"], strict=True
        ):
            c.episodes.append(EpisodeRecord(float(r), int(n), None if s < 0 else float(s)))
        c.rng.bit_generator.state = st["collector_rng"]
        # The env's episode in progress at save time is not restorable: start a fresh one.
        c._reset_seed = self.spec.seed + 1000 * self.iteration
        self.wall_offset = float(st["wall_s"])
        self.learn_s = float(st.get("learn_s", 0.0))

    def save(self) -> None:
        save_checkpoint(self.out / self.CHECKPOINT, self.state())

    def keep_policy(self) -> Path:
        """The policy as it is now, kept for evaluation at this transition count: the
        agent's weights (its observation normaliser with them) and the run's spec only,
        without the buffer or the optimiser, so a run can keep one per batch."""
        steps = self.collector.total_steps
        path = kept_policy_path(self.out, steps)
        state = {"agent": self.agent.state_dict(), "steps": steps, "iteration": self.iteration}
        save_checkpoint(path, {**state, "spec": self.spec.to_dict()})
        return path

    # -- loop -------------------------------------------------------------------------------
    @abstractmethod
    def _next_chunk(self) -> int:
        """Transitions of the next iteration; 0 ends the run."""

    @abstractmethod
    def _iterate(self, n: int) -> dict[str, float]:
        """Collect ``n`` transitions and learn from them; the iteration's statistics."""

    @abstractmethod
    def gradient_steps(self) -> tuple[int, int]:
        """Gradient steps so far of the policy (actor) and of the value function (critics)."""

    def run(self, progress: ProgressFn | None = None) -> list[dict[str, float]]:
        """Iterate until ``total_steps``; write CSV, TensorBoard and checkpoints as it goes."""
        rows: list[dict[str, float]] = []
        t_start = self._run_start = time.perf_counter()
        with ProgressLog(self.out, self.iteration > 0, self.EXTRA_FIELDS) as log:
            while self.collector.total_steps < self.spec.total_steps:
                t0 = time.perf_counter()
                before = self.collector.total_steps
                n = self._next_chunk()
                if n == 0:
                    break
                stats = self._iterate(n)
                self.iteration += 1
                dt = time.perf_counter() - t0
                row = {
                    "iteration": self.iteration,
                    "steps": self.collector.total_steps,
                    "episodes": self.collector.total_episodes,
                    "mean_return_100": self.collector.mean_return(),
                    "success_rate_100": self.collector.success_rate(),
                    "iteration_s": dt,
                    "steps_per_s": n / dt,
                    "wall_s": self.wall_s(),
                    **stats,
                }
                row["policy_steps"], row["value_steps"] = self.gradient_steps()
                row["learn_s"] = self.learn_s
                log.write(row)
                rows.append(row)
                self.save()
                every = self.spec.keep_every
                if every and self.collector.total_steps // every > before // every:
                    self.keep_policy()
                if progress is not None:
                    progress(self.collector.total_steps, row)
        self.wall_offset += time.perf_counter() - t_start
        self._run_start = None
        return rows

    def wall_s(self) -> float:
        """Training wall time over all sessions of this run."""
        running = 0.0 if self._run_start is None else time.perf_counter() - self._run_start
        return self.wall_offset + running


Policy = Callable[[np.ndarray], np.ndarray]


def mean_return(
    env_name: str, make_policy: Callable[[gym.Env], Policy], episodes: int, seed: int
) -> float:
    """Mean undiscounted return of ``make_policy(env)`` (raw obs -> action) on fresh seeded
    episodes; actions are clipped to the env's box as in training."""
    env = make_env(env_name, seed=seed)
    policy = make_policy(env)
    low, high = env.action_space.low, env.action_space.high
    out = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        ret, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(np.clip(policy(obs), low, high))
            ret += float(r)
            done = term or trunc
        out.append(ret)
    env.close()
    return float(np.mean(out))


def random_policy_return(env_name: str, episodes: int, seed: int) -> float:
    """Mean return of uniform random actions: the floor a learning run must rise above."""
    rng = np.random.default_rng(seed)

    def make(env: gym.Env) -> Policy:
        space = env.action_space
        return lambda _obs: rng.uniform(space.low, space.high).astype(np.float32)

    return mean_return(env_name, make, episodes, seed)


def greedy_policy_return(env_name: str, agent: ActingPolicy, episodes: int, seed: int) -> float:
    """Mean return of the policy's mean action."""
    rng = np.random.default_rng(seed)
    return mean_return(
        env_name,
        lambda _env: lambda obs: agent.act(obs, rng, deterministic=True)[0],
        episodes,
        seed,
    )
