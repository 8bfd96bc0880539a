"""GAE, λ'-returns, V-trace and trajectory ratios against slow loop references."""

from __future__ import annotations

import numpy as np
import pytest

from ppor.replaymath.returns import (
    gae,
    lambda_decay,
    next_values_from,
    reverse_linear_scan,
    segment_end_index,
    trajectory_log_ratio,
    vtrace,
)


def random_stream(n: int, seed: int):
    """Random transitions with terminations and truncations in the middle, and batch ends."""
    rng = np.random.default_rng(seed)
    rewards = rng.standard_normal(n)
    values = rng.standard_normal(n)
    next_values = rng.standard_normal(n)
    terminated = rng.random(n) < 0.05
    truncated = (rng.random(n) < 0.05) & ~terminated
    piece_end = rng.random(n) < 0.02  # batch or actor boundary
    seg_end = terminated | truncated | piece_end
    seg_end[-1] = True
    # log ρ spread so that ρ falls both above and below the truncation levels
    log_rho = rng.normal(0.0, 0.8, n)
    lambdas = rng.choice([0.95, 0.95**2, 0.95**3, 1.0, 0.0], n)
    return rewards, values, next_values, terminated, seg_end, log_rho, lambdas


def gae_loop(r, v, nv, term, seg_end, gamma, lam):
    n = len(r)
    adv = np.zeros(n)
    nxt = 0.0
    for t in reversed(range(n)):
        if seg_end[t]:
            nxt = 0.0
        delta = r[t] + gamma * (0.0 if term[t] else nv[t]) - v[t]
        adv[t] = delta + gamma * lam[t] * nxt
        nxt = adv[t]
    return adv


def vtrace_loop(r, v, nv, term, seg_end, log_rho, gamma, lam, rho_bar, c_bar):
    """Direct evaluation of the V-trace sum formula, segment by segment."""
    n = len(r)
    rho = np.exp(log_rho)
    out = np.zeros(n)
    ends = [t for t in range(n) if seg_end[t]]
    start = 0
    for end in ends:
        for s in range(start, end + 1):
            acc = 0.0
            for t in range(s, end + 1):
                prod = 1.0
                for i in range(s, t):
                    prod *= lam[i] * min(c_bar, rho[i])
                boot = 0.0 if term[t] else nv[t]
                delta = min(rho_bar, rho[t]) * (r[t] + gamma * boot - v[t])
                acc += gamma ** (t - s) * prod * delta
            out[s] = v[s] + acc
        start = end + 1
    return out


@pytest.mark.parametrize("seed", range(5))
def test_gae_matches_loop(seed: int) -> None:
    r, v, nv, term, seg_end, _, lam = random_stream(700, seed)
    adv, ret = gae(r, v, nv, term, seg_end, 0.99, lam)
    ref = gae_loop(r, v, nv, term, seg_end, 0.99, lam)
    np.testing.assert_allclose(adv, ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ret, ref + v, rtol=1e-10, atol=1e-10)


def test_gae_scalar_lambda_equals_constant_array() -> None:
    r, v, nv, term, seg_end, _, _ = random_stream(300, 7)
    a1, _ = gae(r, v, nv, term, seg_end, 0.99, 0.95)
    a2, _ = gae(r, v, nv, term, seg_end, 0.99, np.full(300, 0.95))
    np.testing.assert_array_equal(a1, a2)


def test_truncation_bootstraps_and_termination_cuts() -> None:
    # one step episodes: advantage is r + γ·V(s') − V(s) only when not terminated
    r = np.array([1.0, 1.0])
    v = np.array([0.5, 0.5])
    nv = np.array([2.0, 2.0])
    term = np.array([True, False])
    seg_end = np.array([True, True])
    adv, _ = gae(r, v, nv, term, seg_end, 0.9, 0.95)
    np.testing.assert_allclose(adv, [1.0 - 0.5, 1.0 + 0.9 * 2.0 - 0.5])


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("rho_bar,c_bar", [(1.0, 1.0), (2.0, 0.5), (0.7, 0.7)])
def test_vtrace_matches_loop(seed: int, rho_bar: float, c_bar: float) -> None:
    r, v, nv, term, seg_end, log_rho, lam = random_stream(160, seed)
    got = vtrace(r, v, nv, term, seg_end, log_rho, 0.99, lam, rho_bar, c_bar)
    ref = vtrace_loop(r, v, nv, term, seg_end, log_rho, 0.99, lam, rho_bar, c_bar)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)


def test_on_policy_vtrace_is_lambda_return() -> None:
    r, v, nv, term, seg_end, _, lam = random_stream(900, 11)
    targets = vtrace(r, v, nv, term, seg_end, np.zeros(900), 0.99, lam, 1.0, 1.0)
    _, ret = gae(r, v, nv, term, seg_end, 0.99, lam)
    np.testing.assert_allclose(targets, ret, rtol=1e-10, atol=1e-10)


def test_vtrace_rejects_rho_bar_below_c_bar() -> None:
    r, v, nv, term, seg_end, log_rho, lam = random_stream(10, 0)
    with pytest.raises(ValueError, match="rho_bar"):
        vtrace(r, v, nv, term, seg_end, log_rho, 0.99, lam, rho_bar=0.5, c_bar=1.0)


def test_scan_long_segments_and_tiny_coefficients() -> None:
    rng = np.random.default_rng(3)
    n = 5000
    x = rng.standard_normal(n)
    a = rng.uniform(0.0, 1.0, n) ** 8  # many products underflow
    a[-1] = 0.0
    y = reverse_linear_scan(x, a)
    ref = np.zeros(n)
    nxt = 0.0
    for t in reversed(range(n)):
        ref[t] = x[t] + a[t] * nxt
        nxt = ref[t]
    np.testing.assert_allclose(y, ref, rtol=1e-10, atol=1e-12)


def test_next_values_from_segment_ends() -> None:
    values = np.array([1.0, 2.0, 3.0, 4.0])
    seg_end = np.array([False, True, False, True])
    nv = next_values_from(values, seg_end, np.array([10.0, 20.0]))
    np.testing.assert_array_equal(nv, [2.0, 10.0, 4.0, 20.0])


def trajectory_loop(log_rho, seg_end, horizon, log_clip):
    n = len(log_rho)
    out = np.zeros(n)
    for t in range(n):
        acc, k = 0.0, t
        while True:
            acc += log_rho[k]
            if seg_end[k] or (horizon is not None and k - t + 1 >= horizon) or k == n - 1:
                break
            k += 1
        out[t] = acc if log_clip is None else min(acc, log_clip)
    return out


@pytest.mark.parametrize("horizon", [None, 1, 4, 17])
@pytest.mark.parametrize("log_clip", [None, 0.5])
def test_trajectory_ratio_matches_loop(horizon, log_clip) -> None:
    _, _, _, _, seg_end, log_rho, _ = random_stream(600, 5)
    got = trajectory_log_ratio(log_rho, seg_end, horizon, log_clip)
    np.testing.assert_allclose(got, trajectory_loop(log_rho, seg_end, horizon, log_clip), atol=1e-9)


def test_trajectory_ratio_in_log_space_does_not_overflow() -> None:
    log_rho = np.full(2000, 3.0)  # the ratio product is e^6000
    seg_end = np.zeros(2000, bool)
    seg_end[-1] = True
    out = trajectory_log_ratio(log_rho, seg_end, None)
    assert np.isfinite(out).all() and out[0] == pytest.approx(6000.0)


def test_segment_end_index() -> None:
    seg_end = np.array([False, False, True, True, False, True])
    np.testing.assert_array_equal(segment_end_index(seg_end), [2, 2, 2, 3, 5, 5])


def test_lambda_decay_schedule() -> None:
    lam = lambda_decay(0.95, np.array([0, 1, 2, 4]))
    np.testing.assert_allclose(lam, [0.95, 0.95**2, 0.95**3, 0.95**5])
    assert np.all(np.diff(lam) < 0)
