"""The Python API: train, evaluate, load a policy and act, as the README's example does."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ppor
from ppor.envs.registry import make_env
from ppor.errors import PporError


def test_train_evaluate_load_and_act(tmp_path) -> None:
    folder = ppor.train(
        "ur5-sim", variant="replay", steps=1000, out=tmp_path / "run", batch_size=500,
        minibatch_size=50, on_epochs=1, off_epochs=1, lr=1e-4, vf_clip="off",
    )  # fmt: skip
    config = json.loads((folder / "config.json").read_text())["config"]
    assert config["lr"] == 1e-4 and config["vf_clip"] is None and config["batch_size"] == 500
    assert (folder / "checkpoint.pt").exists()
    result = ppor.evaluate(folder, episodes=2, deterministic=True, max_steps=20)
    assert len(result.returns) == 2 and np.isfinite(result.mean_return)
    policy = ppor.load_policy(folder)
    env = make_env("ur5-sim", seed=3)
    obs, _ = env.reset(seed=3)
    action = policy.act(obs)
    assert action.shape == env.action_space.shape
    assert np.all(action >= env.action_space.low) and np.all(action <= env.action_space.high)
    # the policy is the trained one: its mean action is the agent's
    again = ppor.load_policy(folder)
    assert np.array_equal(again.act(obs), action)
    env.close()


def test_an_unknown_option_is_refused_by_name(tmp_path) -> None:
    with pytest.raises(PporError, match="learning_rate"):
        ppor.train("ur5-sim", steps=1000, out=tmp_path / "x", learning_rate=1e-3)
