"""``ppor eval``: run a trained policy for a few episodes, report its return, record a video.

Contract:

- A run folder is either serial (``ppor train``: ``config.json`` with ``env`` and ``config``,
  and ``checkpoint.pt``) or service (``ppor learner``: ``learner.pt`` with ``agent`` and
  ``config``, and ``config.json`` naming the ``env``). :func:`load_run` reads either; the
  PPOConfig comes from ``config.json["config"]``, else from the checkpoint's ``config``.
- A run trained with ``--keep-every`` also keeps its policy in ``policies/steps-N.pt`` each
  time it passes a multiple of that many transitions. ``policy_at=N`` evaluates the first
  kept policy at or after N transitions (``EvalResult.policy_steps`` says which) instead of
  the final checkpoint, with the run's own config.
- :func:`evaluate` runs fresh episodes seeded ``seed, seed + 1, ...``: actions are sampled
  from the policy (``deterministic``: its mean) and clipped to the env's box as in training.
  An episode ends when the env ends it, or after ``max_steps`` steps when that is given.
  Success is the last step's ``info["is_success"]`` where the env reports it.
- With a video path every step is rendered offscreen (``rgb_array``) and the episodes are
  written one after another to ``.gif`` (Pillow) or ``.mp4`` (imageio-ffmpeg, the ``video``
  extra): one frame per step, at the env's ``render_fps``. The file appears only when
  complete.
- Everything a user can get wrong (folder, checkpoint, suffix, no OpenGL) is a PporError.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ppor.errors import PporError

VIDEO_SUFFIXES = (".gif", ".mp4")
VIDEO_EXTRA = "pip install 'ppor[video]'"
# Envs whose constructor takes width and height for rgb_array frames.
SIZED_RENDER_ENVS = ("fetchreach", "fetchreach-dense", "ur5-sim")


def ensure_offscreen_gl() -> None:
    """Choose OSMesa for MuJoCo where there is no display and the user chose nothing.

    MuJoCo reads ``MUJOCO_GL`` once, when it is first imported, so this must run before
    anything imports mujoco (the CLI imports it lazily, inside commands).
    """
    if os.environ.get("MUJOCO_GL"):
        return
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    os.environ["MUJOCO_GL"] = "osmesa"


# -- run folders ------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoadedRun:
    """What evaluating a run needs: its env, its configuration and the agent's weights."""

    folder: Path
    env: str
    config: dict[str, Any]
    agent_state: dict[str, Any]
    checkpoint: Path
    policy_steps: int | None = None  # a kept policy's transitions; None: the final checkpoint


def kept_policy_at(folder: Path, steps: int) -> tuple[int, Path]:
    """The first policy ``folder`` kept at or after ``steps`` transitions, as (its
    transitions, its file); PporError naming what was kept when there is none."""
    from ppor.learner.serial import KEPT_POLICIES, kept_policies

    kept = kept_policies(folder)
    hit = next(((n, p) for n, p in kept if n >= steps), None)
    if hit is None:
        what = f"{kept[0][0]}..{kept[-1][0]}" if kept else "none (train it with --keep-every N)"
        raise PporError(
            f"no policy kept at or after {steps} transitions in {folder / KEPT_POLICIES} "
            f"(kept: {what})"
        )
    return hit


def load_run(folder: Path, policy_at: int | None = None) -> LoadedRun:
    """Read a serial or service run folder (see the module doc); PporError on anything off.
    With ``policy_at``, the weights are those of :func:`kept_policy_at`."""
    from ppor.learner.checkpoint import load_checkpoint

    if not folder.exists():
        raise PporError(f"no run folder {folder}")
    if not folder.is_dir():
        raise PporError(f"{folder} is not a run folder (it is a file)")
    ckpt_path = next(
        (folder / n for n in ("checkpoint.pt", "learner.pt") if (folder / n).exists()), None
    )
    if ckpt_path is None:
        raise PporError(f"no checkpoint in {folder} (expected checkpoint.pt or learner.pt)")
    cfg_path = folder / "config.json"
    if not cfg_path.exists():
        raise PporError(f"{folder} has no config.json: cannot tell which env the run is on")
    try:
        meta = json.loads(cfg_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PporError(f"cannot read {cfg_path}: {exc}") from None
    env = meta.get("env") if isinstance(meta, dict) else None
    if not isinstance(env, str) or not env:
        raise PporError(f"{cfg_path} does not name the run's env (no 'env' key)")
    policy_steps = None
    if policy_at is not None:
        policy_steps, ckpt_path = kept_policy_at(folder, policy_at)
    state = load_checkpoint(ckpt_path)
    if not isinstance(state, dict) or not isinstance(state.get("agent"), dict):
        raise PporError(f"{ckpt_path} holds no agent weights (no 'agent' entry)")
    config = meta.get("config")
    if not isinstance(config, dict):
        config = state.get("config")
    if not isinstance(config, dict):
        raise PporError(f"neither {cfg_path} nor {ckpt_path} holds the run's config")
    return LoadedRun(folder, env, config, state["agent"], ckpt_path, policy_steps)


def build_agent(run: LoadedRun, obs_dim: int, act_dim: int, action_space: Any = None) -> Any:
    """The run's Agent with its saved weights (observation normaliser included); for a SAC
    run, its actor scaled to ``action_space`` (the env's Box)."""
    from ppor.learner.families import family_of_saved

    family = family_of_saved(run.config)
    try:
        cfg = family.config_from_dict(run.config)
    except PporError:
        raise
    except Exception as exc:  # a config written by another version
        raise PporError(f"cannot read the config of {run.folder}: {exc}") from None
    agent = cfg.build_agent(obs_dim, act_dim)
    try:
        agent.load_state_dict(run.agent_state)
    except (RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PporError(
            f"the weights in {run.checkpoint} do not fit env {run.env!r} "
            f"(obs {obs_dim}, act {act_dim}): {first}"
        ) from None
    agent.eval()
    return family.acting_policy(agent, action_space)


# -- videos -----------------------------------------------------------------------------------
def check_video_path(path: Path) -> None:
    """Refuse a video file this build cannot write, before any episode runs."""
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise PporError(
            f"cannot write video {path}: unknown suffix {path.suffix or '(none)'!r} "
            f"(use {' or '.join(VIDEO_SUFFIXES)})"
        )
    if suffix == ".mp4":
        try:
            import imageio  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise PporError(
                f"--video {path.name} needs imageio and imageio-ffmpeg: {VIDEO_EXTRA}"
            ) from None


class VideoWriter:
    """Frames in, one .gif or .mp4 out; written under a temporary name, renamed on close."""

    def __init__(self, path: Path, fps: float) -> None:
        check_video_path(path)
        self.path = path
        self.fps = float(fps)
        self.frames = 0
        self.size: tuple[int, int] | None = None  # (width, height)
        self._tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
        self._gif: list[Any] = []
        self._mp4: Any = None
        path.parent.mkdir(parents=True, exist_ok=True)

    def append(self, frame: np.ndarray) -> None:
        if frame is None or frame.ndim != 3 or frame.shape[2] not in (3, 4):
            raise PporError("the env rendered no RGB frame (does it support rgb_array?)")
        frame = np.ascontiguousarray(frame[:, :, :3], dtype=np.uint8)
        h, w = frame.shape[:2]
        if self.size is None:
            self.size = (w, h)
            self._open(w, h)
        elif self.size != (w, h):
            raise PporError(f"frame size changed from {self.size} to {(w, h)} mid-video")
        if self._mp4 is not None:
            self._mp4.append_data(frame)
        else:
            from PIL import Image

            # Palette now, not at save: a third of the memory of keeping RGB frames.
            self._gif.append(Image.fromarray(frame).convert("P", palette=Image.Palette.ADAPTIVE))
        self.frames += 1

    def _open(self, w: int, h: int) -> None:
        if self.path.suffix.lower() != ".mp4":
            return
        if w % 2 or h % 2:
            raise PporError(f"an .mp4 needs an even width and height, the frames are {w}x{h}")
        import imageio.v2 as iio

        # macro_block_size=1: keep the requested size (imageio would rescale to 16s).
        self._mp4 = iio.get_writer(
            str(self._tmp),
            format="FFMPEG",
            fps=self.fps,
            codec="libx264",
            pixelformat="yuv420p",
            macro_block_size=1,
            ffmpeg_log_level="error",
        )

    def close(self) -> None:
        """Finish the file and move it into place."""
        if self.frames == 0:
            raise PporError("no frames to write")
        if self._mp4 is not None:
            self._mp4.close()
            self._mp4 = None
        else:
            first, *rest = self._gif
            # GIF delays are in 1/100 s; Pillow merges identical consecutive frames.
            duration = max(10, round(1000.0 / self.fps / 10) * 10)
            first.save(
                self._tmp, format="GIF", save_all=True, append_images=rest, duration=duration,
                loop=0, optimize=False,
            )  # fmt: skip
            self._gif = []
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Drop a video that will not be finished."""
        if self._mp4 is not None:
            try:
                self._mp4.close()
            except Exception:  # the pipe may already be broken; the file goes anyway
                pass
            self._mp4 = None
        self._gif = []
        self._tmp.unlink(missing_ok=True)


# -- evaluation -------------------------------------------------------------------------------
@dataclass
class EvalResult:
    """Per-episode returns, lengths and successes, and the video's numbers if one was made."""

    run: str
    env: str
    deterministic: bool
    seed: int
    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    successes: list[float] = field(default_factory=list)  # only episodes that reported one
    video: str | None = None
    frames: int = 0
    width: int | None = None
    height: int | None = None
    render_s: float = 0.0
    wall_s: float = 0.0
    policy_steps: int | None = None  # a kept policy's transitions; None: the final checkpoint

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    @property
    def success_rate(self) -> float | None:
        return float(np.mean(self.successes)) if self.successes else None

    @property
    def render_ms_per_frame(self) -> float | None:
        return 1000.0 * self.render_s / self.frames if self.frames else None

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe summary (non-finite numbers become null)."""
        d = {
            "run": self.run,
            "env": self.env,
            "episodes": len(self.returns),
            "policy": "deterministic" if self.deterministic else "stochastic",
            "seed": self.seed,
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "success_rate": self.success_rate,
            "returns": self.returns,
            "lengths": self.lengths,
            "steps": int(sum(self.lengths)),
            "video": self.video,
            "frames": self.frames,
            "width": self.width,
            "height": self.height,
            "render_ms_per_frame": self.render_ms_per_frame,
            "wall_s": self.wall_s,
            "policy_steps": self.policy_steps,
        }
        return _finite(d)

    def summary(self) -> str:
        """The one line ``ppor eval`` prints."""
        policy = "deterministic" if self.deterministic else "stochastic"
        rate = self.success_rate
        parts = [
            f"eval {self.run}{'' if self.policy_steps is None else f' at {self.policy_steps}'}"
            f" env={self.env} policy={policy} seed={self.seed}:",
            f"return {self.mean_return:.3f} ± {self.std_return:.3f}",
            f"success {'n/a' if rate is None else f'{rate:.2f}'}",
            f"episodes {len(self.returns)}",
            f"steps {sum(self.lengths)}",
        ]
        if self.video:
            parts.append(
                f"video {self.video} ({self.frames} frames {self.width}x{self.height}, "
                f"render {self.render_ms_per_frame:.1f} ms/frame)"
            )
        return f"{parts[0]} " + ", ".join(parts[1:])


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def make_eval_env(env_name: str, seed: int, video: bool, width: int, height: int) -> Any:
    """The run's env; with ``video``, in rgb_array mode at width x height where it can be."""
    from ppor.envs.registry import make_env

    if not video:
        return make_env(env_name, seed=seed)
    sized = {"render_mode": "rgb_array", "width": width, "height": height}
    if env_name in SIZED_RENDER_ENVS:
        return make_env(env_name, seed=seed, **sized)
    try:  # gym:<id>: Gymnasium's MuJoCo envs take a size
        return make_env(env_name, seed=seed, **sized)
    except TypeError:  # the others (classic control) render at their own size
        return make_env(env_name, seed=seed, render_mode="rgb_array")


def _render(env: Any, first: bool) -> np.ndarray:
    if not first:
        return env.render()
    with _quiet_half_built_gl_contexts():
        return _first_render(env)


# The __del__ of renderers that fail half-built without libOSMesa: mujoco's GLContext (the
# reacher's renderer) and Gymnasium's OffScreenViewer (FetchReach's)
HALF_BUILT_DELS = ("GLContext.__del__", "OffScreenViewer.__del__")


@contextlib.contextmanager
def _quiet_half_built_gl_contexts() -> Iterator[None]:
    """The first render's failure stays one line: a renderer that failed to make its GL
    context (no libOSMesa) raises again from its ``__del__`` when freed, which Python prints
    as a traceback ("Exception ignored in"). Freed here, those are dropped; every other
    unraisable exception still goes to the usual hook."""
    hook = sys.unraisablehook

    def filtered(u: Any) -> None:
        if getattr(u.object, "__qualname__", "") not in HALF_BUILT_DELS:
            hook(u)

    sys.unraisablehook = filtered
    try:
        yield
    finally:
        gc.collect()  # a half-built context in a reference cycle goes now, not at exit
        sys.unraisablehook = hook


def _first_render(env: Any) -> np.ndarray:
    try:
        frame = env.render()
    except PporError:
        raise
    except Exception as exc:  # no display / no OSMesa / no PyOpenGL: say how to get one
        error = _render_error(exc)
    else:
        if frame is None:
            raise PporError("the env rendered no frame (does it support render_mode='rgb_array'?)")
        return frame
    # raised here, not in the handler: the error does not keep the failure's frames (and a
    # half-built GL context in them) alive as its context until the process exits
    raise error


def _render_error(exc: Exception) -> PporError:
    """The one line for a first render that failed."""
    import gymnasium as gym

    from ppor.ur5.sim.render import RenderUnavailable

    gl = os.environ.get("MUJOCO_GL", "(unset)")
    reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    if isinstance(exc, gym.error.DependencyNotInstalled):  # e.g. pygame for classic control
        return PporError(f"rendering unavailable: {reason}")
    if isinstance(exc, RenderUnavailable):  # already says how
        return PporError(f"rendering unavailable (MUJOCO_GL={gl}): {exc}")
    return PporError(
        f"rendering unavailable (MUJOCO_GL={gl}): {reason}; without a display install "
        f"libosmesa6 and PyOpenGL ({VIDEO_EXTRA}) and set MUJOCO_GL=osmesa"
    )


def _import_mujoco() -> None:
    """Import mujoco here, where a bad MUJOCO_GL can still become a one-line error."""
    try:
        import mujoco  # noqa: F401
    except (ImportError, RuntimeError) as exc:
        gl = os.environ.get("MUJOCO_GL", "(unset)")
        raise PporError(f"cannot load mujoco (MUJOCO_GL={gl}): {exc}") from None


def evaluate(
    folder: Path,
    episodes: int = 10,
    deterministic: bool = False,
    seed: int = 0,
    video: Path | None = None,
    width: int = 320,
    height: int = 240,
    max_steps: int | None = None,
    policy_at: int | None = None,
) -> EvalResult:
    """Run ``episodes`` episodes of the run's policy (see the module doc for the rules);
    with ``policy_at``, of the policy it kept at that many transitions."""
    if episodes < 1:
        raise PporError("--episodes must be >= 1")
    if max_steps is not None and max_steps < 1:
        raise PporError("--max-steps must be >= 1")
    if width < 1 or height < 1:
        raise PporError(f"--width and --height must be >= 1, got {width}x{height}")
    if video is not None:
        check_video_path(video)
    run = load_run(folder, policy_at)
    _import_mujoco()
    import torch

    torch.set_num_threads(1)  # one observation at a time: threads only add overhead
    env = make_eval_env(run.env, seed, video is not None, width, height)
    res = EvalResult(str(folder), run.env, deterministic, seed, policy_steps=run.policy_steps)
    writer: VideoWriter | None = None
    t_start = time.perf_counter()
    try:
        agent = build_agent(
            run, env.observation_space.shape[0], env.action_space.shape[0], env.action_space
        )
        if video is not None:
            writer = VideoWriter(video, env.metadata.get("render_fps") or 25)
        low = env.action_space.low.astype(np.float32)
        high = env.action_space.high.astype(np.float32)
        rng = np.random.default_rng(seed)
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            ret, n, done, info = 0.0, 0, False, {}
            while not done:
                action, _ = agent.act(obs, rng, deterministic=deterministic)
                obs, r, term, trunc, info = env.step(np.clip(action, low, high))
                ret += float(r)
                n += 1
                done = bool(term or trunc) or (max_steps is not None and n >= max_steps)
                if writer is not None:
                    t0 = time.perf_counter()
                    frame = _render(env, writer.frames == 0)
                    res.render_s += time.perf_counter() - t0
                    writer.append(frame)
            res.returns.append(ret)
            res.lengths.append(n)
            if info.get("is_success") is not None:
                res.successes.append(float(info["is_success"]))
        if writer is not None:
            writer.close()
            res.video, res.frames = str(video), writer.frames
            res.width, res.height = writer.size or (None, None)
            writer = None
    finally:
        if writer is not None:
            writer.abort()
        env.close()
    res.wall_s = time.perf_counter() - t_start
    return res
