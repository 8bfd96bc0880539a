"""Short real training runs on FetchReachDense: learning, the replay stage, resume, CLI."""

from __future__ import annotations

import csv
import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from ppor.errors import PporError
from ppor.learner.presets import get_preset
from ppor.learner.serial import RunSpec, greedy_policy_return, random_policy_return
from ppor.learner.trainer import PPOTrainer


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_ppo_return_rises_above_random(tmp_path) -> None:
    cfg = get_preset("fetch-ppo10")
    spec = RunSpec("fetchreach-dense", 16000, 0, str(tmp_path / "run"), cfg, "fetch-ppo10")
    trainer = PPOTrainer(spec)
    rows = trainer.run()
    assert rows[-1]["steps"] == 16000
    random_ret = random_policy_return("fetchreach-dense", 20, seed=123)
    learned = greedy_policy_return("fetchreach-dense", trainer.agent, 20, seed=123)
    # random actions score about -10 per 50-step episode; a policy that reaches scores near 0
    assert learned > random_ret + 3.0, (learned, random_ret)
    files = {p.name for p in (tmp_path / "run").iterdir()}
    assert {"progress.csv", "config.json", "checkpoint.pt", "tb"} <= files
    assert len(read_csv(tmp_path / "run" / "progress.csv")) == 10


def test_replay_stage_runs_and_resume_continues(tmp_path) -> None:
    cfg = dataclasses.replace(
        get_preset("fetch-replay"),
        batch_size=400,
        minibatch_size=40,
        on_epochs=4,
        off_epochs=4,
        buffer_size=1200,
    )
    out = tmp_path / "run"
    spec = RunSpec("fetchreach-dense", 2000, 1, str(out), cfg, "fetch-replay")
    rows = PPOTrainer(spec).run()
    assert len(rows) == 5
    for r in rows:
        assert 0.0 < r["ess_frac_policy"] <= 1.0 and 0.0 < r["ess_frac_value"] <= 1.0
        assert r["replay_size"] <= 1200 and np.isfinite(r["off_value_loss"])
        assert r["recompute_ms"] > 0.0
    assert rows[-1]["replay_size"] == 1200
    # what learning cost: each iteration's on-policy minibatches train both networks, each
    # off-policy epoch one value and one policy step per minibatch
    per_epoch = cfg.minibatches_per_off_epoch
    steps = np.cumsum([4 * 10 + int(r["off_epochs_run"]) * per_epoch for r in rows])
    assert [r["policy_steps"] for r in rows] == list(steps)
    assert [r["value_steps"] for r in rows] == list(steps)
    learn = [r["learn_s"] for r in rows]
    assert all(0 < a < b for a, b in zip(learn, learn[1:], strict=False))
    assert learn[-1] < rows[-1]["wall_s"]
    # the value fit improves as the critic learns the task's scale
    assert rows[-1]["value_loss"] < rows[0]["value_loss"]
    resumed = PPOTrainer(dataclasses.replace(spec, total_steps=2800), resume=True)
    assert len(resumed.variant.buffer) == 1200 and resumed.iteration == 5
    more = resumed.run()
    assert [r["iteration"] for r in more] == [6, 7]
    assert len(read_csv(out / "progress.csv")) == 7
    assert more[0]["learn_s"] > learn[-1] and more[0]["policy_steps"] > steps[-1]


def test_a_resumed_log_from_before_the_compute_columns_gets_them(tmp_path) -> None:
    from ppor.learner.progress import COMPUTE_FIELDS, PROGRESS_FIELDS, ProgressLog

    old = [f for f in PROGRESS_FIELDS if f not in COMPUTE_FIELDS]
    path = tmp_path / "progress.csv"
    path.write_text(",".join(old) + "\n" + ",".join(str(i) for i in range(len(old))) + "\n")
    with ProgressLog(tmp_path, append=True) as log:
        log.write({"steps": 99, "iteration": 2, "learn_s": 1.5})
    rows = read_csv(path)
    assert list(rows[0]) == PROGRESS_FIELDS
    assert rows[0]["steps"] == "1" and rows[0]["learn_s"] == ""
    assert rows[1]["steps"] == "99" and rows[1]["learn_s"] == "1.5"


def test_existing_run_is_not_overwritten(tmp_path) -> None:
    cfg = dataclasses.replace(
        get_preset("fetch-ppo10"), batch_size=200, minibatch_size=50, on_epochs=1
    )
    spec = RunSpec("fetchreach-dense", 200, 0, str(tmp_path / "r"), cfg, "fetch-ppo10")
    PPOTrainer(spec).run()
    from ppor.errors import PporError

    with pytest.raises(PporError, match="already holds a run"):
        PPOTrainer(spec)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ppor.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_cli_help_lists_commands() -> None:
    res = run_cli("--help")
    assert res.returncode == 0
    for cmd in ("train", "bench"):
        assert cmd in res.stdout


@pytest.mark.parametrize(
    "args,needle",
    [
        (["train", "--env", "nosuchenv", "--steps", "10"], "unknown env 'nosuchenv'"),
        (["train", "--variant", "dqn", "--steps", "10"], "unknown variant 'dqn'"),
        (["train", "--env", "gym:NoSuch-v9", "--steps", "10"], "gymnasium cannot make"),
        (["train", "--preset", "nope", "--steps", "10"], "unknown preset 'nope'"),
    ],
)
def test_cli_bad_options_give_one_line_errors(tmp_path, args, needle) -> None:
    res = run_cli(*args, "--out", str(tmp_path / "x"))
    assert res.returncode == 2
    assert needle in res.stderr
    assert "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_cli_train_gym_env(tmp_path) -> None:
    res = run_cli(
        "train",
        "--env",
        "gym:Pendulum-v1",
        "--variant",
        "replay",
        "--steps",
        "400",
        "--batch-size",
        "200",
        "--minibatch-size",
        "50",
        "--epochs",
        "2",
        "--off-epochs",
        "1",
        "--buffer-size",
        "400",
        "--out",
        str(tmp_path / "p"),
        "--quiet",
    )
    assert res.returncode == 0, res.stderr
    rows = read_csv(tmp_path / "p" / "progress.csv")
    assert [int(r["steps"]) for r in rows] == [200, 400]


def test_off_policy_stage_stops_at_target_kl() -> None:
    from ppor.bench.common import synthetic_batch
    from ppor.learner.variants import Variant
    from ppor.policy.networks import Agent

    rng = np.random.default_rng(0)
    base = dataclasses.replace(
        get_preset("fetch-replay"), batch_size=200, minibatch_size=50, on_epochs=1,
        off_epochs=5, buffer_size=400,
    )  # fmt: skip
    runs = {}
    for kl in (None, 1e-12):
        cfg = dataclasses.replace(base, off_target_kl=kl)
        variant = Variant(Agent(13, 4), cfg, seed=0)
        stats = variant.iterate(synthetic_batch(200, 13, 4, 50, rng, 0))
        runs[kl] = stats["off_epochs_run"]
    assert runs[None] == 5.0 and runs[1e-12] == 1.0


def test_off_rounds_recompute_r_and_rerun_the_stage_against_the_newer_pi_k() -> None:
    """Hypothesis 4's rounds (issue 21): each round recomputes R with the last round's
    networks, so its π_k is the policy the previous round ended at; the batch enters R once."""
    from ppor.bench.common import synthetic_batch
    from ppor.learner.variants import Variant
    from ppor.policy.networks import Agent

    rng = np.random.default_rng(0)
    cfg = dataclasses.replace(
        get_preset("fetch-replay"), batch_size=200, minibatch_size=50, on_epochs=1,
        off_epochs=3, buffer_size=400, off_rounds=2,
    )  # fmt: skip
    variant = Variant(Agent(13, 4), cfg, seed=0)
    anchors: list[torch.Tensor] = []
    refresh = variant.source.refresh

    def recorded(*args: object, **kwargs: object) -> float:
        took = refresh(*args, **kwargs)
        anchors.append(variant.source._tensors["logp_old"].clone())
        return took

    variant.source.refresh = recorded  # type: ignore[method-assign]
    stats = variant.iterate(synthetic_batch(200, 13, 4, 50, rng, 0))
    assert len(anchors) == 2 and len(variant.buffer) == 200
    assert stats["off_epochs_run"] == 6.0
    assert not torch.allclose(anchors[0], anchors[1])  # round 1 moved π_k of round 2
    with pytest.raises(PporError, match="off-policy rounds"):
        dataclasses.replace(cfg, off_rounds=0).validate()


def test_off_policy_stage_stops_once_its_tv_from_pi_k_exceeds_the_budget() -> None:
    """The budget of hypothesis 4 (issue 21): epochs run until the policy's total variation
    from π_k passes it. A budget no epoch reaches runs them all; a budget the first epoch
    passes stops there, and the stage's TV then exceeds it."""
    from ppor.bench.common import synthetic_batch
    from ppor.learner.variants import Variant
    from ppor.policy.networks import Agent

    rng = np.random.default_rng(0)
    base = dataclasses.replace(
        get_preset("fetch-replay"), batch_size=200, minibatch_size=50, on_epochs=1,
        off_epochs=5, buffer_size=400,
    )  # fmt: skip
    batch = synthetic_batch(200, 13, 4, 50, rng, 0)
    runs = {}
    for tv in (None, 1e9, 1e-12):
        cfg = dataclasses.replace(base, off_target_tv=tv)
        runs[tv] = Variant(Agent(13, 4), cfg, seed=0).iterate(batch)
    assert runs[None]["off_epochs_run"] == runs[1e9]["off_epochs_run"] == 5.0
    assert runs[1e-12]["off_epochs_run"] == 1.0 and runs[1e-12]["off_tv"] > 1e-12
    assert runs[None]["off_tv"] != runs[1e-12]["off_tv"]
