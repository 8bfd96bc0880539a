"""PPO as a learner family (``learner.families``): PPO (``--variant ppo``) and PPO with Replay
(``--variant replay``, Algorithm 2), serial and as a service.

Its weights are the Gaussian policy's and the value's (``policy.architecture.PPO``), its
replay server cuts on-policy batches and keeps R, recomputed for every weights version
(``replaymath.stores.BatchStoreConfig``), and its learner completes iterations an actor can
wait for (``--lockstep``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ppor.errors import PporError
from ppor.learner.presets import PRESETS, VARIANTS, PPOConfig
from ppor.policy.architecture import PPO
from ppor.replaymath.stores import BatchStoreConfig

if TYPE_CHECKING:  # the CLI imports the families at start: torch and Zenoh load when used
    from ppor.learner.bus import LearnerBus, LearnerSetup
    from ppor.learner.serial import RunSpec, SerialTrainer
    from ppor.protocol.transport import Transport


def build_config(
    env: str, variant: str, preset: str | None, knobs: dict[str, Any] | None = None
) -> tuple[str, PPOConfig]:
    """Preset (explicit, or the default for this env and variant) plus the given knobs."""
    from ppor.learner.knobs import split_overrides
    from ppor.learner.presets import default_preset, get_preset

    if variant not in VARIANTS:
        raise PporError(f"unknown variant {variant!r} (choose from {', '.join(VARIANTS)})")
    name = preset or default_preset(env, variant)
    cfg = get_preset(name)
    if preset is None or variant != cfg.variant:
        cfg = dataclasses.replace(cfg, variant=variant)
    if variant == "ppo":
        cfg = dataclasses.replace(cfg, off_epochs=0)
    over, rc_over = split_overrides(knobs or {})
    rc = dataclasses.replace(cfg.recompute, **rc_over)
    return name, dataclasses.replace(cfg, recompute=rc, **over).validate()


class PPOFamily:
    name = PPO
    variants = VARIANTS
    default_variant = "replay"
    presets: Mapping[str, PPOConfig] = PRESETS
    architecture = PPO

    # -- config and knobs ---------------------------------------------------------------------
    def build_config(
        self, env: str, variant: str, preset: str | None, knobs: dict[str, Any]
    ) -> tuple[str, PPOConfig]:
        return build_config(env, variant, preset, knobs)

    def foreign_preset(self, preset: str, variant: str, owner_variant: str | None) -> str:
        return f"preset {preset!r} is for variant {owner_variant}, not {variant!r}"

    def config_from_dict(self, d: dict[str, Any]) -> PPOConfig:
        return PPOConfig.from_dict(d)

    def knob_conflicts(
        self, cfg: PPOConfig, knobs: dict[str, Any]
    ) -> list[tuple[dict[str, Any], dict[str, Any]]]:
        from ppor.learner.knobs import split_overrides

        over, rc_over = split_overrides(knobs)
        return [(dataclasses.asdict(cfg), over), (dataclasses.asdict(cfg.recompute), rc_over)]

    # -- serial and service -------------------------------------------------------------------
    def trainer(self, spec: RunSpec, resume: bool) -> SerialTrainer:
        from ppor.learner.trainer import PPOTrainer

        return PPOTrainer(spec, resume=resume)

    def check_options(
        self, *, max_policy_lag: int | None, publish_every: int | None, lockstep: bool
    ) -> None:
        if publish_every is not None:
            raise PporError("--publish-every applies to variant sac only")

    def learner_process(
        self, transport: Transport, run: str, setup: LearnerSetup, resume: bool
    ) -> LearnerBus:
        from ppor.learner.process import LearnerProcess, LearnerSpec

        s = setup
        spec = LearnerSpec(
            s.cfg, s.obs_dim, s.act_dim, s.total_steps, s.seed, Path(s.run_dir),
            s.max_policy_lag, env=s.env, preset=s.preset,
        )  # fmt: skip
        return LearnerProcess(transport, run, spec, resume=resume)

    def replay_store(self, cfg: PPOConfig) -> BatchStoreConfig:
        return BatchStoreConfig(cfg.batch_size, cfg.buffer_size, cfg.recompute)

    def replay_summary(self, cfg: PPOConfig) -> str:
        rc = cfg.recompute
        return (
            f"batches and R; recompute gamma={rc.gamma:g} lam={rc.lam:g} "
            f"lambda_decay={rc.lambda_decay} traj_horizon={rc.traj_horizon} "
            f"traj_clip={rc.traj_clip} policy_rho_clip={rc.policy_rho_clip}"
        )

    def acting_policy(self, agent: Any, action_space: Any) -> Any:
        """The trained agent acts on raw observations itself (``ppor eval``)."""
        return agent


PPO_FAMILY = PPOFamily()
