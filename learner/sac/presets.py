"""SAC's hyper-parameters: one config type and a preset per task family.

Contract: every default is SB3's SAC default (stable_baselines3/sac/sac.py, 2.x) unless its
comment says otherwise, so ``ppor train --variant sac`` and the ``sb3-sac`` peer of
``ppor experiment`` run the same algorithm. ``batch_size`` keeps the PPO meaning of ppor's
flags (transitions per iteration: one progress row and one checkpoint); the samples per
gradient step, SB3's ``batch_size``, are ``minibatch_size``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ppor.errors import PporError

SAC_VARIANT = "sac"  # the family's one variant, as ``--variant`` and config.json name it


@dataclass(frozen=True)
class SACConfig:
    variant: str = SAC_VARIANT
    lr: float = 3e-4  # SB3 learning_rate, for actor, critics and temperature
    buffer_size: int = 1_000_000  # SB3 buffer_size
    minibatch_size: int = 256  # SB3 batch_size
    tau: float = 0.005  # SB3 tau (Polyak coefficient)
    gamma: float = 0.99  # SB3 gamma
    learning_starts: int = 100  # SB3: uniform random actions, and no update, before this
    train_freq: int = 1  # SB3: env steps between updates
    gradient_steps: int = 1  # SB3: gradient steps per update
    # SB3: gradient steps between Polyak updates. ppor counts every update of the run; SB3
    # 2.x counts within one train() call, so with gradient_steps=1 it updates every step
    # whatever this is. Equal at the default, 1.
    target_update_interval: int = 1
    alpha_init: float = 1.0  # SB3 ent_coef "auto": α starts at 1.0
    alpha_auto: bool = True  # SB3 ent_coef "auto": optimise log α; off: α stays alpha_init
    target_entropy: float | None = None  # SB3 "auto": −act_dim
    hidden: tuple[int, ...] = (256, 256)  # SB3 net_arch for the actor and each critic
    adam_eps: float = 1e-8  # SB3: torch's Adam defaults
    # Not SB3's: transitions per iteration (progress row, TensorBoard point, checkpoint).
    # The presets take the PPO presets' batch, so the curves sit on the same step grid.
    batch_size: int = 2000

    @property
    def updates_per_step(self) -> float:
        """The update-to-data ratio: gradient steps per env transition."""
        return self.gradient_steps / self.train_freq

    def target_entropy_for(self, act_dim: int) -> float:
        return -float(act_dim) if self.target_entropy is None else float(self.target_entropy)

    def build_agent(self, obs_dim: int, act_dim: int):  # -> SACAgent
        from ppor.policy.sac_networks import SACAgent

        return SACAgent(obs_dim, act_dim, self.hidden, self.alpha_init)

    def validate(self) -> SACConfig:
        """Refuse settings that cannot run, with the reason."""
        checks = [
            (self.variant == SAC_VARIANT, f"SAC config with variant {self.variant!r}"),
            (self.lr > 0, "learning rate must be > 0"),
            (self.buffer_size >= 1, "buffer must hold at least one transition"),
            (self.minibatch_size >= 1, "minibatch must be >= 1"),
            (self.batch_size >= 1, "batch size must be >= 1"),
            (0 < self.tau <= 1, "tau must be in (0, 1]"),
            (0 <= self.gamma <= 1, "gamma must be in [0, 1]"),
            (self.learning_starts >= 0, "learning starts must be >= 0"),
            (self.train_freq >= 1 and self.gradient_steps >= 1, "train freq and steps >= 1"),
            (self.target_update_interval >= 1, "target update interval must be >= 1"),
            (self.alpha_init > 0, "initial temperature must be > 0"),
            (self.adam_eps > 0, "Adam epsilon must be > 0"),
            (len(self.hidden) >= 1 and min(self.hidden) >= 1, "hidden sizes must be >= 1"),
        ]
        for ok, why in checks:
            if not ok:
                raise PporError(why)
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> SACConfig:
        d = dict(d)
        d["hidden"] = tuple(d.get("hidden", (256, 256)))
        return SACConfig(**d)


SAC_PRESETS: dict[str, SACConfig] = {
    "ur5-sac": SACConfig(batch_size=2000),  # the UR5 PPO presets' batch
    "fetch-sac": SACConfig(batch_size=1600),  # the FetchReach PPO presets' batch
}


def default_sac_preset(env: str) -> str:
    return "ur5-sac" if env.startswith("ur5") else "fetch-sac"


def get_sac_preset(name: str) -> SACConfig:
    try:
        return SAC_PRESETS[name]
    except KeyError:
        raise PporError(
            f"unknown SAC preset {name!r} (choose from {', '.join(SAC_PRESETS)})"
        ) from None
