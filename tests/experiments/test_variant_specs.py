"""The experiment's variant list: labels, bases and flags, including list-valued flags."""

from __future__ import annotations

import pytest

from ppor.errors import PporError
from ppor.experiments.runner import VariantSpec, check_variant, parse_variants


def test_a_list_valued_flag_keeps_its_commas() -> None:
    got = parse_variants("replay, wide=replay --vf-hidden 256,256 --lr 1e-3,b=replay --epochs 5")
    assert got == [
        VariantSpec("replay", "replay"),
        VariantSpec("wide", "replay", ("--vf-hidden", "256,256", "--lr", "1e-3")),
        VariantSpec("b", "replay", ("--epochs", "5")),
    ]
    assert parse_variants("w=replay --vf-hidden 64,64,64,ppo10") == [
        VariantSpec("w", "replay", ("--vf-hidden", "64,64,64")),
        VariantSpec("ppo10", "ppo10"),
    ]


def test_a_stray_number_is_still_refused_as_a_variant() -> None:
    # with no flags before it, a number is not a flag's value: it is an unknown variant
    (spec,) = [v for v in parse_variants("ppo10,256") if v.label == "256"]
    with pytest.raises(PporError, match="unknown experiment variant '256'"):
        check_variant("ur5-sim", spec)
