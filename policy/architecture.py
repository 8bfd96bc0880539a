"""The architecture of an acting policy, as a Weights message's ``meta`` names it.

Torch-free, so the actor's bus process can key its shared-memory generations on it without
importing torch. The keys (``ARCH_KEYS``):

- ``family``: ``ppo`` (absent: ppo), the Gaussian policy and value of ``policy.networks``
  (PPO and PPO with Replay), or ``sac``, the squashed actor of ``policy.sac_networks``;
- ``hidden``: the widths, e.g. ``"64,64"``;
- ppo only: ``state_std``, ``log_std_min`` (absent: no floor) and ``vf_hidden``, the value
  network's widths (absent: ``hidden``);
- sac only: ``action_low`` and ``action_high``, the env Box the squashed action is scaled to
  (comma lists of floats), so the actor's action and the learner's stored one agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI reads the names at start; the message schemas load when used
    from ppor.protocol.messages import Weights

ARCH_KEYS = (
    "family", "hidden", "state_std", "log_std_min", "action_low", "action_high", "vf_hidden",
)  # fmt: skip
# The architectures' names on the wire, defined here once: the actor, which knows no learner
# family, builds its policy by them (``policy.weights.build_policy``).
PPO = "ppo"
SAC = "sac"
FAMILIES = (PPO, SAC)


@dataclass(frozen=True)
class Architecture:
    """What an acting policy must be built as (equal architectures: the same parameters)."""

    family: str = PPO
    hidden: tuple[int, ...] = (64, 64)
    state_std: bool = False
    log_std_min: float | None = None
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    vf_hidden: tuple[int, ...] | None = None  # ppo: the value network's, None: ``hidden``


def _widths(text: str, key: str, version: int) -> tuple[int, ...]:
    try:
        widths = tuple(int(x) for x in text.split(",") if x)
    except ValueError:
        raise ValueError(f"weights v{version}: bad {key} widths {text!r}") from None
    if not widths or min(widths) < 1:
        raise ValueError(f"weights v{version}: bad {key} widths {text!r}")
    return widths


def _float_list(text: object, key: str, version: int) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in str(text).split(",") if x)
    except ValueError:
        raise ValueError(f"weights v{version}: bad {key} {text!r}") from None
    if not all(math.isfinite(x) for x in values):
        raise ValueError(f"weights v{version}: {key} must be finite, not {text!r}")
    return values


def architecture_of(w: Weights) -> Architecture:
    """The architecture a Weights message names (ValueError, with the reason, if malformed)."""
    meta, v = w.meta, w.version
    family = meta.get("family") or PPO
    if family not in FAMILIES:
        raise ValueError(f"weights v{v}: unknown family {family!r} (known: {FAMILIES})")
    hidden = _widths(str(meta.get("hidden") or "64,64"), "hidden", v)
    if family == SAC:
        low = _float_list(meta.get("action_low") or "", "action_low", v)
        high = _float_list(meta.get("action_high") or "", "action_high", v)
        if len(low) != len(high) or not all(a < b for a, b in zip(low, high, strict=True)):
            raise ValueError(f"weights v{v}: action bounds {low} .. {high} are not a box")
        return Architecture(SAC, hidden, action_low=low, action_high=high)
    floor = meta.get("log_std_min")
    if floor is not None and (type(floor) not in (int, float) or not math.isfinite(floor)):
        raise ValueError(f"weights v{v}: bad log_std_min {floor!r}")
    state_std = bool(meta.get("state_std", False))
    vf = meta.get("vf_hidden")
    vf_hidden = None if vf is None else _widths(str(vf), "vf_hidden", v)
    return Architecture(
        PPO, hidden, state_std, None if floor is None else float(floor), vf_hidden=vf_hidden
    )
