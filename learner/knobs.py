"""The learner's hyper-parameter flags, declared once for ``ppor train``, ``ppor learner``
and the ``LABEL=BASE FLAGS`` variants of ``ppor experiment``.

Every flag defaults to "not given" (None), so a preset's value stands unless the user says
otherwise; ``split_overrides`` turns the given ones into PPOConfig and RecomputeConfig
overrides, ``sac_overrides`` into SACConfig overrides. Flags that take ``off``
(``--vf-clip off``) turn a mechanism off. ``SAC_KNOBS`` are the flags only SAC has; the flags
both families have (``--lr``, ``--gamma``, ...) are declared once, in ``KNOBS``, and a flag
of one family given to the other is refused by name.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import typer

from ppor.errors import PporError

OFF_WORDS = ("off", "none")


@dataclass(frozen=True)
class Knob:
    """One flag: ``field`` is a PPOConfig field, or ``recompute.<field>``."""

    field: str
    kind: str  # "int", "float", "float|off", "float|auto", "ints", "bool", "str"
    help: str
    flag: str | None = None  # default: --field-with-dashes
    min: float | None = None
    positive: bool = True  # for "float|off": the number must be > 0

    @property
    def dest(self) -> str:
        return self.field.split(".")[-1]

    @property
    def option(self) -> str:
        return self.flag or "--" + self.dest.replace("_", "-")

    def annotation(self) -> Any:
        return {"int": int | None, "float": float | None, "bool": bool | None}.get(
            self.kind, str | None
        )

    @property
    def help_text(self) -> str:
        """The help, saying where the value comes from when the flag is not given."""
        if "default" in self.help or "preset" in self.help:
            return self.help
        return f"{self.help} (default: the preset's)"

    def typer_option(self) -> Any:
        if self.kind == "bool":
            name = self.option[2:]
            return typer.Option(None, f"--{name}/--no-{name}", help=self.help_text)
        return typer.Option(None, self.option, help=self.help_text, min=self.min)

    def parse(self, value: Any) -> Any:
        if self.kind == "ints":
            try:
                parts = str(value).replace("x", ",").split(",")
                sizes = tuple(int(x) for x in parts if x.strip())
            except ValueError:
                sizes = ()
            if not sizes or min(sizes) < 1:
                raise PporError(f"{self.option} takes sizes like 256,256, got {value!r}")
            return sizes
        if self.kind not in ("float|off", "float|auto"):
            return value
        text = str(value).strip().lower()
        if text in (("auto",) if self.kind == "float|auto" else OFF_WORDS):
            return None
        try:
            x = float(text)
        except ValueError:
            word = "auto" if self.kind == "float|auto" else "off"
            raise PporError(f"{self.option} takes a number or '{word}', got {value!r}") from None
        if self.positive and not x > 0:
            raise PporError(f"{self.option} must be > 0 (or 'off'), got {value!r}")
        return x


KNOBS: tuple[Knob, ...] = (
    Knob("on_epochs", "int", "on-policy epochs (paper: 10 or 30)", flag="--epochs", min=0),
    Knob("off_epochs", "int", "off-policy epochs (replay)", min=0),
    Knob(
        "off_minibatches",
        "int",
        "minibatches per off-policy epoch (preset: 10 in ur5-replay/fetch-replay, "
        "batch/minibatch in the -literal presets)",
        min=1,
    ),
    Knob("batch_size", "int", "on-policy batch size (sac: transitions per progress row)", min=1),
    Knob("minibatch_size", "int", "minibatch size (sac: samples per gradient step)", min=1),
    Knob("buffer_size", "int", "replay capacity in transitions", min=1),
    Knob(
        "off_value_minibatches",
        "int",
        "value steps per off-policy epoch (default: as many as its policy steps)",
        min=1,
    ),
    Knob("lr", "float", "Adam learning rate"),
    Knob("lr_schedule", "str", "learning-rate schedule: constant, or linear (to 0 at the end)"),
    Knob(
        "lr_anneal_steps",
        "int",
        "transitions over which the linear schedule reaches 0 (default: the run's)",
        min=1,
    ),
    Knob("adam_eps", "float", "Adam epsilon (baselines 1e-5, torch 1e-8)"),
    Knob("ent_coef", "float", "entropy bonus coefficient"),
    Knob("clip_range", "float", "PPO ratio clip ε"),
    Knob("vf_clip", "float|off", "clip of the value change per update, or off"),
    Knob("vf_coef", "float", "value loss coefficient"),
    Knob("max_grad_norm", "float|off", "gradient-norm clip per network, or off"),
    Knob("obs_norm", "bool", "running mean/std observation normalisation"),
    Knob("reward_scale", "bool", "divide rewards by the running std of the return"),
    Knob("log_std_min", "float|off", "floor of the policy's log-std, or off", positive=False),
    Knob("log_std_init", "float", "the policy's log-std at the start (0: σ = 1)", min=-20.0),
    Knob("state_std", "bool", "state-dependent log-std (a network head)"),
    Knob(
        "vf_hidden", "ints", "hidden widths of the value network: 256,256 (default: the policy's)"
    ),
    Knob("bc_ir", "bool", "scale off-policy updates by the mean weight (BC-IR)"),
    Knob("off_target_kl", "float|off", "stop the off-policy stage once an epoch's KL exceeds this"),
    Knob(
        "off_target_tv",
        "float|off",
        "stop the off-policy stage once an epoch's total variation from π_k exceeds this",
    ),
    Knob(
        "off_rounds",
        "int",
        "off-policy rounds per batch, each against a freshly recomputed R (π_k: its start)",
        min=1,
    ),
    Knob(
        "tv_adapt",
        "float|off",
        "GePPO's adaptive learning rate with this ε: ÷1.03 when an iteration's total "
        "variation exceeds ε/2, ×1.03 under ε/4, or off",
    ),
    Knob("recompute.gamma", "float", "discount γ"),
    Knob("recompute.lam", "float", "GAE λ (λ-decay starts from it)"),
    Knob("recompute.traj_horizon", "int", "steps in the value sampler's trajectory ratio", min=1),
    Knob("recompute.traj_clip", "float|off", "upper truncation of the trajectory ratio, or off"),
    Knob("recompute.lambda_decay", "bool", "λ_i = λ^(i+1) by batch age"),
    Knob(
        "recompute.lambda_decay_every",
        "int",
        "λ-decay's age in steps of N transitions (default: one step per batch)",
        min=1,
    ),
    Knob("recompute.policy_rho_clip", "float|off", "cap of the policy sampler's ρ weights, or off"),
)
# The flags only SAC has; its fields of the same name as a PPO knob take that knob's flag.
SAC_KNOBS: tuple[Knob, ...] = (
    Knob("tau", "float", "sac: Polyak coefficient of the target critics"),
    Knob("learning_starts", "int", "sac: uniform random actions and no update before", min=0),
    Knob("train_freq", "int", "sac: env transitions between updates", min=1),
    Knob("gradient_steps", "int", "sac: gradient steps per update", min=1),
    Knob("target_update_interval", "int", "sac: gradient steps between target updates", min=1),
    Knob("alpha_init", "float", "sac: initial entropy temperature α"),
    Knob("alpha_auto", "bool", "sac: tune α to the target entropy (off: α fixed)"),
    Knob("target_entropy", "float|auto", "sac: target entropy, or auto (−act_dim)", positive=False),
    Knob("hidden", "ints", "sac: hidden sizes of the actor and each critic: 256,256 or 256x256"),
)
# SACConfig fields that PPO knobs set (the discount is the recompute's γ for PPO).
_SAC_SHARED = ("lr", "batch_size", "minibatch_size", "buffer_size", "adam_eps", "gamma")
_BY_DEST = {k.dest: k for k in KNOBS}
_SAC_BY_DEST = {
    **{k.dest: k for k in SAC_KNOBS},
    **{d: _BY_DEST[d] for d in _SAC_SHARED},
}
_ALL_BY_DEST = {**_BY_DEST, **_SAC_BY_DEST}


def _knob_options(table: tuple[Knob, ...]) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    def decorate(fn: Callable[..., Any]) -> Callable[..., Any]:
        sig = inspect.signature(fn, eval_str=True)
        own = [p for p in sig.parameters.values() if p.name != "knobs"]
        taken = {p.name for p in own}
        extra = [
            inspect.Parameter(
                k.dest,
                inspect.Parameter.KEYWORD_ONLY,
                default=k.typer_option(),
                annotation=k.annotation(),
            )
            for k in table
            if k.dest not in taken
        ]

        added = {p.name for p in extra}

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            knobs = {d: kwargs.pop(d) for d in added if d in kwargs}
            return fn(*args, knobs=knobs, **kwargs)

        params = own + extra
        wrapper.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        return wrapper

    return decorate


def is_replay_knob(knob: Knob) -> bool:
    """Whether the replay server needs the knob too: its batches, its capacity and every
    setting of the recompute (ρ, λ-returns, V-trace) it runs for the learner."""
    return knob.field.startswith("recompute.") or knob.dest in ("batch_size", "buffer_size")


def knob_args(knobs: dict[str, Any], which: Callable[[Knob], bool] | None = None) -> list[str]:
    """The given knobs as the flags a user would type (``--lr 0.0001 --no-obs-norm``), for a
    process that starts another with the same settings; ``which`` picks among them."""
    args: list[str] = []
    for dest, value in knobs.items():
        knob = _ALL_BY_DEST.get(dest)
        if value is None or knob is None or (which is not None and not which(knob)):
            continue
        if knob.kind == "bool":
            name = knob.option[2:]
            args.append(f"--{name}" if value else f"--no-{name}")
        else:
            args += [knob.option, str(value)]
    return args


with_knobs = _knob_options(KNOBS)
with_knobs.__doc__ = """Adds every PPO knob as a keyword option of a typer command; the command
receives them as one ``knobs`` dict (dest -> value or None)."""
# ``ppor train``: the PPO knobs and SAC's own.
with_train_knobs = _knob_options(KNOBS + SAC_KNOBS)
# ``ppor replay``: what the replay server needs of the learner's settings.
with_replay_knobs = _knob_options(tuple(k for k in KNOBS if is_replay_knob(k)))


def flag_of(dest: str) -> str:
    """The command-line spelling of a knob or of a plain option named ``dest``."""
    return _ALL_BY_DEST[dest].option if dest in _ALL_BY_DEST else "--" + dest.replace("_", "-")


def sac_overrides(knobs: dict[str, Any]) -> dict[str, Any]:
    """SACConfig overrides of the knobs that were given; a PPO-only flag is refused."""
    out: dict[str, Any] = {}
    for dest, value in knobs.items():
        if value is None:
            continue
        if dest not in _SAC_BY_DEST:
            raise PporError(f"{flag_of(dest)} does not apply to variant sac")
        out[dest] = _SAC_BY_DEST[dest].parse(value)
    return out


def split_overrides(knobs: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(PPOConfig overrides, RecomputeConfig overrides) of the knobs that were given."""
    cfg: dict[str, Any] = {}
    rc: dict[str, Any] = {}
    for dest, value in knobs.items():
        if value is None:
            continue
        if dest not in _BY_DEST:
            raise PporError(f"{flag_of(dest)} applies to variant sac only")
        k = _BY_DEST[dest]
        target = rc if k.field.startswith("recompute.") else cfg
        target[dest] = k.parse(value)
    return cfg, rc
