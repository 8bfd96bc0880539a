"""The family registry: a variant resolves once to a family, which gives every part."""

from __future__ import annotations

import numpy as np
import pytest

from ppor.errors import PporError
from ppor.learner.families import (
    FAMILIES,
    VARIANTS,
    build_train_config,
    config_from_dict,
    family_of,
)
from ppor.policy.architecture import FAMILIES as ARCHITECTURES
from ppor.policy.architecture import architecture_of
from ppor.policy.weights import agent_to_weights, sac_to_weights
from ppor.replaymath.stores import BatchStoreConfig, FifoStoreConfig


def test_every_variant_resolves_to_the_family_that_lists_it() -> None:
    assert VARIANTS == ("ppo", "replay", "sac")
    assert family_of("ppo") is family_of("replay") is not family_of("sac")
    for family in FAMILIES:
        assert family.default_variant in family.variants
        assert family.architecture in ARCHITECTURES
        for name, cfg in family.presets.items():
            assert family_of(cfg.variant) is family, name
    with pytest.raises(PporError, match=r"unknown variant 'dqn' \(choose from ppo, replay, sac\)"):
        family_of("dqn")


def test_a_preset_implies_its_family_and_another_familys_preset_is_refused() -> None:
    assert build_train_config("ur5-sim", None, "ur5-sac", None)[:2] == ("sac", "ur5-sac")
    default = ("replay", "ur5-replay-b800-tv-g97")
    assert build_train_config("ur5-sim", None, None, None)[:2] == default
    assert build_train_config("fetchreach", "sac", None, None)[:2] == ("sac", "fetch-sac")
    with pytest.raises(PporError, match="preset 'ur5-sac' is for variant sac, not 'replay'"):
        build_train_config("ur5-sim", "replay", "ur5-sac", None)
    with pytest.raises(PporError, match="preset 'ur5-ppo10' is not a SAC preset"):
        build_train_config("ur5-sim", "sac", "ur5-ppo10", None)
    with pytest.raises(PporError, match="preset 'nope' is not a SAC preset"):
        build_train_config("ur5-sim", "sac", "nope", None)
    with pytest.raises(PporError, match="unknown preset 'nope'"):
        build_train_config("ur5-sim", "ppo", "nope", None)


def test_each_family_names_its_replay_store_and_reads_its_own_config_back() -> None:
    _, _, ppo = build_train_config("ur5-sim", "replay", None, {"buffer_size": 6000})
    store = family_of("replay").replay_store(ppo)
    assert store == BatchStoreConfig(ppo.batch_size, 6000, ppo.recompute)
    _, _, sac = build_train_config("ur5-sim", "sac", None, {"buffer_size": 5000})
    assert family_of("sac").replay_store(sac) == FifoStoreConfig(5000)
    assert config_from_dict(ppo.to_dict()) == ppo and config_from_dict(sac.to_dict()) == sac


def test_a_family_refuses_by_flag_the_service_options_it_has_no_use_for() -> None:
    ppo, sac = family_of("ppo"), family_of("sac")
    ppo.check_options(max_policy_lag=2, publish_every=None, lockstep=True)
    sac.check_options(max_policy_lag=None, publish_every=5, lockstep=False)
    with pytest.raises(PporError, match="--publish-every applies to variant sac only"):
        ppo.check_options(max_policy_lag=None, publish_every=5, lockstep=False)
    with pytest.raises(PporError, match="--max-policy-lag applies to ppo and replay"):
        sac.check_options(max_policy_lag=2, publish_every=None, lockstep=False)
    with pytest.raises(PporError, match="--lockstep waits for each PPO iteration's weights"):
        sac.check_options(max_policy_lag=None, publish_every=None, lockstep=True)


def test_each_familys_learner_weights_name_its_architecture() -> None:
    _, _, ppo = build_train_config("ur5-sim", "replay", None, None)
    w = agent_to_weights(ppo.build_agent(6, 2), 0)
    assert architecture_of(w).family == family_of("replay").architecture
    _, _, sac = build_train_config("ur5-sim", "sac", None, None)
    w = sac_to_weights(sac.build_agent(6, 2), -np.ones(2), np.ones(2), 0)
    assert architecture_of(w).family == family_of("sac").architecture
