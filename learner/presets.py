"""Hyper-parameters: one config type, and the paper's Tables I and II as named presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ppor.errors import PporError
from ppor.replaymath.recompute import RecomputeConfig

VARIANTS = ("ppo", "replay")
LR_SCHEDULES = ("constant", "linear")


@dataclass(frozen=True)
class PPOConfig:
    """Everything an iteration needs. Field comments give where a default comes from."""

    variant: str = "replay"
    lr: float = 3e-4  # Tables I/II
    vf_coef: float = 0.5  # Tables I/II (with separate nets it only scales the value gradient)
    ent_coef: float = 0.0  # Tables I/II
    batch_size: int = 1600  # Table I (FetchReach); 2000 for UR5
    minibatch_size: int = 40  # Table I; 50 for UR5
    on_epochs: int = 10  # Tables I/II: 10 or 30 for PPO; 30 (Fetch) / 20 (UR5) for replay
    off_epochs: int = 0  # Table I text: 60 (Fetch); Table II: 40 (UR5); 0 for plain PPO
    # Minibatches in one off-policy epoch, each of the value and the policy step. None means
    # batch_size // minibatch_size, so an off-policy epoch sees as many samples as an
    # on-policy epoch does. The paper leaves it open.
    off_minibatches: int | None = None
    # Value steps in one off-policy epoch (None: as many as its policy steps). The value
    # function learns from V-trace targets over the whole buffer, so it can take more steps
    # than the policy for little risk (issue 21, hypothesis 2). Not in the paper.
    off_value_minibatches: int | None = None
    buffer_size: int = 8000  # Tables I/II
    clip_range: float = 0.2  # Tables I/II
    # Clip of the value change per update, in the units of the (scaled) return; None: off.
    # baselines clips at the clip range, after VecNormalize has scaled the rewards.
    vf_clip: float | None = 0.2
    max_grad_norm: float | None = 0.5  # Tables I/II, per network; None: no clipping
    hidden: tuple[int, ...] = (64, 64)
    # The value network's widths (None: ``hidden``); SAC's critics are 256x256 (issue 21,
    # hypothesis 2). Not in the paper.
    vf_hidden: tuple[int, ...] | None = None
    # Running mean/std observation normalisation (baselines); the paper did not use it.
    obs_norm: bool = True
    # Divide rewards by the running std of the discounted return (VecNormalize's reward
    # scaling), in the learner: the buffer keeps raw rewards.
    reward_scale: bool = False
    lr_schedule: str = "constant"  # or "linear": to 0 over the run's transitions (baselines)
    # Transitions over which the linear schedule reaches 0 (None: the run's own length). A
    # 40k screen with 150000 here learns at the rates of a 150k run's first 40k. Not in the
    # paper.
    lr_anneal_steps: int | None = None
    log_std_min: float | None = None  # floor of the policy's log-std; None: none
    # The policy's log-std at the start (0: σ = 1 in the env's action units, baselines').
    # Not in the paper.
    log_std_init: float = 0.0
    state_std: bool = False  # log-std from the policy network instead of a free parameter
    bc_ir: bool = False  # scale off-policy updates by the buffer's mean weight (BC-IR)
    # Stop the off-policy stage after an epoch whose mean approx KL(π_k ‖ π_θ) exceeds this
    # (None: run every epoch, as the paper). Not in the paper; see README.
    off_target_kl: float | None = None
    # Stop the off-policy stage after an epoch whose mean total variation ½ E|π_θ/π_k − 1|
    # exceeds this (None: off). With many epochs allowed it is the budget of the learner that
    # never idles (issue 21, hypothesis 4): each batch's off-policy work runs until the
    # policy has moved this far from π_k, not for a fixed count. Not in the paper.
    off_target_tv: float | None = None
    # Off-policy rounds per batch: each round has R recomputed with the newest π_θ and V_w,
    # which becomes the next round's π_k, then runs the off-policy stage (1: Algorithm 2).
    # More rounds move the policy by up to a trust region each, on the same transitions: the
    # learner that spends the robot's time between batches (issue 21, hypothesis 4). In the
    # service each round publishes its weights and waits for the server's recompute. Not in
    # the paper.
    off_rounds: int = 1
    # GePPO's learning-rate rule (Queeney et al., 2021), with this as its ε: after each
    # iteration, ÷1.03 when the policy's total-variation distance from π_k exceeds ε/2, ×1.03
    # when it is under ε/4 (None: off). The distance is ½ E|π_θ/π_k − 1| over the last
    # stage's policy minibatches (off-policy: resampled to π_k). Not in the paper.
    tv_adapt: float | None = None
    adam_eps: float = 1e-5  # baselines
    recompute: RecomputeConfig = field(default_factory=RecomputeConfig)

    @property
    def gamma(self) -> float:
        return self.recompute.gamma

    @property
    def lam(self) -> float:
        return self.recompute.lam

    def schedule_progress(self, collected: int, run_steps: int) -> float:
        """The learning-rate schedule's fraction for a batch that begins after ``collected``
        of a run's ``run_steps`` transitions."""
        return collected / (self.lr_anneal_steps or run_steps)

    @property
    def minibatches_per_off_epoch(self) -> int:
        if self.off_minibatches is not None:
            return self.off_minibatches
        return max(1, self.batch_size // self.minibatch_size)

    @property
    def value_minibatches_per_off_epoch(self) -> int:
        if self.off_value_minibatches is not None:
            return self.off_value_minibatches
        return self.minibatches_per_off_epoch

    def build_agent(self, obs_dim: int, act_dim: int):  # -> Agent
        """A fresh agent of this configuration's architecture."""
        from ppor.policy.networks import Agent

        return Agent(
            obs_dim,
            act_dim,
            self.hidden,
            self.state_std,
            self.log_std_min,
            self.vf_hidden,
            log_std_init=self.log_std_init,
        )

    def validate(self) -> PPOConfig:
        """Refuse settings that cannot run, with the reason."""
        if self.variant not in VARIANTS:
            raise PporError(f"unknown variant {self.variant!r} (choose from {', '.join(VARIANTS)})")
        checks = [
            (self.batch_size >= 1, "batch size must be >= 1"),
            (1 <= self.minibatch_size <= self.batch_size, "minibatch must be in [1, batch]"),
            (self.on_epochs >= 0 and self.off_epochs >= 0, "epochs must be >= 0"),
            (self.buffer_size >= self.batch_size, "buffer must hold at least one batch"),
            (self.lr > 0, "learning rate must be > 0"),
            (self.clip_range > 0, "clip range must be > 0"),
            (self.vf_clip is None or self.vf_clip > 0, "value clip must be > 0 (or off)"),
            (
                self.max_grad_norm is None or self.max_grad_norm > 0,
                "gradient-norm clip must be > 0 (or off)",
            ),
            (self.ent_coef >= 0, "entropy coefficient must be >= 0"),
            (self.vf_coef > 0, "value loss coefficient must be > 0"),
            (self.adam_eps > 0, "Adam epsilon must be > 0"),
            (self.off_target_kl is None or self.off_target_kl > 0, "off-policy KL must be > 0"),
            (self.off_target_tv is None or self.off_target_tv > 0, "off-policy TV must be > 0"),
            (self.off_rounds >= 1, "off-policy rounds must be >= 1"),
            (
                self.lr_schedule in LR_SCHEDULES,
                f"unknown learning-rate schedule {self.lr_schedule!r} "
                f"(choose from {', '.join(LR_SCHEDULES)})",
            ),
            (
                self.recompute.policy_rho_clip is None or self.recompute.policy_rho_clip > 0,
                "policy-sampler ρ cap must be > 0",
            ),
            (0 <= self.gamma <= 1 and 0 <= self.lam <= 1, "gamma and lambda must be in [0, 1]"),
            (self.tv_adapt is None or self.tv_adapt > 0, "the TV target must be > 0"),
            (
                self.off_value_minibatches is None or self.off_value_minibatches >= 1,
                "off-policy value minibatches must be >= 1",
            ),
            (
                self.recompute.lambda_decay_every is None or self.recompute.lambda_decay_every >= 1,
                "the λ-decay step must be >= 1 transition",
            ),
            (self.recompute.rho_bar >= self.recompute.c_bar, "rho_bar must be >= c_bar"),
            (
                self.recompute.traj_clip is None or self.recompute.traj_clip > 0,
                "trajectory-ratio cap must be > 0",
            ),
        ]
        for ok, why in checks:
            if not ok:
                raise PporError(why)
        if self.variant == "ppo" and self.off_epochs:
            raise PporError("variant ppo has no off-policy stage; use --off-epochs 0")
        if self.variant == "ppo" and self.off_rounds != 1:
            raise PporError("variant ppo has no off-policy stage; use --off-rounds 1")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> PPOConfig:
        d = dict(d)
        rc = RecomputeConfig(**d.pop("recompute", {}))
        d["hidden"] = tuple(d.get("hidden", (64, 64)))
        if d.get("vf_hidden") is not None:
            d["vf_hidden"] = tuple(d["vf_hidden"])
        return PPOConfig(recompute=rc, **d)


_FETCH = PPOConfig(batch_size=1600, minibatch_size=40)
_UR5 = PPOConfig(batch_size=2000, minibatch_size=50)
# Table III: the Appendix's "9 steps" PPO, without any baselines trick (no value or gradient
# clipping, no observation normalisation, a free log-std, torch's Adam epsilon). The
# Appendix ablation adds each trick back by flag (`--vf-clip 0.5`, `--max-grad-norm 0.5`,
# `--state-std`, `--obs-norm`). Its advantages are normalised per minibatch of 250, not per
# batch.
_PPO9 = PPOConfig(
    variant="ppo",
    batch_size=2000,
    minibatch_size=250,
    on_epochs=10,
    vf_coef=1.0,
    vf_clip=None,
    max_grad_norm=None,
    obs_norm=False,
    adam_eps=1e-8,
)

PRESETS: dict[str, PPOConfig] = {
    # Table I (FetchReach), the three variants of Fig. 5.
    "fetch-ppo10": dataclasses.replace(_FETCH, variant="ppo", on_epochs=10),
    "fetch-ppo30": dataclasses.replace(_FETCH, variant="ppo", on_epochs=30),
    "fetch-replay-literal": dataclasses.replace(
        _FETCH, variant="replay", on_epochs=30, off_epochs=60
    ),
    "fetch-ppo9": _PPO9,
    # Table II (UR5-2D), the three variants of Fig. 6.
    "ur5-ppo10": dataclasses.replace(_UR5, variant="ppo", on_epochs=10),
    "ur5-ppo30": dataclasses.replace(_UR5, variant="ppo", on_epochs=30),
    "ur5-replay-literal": dataclasses.replace(_UR5, variant="replay", on_epochs=20, off_epochs=40),
    "ur5-ppo9": _PPO9,
}

# The replay of each family that the first study chose (docs/results/, README, Results), the
# default until the replay-ratio study replaced it (below): the paper's epochs and batches,
# with an off-policy epoch of 10 minibatches (not batch/minibatch: 40 diverged late),
# rewards scaled by the running return std (value
# clipping in raw return units held the critic back), a log-std floor of -2.3 (sigma 0.1:
# without it sigma collapses on FetchReach's unused gripper dimension) and a learning rate
# annealed to 0 over the run (without it FetchReach degraded after 130k).
_STUDY = dict(off_minibatches=10, reward_scale=True, log_std_min=-2.3, lr_schedule="linear")
PRESETS["fetch-replay"] = dataclasses.replace(PRESETS["fetch-replay-literal"], **_STUDY)
PRESETS["ur5-replay"] = dataclasses.replace(PRESETS["ur5-replay-literal"], **_STUDY)
# The replay-ratio study's frozen preset (docs/results/replay-ratio-study.md, issue 21): the
# first study's replay with an on-policy batch of 800 and minibatches of 20 (2.5x its
# policy steps per transition on UR5) and GePPO's adaptive rate at eps = 0.1. On the finals'
# seeds it reaches UR5-sim's 300 in 43k transitions (`*-replay`: 57k) and FetchReach's 90 %
# success in 16k (`*-replay`: 22k).
_B800_TV = dict(batch_size=800, minibatch_size=20, tv_adapt=0.1)
PRESETS["fetch-replay-b800-tv"] = dataclasses.replace(PRESETS["fetch-replay"], **_B800_TV)
PRESETS["ur5-replay-b800-tv"] = dataclasses.replace(PRESETS["ur5-replay"], **_B800_TV)
# Its second candidate (rounds 13-15 and the finals after them): the same with gamma = 0.97.
# The tasks' episodes are short (UR5-sim 100 steps, FetchReach 50) and their rewards dense;
# on the finals' seeds it reaches UR5-sim's 300 in 32k (the old default: 57k) and
# FetchReach's 90 % in 13k (22k), and it leads the old default on both held-out tasks
# (docs/results/heldout-tasks.md). So it is the default replay (issue 21's rule for a new
# default: it wins on both tasks and does not lose on the held-out ones).
for _family in ("fetch", "ur5"):
    _base = PRESETS[f"{_family}-replay-b800-tv"]
    PRESETS[f"{_family}-replay-b800-tv-g97"] = dataclasses.replace(
        _base, recompute=dataclasses.replace(_base.recompute, gamma=0.97)
    )


DEFAULT_REPLAY = "replay-b800-tv-g97"  # the default replay preset, after the family's prefix


def preset_family(env: str) -> str:
    """The presets' prefix for an env: UR5 tasks take Table II's ``ur5-``, every other env
    Table I's ``fetch-``."""
    return "ur5" if env.startswith("ur5") else "fetch"


def default_preset(env: str, variant: str) -> str:
    """The preset for an env and variant when none is named: the paper's PPO-10 for ``ppo``,
    the replay-ratio study's for ``replay``."""
    family = preset_family(env)
    return f"{family}-ppo10" if variant == "ppo" else f"{family}-{DEFAULT_REPLAY}"


def get_preset(name: str) -> PPOConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise PporError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})") from None
