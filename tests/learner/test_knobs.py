"""Each study knob changes the computation it names (issue 8), and reaches the config."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from ppor.errors import PporError
from ppor.learner.knobs import KNOBS, split_overrides
from ppor.learner.ppo import Minibatch, PPOUpdater, StatAccumulator
from ppor.learner.ppo_family import build_config
from ppor.learner.presets import PPOConfig, get_preset
from ppor.learner.return_normalizer import ReturnNormalizer
from ppor.learner.variants import on_policy_stage
from ppor.policy.networks import Agent
from ppor.replaymath.buffer import Batch
from ppor.replaymath.recompute import RecomputeConfig, recompute
from ppor.replaymath.returns import discounted_returns, scaled_rewards

# A value for each knob that differs from the paper-literal preset's.
NON_DEFAULT = {
    "on_epochs": 7, "off_epochs": 3, "off_minibatches": 2, "batch_size": 3000,
    "minibatch_size": 60, "buffer_size": 9000, "lr": 1e-3, "lr_schedule": "linear",
    "adam_eps": 1e-7, "ent_coef": 0.01, "clip_range": 0.1, "vf_clip": "off", "vf_coef": 0.7,
    "max_grad_norm": "off", "obs_norm": False, "reward_scale": True, "log_std_min": "-1.5",
    "state_std": True, "bc_ir": True, "off_target_kl": "0.05", "gamma": 0.98, "lam": 0.9,
    "traj_horizon": 3, "traj_clip": "off", "lambda_decay": False, "policy_rho_clip": "2",
    "off_value_minibatches": 5, "lambda_decay_every": 500, "vf_hidden": "256,256",
    "tv_adapt": "0.03", "off_target_tv": "0.04", "off_rounds": 3, "lr_anneal_steps": 150000,
    "log_std_init": -1.0,
}  # fmt: skip


def test_every_knob_reaches_the_config() -> None:
    assert {k.dest for k in KNOBS} == set(NON_DEFAULT)
    base = get_preset("ur5-replay-literal")
    _, cfg = build_config("ur5-sim", "replay", "ur5-replay-literal", NON_DEFAULT)
    for k in KNOBS:
        got = getattr(cfg.recompute if k.field.startswith("recompute.") else cfg, k.dest)
        want = k.parse(NON_DEFAULT[k.dest])
        old = getattr(base.recompute if k.field.startswith("recompute.") else base, k.dest)
        assert got == want and got != old, (k.dest, got, want, old)
    # knobs left out keep the preset's value
    _, same = build_config("ur5-sim", "replay", "ur5-replay-literal", {"lr": None})
    assert same == base


@pytest.mark.parametrize(
    ("knobs", "message"),
    [
        ({"vf_clip": "abc"}, "--vf-clip takes a number or 'off'"),
        ({"vf_clip": "-1"}, "--vf-clip must be > 0"),
        ({"lr_schedule": "cosine"}, "unknown learning-rate schedule"),
        ({"ent_coef": -0.1}, "entropy coefficient must be >= 0"),
    ],
)
def test_bad_knob_values_are_refused_with_the_reason(knobs: dict, message: str) -> None:
    with pytest.raises(PporError, match=message):
        build_config("ur5-sim", "replay", None, knobs)


def test_off_words_and_numbers_parse() -> None:
    cfg, rc = split_overrides({"vf_clip": "OFF", "traj_clip": "none", "log_std_min": "-2"})
    assert cfg == {"vf_clip": None, "log_std_min": -2.0} and rc == {"traj_clip": None}


def _minibatch(agent: Agent, n: int, adv: float = 1.0, **over) -> Minibatch:
    torch.manual_seed(0)
    obs = torch.randn(n, agent.obs_dim)
    with torch.no_grad():
        mu = agent.pi(obs)
        logp = agent.pi.log_prob(obs, mu)
    fields = dict(
        obs_n=obs, actions=mu, logp_old=logp, adv=torch.full((n,), adv) + torch.randn(n) * 0.1,
        value_target=torch.zeros(n), value_old=torch.zeros(n),
    )  # fmt: skip
    fields.update(over)
    return Minibatch(**fields)


def _narrowing_minibatch(agent: Agent, n: int = 64) -> Minibatch:
    """Good actions at the mean, bad ones two units away: the surrogate shrinks σ."""
    mb = _minibatch(agent, n)
    half = n // 2
    actions = mb.actions.clone()
    actions[half:] += 2.0
    adv = torch.ones(n)
    adv[half:] = -1.0
    with torch.no_grad():
        logp = agent.pi.log_prob(mb.obs_n, actions)
    return dataclasses.replace(mb, actions=actions, adv=adv, logp_old=logp)


def test_log_std_floor_holds_under_a_loss_that_pushes_sigma_down() -> None:
    def final_log_std(floor: float | None) -> torch.Tensor:
        agent = Agent(5, 2, log_std_min=floor)
        up = PPOUpdater(agent, PPOConfig(lr=1e-2, clip_range=10.0, log_std_min=floor))
        for _ in range(300):
            up.step(_narrowing_minibatch(agent), StatAccumulator(), value=False)
        return agent.pi.log_std.detach()

    assert float(final_log_std(None).max()) < -1.5  # without a floor σ keeps shrinking
    floored = final_log_std(-1.0)
    assert torch.allclose(floored, torch.full_like(floored, -1.0))


def test_state_dependent_std_has_consistent_log_probs_and_entropy() -> None:
    torch.manual_seed(1)
    agent = Agent(4, 3, state_std=True, log_std_min=-2.0)
    with torch.no_grad():  # make σ depend on the state visibly
        agent.pi.mean_net[-1].weight.normal_(0, 1.0)
    obs = np.random.default_rng(0).standard_normal((6, 4)).astype(np.float32)
    x = torch.from_numpy(obs)
    mu, log_std = agent.pi.dist(x)
    assert log_std.shape == (6, 3) and float(log_std.detach().std()) > 0.05
    assert float(log_std.detach().min()) >= -2.0
    ref = torch.distributions.Normal(mu, log_std.exp())
    acts = ref.sample()
    lp = agent.pi.log_prob(x, acts)
    torch.testing.assert_close(lp, ref.log_prob(acts).sum(-1))
    torch.testing.assert_close(agent.pi.entropy(x), ref.entropy().sum(-1).mean())
    # the buffer-wide evaluation and the actor agree with the training log-prob
    logp_eval, _ = agent.evaluate(obs, acts.numpy())
    np.testing.assert_allclose(logp_eval, lp.detach().numpy(), rtol=1e-5, atol=1e-5)
    a, logp_act = agent.act(obs[0], np.random.default_rng(3))
    lp0 = agent.pi.log_prob(x[:1], torch.from_numpy(a).unsqueeze(0))
    assert logp_act == pytest.approx(float(lp0.detach()), abs=1e-4)


def test_value_clip_off_lets_the_value_move_where_clipping_holds_it() -> None:
    def moved(vf_clip: float | None) -> float:
        torch.manual_seed(0)
        agent = Agent(5, 2)
        up = PPOUpdater(agent, PPOConfig(vf_clip=vf_clip))
        obs = torch.randn(32, 5)
        with torch.no_grad():
            v0 = agent.v(obs)
        # V_old well below V, target far above: the clipped branch is the larger error, and
        # its gradient through clamp is zero.
        mb = _minibatch(agent, 32, obs_n=obs, value_old=v0 - 5.0, value_target=v0 + 50.0)
        up.step(mb, StatAccumulator(), policy=False)
        with torch.no_grad():
            return float((agent.v(obs) - v0).abs().max())

    assert moved(0.2) == 0.0
    assert moved(None) > 1e-4


def test_max_grad_norm_off_leaves_the_gradient_unclipped() -> None:
    def grad_norm(max_norm: float | None) -> float:
        torch.manual_seed(0)
        agent = Agent(5, 2)
        up = PPOUpdater(agent, PPOConfig(max_grad_norm=max_norm, vf_clip=None))
        mb = _minibatch(agent, 32, value_target=torch.full((32,), 100.0))
        up.step(mb, StatAccumulator(), policy=False)
        return float(torch.sqrt(sum(p.grad.square().sum() for p in agent.v.parameters())))

    assert grad_norm(0.5) == pytest.approx(0.5, rel=1e-3)
    assert grad_norm(None) > 10.0


def test_entropy_coefficient_raises_sigma_when_advantages_carry_no_signal() -> None:
    def log_std_after(ent: float) -> float:
        agent = Agent(5, 2)
        up = PPOUpdater(agent, PPOConfig(ent_coef=ent, lr=1e-2))
        for _ in range(20):
            mb = _minibatch(agent, 64, adv=0.0)
            mb.adv.zero_()
            up.step(mb, StatAccumulator(), value=False)
        return float(agent.pi.log_std.detach().mean())

    assert log_std_after(0.0) == pytest.approx(0.0, abs=1e-6)
    assert log_std_after(0.1) > 0.05


def _batch(rng: np.random.Generator, n: int = 40, scale: float = 30.0) -> Batch:
    seg_end = np.zeros(n, bool)
    seg_end[[9, 24, n - 1]] = True
    trunc = seg_end.copy()
    return Batch(
        obs=rng.standard_normal((n, 3)).astype(np.float32) * 5 + 2,
        next_obs=rng.standard_normal((n, 3)).astype(np.float32),
        actions=rng.standard_normal((n, 2)).astype(np.float32),
        rewards=(rng.standard_normal(n) * scale).astype(np.float32),
        terminated=np.zeros(n, bool), truncated=trunc, seg_end=seg_end,
        logp_mu=np.full(n, -2.0, np.float32), policy_version=np.zeros(n, np.int64),
    )  # fmt: skip


def test_discounted_returns_match_a_loop_reference() -> None:
    rng = np.random.default_rng(0)
    b = _batch(rng)
    want, g = np.empty(len(b)), 0.0
    for t in range(len(b)):
        start = t == 0 or b.seg_end[t - 1]
        g = float(b.rewards[t]) + (0.0 if start else 0.9 * g)
        want[t] = g
    np.testing.assert_allclose(discounted_returns(b.rewards, b.seg_end, 0.9), want, rtol=1e-12)


def test_reward_scale_divides_by_the_return_std_in_both_stages() -> None:
    rng = np.random.default_rng(0)
    b = _batch(rng)
    norm = ReturnNormalizer(0.99)
    norm.update(b.rewards, b.seg_end)
    g = discounted_returns(b.rewards, b.seg_end, 0.99)
    assert norm.scale == pytest.approx(1.0 / g.std(), rel=1e-3)
    # the on-policy stage's returns are in scaled units
    agent = Agent(3, 2)
    cfg = PPOConfig(reward_scale=True, on_epochs=0, batch_size=40, minibatch_size=40)
    up = PPOUpdater(agent, cfg)
    up.observe(b, 0.0)
    scale = up.reward_scale
    assert scale == pytest.approx(1.0 / g.std(), rel=1e-3)
    # ... as the recompute's, which the replay server runs with the scale from the weights
    logp, values = agent.evaluate(b.obs, b.actions)
    end_v = agent.value(b.next_obs[b.seg_end])
    ages = np.zeros(len(b), np.int64)
    raw = recompute(b, ages, logp, values, end_v, RecomputeConfig())
    scaled = recompute(b, ages, logp, values, end_v, RecomputeConfig(), scale)
    assert not np.allclose(raw.returns, scaled.returns)
    b_scaled = dataclasses.replace(b, rewards=scaled_rewards(b.rewards, scale).astype(np.float32))
    np.testing.assert_allclose(
        scaled.returns,
        recompute(b_scaled, ages, logp, values, end_v, RecomputeConfig()).returns,
        rtol=1e-5,
        atol=1e-6,
    )
    stats = on_policy_stage(up, b, cfg, torch.Generator().manual_seed(0))
    assert math.isfinite(stats["explained_variance"])


def test_obs_norm_off_keeps_the_identity_normaliser() -> None:
    rng = np.random.default_rng(0)
    b = _batch(rng)
    for on in (True, False):
        agent = Agent(3, 2)
        PPOUpdater(agent, PPOConfig(obs_norm=on)).observe(b, 0.0)
        moved = not torch.allclose(agent.normalizer.mean, torch.zeros(3, dtype=torch.float64))
        assert moved == on


def test_linear_lr_schedule_anneals_with_progress() -> None:
    agent = Agent(3, 2)
    b = _batch(np.random.default_rng(0))
    up = PPOUpdater(agent, PPOConfig(lr=1e-3, lr_schedule="linear"))
    up.observe(b, 0.25)
    assert up.opt.lr == pytest.approx(0.75e-3)
    const = PPOUpdater(agent, PPOConfig(lr=1e-3))
    const.observe(b, 0.25)
    assert const.opt.lr == pytest.approx(1e-3)


def test_lr_anneal_steps_sets_the_schedules_length_apart_from_the_runs() -> None:
    # A 40k screen with a 150k schedule learns at a 150k run's rates: 20k in, 13 % annealed.
    assert PPOConfig().schedule_progress(20_000, 40_000) == 0.5
    long = PPOConfig(lr=1e-3, lr_schedule="linear", lr_anneal_steps=150_000)
    assert long.schedule_progress(20_000, 40_000) == pytest.approx(20_000 / 150_000)
    up = PPOUpdater(Agent(3, 2), long)
    up.observe(_batch(np.random.default_rng(0)), long.schedule_progress(20_000, 40_000))
    assert up.opt.lr == pytest.approx(1e-3 * (1 - 20_000 / 150_000))
    # past its horizon the schedule holds at 0, and a run longer than it learns no more
    up.observe(_batch(np.random.default_rng(1)), long.schedule_progress(200_000, 300_000))
    assert up.opt.lr == 0.0


def test_log_std_init_sets_the_starting_spread_and_the_floor_still_holds() -> None:
    obs = torch.zeros(5, 3)
    for state_std in (False, True):
        cfg = PPOConfig(log_std_init=-1.0, state_std=state_std, log_std_min=-2.3)
        _, log_std = cfg.build_agent(3, 2).pi.dist(obs)
        assert torch.allclose(log_std, torch.tensor(-1.0), atol=0.05), state_std
        floored = dataclasses.replace(cfg, log_std_init=-5.0).build_agent(3, 2)
        assert float(floored.pi.dist(obs)[1].detach().min()) >= -2.3
    _, default = PPOConfig().build_agent(3, 2).pi.dist(obs)
    assert torch.equal(default, torch.zeros(2))


def test_policy_rho_cap_bounds_the_largest_draw_probability() -> None:
    rng = np.random.default_rng(0)
    b = _batch(rng, n=200)
    logp = b.logp_mu.astype(np.float64) + rng.normal(0, 1.5, len(b))  # wide ratios
    values = np.zeros(len(b))
    end_v = np.zeros(int(b.seg_end.sum()))
    ages = np.zeros(len(b), np.int64)
    free = recompute(b, ages, logp, values, end_v, RecomputeConfig())
    capped = recompute(b, ages, logp, values, end_v, RecomputeConfig(policy_rho_clip=1.5))
    rho = np.exp(free.log_rho)
    bound = 1.5 / np.minimum(rho, 1.5).sum()
    assert free.policy_sampler().probabilities().max() > bound
    assert capped.policy_sampler().probabilities().max() == pytest.approx(bound, rel=1e-9)
    # the value sampler and the targets do not change
    np.testing.assert_array_equal(free.vtrace_targets, capped.vtrace_targets)


def test_the_study_presets_are_the_literal_ones_plus_the_chosen_knobs() -> None:
    for family in ("ur5", "fetch"):
        literal, chosen = get_preset(f"{family}-replay-literal"), get_preset(f"{family}-replay")
        assert chosen == dataclasses.replace(
            literal, off_minibatches=10, reward_scale=True, log_std_min=-2.3, lr_schedule="linear"
        )
        assert literal.off_minibatches is None and not literal.reward_scale


def test_off_value_minibatches_gives_the_critic_its_own_step_count() -> None:
    """The off-policy stage takes ``off_value_minibatches`` value steps per epoch and
    ``off_minibatches`` policy steps; by default as many of each, in the same order."""
    from ppor.learner.variants import LocalReplaySource, off_policy_stage
    from ppor.replaymath.buffer import ReplayBuffer

    def stage(**over) -> list[int]:
        torch.manual_seed(0)
        cfg = dataclasses.replace(
            get_preset("ur5-replay"), batch_size=200, minibatch_size=20, off_epochs=3,
            off_minibatches=2, buffer_size=400, **over,
        )  # fmt: skip
        agent = Agent(13, 4)
        buf = ReplayBuffer(cfg.buffer_size)
        rng = np.random.default_rng(0)
        from ppor.bench.common import synthetic_batch

        for version in range(2):
            buf.add(synthetic_batch(200, 13, 4, 50, rng, version))
        source = LocalReplaySource(buf, agent, cfg, seed=1)
        source.refresh()
        updater = PPOUpdater(agent, cfg)
        off_policy_stage(updater, source, cfg)
        return updater.opt.steps

    assert stage() == [6, 6]  # policy, value: 3 epochs x 2 each
    assert stage(off_value_minibatches=7) == [6, 21]
    assert stage(off_value_minibatches=1) == [6, 3]


def test_vf_hidden_widens_the_critic_and_travels_in_the_weights() -> None:
    """The value network takes its own widths; a weights message names them, so the replay
    server rebuilds the same critic for its recompute, and the policy is untouched."""
    from ppor.policy.weights import agent_to_weights, weights_to_agent

    _, cfg = build_config("ur5-sim", "replay", None, {"vf_hidden": "256x256"})
    assert cfg.vf_hidden == (256, 256)
    agent = cfg.build_agent(8, 2)
    widths = [m.out_features for m in agent.v.net if isinstance(m, torch.nn.Linear)]
    assert widths == [256, 256, 1] and agent.hidden == (64, 64)
    copy = weights_to_agent(agent_to_weights(agent, 3))
    obs = torch.randn(5, 8)
    assert torch.equal(copy.v(copy.normalizer(obs)), agent.v(agent.normalizer(obs)))
    # a config.json round trip keeps the widths
    assert PPOConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))).vf_hidden == (256, 256)


def _small_batch(rng: np.random.Generator) -> Batch:
    from ppor.bench.common import synthetic_batch

    return synthetic_batch(200, 8, 2, 50, rng, 0)


def test_tv_adapt_moves_the_learning_rate_the_way_geppos_rule_says() -> None:
    cfg = dataclasses.replace(get_preset("ur5-replay"), tv_adapt=0.02, lr_schedule="linear")
    updater = PPOUpdater(Agent(8, 2), cfg)
    updater.adapt_lr(0.011)  # above ε/2: slower
    assert updater.lr_multiplier == pytest.approx(1 / 1.03)
    updater.adapt_lr(0.007)  # between ε/4 and ε/2: kept
    assert updater.lr_multiplier == pytest.approx(1 / 1.03)
    updater.adapt_lr(0.004)  # below ε/4: faster
    updater.adapt_lr(0.004)
    assert updater.lr_multiplier == pytest.approx(1.03)
    batch = _small_batch(np.random.default_rng(0))
    updater.observe(batch, progress=0.5)
    assert updater.opt.lr == pytest.approx(cfg.lr * 0.5 * 1.03)
    again = PPOUpdater(Agent(8, 2), cfg)
    again.load_state_dict(updater.state_dict())
    assert again.lr_multiplier == updater.lr_multiplier
    off = PPOUpdater(Agent(8, 2), dataclasses.replace(cfg, tv_adapt=None))
    off.adapt_lr(0.5)
    assert off.lr_multiplier == 1.0


def test_an_iteration_measures_its_tv_and_adapts_on_it() -> None:
    """The stage's TV is ½ E|r − 1| of its policy steps; an ε far below it slows the rate."""
    from ppor.learner.variants import iterate

    cfg = dataclasses.replace(
        get_preset("ur5-ppo10"), batch_size=200, minibatch_size=50, on_epochs=4, tv_adapt=1e-6
    )
    updater = PPOUpdater(Agent(8, 2), cfg)
    stats = iterate(
        updater, _small_batch(np.random.default_rng(1)), cfg, torch.Generator().manual_seed(0),
        replay_ready=lambda: (_ for _ in ()).throw(AssertionError("ppo has no replay")),
    )  # fmt: skip
    assert stats["tv"] > 1e-6 and stats["lr_multiplier"] == pytest.approx(1 / 1.03)


@pytest.mark.parametrize("env", ["ur5-sim", "fetchreach-dense"])
@pytest.mark.parametrize(
    ("variant", "extra"), [("replay-b800-tv", {}), ("replay-b800-tv-g97", {"gamma": 0.97})]
)
def test_the_studys_named_presets_are_its_flags_on_the_default_replay(
    env: str, variant: str, extra: dict
) -> None:
    """The study froze its presets as flags on the replay it started from, the first study's
    ``*-replay`` (docs/results/replay-ratio-study.md): each named preset must be exactly
    those flags on it."""
    from ppor.experiments.runner import preset_for

    family = "ur5" if env.startswith("ur5") else "fetch"
    flags = {"batch_size": 800, "minibatch_size": 20, "tv_adapt": "0.1", **extra}
    _, from_flags = build_config(env, "replay", f"{family}-replay", flags)
    _, named = build_config(env, "replay", preset_for(env, variant), {})
    assert named == from_flags and named != get_preset(f"{family}-replay")


@pytest.mark.parametrize(
    ("env", "family"),
    [("ur5-sim", "ur5"), ("fetchreach-dense", "fetch"), ("fetchreach", "fetch"),
     ("gym:Reacher-v5", "fetch")],
)  # fmt: skip
def test_a_replay_run_without_a_preset_is_the_replay_ratio_studys_second_candidate(
    env: str, family: str
) -> None:
    """The study's rule for a new default was met by b800-tv-g97 (replay-ratio-study.md):
    ``--variant replay`` with no preset is it, in the learner and in the replay server alike
    (both resolve it here), and ``ppo`` keeps the paper's PPO-10."""
    name, cfg = build_config(env, "replay", None, {})
    assert name == f"{family}-replay-b800-tv-g97" and cfg == get_preset(name)
    assert (cfg.batch_size, cfg.minibatch_size, cfg.tv_adapt, cfg.gamma) == (800, 20, 0.1, 0.97)
    assert cfg.off_epochs > 0 and cfg.reward_scale and cfg.lr_schedule == "linear"
    assert build_config(env, "ppo", None, {})[0] == f"{family}-ppo10"
