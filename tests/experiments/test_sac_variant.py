"""``ppor experiment`` runs ppor's SAC as a variant, with extra flags, and reports it."""

from __future__ import annotations

import json
import subprocess
import sys

from ppor.experiments.runner import RunPlan, VariantSpec, preset_for, read_progress


def test_sac_base_maps_to_the_families_preset_and_variant() -> None:
    assert preset_for("ur5-sim", "sac") == "ur5-sac"
    assert preset_for("fetchreach-dense", "sac") == "fetch-sac"
    assert RunPlan(VariantSpec("sac", "sac"), 0, None).algo == "sac"


def test_sac_variant_runs_end_to_end_with_its_flags(tmp_path) -> None:
    out = tmp_path / "exp"
    cmd = [
        sys.executable, "-m", "ppor.cli", "experiment", "--env", "ur5-sim", "--variants",
        "sac-small=sac --hidden 32x32 --batch-size 200", "--seeds", "0", "--steps", "400",
        "--out", str(out), "--at", "400",
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    rows = read_progress(out / "sac-small-s0")
    assert [r["steps"] for r in rows] == [200, 400] and rows[-1]["episodes"] == 4
    assert rows[-1]["updates"] == 300  # after learning_starts = 100
    cfg = json.loads((out / "sac-small-s0" / "config.json").read_text())
    assert cfg["preset"] == "ur5-sac" and cfg["config"]["hidden"] == [32, 32]
    table = json.loads((out / "results.json").read_text())
    assert set(table["variants"]) == {"sac-small"}
