"""Between Batch and its wire message, with ``seg_end`` derived from the rows themselves.

Deriving it from the rows makes it the same on the replay server and in the learner: a row
ends its segment where the episode ends or where the next row is not its successor (another
actor, another episode, a lost chunk, the batch end).
"""

from __future__ import annotations

import numpy as np

from ppor.protocol.messages import OnPolicyBatch
from ppor.replaymath.buffer import Batch


def derive_seg_end(
    obs: np.ndarray,
    next_obs: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    actor_index: np.ndarray,
    episode_id: np.ndarray,
) -> np.ndarray:
    n = obs.shape[0]
    end = terminated | truncated
    end = end.copy()
    if n > 1:
        same = (actor_index[1:] == actor_index[:-1]) & (episode_id[1:] == episode_id[:-1])
        same &= np.all(next_obs[:-1] == obs[1:], axis=1)
        end[:-1] |= ~same
    end[-1] = True
    return end


def batch_from_message(msg: OnPolicyBatch) -> Batch:
    """The learner's Batch of a received OnPolicyBatch (arrays copied: decoded ones are
    read-only views of the payload)."""
    return Batch(
        obs=np.array(msg.obs),
        next_obs=np.array(msg.next_obs),
        actions=np.array(msg.action),
        rewards=np.array(msg.reward),
        terminated=np.array(msg.terminated),
        truncated=np.array(msg.truncated),
        seg_end=derive_seg_end(
            msg.obs, msg.next_obs, msg.terminated, msg.truncated, msg.actor_index, msg.episode_id
        ),
        logp_mu=np.array(msg.logp_mu),
        policy_version=np.array(msg.policy_version),
    )
