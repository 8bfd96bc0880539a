"""The learner families, and the one place a ``--variant`` is resolved to its algorithm.

A family is one object; ppor asks it, never the variant's name, for everything that differs
between algorithms. A new family (say a high update-ratio off-policy critic) is one folder,
``learner/<name>/``, whose ``family.py`` holds an object that provides:

- ``name``, ``variants``, ``default_variant``: its name, the ``--variant`` values a user types
  for it (each config's ``variant`` field holds one, and ``config.json`` with it), and the
  one a preset of its own implies;
- ``presets``: its named configs (``--preset``), of its own config type, which has
  ``variant``, ``batch_size`` (transitions per progress row), ``minibatch_size``,
  ``buffer_size``, ``validate()``, ``to_dict()`` and ``build_agent(obs_dim, act_dim)``;
- ``build_config(env, variant, preset, knobs)``: (preset name, validated config), the preset
  (explicit, or its default for the env) plus the given knobs (``learner.knobs``, by dest);
  a knob of another family is refused by name, and so is a preset not its own;
- ``foreign_preset(preset, variant, owner_variant)``: why a preset of another family (whose
  default variant is ``owner_variant``) is refused for ``variant``;
- ``config_from_dict(d)``: its config as ``to_dict`` saved it;
- ``knob_conflicts(cfg, knobs)``: (saved values, given overrides) pairs a resume compares;
- ``trainer(spec, resume)``: its serial trainer, a ``learner.serial.SerialTrainer``;
- ``check_options(max_policy_lag=, publish_every=, lockstep=)``: refuses, by flag, the
  service options it has no use for;
- ``learner_process(transport, run, setup, resume)``: its learner process, a
  ``learner.bus.LearnerBus`` built from a ``learner.bus.LearnerSetup``;
- ``replay_store(cfg)``: the store its replay server keeps, a ``replaymath.stores`` config
  (a new kind of store is a ``replay/`` module and its config type there, as a new family
  may well reuse one: an off-policy critic keeps SAC's uniform FIFO);
- ``replay_summary(cfg)``: what ``ppor replay`` says it keeps, for its start-up line;
- ``architecture``: the ``policy.architecture`` name its learner's weights carry, by which
  the actor builds the policy (a new architecture is a ``policy/`` change: the actor, which
  knows no family, builds from it);
- ``acting_policy(agent, action_space)``: the trained agent as it acts on the env
  (``ppor eval``).

and one line in ``FAMILIES`` below. Nothing else in ppor tests a family by its name; the
families do not import each other (``lint-imports``), and the learner's shared modules
(``bus``, ``serial``, ``checkpoint``, ``progress``, ``knobs``, ``optim``) import no family.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Protocol

from ppor.errors import PporError
from ppor.learner.ppo_family import PPO_FAMILY
from ppor.learner.sac.family import SAC_FAMILY

if TYPE_CHECKING:
    from ppor.learner.bus import LearnerBus, LearnerSetup
    from ppor.learner.serial import RunSpec, SerialTrainer
    from ppor.protocol.transport import Transport
    from ppor.replaymath.stores import StoreConfig


class Family(Protocol):
    name: str
    variants: tuple[str, ...]
    default_variant: str
    presets: Mapping[str, Any]
    architecture: str

    def build_config(
        self, env: str, variant: str, preset: str | None, knobs: dict[str, Any]
    ) -> tuple[str, Any]: ...

    def foreign_preset(self, preset: str, variant: str, owner_variant: str | None) -> str: ...

    def config_from_dict(self, d: dict[str, Any]) -> Any: ...

    def knob_conflicts(
        self, cfg: Any, knobs: dict[str, Any]
    ) -> list[tuple[dict[str, Any], dict[str, Any]]]: ...

    def trainer(self, spec: RunSpec, resume: bool) -> SerialTrainer: ...

    def check_options(
        self, *, max_policy_lag: int | None, publish_every: int | None, lockstep: bool
    ) -> None: ...

    def learner_process(
        self, transport: Transport, run: str, setup: LearnerSetup, resume: bool
    ) -> LearnerBus: ...

    def replay_store(self, cfg: Any) -> StoreConfig: ...

    def replay_summary(self, cfg: Any) -> str: ...

    def acting_policy(self, agent: Any, action_space: Any) -> Any: ...


FAMILIES: tuple[Family, ...] = (PPO_FAMILY, SAC_FAMILY)
DEFAULT = PPO_FAMILY  # its default variant is ppor train's: replay

_BY_VARIANT: dict[str, Family] = {v: f for f in FAMILIES for v in f.variants}
VARIANTS = tuple(_BY_VARIANT)
PRESET_NAMES = tuple(name for f in FAMILIES for name in f.presets)


def family_of(variant: str) -> Family:
    """The family of a ``--variant`` (PporError naming the choices when there is none)."""
    try:
        return _BY_VARIANT[variant]
    except KeyError:
        choices = ", ".join(VARIANTS)
        raise PporError(f"unknown variant {variant!r} (choose from {choices})") from None


def _owner_of(preset: str | None) -> Family | None:
    return next((f for f in FAMILIES if preset in f.presets), None)


def build_train_config(
    env: str, variant: str | None, preset: str | None, knobs: dict[str, Any] | None
) -> tuple[str, str, Any]:
    """(variant, preset name, config): a preset implies its family's default variant when
    none is given, and a preset of another family than ``--variant``'s is refused."""
    owner = _owner_of(preset)
    family = family_of(variant) if variant is not None else owner or DEFAULT
    variant = variant or family.default_variant
    if owner is not None and owner is not family and preset is not None:
        raise PporError(family.foreign_preset(preset, variant, owner.default_variant))
    return (variant, *family.build_config(env, variant, preset, knobs or {}))


def family_of_saved(d: dict[str, Any]) -> Family:
    """The family of a saved config (one that names no variant of any family is read as
    PPO's, as ppor has always read it)."""
    return _BY_VARIANT.get(d.get("variant"), DEFAULT)


def config_from_dict(d: dict[str, Any]) -> Any:
    """The config of a saved run, read by its family."""
    return family_of_saved(d).config_from_dict(d)


def run_spec_from_dict(d: dict[str, Any]) -> RunSpec:
    """A ``ppor train`` run's spec, as its ``config.json`` holds it."""
    from ppor.learner.serial import RunSpec

    return RunSpec.from_dict(d, config_from_dict(d["config"]))


def make_trainer(spec: RunSpec, resume: bool = False) -> SerialTrainer:
    """The serial trainer of the spec's family."""
    return family_of(spec.config.variant).trainer(spec, resume)
