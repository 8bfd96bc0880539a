"""The UR5-2D reacher on a real UR5 (or the emulator): what ``ppor actor --robot ur5`` calls.

The reacher runs unchanged on a :class:`~ppor.ur5.link.arm.LinkArm`. The wrapper adds the
one thing the simulated arm never needs: a link fault (disconnect, stale stream, malformed
packet, protective stop, e-stop) aborts the episode, as ``truncated`` with the faults in
``info["link_faults"]``. The communicator has already stopped the arm; the next ``reset``
waits for the link to recover, and a fatal fault raises :class:`LinkFatal` there (a
``SafetyFault``, as the simulated reacher raises: stop and close).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import gymnasium as gym
import numpy as np

from ppor.ur5.link.arm import LinkArm, LinkDown, connect_ur5
from ppor.ur5.link.comm_process import LINK_PRIORITY

__all__ = ["LinkFaultAbort", "make_ur5_link_env"]

log = logging.getLogger(__name__)


class LinkFaultAbort(gym.Wrapper):
    """Truncate the episode at the step during which the link reported a fault."""

    def __init__(self, env: gym.Env, link: LinkArm, max_wait: float = 60.0) -> None:
        super().__init__(env)
        self.link = link
        self.max_wait = max_wait
        self.aborted_episodes = 0

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset, waiting up to ``max_wait`` s for a faulted link to come back.

        A fault during the reset itself (the arm may not have reached q_ref) resets again.
        Raises LinkFatal on a fatal fault and LinkDown once ``max_wait`` is spent.
        """
        self.link.pop_faults()  # faults from before this reset belong to the aborted episode
        deadline = time.monotonic() + self.max_wait
        while True:
            try:
                obs, info = self.env.reset(**kwargs)
            except LinkDown as exc:
                if time.monotonic() >= deadline:
                    raise LinkDown(f"{exc}; gave up after {self.max_wait:.0f} s") from exc
                log.warning("waiting for the ur5 link: %s", exc)
                continue
            faults = self.link.pop_faults()
            if not faults:
                return obs, info
            if time.monotonic() >= deadline:
                raise LinkDown(f"ur5 link kept faulting during resets: {faults[-1].message}")
            log.warning("ur5 fault during reset (%s); resetting again", faults[-1].message)
            kwargs.pop("seed", None)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        faults = self.link.pop_faults()
        if faults:
            self.aborted_episodes += 1
            truncated = True
            info = {
                **info,
                "link_faults": [f"{f.kind.value}: {f.message}" for f in faults],
                "link_fatal": any(f.fatal for f in faults),
            }
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        try:
            self.env.close()
        finally:
            self.link.close()


def make_ur5_link_env(
    host: str,
    port: int = 30003,
    dashboard_port: int = 29999,
    *,
    seed: int | None = None,
    firmware: str | tuple[int, ...] | None = None,
    wait: float = 5.0,
    in_process: bool = False,
    link_priority: int = LINK_PRIORITY,
    link_options: dict[str, Any] | None = None,
    **reacher_options: Any,
) -> gym.Env:
    """Connect to the controller at ``host`` and return the reacher driving it.

    The link runs in its own process at SCHED_FIFO ``link_priority`` (``in_process``: a
    thread of this one; see :func:`~ppor.ur5.link.arm.connect_ur5`). ``link_options`` go to
    :class:`~ppor.ur5.link.communicator.LinkConfig` (speedj_timeout, stale_limit, ...);
    ``reacher_options`` to ``make_ur5_reacher`` (episode_steps, ...). The link paces the env
    (one tick per state packet), so the reacher's clock is "fast". ``firmware`` (text such
    as "3.10" or a tuple, never a float) overrides the version the controller reports.
    Raises LinkError (a PporError) when the controller cannot be reached.
    """
    from ppor.ur5.sim.reacher import make_ur5_reacher

    link = connect_ur5(
        host,
        port,
        dashboard_port,
        firmware=firmware,
        wait=wait,
        in_process=in_process,
        link_priority=link_priority,
        **(link_options or {}),
    )
    try:
        env = make_ur5_reacher(seed=seed, clock="fast", arm=link, **reacher_options)
    except Exception:
        link.close()
        raise
    return LinkFaultAbort(env, link)
