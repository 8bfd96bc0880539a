"""Importance resampling frequencies and the ESS."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from ppor.replaymath.resampling import ImportanceSampler, effective_sample_size


def test_frequencies_proportional_to_weights_chi_square() -> None:
    rng = np.random.default_rng(0)
    w = rng.uniform(0.1, 3.0, 50)
    sampler = ImportanceSampler(np.log(w))
    draws = sampler.draw(200_000, np.random.default_rng(1))
    counts = np.bincount(draws, minlength=50)
    expected = w / w.sum() * draws.size
    _, p = stats.chisquare(counts, expected)
    assert p > 1e-3, f"resampling frequencies do not follow the weights (p={p:.2e})"
    # and a sampler with the wrong weights is detected by the same test
    _, p_wrong = stats.chisquare(counts, np.full(50, draws.size / 50))
    assert p_wrong < 1e-6


def test_huge_log_weights_are_stable() -> None:
    lw = np.array([1000.0, 1000.0 + np.log(3.0), -1000.0])
    p = ImportanceSampler(lw).probabilities()
    np.testing.assert_allclose(p, [0.25, 0.75, 0.0], atol=1e-12)


def test_zero_weight_rows_are_never_drawn() -> None:
    lw = np.array([0.0, -np.inf, 0.0, -np.inf])
    draws = ImportanceSampler(lw).draw(10_000, np.random.default_rng(0))
    assert set(np.unique(draws)) == {0, 2}


def test_ess_values() -> None:
    assert effective_sample_size(np.ones(10)) == pytest.approx(10.0)
    assert effective_sample_size(np.array([1.0, 0.0, 0.0])) == pytest.approx(1.0)
    assert effective_sample_size(np.array([1.0, 1.0, 2.0])) == pytest.approx(16.0 / 6.0)
    s = ImportanceSampler(np.log(np.array([1.0, 1.0, 2.0]))).stats
    assert s.ess == pytest.approx(16.0 / 6.0)
    assert s.ess_fraction == pytest.approx(16.0 / 18.0)
    assert s.mean_weight == pytest.approx(4.0 / 3.0)


def test_invalid_weights_are_refused() -> None:
    with pytest.raises(ValueError):
        ImportanceSampler(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError):
        ImportanceSampler(np.array([-np.inf, -np.inf]))
    with pytest.raises(ValueError):
        ImportanceSampler(np.array([]))
