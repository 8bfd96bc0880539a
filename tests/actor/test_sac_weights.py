"""SAC weights on the actor's path: the message, the architecture it names, and the policy
the loop's shared-memory slot builds from it, acting in the env's box."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ppor.actor.bus_side.weights_out import WeightsOut
from ppor.actor.loop_side.shared_policy_slot import SharedPolicySlot
from ppor.actor.shared_memory import ActorBlock
from ppor.policy.architecture import architecture_of
from ppor.policy.sac_networks import SACActingPolicy, SACAgent
from ppor.policy.weights import build_policy, sac_to_weights, weights_to_agent
from ppor.protocol.messages import Weights, decode, encode

LOW, HIGH = np.array([-2.0, 0.0, -0.5]), np.array([2.0, 1.0, 0.5])  # not symmetric


def sac_weights(version: int = 3, seed: int = 0) -> tuple[SACAgent, Weights]:
    torch.manual_seed(seed)
    agent = SACAgent(6, 3, (32, 32))
    w = sac_to_weights(agent, LOW, HIGH, version, iteration=1)
    return agent, decode(encode(w, run="r", sender="learner/l", seq=0), Weights, run="r").msg


def test_sac_weights_rebuild_the_learners_actor_acting_in_the_envs_box() -> None:
    agent, w = sac_weights()
    assert set(w.params) == {f"actor.{n}" for n, _ in agent.actor.named_parameters()}
    assert not any("critic" in n for n in w.params)  # the critics stay with the learner
    pol = weights_to_agent(w)
    assert isinstance(pol, SACActingPolicy) and pol.hidden == (32, 32)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((200, 6)).astype(np.float32)
    for x in obs[:20]:
        a, logp = pol.act(x, np.random.default_rng(5))
        eps = np.random.default_rng(5).standard_normal((1, 3)).astype(np.float32)
        with torch.no_grad():
            sq, want_logp = agent.actor.sample(torch.from_numpy(x)[None], torch.from_numpy(eps))
        want = LOW + (HIGH - LOW) * (sq[0].numpy() + 1) / 2
        np.testing.assert_allclose(a, want, atol=1e-5)
        assert logp == pytest.approx(want_logp[0].item(), abs=1e-5)
    acts = np.array([pol.act(x, rng)[0] for x in obs])
    assert (acts >= LOW - 1e-6).all() and (acts <= HIGH + 1e-6).all()
    assert (acts.max(0) - acts.min(0) > 0.3 * (HIGH - LOW)).all()  # stochastic, spread out
    a_det, logp_det = pol.act(obs[0], rng, deterministic=True)
    assert np.isfinite(logp_det)
    np.testing.assert_array_equal(a_det, pol.act(obs[0], np.random.default_rng(9), True)[0])


@pytest.mark.parametrize(
    ("meta", "why"),
    [
        ({"family": "dqn"}, "unknown family"),
        ({"action_low": "0.0,0.0,0.0", "action_high": "0.0,1.0,1.0"}, "not a box"),
        ({"action_low": "-1.0,nan,-1.0"}, "finite"),
        ({"action_low": "-1,x,-1"}, "bad action_low"),
        ({"hidden": "32,0"}, "bad hidden"),
    ],
)
def test_malformed_sac_architectures_are_refused_with_the_reason(meta, why) -> None:
    _, w = sac_weights()
    bad = dataclasses.replace(w, meta={**w.meta, **meta})
    with pytest.raises(ValueError, match=why):
        architecture_of(bad)


def test_bounds_that_do_not_fit_the_action_size_are_refused_at_build() -> None:
    _, w = sac_weights()
    arch = architecture_of(w)
    with pytest.raises(ValueError, match="act_dim 2"):
        build_policy(arch, 6, 2)


def test_the_shared_memory_slot_builds_and_refills_a_sac_policy() -> None:
    agent, w = sac_weights(version=1)
    block = ActorBlock.create(6, 3, ring_rows=16)
    out = WeightsOut(block)
    slot = SharedPolicySlot(block)
    try:
        for v in (1, 2):
            torch.manual_seed(v)
            agent = SACAgent(6, 3, (32, 32))
            w = sac_to_weights(agent, LOW, HIGH, v, iteration=v)
            out.write(v, v, None, 0, w.meta, w.params, w.norm_mean, w.norm_var, w.norm_count)
            h = slot.take()
            assert h is not None and h.version == v and isinstance(h.agent, SACActingPolicy)
            x = np.ones(6, np.float32)
            a, _ = h.agent.act(x, np.random.default_rng(0), deterministic=True)
            with torch.no_grad():
                want = torch.tanh(agent.actor.dist(torch.from_numpy(x)[None])[0])[0].numpy()
            np.testing.assert_allclose(a, LOW + (HIGH - LOW) * (want + 1) / 2, atol=1e-5)
        assert slot.stats()["weights_generation"] == 1  # one architecture, refilled in place
    finally:
        slot.close()
        out.close()
        block.close()
