"""``ppor experiment --eval-episodes``: final policies on one fixed set of episodes, compared
episode by episode, on real tiny runs."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ppor.experiments.evaluate import evaluate
from ppor.experiments.final_eval import evaluate_final, final_markdown, summarise_final
from ppor.learner.presets import get_preset
from ppor.learner.serial import RunSpec
from ppor.learner.trainer import PPOTrainer


@pytest.fixture(scope="module")
def experiment(tmp_path_factory) -> Path:
    """Two variants on seed 0 (different networks), and a peer's folder without a checkpoint."""
    out = tmp_path_factory.mktemp("exp")
    cfg = dataclasses.replace(
        get_preset("ur5-ppo10"), batch_size=200, minibatch_size=50, on_epochs=1
    )
    for label, lr in (("a", 3e-4), ("b", 3e-3)):
        spec = RunSpec("ur5-sim", 400, 0, str(out / f"{label}-s0"), dataclasses.replace(cfg, lr=lr),
                       "ur5-ppo10")  # fmt: skip
        PPOTrainer(spec).run()
    (out / "peer-s0").mkdir()
    (out / "peer-s0" / "progress.csv").write_text("steps,mean_return_100\n400,-90\n")
    return out


def test_every_run_plays_the_same_episodes_and_is_compared_episode_by_episode(
    experiment: Path,
) -> None:
    table = summarise_final(experiment, ["a", "b", "peer"], [0], "a", 3, 7)
    a, b = (evaluate(experiment / f"{v}-s0", 3, deterministic=True, seed=7) for v in "ab")
    det_a, det_b = table["variants"]["a"]["deterministic"], table["variants"]["b"]["deterministic"]
    assert det_a["per_seed"] == [pytest.approx(a.mean_return)]
    assert det_a["vs_reference"] == 0.0 and det_a["vs_reference_se"] == 0.0
    diff = np.asarray(b.returns) - np.asarray(a.returns)
    assert det_b["pairs"] == 3 and det_b["vs_reference"] == pytest.approx(diff.mean())
    assert det_b["vs_reference_se"] == pytest.approx(diff.std(ddof=1) / np.sqrt(3))
    assert det_b["vs_reference"] != 0.0  # two different policies on the same goals
    sto = table["variants"]["a"]["stochastic"]["per_seed"]
    assert sto == [pytest.approx(evaluate(experiment / "a-s0", 3, seed=7).mean_return)]
    peer = table["variants"]["peer"]
    assert peer["seeds"] == [] and peer["not_evaluated"] == [0]
    md = final_markdown(table)
    assert "episode seeds 7..9" in md and "| peer | not evaluated (no ppor checkpoint)" in md


def test_a_kept_result_is_reused_until_its_checkpoint_changes(experiment: Path) -> None:
    folder = experiment / "a-s0"
    first = evaluate_final(folder, 2, 11)
    cache = folder / "final-eval-2-11.json"
    kept = json.loads(cache.read_text())
    kept["returns"]["stochastic"] = [1.0, 2.0]
    cache.write_text(json.dumps(kept))
    assert evaluate_final(folder, 2, 11)["stochastic"] == [1.0, 2.0]
    ckpt = folder / "checkpoint.pt"
    st = ckpt.stat()
    os.utime(ckpt, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert evaluate_final(folder, 2, 11) == first
    cache.write_text('{"stamp": ')  # a cut-off file, e.g. after a full disk: evaluated again
    assert evaluate_final(folder, 2, 11) == first
    assert json.loads(cache.read_text())["returns"] == first


def test_experiment_report_only_adds_the_final_policies(experiment: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "ppor.cli", "experiment", "--env", "ur5-sim", "--variants",
         "a=ppo10,b=ppo10", "--seeds", "0", "--steps", "400", "--out", str(experiment),
         "--report-only", "--reference", "a", "--eval-episodes", "2", "--eval-seed", "3"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    md = (experiment / "results.md").read_text()
    assert "Final policies on 2 fixed episodes (episode seeds 3..4" in md
    final = json.loads((experiment / "results.json").read_text())["final_eval"]
    assert final["reference"] == "a" and final["variants"]["b"]["deterministic"]["pairs"] == 2
