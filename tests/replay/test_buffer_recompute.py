"""The FIFO buffer of whole batches, and the buffer-wide recompute."""

from __future__ import annotations

import numpy as np
import pytest

from ppor.bench.common import synthetic_batch
from ppor.replaymath.buffer import Batch, ReplayBuffer
from ppor.replaymath.recompute import RecomputeConfig, recompute
from ppor.replaymath.returns import gae, next_values_from, vtrace


def make(n: int, version: int, seed: int = 0) -> Batch:
    return synthetic_batch(n, 3, 2, 7, np.random.default_rng(seed + version), version)


def test_fifo_evicts_whole_oldest_batches() -> None:
    buf = ReplayBuffer(capacity=250)
    for v in range(5):
        buf.add(make(100, v))
    assert len(buf) == 200 and buf.num_batches == 2
    versions = buf.flat().policy_version
    assert set(np.unique(versions)) == {3, 4}
    np.testing.assert_array_equal(buf.ages(), [1] * 100 + [0] * 100)


def test_capacity_exactly_full_and_oversized_batch() -> None:
    buf = ReplayBuffer(capacity=300)
    for v in range(4):
        buf.add(make(100, v))
    assert len(buf) == 300
    buf.add(make(500, 9))  # the newest batch is kept even when alone it exceeds capacity
    assert len(buf) == 500 and buf.num_batches == 1


def test_batch_validation() -> None:
    b = make(10, 0)
    with pytest.raises(ValueError, match="rows"):
        Batch(**{**b.__dict__, "rewards": b.rewards[:5]})
    seg = b.seg_end.copy()
    seg[-1] = False
    with pytest.raises(ValueError, match="last row"):
        Batch(**{**b.__dict__, "seg_end": seg})


def test_recompute_matches_per_batch_computation() -> None:
    buf = ReplayBuffer(capacity=1000)
    for v in range(3):
        buf.add(make(90, v))
    flat = buf.flat()
    rng = np.random.default_rng(5)
    n = len(flat)
    logp = flat.logp_mu + rng.normal(0, 0.5, n).astype(np.float32)
    values = rng.standard_normal(n)
    end_values = rng.standard_normal(int(flat.seg_end.sum()))
    cfg = RecomputeConfig(gamma=0.97, lam=0.9, traj_horizon=5)
    res = recompute(flat, buf.ages(), logp, values, end_values, cfg)
    nv = next_values_from(values, flat.seg_end, end_values)
    np.testing.assert_allclose(np.exp(res.log_rho), np.exp(logp - flat.logp_mu), rtol=1e-6)
    # each batch separately, with its own λ_i = λ^(i+1)
    for age, sl in [(2, slice(0, 90)), (1, slice(90, 180)), (0, slice(180, 270))]:
        lam = 0.9 ** (age + 1)
        a, _ = gae(
            flat.rewards[sl].astype(float),
            values[sl],
            nv[sl],
            flat.terminated[sl],
            flat.seg_end[sl],
            0.97,
            lam,
        )
        np.testing.assert_allclose(res.advantages[sl], a, atol=1e-10)
        vt = vtrace(
            flat.rewards[sl].astype(float),
            values[sl],
            nv[sl],
            flat.terminated[sl],
            flat.seg_end[sl],
            res.log_rho[sl],
            0.97,
            lam,
        )
        np.testing.assert_allclose(res.vtrace_targets[sl], vt, atol=1e-10)
        np.testing.assert_allclose(res.lambdas[sl], lam)
    # samplers weight by ρ and by the trajectory ratio
    p = res.policy_sampler().probabilities()
    np.testing.assert_allclose(p, np.exp(res.log_rho) / np.exp(res.log_rho).sum(), rtol=1e-9)


def test_lambda_decay_off_uses_plain_lambda() -> None:
    buf = ReplayBuffer(capacity=1000)
    for v in range(3):
        buf.add(make(40, v))
    flat = buf.flat()
    n = len(flat)
    res = recompute(
        flat,
        buf.ages(),
        flat.logp_mu,
        np.zeros(n),
        np.zeros(int(flat.seg_end.sum())),
        RecomputeConfig(lam=0.9, lambda_decay=False),
    )
    np.testing.assert_allclose(res.lambdas, 0.9)


def test_lambda_decay_every_counts_the_age_in_transitions() -> None:
    """Per row, the transitions newer than its batch in units of N: with batches of N it is
    the batch age, with smaller batches λ decays over the same amount of data."""
    rng = np.random.default_rng(3)
    buf = ReplayBuffer(10_000)
    for version, n in enumerate((400, 400, 400)):
        buf.add(synthetic_batch(n, 3, 2, 50, rng, version))
    assert np.array_equal(buf.ages(400), buf.ages())
    small = ReplayBuffer(10_000)
    for version, n in enumerate((300, 100, 200, 200)):
        small.add(synthetic_batch(n, 3, 2, 50, rng, version))
    ages = small.ages(400)
    expected = np.repeat([500 / 400, 400 / 400, 200 / 400, 0.0], [300, 100, 200, 200])
    assert np.allclose(ages, expected)
    # the recompute's λ per row follows: λ^(1 + newer / N)
    flat = small.flat()
    v = rng.normal(size=len(flat))
    cfg = RecomputeConfig(lam=0.9, lambda_decay_every=400)
    res = recompute(flat, ages, flat.logp_mu, v, np.zeros(int(flat.seg_end.sum())), cfg)
    assert np.allclose(res.lambdas, 0.9 ** (1.0 + expected))
