"""End to end: the UR5-2D reacher -> LinkArm -> communicator -> TCP -> emulator -> MuJoCo."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from ur5_link_support import emulator, fault_packet_time, wait_for

from ppor.ur5.link.env import make_ur5_link_env
from ppor.ur5.sim.safety import SafetyFault
from ppor.ur5.sim.setups import UR5_DEFAULT

EPISODE = 25  # steps; a full 100-step episode is in the slow test below


def run_episode(env, rng: np.random.Generator, steps: int):  # type: ignore[no-untyped-def]
    obs, info = env.reset()
    rewards, infos = [], []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2))
        rewards.append(reward)
        infos.append(info)
        assert not terminated
        if truncated:
            break
    return obs, rewards, infos


def test_episode_runs_end_to_end_through_the_emulator() -> None:
    with emulator(firmware="3.5", limits="ur5-default") as emu:
        env = make_ur5_link_env(
            "127.0.0.1", emu.port, emu.dashboard_port, seed=3, episode_steps=EPISODE
        )
        try:
            rng = np.random.default_rng(0)
            start = time.monotonic()
            since = time.monotonic()
            obs, rewards, infos = run_episode(env, rng, EPISODE)
            elapsed = time.monotonic() - start
            assert len(rewards) == EPISODE and all(math.isfinite(r) for r in rewards)
            assert obs.shape == (8,) and np.all(np.isfinite(obs))
            assert not any("link_faults" in i for i in infos)
            # The reset (~3.5 s) and the steps (40 ms each) ran on the controller's clock.
            assert elapsed >= 3.5 + EPISODE * 0.04 * 0.9
            kinds = [c.kind for c in emu.commands(since)]
            assert "movej" in kinds and kinds.count("speedj") >= EPISODE * 4
            assert emu.stats()["pstop_reasons"] == []
            q = emu.state().q_actual
            assert not np.allclose(q[1:3], UR5_DEFAULT.q_ref[1:3], atol=1e-3)  # it moved
        finally:
            env.close()
        # close() stops the arm and the link.
        assert wait_for(lambda: float(np.abs(emu.state().qd_actual).max()) < 1e-3, 1.0)


def test_fault_aborts_the_episode_and_the_next_reset_recovers() -> None:
    with emulator() as emu:
        env = make_ur5_link_env(
            "127.0.0.1",
            emu.port,
            emu.dashboard_port,
            seed=1,
            episode_steps=EPISODE,
            link_options={"unlock_delay": 0.2},
        )
        try:
            rng = np.random.default_rng(1)
            env.reset()
            for _ in range(3):
                env.step(rng.uniform(-1, 1, 2))
            emu.raise_protective_stop()
            truncated, info = False, {}
            for _ in range(10):
                _, _, _, truncated, info = env.step(rng.uniform(-1, 1, 2))
                if truncated:
                    break
            assert truncated and info["link_faults"][0].startswith("protective_stop")
            assert info["link_fatal"] is False
            # The next episode resets through the recovered link and runs normally.
            _, rewards, infos = run_episode(env, rng, EPISODE)
            assert len(rewards) == EPISODE
            assert not any("link_faults" in i for i in infos)
            np.testing.assert_allclose(emu.state().safety_mode, 1)
        finally:
            env.close()


@pytest.mark.slow
def test_full_episodes_with_default_link_settings() -> None:
    """Two full 100-step episodes with SenseAct's defaults (2 s unlock, 0.5 s timeout)."""
    with emulator(firmware="3.3", limits="ur5-default") as emu:
        env = make_ur5_link_env("127.0.0.1", emu.port, emu.dashboard_port, seed=7)
        try:
            rng = np.random.default_rng(7)
            for _ in range(2):
                _, rewards, infos = run_episode(env, rng, 200)
                assert len(rewards) == 100
                assert not any("link_faults" in i for i in infos)
            assert emu.stats()["pstop_reasons"] == []
        finally:
            env.close()


def test_disconnect_mid_episode_aborts_it_and_the_link_comes_back() -> None:
    with emulator() as emu:
        env = make_ur5_link_env(
            "127.0.0.1", emu.port, emu.dashboard_port, seed=2, episode_steps=EPISODE
        )
        try:
            rng = np.random.default_rng(2)
            env.reset()
            env.step(rng.uniform(-1, 1, 2))
            emu.drop_connections()
            _, _, _, truncated, info = env.step(rng.uniform(-1, 1, 2))
            if not truncated:  # the drop may land just after this step's ticks
                _, _, _, truncated, info = env.step(rng.uniform(-1, 1, 2))
            assert truncated and info["link_faults"][0].startswith("disconnected")
            _, rewards, infos = run_episode(env, rng, EPISODE)
            assert len(rewards) == EPISODE
            assert not any("link_faults" in i for i in infos)
        finally:
            env.close()


def test_estop_mid_episode_ends_in_a_safety_fault() -> None:
    with emulator() as emu:
        env = make_ur5_link_env("127.0.0.1", emu.port, emu.dashboard_port, seed=4)
        try:
            rng = np.random.default_rng(4)
            env.reset()
            env.step(rng.uniform(-1, 1, 2))
            since = time.monotonic()
            emu.raise_estop()
            with pytest.raises(SafetyFault):  # the reacher's, or LinkFatal at the reset
                for _ in range(5):
                    env.step(rng.uniform(-1, 1, 2))
                env.reset()
            stop = emu.wait_command("stopj", fault_packet_time(emu, 7, since), 0.5)
            assert stop is not None
            assert not any(c.kind == "speedj" for c in emu.commands(stop.t))
        finally:
            env.close()
