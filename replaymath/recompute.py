"""The recompute of step 4 of Algorithm 2: everything the current π_θ and V_w imply for R.

It is pure: the caller evaluates the networks (log π_θ(a|s) and V over the buffer, V at the
segment ends' next observations) and hands the arrays in. The serial trainer and the replay
server call the same function.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ppor.replaymath.buffer import Batch
from ppor.replaymath.resampling import ImportanceSampler
from ppor.replaymath.returns import (
    gae,
    lambda_decay,
    next_values_from,
    scaled_rewards,
    trajectory_log_ratio,
    vtrace,
)


@dataclass(frozen=True)
class RecomputeConfig:
    """Off-policy correction settings; defaults are the paper's where it gives them."""

    gamma: float = 0.99
    lam: float = 0.95
    rho_bar: float = 1.0
    c_bar: float = 1.0
    # Steps of the trajectory ratio that weights a row for the value step (None: to the end of
    # its segment), and its upper truncation (None: none). The paper leaves both open. On a
    # FetchReach buffer (`ppor bench ess`) an untruncated 8-step ratio left an ESS of 0.2%
    # of the buffer; capped at 2 it keeps 35%, close to the ρ sampler's 41%.
    traj_horizon: int | None = 8
    traj_clip: float | None = 2.0
    # λ_i = λ^(i+1) for a batch of age i; off gives every batch the plain λ.
    lambda_decay: bool = True
    # The age i of λ-decay in steps of this many transitions, counted from the newest row's
    # batch (None: one step per batch). With smaller batches, one step per batch would decay
    # λ over less data; a fixed step keeps its span (issue 21, hypothesis 1).
    lambda_decay_every: int | None = None
    # Upper truncation of the policy sampler's weights ρ_t (None: none), which bounds the
    # share of the draws a single row can take. Not in the paper.
    policy_rho_clip: float | None = None


def recompute_to_meta(cfg: RecomputeConfig) -> str:
    """The settings as one JSON text, for a weights message's flat ``meta``."""
    return json.dumps(dataclasses.asdict(cfg), sort_keys=True)


def recompute_from_meta(text: object) -> RecomputeConfig:
    """Inverse of ``recompute_to_meta``; ValueError with the reason for anything else."""
    try:
        d = json.loads(str(text))
        cfg = RecomputeConfig(**d)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"bad recompute settings: {exc}") from None
    numbers = [cfg.gamma, cfg.lam, cfg.rho_bar, cfg.c_bar]
    if not all(isinstance(x, (int, float)) and 0 <= x for x in numbers) or cfg.gamma > 1:
        raise ValueError(f"bad recompute settings: {text}")
    if cfg.rho_bar < cfg.c_bar:
        raise ValueError("bad recompute settings: rho_bar < c_bar")
    for name in ("traj_horizon", "traj_clip", "policy_rho_clip", "lambda_decay_every"):
        x = getattr(cfg, name)
        if x is not None and (not isinstance(x, (int, float)) or x <= 0):
            raise ValueError(f"bad recompute settings: {name}={x!r}")
    return cfg


@dataclass(frozen=True)
class Recomputed:
    """Per-row targets and weights for the whole buffer, under one policy snapshot π_k."""

    logp: np.ndarray  # log π_k(a|s), the "old" log-prob of the off-policy PPO ratio
    values: np.ndarray  # V_k(s), the old values for value clipping
    log_rho: np.ndarray  # log π_k/μ
    lambdas: np.ndarray  # λ_i per row
    advantages: np.ndarray  # λ'-advantages
    returns: np.ndarray  # λ'-returns
    vtrace_targets: np.ndarray  # V-trace v_s
    traj_log_ratio: np.ndarray  # log trajectory ratio, the value sampler's log-weights
    policy_log_weights: np.ndarray  # log ρ_t, truncated at policy_rho_clip when it is set

    def policy_sampler(self) -> ImportanceSampler:
        """Resampling by the state-action ratio ρ_t."""
        return ImportanceSampler(self.policy_log_weights)

    def value_sampler(self) -> ImportanceSampler:
        """Resampling by the ratio of the steps from t on."""
        return ImportanceSampler(self.traj_log_ratio)


def recompute(
    flat: Batch,
    ages: np.ndarray,
    logp: np.ndarray,
    values: np.ndarray,
    end_values: np.ndarray,
    cfg: RecomputeConfig,
    reward_scale: float = 1.0,
) -> Recomputed:
    """ρ, λ'-advantages and returns, V-trace targets and trajectory ratios for every row.

    ``end_values`` is V at ``flat.next_obs[flat.seg_end]``, in order. ``reward_scale`` is
    the learner's current reward scaling (1: raw rewards); values are in its units.
    """
    logp64 = np.asarray(logp, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    rewards = scaled_rewards(flat.rewards, reward_scale)
    nv = next_values_from(v, flat.seg_end, np.asarray(end_values, dtype=np.float64))
    log_rho = logp64 - flat.logp_mu.astype(np.float64)
    lambdas = lambda_decay(cfg.lam, ages) if cfg.lambda_decay else np.full(len(v), cfg.lam)
    adv, ret = gae(rewards, v, nv, flat.terminated, flat.seg_end, cfg.gamma, lambdas)
    targets = vtrace(
        rewards,
        v,
        nv,
        flat.terminated,
        flat.seg_end,
        log_rho,
        cfg.gamma,
        lambdas,
        cfg.rho_bar,
        cfg.c_bar,
    )
    log_clip = None if cfg.traj_clip is None else float(np.log(cfg.traj_clip))
    traj = trajectory_log_ratio(log_rho, flat.seg_end, cfg.traj_horizon, log_clip)
    policy_lw = log_rho
    if cfg.policy_rho_clip is not None:
        policy_lw = np.minimum(log_rho, float(np.log(cfg.policy_rho_clip)))
    return Recomputed(
        logp=logp64,
        values=v,
        log_rho=log_rho,
        lambdas=lambdas,
        advantages=adv,
        returns=ret,
        vtrace_targets=targets,
        traj_log_ratio=traj,
        policy_log_weights=policy_lw,
    )


Evaluator = Callable[[Batch], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class ReplaySnapshot:
    """The buffer's rows with their recomputed targets and samplers, under weights ``version``.

    Immutable once built, so a sampler thread can keep drawing from one snapshot while the
    next recompute builds its successor.
    """

    version: int
    flat: Batch
    result: Recomputed
    samplers: dict[str, ImportanceSampler]
    seconds: float  # how long the recompute took

    def indices(self, kind: str, m: int, rng: np.random.Generator) -> np.ndarray:
        """``kind`` "value" draws by trajectory ratio, "policy" by ρ."""
        return self.samplers[kind].draw(m, rng)

    def rows(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Raw observations and targets of the drawn rows, as float32."""
        r = self.result
        return {
            "obs": self.flat.obs[idx],
            "action": self.flat.actions[idx],
            "logp_old": r.logp[idx].astype(np.float32),
            "adv": r.advantages[idx].astype(np.float32),
            "value_target": r.vtrace_targets[idx].astype(np.float32),
            "value_old": r.values[idx].astype(np.float32),
        }


def build_snapshot(
    flat: Batch,
    ages: np.ndarray,
    evaluate: Evaluator,
    cfg: RecomputeConfig,
    version: int,
    reward_scale: float = 1.0,
) -> ReplaySnapshot:
    """Evaluate the networks over the buffer and recompute everything (step 4 of Alg. 2)."""
    t0 = time.perf_counter()
    logp, values, end_values = evaluate(flat)
    res = recompute(flat, ages, logp, values, end_values, cfg, reward_scale)
    samplers = {"policy": res.policy_sampler(), "value": res.value_sampler()}
    return ReplaySnapshot(version, flat, res, samplers, time.perf_counter() - t0)
