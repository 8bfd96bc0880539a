"""One learning iteration of each variant: ``ppo`` (on-policy) and ``replay`` (Algorithm 2).

The off-policy stage draws its minibatches from a ``MinibatchSource``: in the serial trainer
that is a ``LocalReplaySource`` over an in-process buffer, in the service it is the replay
server behind Zenoh. Both run the same ``off_policy_stage``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch

from ppor.learner.ppo import Minibatch, PPOUpdater, StatAccumulator
from ppor.learner.presets import PPOConfig
from ppor.policy.evaluation import evaluate_buffer
from ppor.policy.networks import Agent
from ppor.replaymath.buffer import Batch, ReplayBuffer
from ppor.replaymath.recompute import ReplaySnapshot, build_snapshot
from ppor.replaymath.resampling import WeightStats
from ppor.replaymath.returns import explained_variance, gae, next_values_from, scaled_rewards


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


def on_policy_stage(
    updater: PPOUpdater,
    batch: Batch,
    cfg: PPOConfig,
    gen: torch.Generator,
    rows: np.ndarray | None = None,
) -> dict[str, float]:
    """Standard PPO over the newest batch: GAE(λ), ratio π_θ/μ, shuffled minibatches.

    ``rows`` (a boolean mask, default every row) picks the rows the minibatches are drawn
    from. GAE still runs over the whole contiguous batch, so a masked-out row (acted by
    weights too old to count as on-policy) keeps its place in its neighbours' returns.
    Minibatches are whole: the masked rows' remainder beyond a multiple of the minibatch
    size sits out the epoch, as the batch's own remainder does.
    """
    agent = updater.agent
    values = agent.value(batch.obs).astype(np.float64)
    end_values = agent.value(batch.next_obs[batch.seg_end]).astype(np.float64)
    nv = next_values_from(values, batch.seg_end, end_values)
    adv, ret = gae(
        scaled_rewards(batch.rewards, updater.reward_scale),
        values,
        nv,
        batch.terminated,
        batch.seg_end,
        cfg.gamma,
        cfg.lam,
    )
    with torch.no_grad():
        obs_n = agent.normalizer(_t(batch.obs))
    actions, logp_old = _t(batch.actions), _t(batch.logp_mu)
    adv_t, ret_t, v_old = _t(adv), _t(ret), _t(values)
    stats = StatAccumulator()
    pool = None if rows is None else torch.from_numpy(np.flatnonzero(rows))
    n, m = (len(batch) if pool is None else len(pool)), cfg.minibatch_size
    fields = (obs_n, actions, logp_old, adv_t, ret_t, v_old)
    for _ in range(cfg.on_epochs):
        # Shuffle once per epoch; each minibatch is then a view, not a gather.
        perm = torch.randperm(n, generator=gen)
        if pool is not None:
            perm = pool[perm]
        shuffled = [f[perm] for f in fields]
        for start in range(0, n - m + 1, m):
            updater.step(Minibatch(*(f[start : start + m] for f in shuffled)), stats)
    out = stats.means()
    out["explained_variance"] = explained_variance(values, ret)
    return out


class MinibatchSource(Protocol):
    """Where the off-policy stage gets resampled minibatches from."""

    def draw(self, kind: str, size: int) -> Minibatch:
        """``kind`` is "value" (by trajectory ratio) or "policy" (by state-action ratio)."""
        ...

    def weight_stats(self, kind: str) -> WeightStats: ...


class LocalReplaySource:
    """An in-process replay buffer with its recomputed snapshot, as torch tensors."""

    def __init__(self, buffer: ReplayBuffer, agent: Agent, cfg: PPOConfig, seed: int) -> None:
        self.buffer = buffer
        self.agent = agent
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.snapshot: ReplaySnapshot | None = None
        self._tensors: dict[str, torch.Tensor] = {}

    def refresh(self, version: int = 0, reward_scale: float = 1.0) -> float:
        """Recompute everything for the current π_θ and V_w; returns the seconds it took."""
        snap = build_snapshot(
            self.buffer.flat(),
            self.buffer.ages(self.cfg.recompute.lambda_decay_every),
            lambda flat: evaluate_buffer(self.agent, flat),
            self.cfg.recompute,
            version,
            reward_scale,
        )
        self.snapshot = snap
        rows = snap.rows(np.arange(len(snap.flat)))
        with torch.no_grad():
            rows["obs"] = self.agent.normalizer(_t(rows["obs"]))
        self._tensors = {k: v if isinstance(v, torch.Tensor) else _t(v) for k, v in rows.items()}
        return snap.seconds

    def weight_stats(self, kind: str) -> WeightStats:
        return self.snapshot.samplers[kind].stats

    def draw(self, kind: str, size: int) -> Minibatch:
        idx = torch.from_numpy(self.snapshot.indices(kind, size, self.rng))
        return minibatch_from_rows({k: v[idx] for k, v in self._tensors.items()})

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]


def minibatch_from_rows(rows: dict[str, torch.Tensor]) -> Minibatch:
    """A Minibatch of the snapshot's row fields (``obs`` already normalised)."""
    return Minibatch(
        rows["obs"],
        rows["action"],
        rows["logp_old"],
        rows["adv"],
        rows["value_target"],
        rows["value_old"],
    )


def off_policy_stage(
    updater: PPOUpdater, source: MinibatchSource, cfg: PPOConfig
) -> dict[str, float]:
    """Algorithm 2's inner loop: per epoch, value steps on V-trace targets drawn by trajectory
    ratio, and PPO policy steps drawn by ρ with ratio π_θ/π_k."""
    stats = StatAccumulator()
    v_scale = source.weight_stats("value").mean_weight if cfg.bc_ir else 1.0
    p_scale = source.weight_stats("policy").mean_weight if cfg.bc_ir else 1.0
    epochs_run = 0
    n_policy, n_value = cfg.minibatches_per_off_epoch, cfg.value_minibatches_per_off_epoch
    for _ in range(cfg.off_epochs):
        epoch_stats = StatAccumulator()
        for i in range(max(n_policy, n_value)):
            if i < n_value:
                updater.step(
                    source.draw("value", cfg.minibatch_size), stats, policy=False, scale=v_scale
                )
            if i < n_policy:
                updater.step(
                    source.draw("policy", cfg.minibatch_size),
                    epoch_stats,
                    value=False,
                    scale=p_scale,
                )
        stats.merge(epoch_stats)
        epochs_run += 1
        if cfg.off_target_kl is not None or cfg.off_target_tv is not None:
            # KL(π_k ‖ π_θ) or TV over this epoch's policy minibatches: stop before the
            # policy leaves the region the resampled data describes.
            means = epoch_stats.means()
            if cfg.off_target_kl is not None and means.get("approx_kl", 0.0) > cfg.off_target_kl:
                break
            if cfg.off_target_tv is not None and means.get("tv", 0.0) > cfg.off_target_tv:
                break
    out = stats.means("off_")
    out["off_epochs_run"] = float(epochs_run)
    for kind in ("policy", "value"):
        ws = source.weight_stats(kind)
        out[f"ess_{kind}"] = ws.ess
        out[f"ess_frac_{kind}"] = ws.ess_fraction
        out[f"mean_weight_{kind}"] = ws.mean_weight
    return out


ReplayReady = Callable[[], tuple[MinibatchSource, dict[str, float]]]


def iterate(
    updater: PPOUpdater,
    batch: Batch,
    cfg: PPOConfig,
    gen: torch.Generator,
    replay_ready: ReplayReady,
    on_policy_rows: np.ndarray | None = None,
    progress: float = 0.0,
) -> dict[str, float]:
    """One iteration of Algorithm 2 (of PPO, without the off-policy stage).

    The normalisers take in the batch, the on-policy stage runs, then ``replay_ready`` puts
    the batch in R and has R recomputed with the updated networks (in process, or by the
    replay server) and returns the source to draw from, with its own statistics. With
    ``off_rounds`` > 1 it is called once per round: R (the batch in it once) is recomputed
    with the last round's networks, and the off-policy stage runs again against them. The
    off-policy statistics are the last round's; its epochs and recompute time are summed.
    ``on_policy_rows`` (a boolean mask, default all) are the rows the on-policy stage
    trains on; with fewer than one minibatch of them it does not run. Every row of the
    batch goes to R either way. ``progress`` is the fraction of the run's transitions
    collected before this batch.
    """
    updater.observe(batch, progress)
    stats: dict[str, float] = {}
    if on_policy_rows is None or np.count_nonzero(on_policy_rows) >= cfg.minibatch_size:
        stats = on_policy_stage(updater, batch, cfg, gen, on_policy_rows)
    stats["lr"] = updater.opt.lr
    stats["reward_scale"] = updater.reward_scale
    if cfg.variant == "replay":
        epochs_run, recompute_ms = 0.0, 0.0
        for _ in range(cfg.off_rounds):
            source, ready_stats = replay_ready()
            stats.update(ready_stats)
            recompute_ms += ready_stats.get("recompute_ms", 0.0)
            stats.update(off_policy_stage(updater, source, cfg))
            epochs_run += stats["off_epochs_run"]
        stats["off_epochs_run"] = epochs_run
        if "recompute_ms" in stats:
            stats["recompute_ms"] = recompute_ms
    stats["log_std"] = mean_log_std(updater.agent, batch.obs)
    # GePPO's rule measures the policy's move over the whole iteration: the last stage's TV
    # is against π_k, the policy that began it (with off-policy rounds: that began the last)
    tv = stats.get("off_tv", stats.get("tv", float("nan")))
    updater.adapt_lr(tv)
    stats["lr_multiplier"] = updater.lr_multiplier
    return stats


def mean_log_std(agent: Agent, obs: np.ndarray) -> float:
    """The policy's mean log σ over these raw observations (σ's collapse is a failure mode
    of long off-policy stages)."""
    with torch.no_grad():
        return float(agent.pi.dist(agent.normalizer(_t(obs)))[1].mean())


class Variant:
    """The serial trainer's iterations: the replay buffer R lives in this process."""

    def __init__(self, agent: Agent, cfg: PPOConfig, seed: int) -> None:
        self.agent = agent
        self.cfg = cfg
        self.updater = PPOUpdater(agent, cfg)
        self.gen = torch.Generator().manual_seed(seed)
        self.buffer = ReplayBuffer(cfg.buffer_size)
        self.source = LocalReplaySource(self.buffer, agent, cfg, seed + 1)

    def iterate(self, batch: Batch, progress: float = 0.0) -> dict[str, float]:
        added = False

        def replay_ready() -> tuple[MinibatchSource, dict[str, float]]:
            nonlocal added
            if not added:  # later off-policy rounds recompute R as it is
                self.buffer.add(batch)
                added = True
            ms = 1e3 * self.source.refresh(reward_scale=self.updater.reward_scale)
            return self.source, {"recompute_ms": ms, "replay_size": float(len(self.buffer))}

        return iterate(self.updater, batch, self.cfg, self.gen, replay_ready, progress=progress)

    def state_dict(self) -> dict:
        return {
            "updater": self.updater.state_dict(),
            "gen": self.gen.get_state(),
            "source": self.source.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.updater.load_state_dict(state["updater"])
        self.gen.set_state(state["gen"])
        self.source.load_state_dict(state["source"])
