"""Environment names a user passes to ``--env``, and the wrappers that make them uniform.

Every env here has a flat float32 Box observation, a Box action and ``info["is_success"]``
where the task defines success.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ppor.errors import PporError

FETCH_IDS = {"fetchreach": "FetchReach-v4", "fetchreach-dense": "FetchReachDense-v4"}
ENV_NAMES = (*FETCH_IDS, "ur5-sim", "gym:<id>")


class GoalObservation(gym.ObservationWrapper):
    """observation ‖ desired_goal: the 13-D observation of the paper's FetchReach runs."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        dim = space["observation"].shape[0] + space["desired_goal"].shape[0]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([observation["observation"], observation["desired_goal"]]).astype(
            np.float32
        )


class Float32Observation(gym.ObservationWrapper):
    """Casts a Box observation to float32, the dtype of every buffer and message."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(
            space.low.astype(np.float32), space.high.astype(np.float32), space.shape, np.float32
        )

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(observation, dtype=np.float32)


def _check_boxes(env: gym.Env, name: str) -> None:
    obs, act = env.observation_space, env.action_space
    if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
        raise PporError(f"env {name!r} needs a flat Box observation space, it has {obs}")
    if not isinstance(act, gym.spaces.Box) or len(act.shape) != 1:
        raise PporError(f"env {name!r} needs a flat Box action space, it has {act}")


def _gymnasium_robotics():  # -> module
    """Import gymnasium-robotics without its import-time notice about the Adroit tasks
    (printed to stderr by 1.4.x on every import; ppor uses none of them)."""
    import contextlib
    import io

    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics
    return gymnasium_robotics


def make_env(name: str, seed: int | None = None, **options: Any) -> gym.Env:
    """Build the env named ``name``: fetchreach, fetchreach-dense, ur5-sim or gym:<id>."""
    if name in FETCH_IDS:
        gym.register_envs(_gymnasium_robotics())
        env: gym.Env = GoalObservation(gym.make(FETCH_IDS[name], **options))
    elif name == "ur5-sim":
        from ppor.ur5.sim.reacher import make_ur5_reacher

        env = make_ur5_reacher(seed=seed, **options)
    elif name.startswith("gym:"):
        env_id = name[4:]
        try:
            env = gym.make(env_id, **options)
        except gym.error.Error as exc:
            raise PporError(f"gymnasium cannot make {env_id!r}: {exc}") from None
        _check_boxes(env, name)
        env = Float32Observation(env)
    else:
        raise PporError(f"unknown env {name!r} (choose from {', '.join(ENV_NAMES)})")
    _check_boxes(env, name)
    env.action_space.seed(seed)
    return env
