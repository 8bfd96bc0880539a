"""``--keep-every``: a run keeps its policy along the way, ``ppor eval --policy-at`` plays
one, and ``ppor experiment`` reads the transitions to a return on fixed episodes, on real
tiny runs."""

from __future__ import annotations

import copy
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ppor.errors import PporError
from ppor.experiments.evaluate import evaluate, kept_policy_at
from ppor.experiments.final_eval import evaluate_kept, kept_markdown, summarise_kept
from ppor.learner.checkpoint import load_checkpoint
from ppor.learner.presets import get_preset
from ppor.learner.serial import RunSpec, kept_policies
from ppor.learner.trainer import PPOTrainer


def _spec(out: Path, keep_every: int, steps: int = 900) -> RunSpec:
    cfg = dataclasses.replace(
        get_preset("ur5-ppo10"), batch_size=300, minibatch_size=50, on_epochs=1, lr=3e-3
    )
    return RunSpec("ur5-sim", steps, 0, str(out), cfg, "ur5-ppo10", keep_every=keep_every)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """Batches of 300, a policy kept each time the run passes a multiple of 400; beside it,
    a run without ``keep_every`` (in the fixture: under xdist a test may run alone)."""
    out = tmp_path_factory.mktemp("kept") / "a-s0"
    trainer = PPOTrainer(_spec(out, 400))
    weights = {}
    trainer.run(
        lambda steps, row: weights.update({steps: copy.deepcopy(trainer.agent.state_dict())})
    )
    torch.save(weights, out.parent / "weights.pt")  # what the agent held after each batch
    PPOTrainer(_spec(out.parent / "bare-s0", 0, steps=300)).run()  # one that kept nothing
    return out


def test_a_run_keeps_its_policy_each_time_it_passes_a_multiple(run: Path) -> None:
    # 300, 600 (passed 400), 900 (passed 800): kept after 600 and 900 only
    assert [n for n, _ in kept_policies(run)] == [600, 900]
    weights = torch.load(run.parent / "weights.pt")
    for n, path in kept_policies(run):
        st = load_checkpoint(path)
        assert st["steps"] == n and set(st) == {"agent", "steps", "iteration", "spec"}
        for k, v in weights[n].items():
            assert torch.equal(st["agent"][k], v), k  # the agent as it was then
    assert json.loads((run / "config.json").read_text())["keep_every"] == 400
    assert kept_policies(run.parent / "bare-s0") == []


def test_eval_policy_at_plays_the_first_policy_kept_at_or_after_it(run: Path) -> None:
    early = evaluate(run, 3, seed=7, policy_at=500)
    assert early.policy_steps == 600 and early.to_dict()["policy_steps"] == 600
    assert " at 600 " in early.summary()
    last, final = evaluate(run, 3, seed=7, policy_at=900), evaluate(run, 3, seed=7)
    assert final.policy_steps is None
    assert last.returns == final.returns  # the last kept policy is the final checkpoint's
    assert early.returns != last.returns  # another policy on the same episodes
    with pytest.raises(PporError, match=r"no policy kept at or after 901 .*kept: 600\.\.900"):
        kept_policy_at(run, 901)
    with pytest.raises(PporError, match="train it with --keep-every"):
        evaluate(run.parent / "bare-s0", 1, policy_at=0)


def test_the_kept_policies_reach_a_level_where_the_seeds_mean_does(run: Path) -> None:
    got = evaluate_kept(run, [300, 600, 900, 1200], 2, 5)
    assert sorted(got) == [300, 600, 900]  # nothing kept at or after 1200
    assert got[300]["policy_steps"] == 600 and got[900]["policy_steps"] == 900
    assert got[600]["returns"] == evaluate(run, 2, seed=5, policy_at=600).returns
    means = {s: float(np.mean(got[s]["returns"])) for s in got}
    level = max(means.values())
    table = summarise_kept(run.parent, ["a", "peer"], [0], [300, 600, 900], [level], 2, 5)
    assert list(table["variants"]) == ["a"]  # no kept policies: left out
    a = table["variants"]["a"]
    assert [r["mean"] for r in a["rows"]] == [pytest.approx(means[s]) for s in (300, 600, 900)]
    first = next(s for s in (300, 600, 900) if means[s] >= level)
    assert a["levels"][f"{level:g}"] == {"curve": first, "per_seed": [first]}
    missed = summarise_kept(run.parent, ["a"], [0], [300], [level + 1e3], 2, 5)
    assert np.isnan(missed["variants"]["a"]["levels"][f"{level + 1e3:g}"]["curve"])
    md = kept_markdown(table)
    assert (
        "| variant | 0.3k | 0.6k | 0.9k |" in md and f"{first / 1000:g}k ({first / 1000:g}k)" in md
    )
    cache = json.loads((run / "kept-eval-2-5.json").read_text())
    assert sorted(cache["policies"]) == ["600", "900"]  # each policy played once


def test_experiment_keeps_policies_and_reports_them(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    proc = subprocess.run(
        [sys.executable, "-m", "ppor.cli", "experiment", "--env", "ur5-sim", "--variants",
         "a=ppo10 --batch-size 200 --minibatch-size 50 --epochs 1", "--seeds", "0",
         "--steps", "400", "--out", str(out), "--reference", "a", "--at", "200,400",
         "--levels", "-1000", "--keep-every", "200", "--eval-episodes", "2", "--jobs", "1"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert [n for n, _ in kept_policies(out / "a-s0")] == [200, 400]
    md = (out / "results.md").read_text()
    assert "Kept policies (`--keep-every`) on 2 fixed episodes" in md
    kept = json.loads((out / "results.json").read_text())["kept_eval"]
    assert kept["variants"]["a"]["levels"]["-1000"]["curve"] == 200
