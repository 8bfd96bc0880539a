"""`ppor eval` and `ppor plot` on real, tiny runs: returns, videos that decode, curves, and
one-line errors for the inputs a user gets wrong.

Rendering runs in subprocesses with MUJOCO_GL=osmesa (mujoco reads it once, at import); a
machine without OSMesa/EGL skips the video tests instead of failing them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ppor.cli import main
from ppor.experiments.evaluate import evaluate
from ppor.experiments.plots import plot_curves
from ppor.learner.checkpoint import load_checkpoint, save_checkpoint
from ppor.learner.presets import get_preset
from ppor.learner.serial import RunSpec
from ppor.learner.trainer import PPOTrainer

ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")}
FRAME_MS = 40  # both envs step at dt = 0.04 s, so every GIF frame lasts 40 ms


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ppor.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
        cwd=cwd,
    )


def cli_in_process(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """`ppor ARGS` through the real entry point, in this process (no interpreter start-up)."""
    monkeypatch.setenv("MUJOCO_GL", ENV["MUJOCO_GL"])  # eval may set it; restore afterwards
    monkeypatch.setattr(sys, "argv", ["ppor", *args])
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = int(exc.code or 0)
    out = capsys.readouterr()
    return code, out.out, out.err


def eval_json(*args: str) -> dict:
    proc = run_cli("eval", *args, "--json")
    if proc.returncode == 2 and "rendering unavailable" in proc.stderr:
        pytest.skip(proc.stderr.strip())
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1, proc.stdout
    return json.loads(lines[0])


def gif_steps(path: Path) -> tuple[int, tuple[int, int]]:
    """Steps a GIF shows (Pillow merges identical consecutive frames, adding their delays)."""
    from PIL import Image

    with Image.open(path) as im:
        size, total_ms = im.size, 0
        for i in range(im.n_frames):
            im.seek(i)
            total_ms += im.info["duration"]
    assert total_ms % FRAME_MS == 0, total_ms
    return total_ms // FRAME_MS, size


@pytest.fixture(scope="module")
def ur5_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ur5") / "ur5-ppo"
    proc = run_cli(
        "train", "--env", "ur5-sim", "--variant", "ppo", "--steps", "2000",
        "--batch-size", "500", "--minibatch-size", "50", "--out", str(out), "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def fetch_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fetch") / "fetch-ppo"
    cfg = dataclasses.replace(
        get_preset("fetch-ppo10"), batch_size=100, minibatch_size=50, on_epochs=1
    )
    PPOTrainer(RunSpec("fetchreach-dense", 200, 0, str(out), cfg, "fetch-ppo10")).run()
    return out


def test_eval_reports_a_finite_mean_return(ur5_run: Path) -> None:
    res = eval_json(str(ur5_run), "--episodes", "2")
    assert res["episodes"] == 2 and res["lengths"] == [100, 100]
    assert math.isfinite(res["mean_return"]) and math.isfinite(res["std_return"])
    assert res["success_rate"] is None  # the reacher reports no success
    assert res["policy"] == "stochastic" and res["video"] is None


def test_deterministic_eval_repeats_and_differs_from_sampling(ur5_run: Path) -> None:
    a = evaluate(ur5_run, episodes=2, deterministic=True, seed=3, max_steps=40)
    b = evaluate(ur5_run, episodes=2, deterministic=True, seed=3, max_steps=40)
    c = evaluate(ur5_run, episodes=2, deterministic=False, seed=3, max_steps=40)
    assert a.returns == b.returns and a.lengths == [40, 40]
    assert a.returns != c.returns
    assert f"{a.mean_return:.3f} ± {a.std_return:.3f}" in a.summary()


def test_service_run_folder_falls_back_to_the_checkpoint_config(ur5_run, tmp_path) -> None:
    """learner.pt carries the PPOConfig; config.json need only name the env."""
    folder = tmp_path / "svc"
    folder.mkdir()
    st = load_checkpoint(ur5_run / "checkpoint.pt")
    cfg = json.loads((ur5_run / "config.json").read_text())["config"]
    save_checkpoint(folder / "learner.pt", {"agent": st["agent"], "config": cfg})
    (folder / "config.json").write_text(json.dumps({"env": "ur5-sim"}))
    served = evaluate(folder, episodes=1, deterministic=True, max_steps=25)
    serial = evaluate(ur5_run, episodes=1, deterministic=True, max_steps=25)
    assert served.returns == serial.returns


def test_gif_holds_one_frame_per_step_at_the_asked_size(ur5_run, tmp_path) -> None:
    gif = tmp_path / "ur5.gif"
    res = eval_json(str(ur5_run), "--episodes", "2", "--max-steps", "15", "--video", str(gif))
    assert res["frames"] == 30 and (res["width"], res["height"]) == (320, 240)
    assert gif_steps(gif) == (30, (320, 240))
    assert not list(tmp_path.glob(".*partial*"))  # the temporary file was moved into place


def test_mp4_decodes_to_every_step(ur5_run, tmp_path) -> None:
    pytest.importorskip("imageio_ffmpeg")
    import imageio.v3 as iio

    mp4 = tmp_path / "ur5.mp4"
    res = eval_json(
        str(ur5_run), "--episodes", "1", "--max-steps", "20", "--video", str(mp4),
        "--width", "160", "--height", "120", "--deterministic",
    )  # fmt: skip
    assert res["frames"] == 20
    frames = iio.imread(mp4)
    assert frames.shape == (20, 120, 160, 3)
    assert frames.std() > 5  # a picture, not a blank buffer


NO_OSMESA = """
import sys
import mujoco.osmesa
from OpenGL.error import NullFunctionError

def missing(*args):  # what PyOpenGL does on a machine without libOSMesa
    raise NullFunctionError("Attempt to call an undefined function OSMesaCreateContextExt")

mujoco.osmesa.osmesa.OSMesaCreateContextExt = missing
from ppor.cli import main
sys.argv = ["ppor", "eval", *sys.argv[1:]]
main()
"""


@pytest.mark.parametrize("which", ["ur5_run", "fetch_run"])
def test_a_renderer_that_cannot_start_is_one_line_and_no_traceback(
    which: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    """Without libOSMesa, a half-built renderer (mujoco's GLContext for the reacher,
    Gymnasium's OffScreenViewer for FetchReach) raises again from its __del__ when it is
    freed; the user still sees the one error line, nothing before or after it."""
    run = request.getfixturevalue(which)
    gif = tmp_path / "none.gif"
    proc = subprocess.run(
        [sys.executable, "-c", NO_OSMESA, str(run), "--episodes", "1", "--video", str(gif)],
        capture_output=True, text=True, timeout=120, env={**ENV, "MUJOCO_GL": "osmesa"},
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ppor: error: rendering unavailable"), lines
    assert "OSMesaCreateContextExt" in lines[0] and not gif.exists()


def test_fetchreach_video_and_success(fetch_run, tmp_path) -> None:
    gif = tmp_path / "fetch.gif"
    res = eval_json(
        str(fetch_run), "--episodes", "1", "--video", str(gif), "--width", "160", "--height", "96"
    )
    assert res["env"] == "fetchreach-dense" and res["lengths"] == [50]
    assert res["success_rate"] in (0.0, 1.0)
    assert gif_steps(gif) == (50, (160, 96))


def test_plot_writes_a_png_for_two_runs(ur5_run, fetch_run, tmp_path) -> None:
    from PIL import Image

    png = tmp_path / "curves.png"
    proc = run_cli("plot", str(ur5_run), str(fetch_run), "--out", str(png))
    assert proc.returncode == 0, proc.stderr
    assert "mean_return_100, success_rate_100" in proc.stdout
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 2 * im.size[1]  # two panels side by side
    # the reacher alone has no success rate: one panel
    assert plot_curves([ur5_run], tmp_path / "one.png") == ["mean_return_100"]


def test_corrupt_checkpoint_is_one_line_end_to_end(ur5_run, tmp_path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(ur5_run, bad)
    (bad / "checkpoint.pt").write_bytes(os.urandom(2048))
    proc = run_cli("eval", str(bad), "--episodes", "1")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    err = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("ppor: error: cannot read checkpoint"), err


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing", "no run folder"),
        ("no-checkpoint", "no checkpoint in"),
        ("garbage-checkpoint", "cannot read checkpoint"),
        ("no-env", "does not name the run's env"),
        ("video-suffix", "unknown suffix '.avi'"),
        ("plot-no-progress", "has no progress.csv"),
        ("plot-suffix", "unknown image suffix '.xyz'"),
    ],
)
def test_bad_inputs_are_one_line_errors(
    ur5_run, tmp_path, monkeypatch, capsys, case: str, message: str
) -> None:
    bad = tmp_path / "run"
    shutil.copytree(ur5_run, bad, ignore=shutil.ignore_patterns("tb"))
    args = ["eval", str(bad), "--episodes", "1"]
    if case == "missing":
        args[1] = str(tmp_path / "nowhere")
    elif case == "no-checkpoint":
        (bad / "checkpoint.pt").unlink()
    elif case == "garbage-checkpoint":
        (bad / "checkpoint.pt").write_bytes(b"\x00not a checkpoint" * 64)
    elif case == "no-env":
        cfg = json.loads((bad / "config.json").read_text())
        del cfg["env"]
        (bad / "config.json").write_text(json.dumps(cfg))
    elif case == "video-suffix":
        args += ["--video", str(tmp_path / "x.avi")]
    elif case == "plot-no-progress":
        (bad / "progress.csv").unlink()
        args = ["plot", str(ur5_run), str(bad), "--out", str(tmp_path / "p.png")]
    elif case == "plot-suffix":
        args = ["plot", str(bad), "--out", str(tmp_path / "p.xyz")]
    code, out, err = cli_in_process(monkeypatch, capsys, *args)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and out == ""
    assert len(lines) == 1 and lines[0].startswith("ppor: error: ") and message in lines[0], err
    assert not (tmp_path / "p.png").exists() and not (tmp_path / "x.avi").exists()


def test_mp4_without_the_video_extra_names_it(monkeypatch) -> None:
    from ppor.errors import PporError
    from ppor.experiments.evaluate import check_video_path

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as if it were not installed
    with pytest.raises(PporError, match=r"pip install 'ppor\[video\]'"):
        check_video_path(Path("out.mp4"))
