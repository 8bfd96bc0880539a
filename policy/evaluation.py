"""The networks over a whole buffer: what the recompute of Algorithm 2 needs from them.

Shared by the serial trainer and the replay server, so both recompute from the same numbers.
"""

from __future__ import annotations

import numpy as np

from ppor.policy.networks import Agent
from ppor.replaymath.buffer import Batch


def evaluate_buffer(agent: Agent, flat: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """log π(a|s), V(s) for every row, and V at the segment ends' next observations."""
    logp, values = agent.evaluate(flat.obs, flat.actions)
    end_values = agent.value(flat.next_obs[flat.seg_end])
    return logp, values, end_values
