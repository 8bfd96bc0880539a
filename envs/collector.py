"""Collects on-policy batches from a Gymnasium env for the serial trainer.

Actions are stored as sampled (their log-prob is μ's), and clipped to the env's box only on
the way to the env, as in baselines.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Protocol

import gymnasium as gym
import numpy as np

from ppor.replaymath.buffer import Batch


class ActingPolicy(Protocol):
    """What the collector acts with: ppor's PPO ``Agent``, or SAC's ``ScaledActor``."""

    def act(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[np.ndarray, float]: ...


@dataclass(frozen=True)
class EpisodeRecord:
    ret: float
    length: int
    success: float | None  # the last step's info["is_success"], when the env reports it


class Collector:
    """Steps one env with the agent's policy; episodes continue across batches."""

    def __init__(self, env: gym.Env, agent: ActingPolicy, seed: int) -> None:
        self.env = env
        self.agent = agent
        self.rng = np.random.default_rng(seed)
        self._reset_seed: int | None = seed  # only the first reset is seeded
        self._obs: np.ndarray | None = None
        self._ep_ret = 0.0
        self._ep_len = 0
        self.episodes: deque[EpisodeRecord] = deque(maxlen=100)
        self.total_episodes = 0
        self.total_steps = 0
        low, high = env.action_space.low, env.action_space.high
        self._low = low.astype(np.float32)
        self._high = high.astype(np.float32)

    def _reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=self._reset_seed)
        self._reset_seed = None
        self._ep_ret, self._ep_len = 0.0, 0
        return np.asarray(obs, dtype=np.float32)

    def collect(self, n: int, policy_version: int = 0) -> tuple[Batch, list[EpisodeRecord]]:
        """n transitions with the current policy, and the episodes that ended among them."""
        d_obs = self.env.observation_space.shape[0]
        d_act = self.env.action_space.shape[0]
        obs_buf = np.empty((n, d_obs), np.float32)
        next_buf = np.empty((n, d_obs), np.float32)
        act_buf = np.empty((n, d_act), np.float32)
        rew = np.empty(n, np.float32)
        term = np.zeros(n, bool)
        trunc = np.zeros(n, bool)
        logp = np.empty(n, np.float32)
        finished: list[EpisodeRecord] = []
        if self._obs is None:
            self._obs = self._reset()
        for t in range(n):
            obs = self._obs
            action, lp = self.agent.act(obs, self.rng)
            nxt, r, terminated, truncated, info = self.env.step(
                np.clip(action, self._low, self._high)
            )
            nxt = np.asarray(nxt, dtype=np.float32)
            obs_buf[t], next_buf[t], act_buf[t] = obs, nxt, action
            rew[t], term[t], trunc[t], logp[t] = r, terminated, truncated, lp
            self._ep_ret += float(r)
            self._ep_len += 1
            if terminated or truncated:
                succ = info.get("is_success")
                rec = EpisodeRecord(
                    self._ep_ret, self._ep_len, None if succ is None else float(succ)
                )
                finished.append(rec)
                self.episodes.append(rec)
                self.total_episodes += 1
                self._obs = self._reset()
            else:
                self._obs = nxt
        self.total_steps += n
        seg_end = term | trunc
        seg_end[-1] = True
        batch = Batch(
            obs=obs_buf,
            next_obs=next_buf,
            actions=act_buf,
            rewards=rew,
            terminated=term,
            truncated=trunc,
            seg_end=seg_end,
            logp_mu=logp,
            policy_version=np.full(n, policy_version, np.int64),
        )
        return batch, finished

    def mean_return(self) -> float:
        return float(np.mean([e.ret for e in self.episodes])) if self.episodes else float("nan")

    def success_rate(self) -> float:
        s = [e.success for e in self.episodes if e.success is not None]
        return float(np.mean(s)) if s else float("nan")
