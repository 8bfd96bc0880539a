"""Return and advantage maths over a whole buffer, vectorised: GAE(λ), λ'-returns, V-trace.

Every quantity here is a backward linear recurrence ``y_t = x_t + a_t · y_{t+1}`` that stops
at segment ends (``a_t = 0``). ``reverse_linear_scan`` solves it for the whole buffer at once
by recursive doubling, so one call costs O(N log L) numpy work for N transitions in segments
of length ≤ L, with no Python loop over time. It is numerically plain: only products of
coefficients in [0, 1]-ish ranges, which underflow to 0 exactly when they are negligible.

Conventions for arrays of N transitions (float64 unless said):
- ``rewards[t]``, ``values[t] = V(s_t)``, ``next_values[t] = V(s'_t)`` where s'_t is the true
  next observation (for a time-limit truncation it is the final observation, so the return is
  bootstrapped with V(s_T); only ``terminated`` cuts the bootstrap).
- ``seg_end[t]`` is True where row t+1 is not the successor of row t: a termination, a
  truncation, or the end of a contiguous piece (batch end, actor change).
- ``lambdas[t]`` is the λ of the batch that row t belongs to (λ-decay: λ_i = λ^(i+1)).
"""

from __future__ import annotations

import numpy as np


def reverse_linear_scan(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Solve y_t = x_t + a_t · y_{t+1} backwards (y_N = 0) for all t at once."""
    y = np.array(x, dtype=np.float64, copy=True)
    coef = np.array(a, dtype=np.float64, copy=True)
    n = y.shape[0]
    shift = 1
    while shift < n and coef.any():
        # Invariant after this step: y_t sums x over [t, t + 2·shift), coef_t is the product
        # of a over the same window (0 once the window crosses a segment end or the array end).
        y[:-shift] += coef[:-shift] * y[shift:]
        coef[:-shift] = coef[:-shift] * coef[shift:]
        coef[n - shift :] = 0.0
        shift *= 2
    return y


def next_values_from(values: np.ndarray, seg_end: np.ndarray, end_values: np.ndarray) -> np.ndarray:
    """V(s'_t) for every row, given V(s'_t) only at segment ends.

    Inside a segment s'_t is s_{t+1}, so its value is already in ``values``; only the rows at
    segment ends need a forward pass on their stored next observation.
    """
    nv = np.empty_like(values, dtype=np.float64)
    nv[:-1] = values[1:]
    nv[seg_end] = end_values
    return nv


REWARD_CLIP = 10.0  # VecNormalize's clip of scaled rewards


def scaled_rewards(rewards: np.ndarray, scale: float) -> np.ndarray:
    """r·scale clipped to ±REWARD_CLIP (VecNormalize), as float64; scale 1 leaves r as is."""
    r = np.asarray(rewards, dtype=np.float64)
    if scale == 1.0:
        return r
    return np.clip(r * scale, -REWARD_CLIP, REWARD_CLIP)


def discounted_returns(rewards: np.ndarray, seg_end: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + γ·G_{t−1}, forward from the start of each segment (VecNormalize's ``ret``).

    Its running variance is what reward scaling divides by. A segment cut at a batch end
    restarts at 0, which slightly underestimates that variance for the piece.
    """
    r = np.asarray(rewards, dtype=np.float64)
    # Forward recurrence = the reverse scan on reversed arrays; a segment starts after an end.
    starts = np.concatenate(([True], np.asarray(seg_end[:-1], dtype=bool)))
    cont = gamma * (1.0 - starts.astype(np.float64))
    return reverse_linear_scan(r[::-1], cont[::-1])[::-1]


def td_errors(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    gamma: float,
) -> np.ndarray:
    """δ_t = r_t + γ·(1 − term_t)·V(s'_t) − V(s_t)."""
    not_term = 1.0 - terminated.astype(np.float64)
    return rewards + gamma * not_term * next_values - values


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    seg_end: np.ndarray,
    gamma: float,
    lambdas: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE advantages and λ-returns; a per-row ``lambdas`` array gives the λ'-returns."""
    delta = td_errors(rewards, values, next_values, terminated, gamma)
    cont = 1.0 - seg_end.astype(np.float64)
    adv = reverse_linear_scan(delta, gamma * np.asarray(lambdas, dtype=np.float64) * cont)
    return adv, adv + values


def vtrace(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    seg_end: np.ndarray,
    log_rho: np.ndarray,
    gamma: float,
    lambdas: np.ndarray | float,
    rho_bar: float = 1.0,
    c_bar: float = 1.0,
) -> np.ndarray:
    """V-trace value targets v_s (Espeholt et al. 2018) with c_t = λ_t·min(c̄, ρ_t), as in rlax.

    v_s = V(s) + Σ_t γ^(t−s) (Π_{i<t} c_i) ρ̄_t δ_t, where ρ̄_t = min(ρ̄, ρ_t).
    """
    if rho_bar < c_bar:
        raise ValueError(f"V-trace needs rho_bar >= c_bar, got {rho_bar} < {c_bar}")
    rho = np.exp(np.minimum(log_rho, 50.0))
    delta = np.minimum(rho_bar, rho) * td_errors(rewards, values, next_values, terminated, gamma)
    c = np.asarray(lambdas, dtype=np.float64) * np.minimum(c_bar, rho)
    cont = 1.0 - seg_end.astype(np.float64)
    return values + reverse_linear_scan(delta, gamma * c * cont)


def segment_end_index(seg_end: np.ndarray) -> np.ndarray:
    """For each row, the index of the last row of its segment (the next seg_end at or after t)."""
    n = seg_end.shape[0]
    idx = np.where(seg_end, np.arange(n), n - 1)
    return np.minimum.accumulate(idx[::-1])[::-1]


def trajectory_log_ratio(
    log_rho: np.ndarray,
    seg_end: np.ndarray,
    horizon: int | None,
    log_clip: float | None = None,
) -> np.ndarray:
    """log Π_{k=t}^{e_t} ρ_k, the ratio of the steps from t on, over at most ``horizon`` steps.

    The window stops at the end of t's segment (its episode, as far as the buffer has it).
    ``log_clip`` truncates the product from above (w ≤ exp(log_clip)). All in log space, so
    long products neither overflow nor underflow.
    """
    n = log_rho.shape[0]
    csum = np.concatenate(([0.0], np.cumsum(log_rho, dtype=np.float64)))
    end = segment_end_index(seg_end)
    if horizon is not None:
        if horizon < 1:
            raise ValueError(f"trajectory horizon must be >= 1, got {horizon}")
        end = np.minimum(end, np.arange(n) + horizon - 1)
    out = csum[end + 1] - csum[:n]
    if log_clip is not None:
        out = np.minimum(out, log_clip)
    return out


def lambda_decay(lam: float, ages: np.ndarray) -> np.ndarray:
    """λ_i = λ^(i+1) for a batch of age i (0 = newest), the paper's Fig. 2."""
    return np.power(float(lam), np.asarray(ages, dtype=np.float64) + 1.0)


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    """1 − Var[target − pred] / Var[target]; NaN when the target is constant."""
    var = float(np.var(target))
    if var == 0.0:
        return float("nan")
    return 1.0 - float(np.var(target - pred)) / var
