"""The loop's policy slot in one process: a built policy, handed over at a cycle boundary.

`PolicySlot` is a one-place mailbox from a weights thread to the loop: only the newest
policy counts, and the loop takes it with a reference swap between cycles. `AgentOffers` is
what an in-process `bus_side.feeder.WeightsFeeder` delivers to (tests, one-process set-ups):
it fills an Agent, recycled from a small pool the loop no longer uses, and offers it. The
actor process has the shared-memory twin of the slot instead
(`loop_side.shared_policy_slot.SharedPolicySlot`), fed by its bus process.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from ppor.policy.architecture import architecture_of
from ppor.policy.networks import Agent
from ppor.policy.weights import acts_finitely, load_weights, weights_to_agent
from ppor.protocol.messages import Weights

log = logging.getLogger("ppor.actor")

POOL_SIZE = 4  # agents AgentOffers recycles (3 can be in use, see PolicySlot.in_use)


@dataclass(frozen=True)
class PolicyHandle:
    """A built policy and where it came from.

    `t_ns` is the Weights envelope's timestamp (the learner's `time.monotonic_ns`, same
    machine): the weights-to-action latency runs from it, or from the end of the reset or
    hold during which the weights came (the arm could not act on them sooner), to the first
    action taken with them. `arrived_ns`, when known, is when they reached this host (the
    actor's bus process stamps it): the latency from it is this host's own share.
    """

    agent: Agent
    version: int
    iteration: int
    t_ns: int | None = None  # None: don't time it (e.g. fetched from a stored reply)
    arrived_ns: int | None = None


class PolicySlot:
    """One-place mailbox from the weights thread to the RT loop: only the newest counts."""

    def __init__(self) -> None:
        self._pending: PolicyHandle | None = None
        self._taken: tuple[PolicyHandle | None, PolicyHandle | None] = (None, None)
        self._lock = threading.Lock()
        self._event = threading.Event()
        self.offered = 0

    def offer(self, handle: PolicyHandle) -> None:
        """Place a policy for the loop to adopt at its next cycle (replaces one not yet taken)."""
        with self._lock:
            self._pending = handle
            self.offered += 1
        self._event.set()

    def take(self) -> PolicyHandle | None:
        """The waiting policy, if any (and the slot is emptied)."""
        if self._pending is None:  # the common case: no lock taken
            return None
        with self._lock:
            got, self._pending = self._pending, None
            self._taken = (got, self._taken[0])
            self._event.clear()
        return got

    def in_use(self) -> list[Agent]:
        """Agents the loop may be acting with or about to take: the pending one and the
        last two taken (the loop's current policy is one of those). Any other may be reused."""
        with self._lock:
            handles = (self._pending, *self._taken)
        return [h.agent for h in handles if h is not None]

    def wait(self, timeout: float) -> bool:
        """Block up to `timeout` s until a policy is offered (used only while holding)."""
        return self._event.wait(timeout)


class AgentOffers:
    """A feeder's delivery into a `PolicySlot` of this process: each version as an Agent,
    tried first (a policy whose output is not finite is refused and counted)."""

    def __init__(self, slot: PolicySlot) -> None:
        self.slot = slot
        self.non_finite = 0
        self._pool: list[Agent] = []
        self._pool_arch: object = None

    def deliver(self, w: Weights, iteration: int, t_ns: int | None) -> None:
        agent = self._agent_with(w)
        if not acts_finitely(agent):
            self.non_finite += 1
            log.error("weights v%d refused: the policy's output is not finite", w.version)
            return
        self.slot.offer(PolicyHandle(agent, w.version, iteration, t_ns))

    def _agent_with(self, w: Weights) -> Agent:
        """An Agent holding `w`: a pooled one the loop no longer uses, refilled in place
        (0.1 ms) rather than a new one (3 ms of GIL-holding init), once the pool is full."""
        arch = architecture_of(w)
        if arch != self._pool_arch:
            self._pool, self._pool_arch = [], arch
        busy = self.slot.in_use()
        free = next((a for a in self._pool if all(a is not b for b in busy)), None)
        if free is None:
            agent = weights_to_agent(w)
            if len(self._pool) < POOL_SIZE:
                self._pool.append(agent)
            return agent
        load_weights(free, w)
        return free

    def stats(self) -> dict[str, int]:
        return {"weights_refused_non_finite": self.non_finite}
