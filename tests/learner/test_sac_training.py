"""SAC in the serial trainer: the loop's bookkeeping, exact resume (optimisers, target critics,
temperature, replay, RNGs), the command line and its flags, and a run that learns."""

from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from ppor.learner.sac.presets import get_sac_preset
from ppor.learner.sac.trainer import SACTrainer
from ppor.learner.serial import RunSpec, greedy_policy_return, random_policy_return

PENDULUM = "gym:Pendulum-v1"  # 200-step episodes, truncated; actions in [-2, 2]


def _small(**over):
    base = dict(batch_size=100, minibatch_size=32, hidden=(32, 32), learning_starts=50)
    return dataclasses.replace(get_sac_preset("fetch-sac"), **{**base, **over})


def test_loop_follows_sb3s_schedule_and_stores_squashed_actions(tmp_path) -> None:
    cfg = _small(train_freq=2, gradient_steps=3)
    trainer = SACTrainer(RunSpec(PENDULUM, 300, 0, str(tmp_path / "r"), cfg, "fetch-sac"))
    rows = trainer.run()
    assert [r["steps"] for r in rows] == [100, 200, 300]
    # updates after every 2nd transition once more than 50 are stored: at 52, 54, ..., 300
    assert rows[-1]["updates"] == 3 * len(range(52, 301, 2))
    replay = trainer.variant.replay
    assert len(replay) == 300 and rows[-1]["replay_size"] == 300
    # Pendulum's box is [-2, 2]; the replay holds the policy's [-1, 1] actions
    assert np.abs(replay.actions[:300]).max() <= 1.0
    assert np.abs(replay.actions[:300]).max() > 0.5
    # time-limit truncations (at 200) are not terminations: every step bootstraps
    assert replay.terminated[:300].sum() == 0.0
    for key in ("value_loss", "policy_loss", "alpha", "entropy", "q_mean"):
        assert np.isfinite(rows[-1][key]), key
    assert rows[-1]["alpha"] < 1.0  # the temperature is being tuned
    with open(tmp_path / "r" / "progress.csv") as fh:
        header = next(csv.reader(fh))
    assert {"mean_return_100", "alpha", "updates", "replay_size"} <= set(header)


def _tensors_equal(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _tensors_equal(a[k], b[k])
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, torch.as_tensor(b)), a
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b)
    else:
        assert a == b


def test_resume_restores_optimisers_targets_temperature_and_replay_exactly(tmp_path) -> None:
    spec = RunSpec(PENDULUM, 300, 1, str(tmp_path / "r"), _small(), "fetch-sac")
    first = SACTrainer(spec)
    first.run()
    again = SACTrainer(spec, resume=True)
    a, b = first.agent, again.agent
    # the saved state is a trained one: moved temperature, target behind the critics
    assert float(a.log_alpha.detach()) < 0.0
    assert not torch.equal(a.critic.weights[1], a.critic_target.weights[1])
    _tensors_equal(a.state_dict(), b.state_dict())
    _tensors_equal(first.variant.updater.state_dict(), again.variant.updater.state_dict())
    _tensors_equal(first.variant.replay.state_dict(), again.variant.replay.state_dict())
    assert first.variant.rng.bit_generator.state == again.variant.rng.bit_generator.state
    assert again.collector.total_steps == 300 and again.iteration == 3
    # and the next gradient steps are the same ones, bit for bit
    first.variant.train(3)
    again.variant.train(3)
    _tensors_equal(a.state_dict(), b.state_dict())
    _tensors_equal(
        first.variant.updater.actor_opt.state_dict(), again.variant.updater.actor_opt.state_dict()
    )


def test_eval_acts_with_the_saved_actor_in_the_envs_bounds(tmp_path) -> None:
    from ppor.experiments.evaluate import evaluate

    out = tmp_path / "r"
    trainer = SACTrainer(RunSpec(PENDULUM, 200, 0, str(out), _small(), "fetch-sac"))
    trainer.run()
    det = [evaluate(out, 2, deterministic=True, seed=3).returns for _ in range(2)]
    assert det[0] == det[1] and all(np.isfinite(det[0]))
    # the deterministic policy is the trained actor's tanh(μ), scaled to Pendulum's [-2, 2]
    want = greedy_policy_return(PENDULUM, trainer.actor, 2, seed=3)
    assert np.mean(det[0]) == pytest.approx(want, rel=1e-6)
    sampled = evaluate(out, 2, deterministic=False, seed=3).returns
    assert sampled != det[0]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ppor.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_cli_records_every_sac_flag_and_refuses_the_other_familys(tmp_path) -> None:
    out = tmp_path / "run"
    flags = [
        "--batch-size", "100", "--minibatch-size", "16", "--hidden", "16,16",
        "--learning-starts", "40", "--tau", "0.02", "--gamma", "0.95", "--lr", "0.001",
        "--train-freq", "2", "--gradient-steps", "2", "--target-update-interval", "2",
        "--alpha-init", "0.5", "--target-entropy", "-1.5", "--buffer-size", "5000",
        "--adam-eps", "1e-6",
    ]  # fmt: skip
    res = run_cli("train", "--env", PENDULUM, "--variant", "sac", "--steps", "200",
                  "--out", str(out), "--quiet", *flags)  # fmt: skip
    assert res.returncode == 0, res.stderr
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["preset"] == "fetch-sac" and cfg["config"]["variant"] == "sac"
    want = dict(batch_size=100, minibatch_size=16, hidden=[16, 16], learning_starts=40,
                tau=0.02, gamma=0.95, lr=0.001, train_freq=2, gradient_steps=2,
                target_update_interval=2, alpha_init=0.5, target_entropy=-1.5,
                buffer_size=5000, adam_eps=1e-6, alpha_auto=True)  # fmt: skip
    assert {k: cfg["config"][k] for k in want} == want
    # resume: a differing flag is refused with the saved value, --steps extends the run
    res = run_cli("train", "--resume", "--out", str(out), "--tau", "0.05")
    assert res.returncode == 2 and "tau=0.02" in res.stderr
    res = run_cli("train", "--resume", "--out", str(out), "--steps", "300", "--quiet")
    assert res.returncode == 0, res.stderr
    with open(out / "progress.csv") as fh:
        assert [int(r["steps"]) for r in csv.DictReader(fh)] == [100, 200, 300]
    res = run_cli("train", "--env", PENDULUM, "--variant", "sac", "--clip-range", "0.1",
                  "--out", str(tmp_path / "x"))  # fmt: skip
    assert res.returncode == 2 and "--clip-range does not apply to variant sac" in res.stderr
    res = run_cli("train", "--env", PENDULUM, "--variant", "ppo", "--tau", "0.1",
                  "--out", str(tmp_path / "y"))  # fmt: skip
    assert res.returncode == 2 and "--tau applies to variant sac only" in res.stderr
    res = run_cli("train", "--env", PENDULUM, "--variant", "sac", "--preset", "ur5-ppo10",
                  "--out", str(tmp_path / "z"))  # fmt: skip
    assert res.returncode == 2 and "not a SAC preset" in res.stderr


@pytest.mark.slow
def test_sac_beats_a_random_policy_on_pendulum(tmp_path) -> None:
    # SB3's defaults but [64, 64] networks and lr 1e-3 (rl-zoo's Pendulum SAC), to fit ~60 s
    cfg = _small(batch_size=1000, minibatch_size=256, hidden=(64, 64), lr=1e-3,
                 learning_starts=100)  # fmt: skip
    trainer = SACTrainer(RunSpec(PENDULUM, 6000, 0, str(tmp_path / "r"), cfg, "fetch-sac"))
    trainer.run()
    random_ret = random_policy_return(PENDULUM, 10, seed=123)
    learned = greedy_policy_return(PENDULUM, trainer.actor, 10, seed=123)
    # random actions score about -1200 per 200-step episode; a swing-up policy about -200
    assert learned > random_ret + 500.0, (learned, random_ret)
