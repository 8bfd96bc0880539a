"""SAC as a learner family (``learner.families``): SB3's SAC, serial and as a service.

Its weights are the squashed actor's (``policy.architecture.SAC``), its replay server keeps
a uniform FIFO of the transitions (``replaymath.stores.FifoStoreConfig``), and its learner
paces itself by the transitions stored; it has no iterations an actor could wait for.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ppor.errors import PporError
from ppor.learner.sac.presets import SAC_PRESETS, SAC_VARIANT, SACConfig, get_sac_preset
from ppor.policy.architecture import SAC
from ppor.replaymath.stores import FifoStoreConfig

if TYPE_CHECKING:  # the CLI imports the families at start: torch and Zenoh load when used
    from ppor.learner.bus import LearnerBus, LearnerSetup
    from ppor.learner.serial import RunSpec, SerialTrainer
    from ppor.protocol.transport import Transport


class SACFamily:
    name = SAC_VARIANT
    variants = (SAC_VARIANT,)
    default_variant = SAC_VARIANT
    presets: Mapping[str, SACConfig] = SAC_PRESETS
    architecture = SAC

    # -- config and knobs ---------------------------------------------------------------------
    def build_config(
        self, env: str, variant: str, preset: str | None, knobs: dict[str, Any]
    ) -> tuple[str, SACConfig]:
        """SAC's preset (explicit, or the env family's) plus the given knobs."""
        from ppor.learner.knobs import sac_overrides
        from ppor.learner.sac.presets import default_sac_preset

        if preset is not None and preset not in SAC_PRESETS:
            raise PporError(self.foreign_preset(preset, variant, None))  # unknown, or PPO's
        name = preset or default_sac_preset(env)
        cfg = get_sac_preset(name)
        return name, dataclasses.replace(cfg, **sac_overrides(knobs)).validate()

    def foreign_preset(self, preset: str, variant: str, owner_variant: str | None) -> str:
        return f"preset {preset!r} is not a SAC preset ({', '.join(SAC_PRESETS)})"

    def config_from_dict(self, d: dict[str, Any]) -> SACConfig:
        return SACConfig.from_dict(d)

    def knob_conflicts(
        self, cfg: SACConfig, knobs: dict[str, Any]
    ) -> list[tuple[dict[str, Any], dict[str, Any]]]:
        from ppor.learner.knobs import sac_overrides

        return [(dataclasses.asdict(cfg), sac_overrides(knobs))]

    # -- serial and service -------------------------------------------------------------------
    def trainer(self, spec: RunSpec, resume: bool) -> SerialTrainer:
        from ppor.learner.sac.trainer import SACTrainer

        return SACTrainer(spec, resume=resume)

    def check_options(
        self, *, max_policy_lag: int | None, publish_every: int | None, lockstep: bool
    ) -> None:
        if max_policy_lag is not None:
            raise PporError("--max-policy-lag applies to ppo and replay; SAC learns off-policy")
        if lockstep:
            raise PporError("--lockstep waits for each PPO iteration's weights; SAC has none")

    def learner_process(
        self, transport: Transport, run: str, setup: LearnerSetup, resume: bool
    ) -> LearnerBus:
        from ppor.learner.sac.process import SACLearnerProcess, SACLearnerSpec

        s = setup
        spec = SACLearnerSpec(
            s.cfg, s.obs_dim, s.act_dim, s.action_low, s.action_high, s.total_steps, s.seed,
            Path(s.run_dir), publish_every=s.publish_every or 10, env=s.env, preset=s.preset,
        )  # fmt: skip
        return SACLearnerProcess(transport, run, spec, resume=resume)

    def replay_store(self, cfg: SACConfig) -> FifoStoreConfig:
        return FifoStoreConfig(cfg.buffer_size)

    def replay_summary(self, cfg: SACConfig) -> str:
        return f"uniform FIFO for {self.name}"

    def acting_policy(self, agent: Any, action_space: Any) -> Any:
        """The trained actor, acting in the env's units (``ppor eval``)."""
        from ppor.policy.sac_networks import ActionScale, ScaledActor

        return ScaledActor(agent, ActionScale(action_space.low, action_space.high))


SAC_FAMILY = SACFamily()
