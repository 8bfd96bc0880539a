"""The observation normaliser: its statistics, and that it survives a checkpoint."""

from __future__ import annotations

import numpy as np
import torch

from ppor.learner.checkpoint import load_checkpoint, save_checkpoint
from ppor.policy.networks import Agent
from ppor.policy.normalizer import ObsNormalizer


def test_running_statistics_match_numpy() -> None:
    rng = np.random.default_rng(0)
    norm = ObsNormalizer(4)
    chunks = [rng.normal(3.0, 2.0, (n, 4)) for n in (10, 500, 37)]
    for c in chunks:
        norm.update(c)
    all_x = np.concatenate(chunks)
    np.testing.assert_allclose(norm.mean.numpy(), all_x.mean(0), rtol=1e-4)
    np.testing.assert_allclose(norm.var.numpy(), all_x.var(0), rtol=1e-3)
    out = norm(torch.from_numpy(all_x.astype(np.float32))).numpy()
    np.testing.assert_allclose(out.mean(0), 0.0, atol=1e-3)
    assert np.abs(norm(torch.full((1, 4), 1e9)).numpy()).max() == norm.clip


def test_normalizer_survives_checkpoint_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(1)
    agent = Agent(6, 2)
    agent.normalizer.update(rng.normal(5.0, 3.0, (1000, 6)))
    obs = rng.normal(5.0, 3.0, (20, 6)).astype(np.float32)
    act = rng.standard_normal((20, 2)).astype(np.float32)
    before = agent.evaluate(obs, act)
    save_checkpoint(tmp_path / "c.pt", {"agent": agent.state_dict()})
    fresh = Agent(6, 2)
    fresh.load_state_dict(load_checkpoint(tmp_path / "c.pt")["agent"])
    for k in ("mean", "var", "count"):
        assert torch.equal(getattr(fresh.normalizer, k), getattr(agent.normalizer, k))
    after = fresh.evaluate(obs, act)
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[1], after[1])
    # the float32 hot-path copies were rebuilt, not left at their defaults
    assert not torch.equal(fresh.normalizer._shift, torch.zeros(6))
