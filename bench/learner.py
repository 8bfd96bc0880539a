"""``ppor bench learner``: one PPO iteration and the replay off-policy stage, vs SB3; with
``--variant sac``, one SAC gradient step vs SB3's ``SAC.train(gradient_steps=1)``.

Both implementations train on the same batch (1600 transitions, minibatch 40, 10 epochs,
separate 64×64 tanh networks; for SAC a replay of the same transitions, minibatch 256,
[256, 256] ReLU networks, UR5-sim's 8-D observation and 2-D action), with one torch thread,
timed alternately in one process so that machine noise hits both alike; the figure to read
is the ratio of medians.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from collections.abc import Callable

import numpy as np
import torch
import typer

from ppor.bench.common import report, synthetic_batch, time_median
from ppor.errors import PporError
from ppor.learner.presets import DEFAULT_REPLAY, PPOConfig, get_preset
from ppor.learner.variants import Variant, off_policy_stage, on_policy_stage
from ppor.policy.networks import Agent


def versus_sb3(
    rows: list[tuple[str, str]],
    payload: dict,
    ours_s: float,
    sb3_s: list[float] | None,
    peers: bool,
    label: str,
    digits: int,
) -> None:
    """Add SB3's median and the ratio ours / SB3 to a table and its JSON, or say why not."""
    if sb3_s is None:
        why = "not installed (pip install 'ppor[peers]')" if peers else "skipped (--no-peers)"
        rows.append(("SB3", why))
        return
    theirs = float(np.median(sb3_s))
    payload.update({"sb3_train_median_s": theirs, "ratio_ours_over_sb3": ours_s / theirs})
    rows += [(label, f"{theirs * 1e3:.{digits}f} ms"),
             ("ratio ours / SB3 (goal ≤ 0.5)", f"{ours_s / theirs:.3f}")]  # fmt: skip


def _sb3_trainer(batch, epochs: int, minibatch: int, seed: int):
    """An SB3 PPO with our network shape and its rollout buffer filled with ``batch``."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    obs_dim, act_dim = batch.obs.shape[1], batch.actions.shape[1]

    class SpacesOnly(gym.Env):
        """SB3 builds its policy from an env's spaces; training never steps it."""

        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

    n = len(batch)
    model = PPO(
        "MlpPolicy",
        SpacesOnly(),
        n_steps=n,
        batch_size=minibatch,
        n_epochs=epochs,
        learning_rate=3e-4,
        clip_range=0.2,
        clip_range_vf=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
        device="cpu",
        seed=seed,
        verbose=0,
    )
    rb = model.rollout_buffer
    rb.reset()
    with torch.no_grad():
        obs_t = torch.from_numpy(batch.obs)
        values, logp, _ = model.policy.evaluate_actions(obs_t, torch.from_numpy(batch.actions))
    starts = np.concatenate(([True], batch.seg_end[:-1]))
    for t in range(n):
        rb.add(
            batch.obs[t : t + 1],
            batch.actions[t : t + 1],
            batch.rewards[t : t + 1],
            starts[t : t + 1],
            values[t : t + 1].reshape(1, 1),
            logp[t : t + 1],
        )
    rb.compute_returns_and_advantage(values[-1:].reshape(1, 1), np.array([False]))
    # train() reads these from a learn() call; set them as learn() would.
    model._current_progress_remaining = 1.0
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(None, [""]))
    return model


def command(
    variant: str = typer.Option("ppo", help="ppo (an iteration and the replay stage) or sac"),
    batch_size: int = typer.Option(1600, min=1),
    minibatch: int = typer.Option(40, min=1),
    epochs: int = typer.Option(10, min=1),
    off_epochs: int = typer.Option(60, min=0, help="off-policy epochs of the replay stage"),
    buffer_size: int = typer.Option(8000, min=1),
    repeats: int = typer.Option(7, min=1),
    peers: bool = typer.Option(True, help="also time SB3 when it is installed"),
    family: str | None = typer.Option(
        None, help="also time whole iterations of this family's presets: ur5 or fetch"
    ),
    json_out: bool = typer.Option(False, "--json", help="one JSON line"),
) -> None:
    """Time one PPO-10 iteration (ours and SB3's ``PPO.train()``) and the off-policy stage;
    with ``--variant sac``, one SAC gradient step (ours and SB3's ``SAC.train()``)."""
    torch.set_num_threads(1)
    if variant == "sac":
        sac_command(repeats, peers, json_out)
        return
    if variant != "ppo":
        raise PporError(f"unknown variant {variant!r} (choose ppo or sac)")
    rng = np.random.default_rng(0)
    batch = synthetic_batch(batch_size, 13, 4, 50, rng, 0)
    cfg = PPOConfig(
        variant="replay",
        batch_size=batch_size,
        minibatch_size=minibatch,
        on_epochs=epochs,
        off_epochs=off_epochs,
        buffer_size=buffer_size,
    )
    agent = Agent(13, 4)
    agent.normalizer.update(batch.obs)
    variant = Variant(agent, cfg, seed=0)
    have_sb3 = peers and importlib.util.find_spec("stable_baselines3") is not None
    sb3 = _sb3_trainer(batch, epochs, minibatch, 0) if have_sb3 else None

    ours_s, sb3_s = [], []
    on_policy_stage(variant.updater, batch, cfg, variant.gen)  # warm-up
    if sb3 is not None:
        sb3.train()
    for _ in range(repeats):
        ours_s.append(
            time_median(lambda: on_policy_stage(variant.updater, batch, cfg, variant.gen), 1, 0)[0]
        )
        if sb3 is not None:
            sb3_s.append(time_median(sb3.train, 1, 0)[0])
    ours = float(np.median(ours_s))
    payload: dict = {
        "bench": "learner",
        "batch": batch_size,
        "minibatch": minibatch,
        "epochs": epochs,
        "repeats": repeats,
        "ppo_iteration_median_s": ours,
        "per_minibatch_ms": 1e3 * ours / (epochs * (batch_size // minibatch)),
    }
    rows = [
        (f"PPO iteration ({batch_size}/{minibatch}/{epochs} ep), ours", f"{ours * 1e3:.1f} ms"),
    ]
    versus_sb3(rows, payload, ours, sb3_s if sb3 is not None else None, peers,
               "SB3 PPO.train(), same batch", digits=1)  # fmt: skip

    if off_epochs:
        # Fill the buffer with batches of several policy ages, then time recompute + stage.
        for v in range(max(1, buffer_size // batch_size)):
            variant.buffer.add(synthetic_batch(batch_size, 13, 4, 50, rng, v))
        variant.source.refresh()
        off_cfg = dataclasses.replace(cfg, off_epochs=off_epochs)
        t_off, _ = time_median(
            lambda: off_policy_stage(variant.updater, variant.source, off_cfg),
            max(1, repeats // 3),
            0,
        )
        steps = 2 * off_epochs * cfg.minibatches_per_off_epoch
        payload.update({"off_policy_stage_median_s": t_off, "off_policy_steps": steps})
        rows.append((f"off-policy stage ({off_epochs} ep, {steps} steps)", f"{t_off:.2f} s"))
    if family is not None:
        costs = iteration_costs(family, max(1, repeats // 2))
        payload["iteration_s"] = costs
        batch = {n: get_preset(n).batch_size for n in costs}
        per_k = {n: 1000 * t / batch[n] for n, t in costs.items()}
        payload["learner_s_per_1000_transitions"] = per_k
        ppo30 = f"{family}-ppo30"
        for name, t in costs.items():
            rows.append((f"whole iteration, {name} (batch {batch[name]})",
                         f"{t:.2f} s  ({t / costs[ppo30]:.2f}× PPO-30); "
                         f"{per_k[name]:.2f} s per 1000 transitions "
                         f"({per_k[name] / per_k[ppo30]:.2f}×)"))  # fmt: skip
        default = f"{family}-{DEFAULT_REPLAY}"
        payload["replay_over_ppo30"] = costs[default] / costs[ppo30]
        payload["replay_over_ppo30_per_transition"] = per_k[default] / per_k[ppo30]
    report("learner", rows, payload, json_out)


def iteration_costs(family: str, repeats: int) -> dict[str, float]:
    """Median seconds of one whole iteration (normalisers, on-policy stage, buffer add and
    recompute, off-policy stage) of PPO-30, the default replay, the first study's replay and
    the paper-literal replay, with a full buffer: the learner's cost per batch on a robot
    host. Their batches differ, so the caller also gives the cost per transition."""
    if family not in ("ur5", "fetch"):
        raise PporError(f"unknown family {family!r} (choose ur5 or fetch)")
    obs_dim, act_dim = (8, 2) if family == "ur5" else (13, 4)
    rng = np.random.default_rng(1)
    out = {}
    names = ("ppo30", DEFAULT_REPLAY, "replay", "replay-literal")
    for name in (f"{family}-{n}" for n in names):
        cfg = get_preset(name)
        variant = Variant(cfg.build_agent(obs_dim, act_dim), cfg, seed=0)
        fill = cfg.buffer_size // cfg.batch_size  # batches in a full buffer, then one more
        batches = [
            synthetic_batch(cfg.batch_size, obs_dim, act_dim, 50, rng, v) for v in range(fill + 1)
        ]
        for b in batches[:-1]:
            variant.buffer.add(b)
        variant.iterate(batches[-1])  # warm-up, and a full buffer from here on
        out[name], _ = time_median(lambda v=variant, b=batches: v.iterate(b[0]), repeats, 0)
    return out


SAC_OBS, SAC_ACT = 8, 2  # UR5-sim's observation and action sizes
SAC_STORED = 10_000  # transitions in both replays when timing starts


def _sac_transitions(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "obs": rng.standard_normal((n, SAC_OBS)).astype(np.float32),
        "next_obs": rng.standard_normal((n, SAC_OBS)).astype(np.float32),
        "actions": rng.uniform(-1.0, 1.0, (n, SAC_ACT)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "terminated": (rng.random(n) < 0.01).astype(np.float32),
    }


def _sb3_sac(data: dict[str, np.ndarray], seed: int):
    """An SB3 SAC with its defaults (nets [256, 256], buffer 1M, tau 0.005, ent_coef auto) and
    its replay buffer holding ``data``."""
    import gymnasium as gym
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import configure

    class SpacesOnly(gym.Env):
        """SB3 builds its policy from an env's spaces; training never steps it."""

        observation_space = gym.spaces.Box(-np.inf, np.inf, (SAC_OBS,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (SAC_ACT,), np.float32)

    model = SAC("MlpPolicy", SpacesOnly(), device="cpu", seed=seed, verbose=0)
    for t in range(len(data["rewards"])):
        model.replay_buffer.add(
            data["obs"][t : t + 1],
            data["next_obs"][t : t + 1],
            data["actions"][t : t + 1],
            data["rewards"][t : t + 1],
            data["terminated"][t : t + 1] > 0,
            [{}],
        )
    model._current_progress_remaining = 1.0  # train() reads it from a learn() call
    model.set_logger(configure(None, [""]))
    return model


def sac_gemms(
    obs: int, act: int, batch: int, hidden: tuple[int, ...]
) -> list[tuple[int, int, int]]:
    """The matrix products (m, k, n) one SAC gradient step cannot do without, whoever
    computes it: forwards of the actor on obs and next obs, of both target critics, of both
    critics twice (on the stored actions, then through the policy's), and the backwards
    that the step's gradients need (critics: weights, and inputs but the first layer's;
    the policy loss through the critics: inputs only; the actor: weights, and inputs but
    the first layer's). Biases, activations and Adam are left out: they are the floor's
    margin, not its substance."""
    actor = [obs, *hidden, 2 * act]
    critic = [obs + act, *hidden, 1]

    def forward(sizes: list[int]) -> list[tuple[int, int, int]]:
        return [(batch, a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]

    def weights(sizes: list[int]) -> list[tuple[int, int, int]]:  # dW = X^T dY
        return [(a, batch, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]

    def inputs(sizes: list[int], first: bool) -> list[tuple[int, int, int]]:  # dX = dY W^T
        pairs = list(zip(sizes[:-1], sizes[1:], strict=True))
        return [(batch, b, a) for i, (a, b) in enumerate(pairs) if first or i > 0]

    twice = 2  # twin critics
    gemms = forward(actor) * 2 + forward(critic) * (3 * twice)
    gemms += (weights(critic) + inputs(critic, first=False)) * twice  # the critic step
    gemms += inputs(critic, first=True) * twice  # the policy loss, back to the action
    gemms += weights(actor) + inputs(actor, first=False)
    return gemms


def gemm_floor(gemms: list[tuple[int, int, int]]) -> Callable[[], None]:
    """A function doing exactly these matrix products into preallocated outputs."""
    ops = [(torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)) for m, k, n in gemms]

    def run() -> None:
        for a, b, out in ops:
            torch.mm(a, b, out=out)

    return run


def sac_command(repeats: int, peers: bool, json_out: bool, steps_per_repeat: int = 50) -> None:
    """Median time of one SAC gradient step (minibatch sampling included, as in SB3's
    ``train``), ours and SB3's, in blocks of ``steps_per_repeat`` steps taken alternately."""
    from ppor.learner.sac.presets import SACConfig
    from ppor.learner.sac.updater import SACLearner

    cfg = SACConfig()
    torch.manual_seed(0)
    data = _sac_transitions(SAC_STORED, np.random.default_rng(0))
    ours = SACLearner(cfg.build_agent(SAC_OBS, SAC_ACT), cfg, seed=0)
    ours.replay.add(**data)
    have_sb3 = peers and importlib.util.find_spec("stable_baselines3") is not None
    sb3 = _sb3_sac(data, 0) if have_sb3 else None

    def ours_block() -> None:
        ours.train(steps_per_repeat)

    gemms = sac_gemms(SAC_OBS, SAC_ACT, cfg.minibatch_size, tuple(cfg.hidden))
    floor_step = gemm_floor(gemms)

    def floor_block() -> None:
        for _ in range(steps_per_repeat):
            floor_step()

    def sb3_steps() -> None:  # SB3's own loop of one-step calls, as learn() makes them
        for _ in range(steps_per_repeat):
            sb3.train(gradient_steps=1, batch_size=cfg.minibatch_size)

    ours_block()  # warm-up
    floor_block()
    if sb3 is not None:
        sb3_steps()
    ours_s, sb3_s, floor_s = [], [], []
    for _ in range(repeats):
        ours_s.append(time_median(ours_block, 1, 0)[0] / steps_per_repeat)
        floor_s.append(time_median(floor_block, 1, 0)[0] / steps_per_repeat)
        if sb3 is not None:
            sb3_s.append(time_median(sb3_steps, 1, 0)[0] / steps_per_repeat)
    mine = float(np.median(ours_s))
    floor = float(np.median(floor_s))
    payload: dict = {
        "bench": "learner",
        "variant": "sac",
        "obs_dim": SAC_OBS,
        "act_dim": SAC_ACT,
        "minibatch": cfg.minibatch_size,
        "hidden": list(cfg.hidden),
        "repeats": repeats,
        "steps_per_repeat": steps_per_repeat,
        "sac_step_median_s": mine,
        "gemm_floor_step_s": floor,
        "gemm_floor_gflop": round(2e-9 * sum(m * k * n for m, k, n in gemms), 4),
        "floor_ratio": mine / floor,
    }
    rows = [
        (f"SAC gradient step (batch {cfg.minibatch_size}, 256x256), ours", f"{mine * 1e3:.2f} ms"),
        (f"its {len(gemms)} matrix products alone (floor)", f"{floor * 1e3:.2f} ms"),
        ("ratio ours / floor", f"{mine / floor:.3f}"),
    ]
    versus_sb3(rows, payload, mine, sb3_s if sb3 is not None else None, peers,
               "SB3 SAC.train(gradient_steps=1, batch_size=256)", digits=2)  # fmt: skip
    if sb3 is not None:
        theirs = payload["sb3_train_median_s"]
        payload["floor_over_sb3"] = floor / theirs
        rows.append(
            ("floor / SB3: the least ratio any implementation can reach", f"{floor / theirs:.3f}")
        )
    report("learner (sac)", rows, payload, json_out)
