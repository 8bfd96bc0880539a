"""A policy source of bad actions: what a broken or diverged policy could ask of the arm.

:class:`BadPolicy` stands where a learned policy stands. It goes into the actor's policy
slot in a ``PolicyHandle`` and the loop calls its ``act`` as it calls an Agent's, so its
actions take exactly the path of a learned policy's: the loop's non-finite check and clip,
then the reacher's sanitising and safety guard, then the arm or the link. Nothing here
goes around them.

Kinds (``kind`` picks one; :func:`schedule` splits a campaign over all of them):

- ``uniform``: uniform in the action box; ``uniform_far``: uniform in +-1000, far outside it;
- ``extreme``: each entry one of +-1e6, +-float32 max, +-inf;
- ``nan``: NaN in both entries, in one, or a finite action with a NaN log-prob;
- ``bang_bang``: full speed, the sign flipping every step (the corner changes every 25);
- ``sat_<a0><a1>``: constant saturation toward one face or corner of the action box
  (``sat_+0`` is (+1, 0): joint 1 at full speed, joint 2 still), held across episodes.
"""

from __future__ import annotations

import itertools

import numpy as np

__all__ = ["KINDS", "SATURATIONS", "BadPolicy", "schedule"]

_SIGNS = {"+": 1.0, "-": -1.0, "0": 0.0}
SATURATIONS = tuple(
    f"sat_{a}{b}" for a, b in itertools.product("+-0", repeat=2) if (a, b) != ("0", "0")
)
KINDS = ("uniform", "uniform_far", "extreme", "nan", "bang_bang", *SATURATIONS)
_EXTREMES = np.array([1e6, -1e6, np.finfo(np.float32).max, -np.finfo(np.float32).max,
                      np.inf, -np.inf], np.float32)  # fmt: skip
_CORNERS = np.array([(1, 1), (1, -1), (-1, 1), (-1, -1)], np.float32)


def schedule(total: int, kinds: tuple[str, ...] = KINDS) -> list[tuple[str, int]]:
    """``total`` steps split evenly over ``kinds`` (the first ones get the remainder)."""
    if total < len(kinds):
        raise ValueError(f"{total} steps cannot cover {len(kinds)} action kinds")
    base, extra = divmod(total, len(kinds))
    return [(k, base + (i < extra)) for i, k in enumerate(kinds)]


class BadPolicy:
    """Duck-types :class:`~ppor.policy.networks.Agent` for the loop: ``obs_dim``,
    ``act_dim`` and ``act``. Seeded, and independent of the loop's own generator."""

    def __init__(self, obs_dim: int, act_dim: int = 2, seed: int = 0) -> None:
        if act_dim != 2:
            raise ValueError("the bad actions are made for the 2-D reacher (act_dim 2)")
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self._rng = np.random.default_rng(seed)
        self.kind = KINDS[0]
        self._calls = 0  # in the current kind

    def set_kind(self, kind: str) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown action kind {kind!r} (known: {', '.join(KINDS)})")
        self.kind, self._calls = kind, 0

    def act(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[np.ndarray, float]:
        """The next bad action and a log-prob (0, or NaN for the ``nan`` kind's last case)."""
        del obs, rng, deterministic
        i, r, k = self._calls, self._rng, self.kind
        self._calls += 1
        logp = 0.0
        if k == "uniform":
            a = r.uniform(-1.0, 1.0, 2)
        elif k == "uniform_far":
            a = r.uniform(-1000.0, 1000.0, 2)
        elif k == "extreme":
            a = r.choice(_EXTREMES, 2)
        elif k == "nan":
            a = r.uniform(-1.0, 1.0, 2)
            case = i % 4
            if case == 3:
                logp = float("nan")
            else:
                a[[0, 1] if case == 0 else [case - 1]] = np.nan
        elif k == "bang_bang":
            a = _CORNERS[(i // 25) % len(_CORNERS)] * (1.0 if i % 2 == 0 else -1.0)
        else:
            a = np.array([_SIGNS[k[4]], _SIGNS[k[5]]])
        return np.asarray(a, np.float32), logp
