"""``--max-policy-lag`` per row: rows acted by weights too old sit out the on-policy stage,
the rest of the batch trains on-policy, and GAE still runs over the whole batch."""

from __future__ import annotations

import copy
import csv
import dataclasses

import numpy as np
import torch

from ppor.envs.collector import Collector
from ppor.envs.registry import make_env
from ppor.learner.ppo import Minibatch, PPOUpdater, StatAccumulator
from ppor.learner.presets import get_preset
from ppor.learner.process import LearnerProcess, LearnerSpec, row_policy_lag
from ppor.learner.variants import on_policy_stage
from ppor.policy.networks import Agent
from ppor.protocol.messages import OnPolicyBatch
from ppor.protocol.transport import InMemoryHub
from ppor.replaymath.buffer import Batch
from ppor.replaymath.wire import batch_from_message

CFG = dataclasses.replace(get_preset("ur5-ppo10"), batch_size=200, minibatch_size=50, on_epochs=2)


class RecordingUpdater(PPOUpdater):
    """The real updater; it also keeps every minibatch it stepped on."""

    def __init__(self, agent: Agent, cfg) -> None:  # type: ignore[no-untyped-def]
        super().__init__(agent, cfg)
        self.minibatches: list[Minibatch] = []

    def step(self, mb: Minibatch, stats: StatAccumulator, **kw) -> None:  # type: ignore[override]
        self.minibatches.append(mb)
        super().step(mb, stats, **kw)


def two_actor_batch(versions: tuple[int, int], n: int = 200) -> OnPolicyBatch:
    """Real UR5-sim rows of two actors in blocks of 25 (a0, a1, a0, ...), each actor's rows
    stamped with its own weights version."""
    parts = []
    for seed in (0, 1):
        col = Collector(make_env("ur5-sim", seed=seed), Agent(8, 2), seed)
        parts.append(col.collect(n // 2)[0])
    blocks = [(i % 2, i // 2) for i in range(n // 25)]
    take = {f: [] for f in ("obs", "next_obs", "actions", "rewards", "terminated",
                            "truncated", "logp_mu")}  # fmt: skip
    actor_index, version, episode = [], [], []
    for a, k in blocks:
        sl = slice(25 * k, 25 * (k + 1))
        for f in take:
            take[f].append(getattr(parts[a], f)[sl])
        actor_index.append(np.full(25, a, np.int32))
        version.append(np.full(25, versions[a], np.int64))
        ends = parts[a].terminated | parts[a].truncated
        episode.append(np.concatenate(([0], np.cumsum(ends)[:-1]))[sl].astype(np.int64))
    t = {f: np.concatenate(v) for f, v in take.items()}
    return OnPolicyBatch(
        batch_id=0, total_transitions=n, actors=["a0", "a1"],
        actor_index=np.concatenate(actor_index), obs=t["obs"], next_obs=t["next_obs"],
        action=t["actions"], reward=t["rewards"], terminated=t["terminated"],
        truncated=t["truncated"], logp_mu=t["logp_mu"],
        policy_version=np.concatenate(version), episode_id=np.concatenate(episode),
    )  # fmt: skip


def stage_rows(batch: Batch, rows: np.ndarray | None, agent: Agent) -> tuple[list, dict]:
    """Run the on-policy stage on a copy of ``agent``: per epoch, the batch rows (indices,
    matched by their action) its minibatches held, and each row's advantage."""
    updater = RecordingUpdater(copy.deepcopy(agent), CFG)
    on_policy_stage(updater, batch, CFG, torch.Generator().manual_seed(0), rows)
    index = {a.tobytes(): i for i, a in enumerate(batch.actions)}
    per_epoch = len(updater.minibatches) // CFG.on_epochs
    epochs, adv = [], {}
    for e in range(CFG.on_epochs):
        seen = []
        for mb in updater.minibatches[e * per_epoch : (e + 1) * per_epoch]:
            for a, v in zip(mb.actions.numpy(), mb.adv.numpy(), strict=True):
                seen.append(index[a.tobytes()])
                adv[seen[-1]] = float(v)
        epochs.append(seen)
    return epochs, adv


def test_row_policy_lag_counts_iterations_and_never_goes_negative() -> None:
    v = np.array([10, 9, 8, 7, 3, 11, 12], np.int64)
    np.testing.assert_array_equal(row_policy_lag(10, v, 2), [0, 0, 1, 1, 3, 0, 0])
    np.testing.assert_array_equal(row_policy_lag(10, v, 1), [0, 1, 2, 3, 7, 0, 0])


def test_on_policy_minibatches_hold_only_the_young_rows_and_gae_spans_the_batch() -> None:
    batch = batch_from_message(two_actor_batch((8, 2)))
    young = batch.policy_version == 8  # a1's rows (version 2) are too old
    agent = Agent(8, 2)
    masked, adv_masked = stage_rows(batch, young, agent)
    everything, adv_all = stage_rows(batch, None, agent)
    for seen in masked:  # each epoch: every young row once, no old row
        assert sorted(seen) == np.flatnonzero(young).tolist()
    for seen in everything:  # no mask: every row of the batch once per epoch
        assert sorted(seen) == list(range(len(batch)))
    # a young row's advantage is the whole batch's GAE, with or without the mask
    for i, v in adv_masked.items():
        assert v == adv_all[i]


def test_learner_trains_the_young_rows_and_reports_the_old_ones(tmp_path) -> None:
    """The learner process (weights v10, PPO: one version per iteration) with
    --max-policy-lag 3: a0's rows (v8, lag 2) train on-policy, a1's (v2, lag 8) do not."""
    hub = InMemoryHub()
    msg = two_actor_batch((8, 2))
    # (limit, rows too old, minibatch steps: epochs x whole minibatches of the young rows)
    for max_lag, too_old, updates in ((3, 100, 2 * 2), (None, 0, 2 * 4), (0, 200, 0)):
        run_dir = tmp_path / f"lag-{max_lag}"
        spec = LearnerSpec(CFG, 8, 2, 10_000, 0, run_dir, max_policy_lag=max_lag)
        learner = LearnerProcess(hub.transport(), "t", spec)
        learner.version = 10
        before = {k: v.clone() for k, v in learner.agent.pi.state_dict().items()}
        stats = learner.iterate(msg)
        learner.log_row(stats, 1.0, len(msg))
        assert stats["rows_too_old"] == too_old
        assert stats["policy_lag"] == 8 and stats["policy_lag_mean"] == (2 + 8) / 2
        assert stats["on_policy_skipped"] == int(too_old == len(msg))
        assert learner.updates == updates
        moved = any(not torch.equal(before[k], v) for k, v in learner.agent.pi.state_dict().items())
        assert moved == (too_old < len(msg))
        learner.close()
        with open(run_dir / "progress.csv") as fh:
            row = next(csv.DictReader(fh))
        assert int(row["rows_too_old"]) == too_old and int(row["policy_lag"]) == 8
    hub.close()
