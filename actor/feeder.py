"""Weights from the bus: receive, validate, keep the newest, hand on; never on the RT thread.

`WeightsFeeder` subscribes to `keys.weights(run)`, decodes on zenoh's thread (a `Receiver`
refuses bad messages with a counted reason), and on a thread of its own drops stale
versions and those for other dimensions, then delivers the newest. Until the first weights
arrive it also asks `keys.weights_latest(run)` every `query_every_s`, so an actor that
starts after the learner does not wait for the next publication. Latency is timed only for
published weights (a stored reply's timestamp says when it was made, not when it was sent).

Delivery is `_deliver`: here it builds an Agent (recycled from a small pool) and offers it
to a `PolicySlot` in this process; the actor's bus process overrides it to write the
parameters into shared memory instead. This module imports no torch: the bus has none.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any

from ppor.clock import set_realtime_priority
from ppor.protocol import keys
from ppor.protocol.messages import Inbox, Received, Receiver, Weights
from ppor.protocol.transport import Transport, TransportError

if TYPE_CHECKING:
    from ppor.policy.networks import Agent

log = logging.getLogger("ppor.actor")

POOL_SIZE = 4  # agents the weights thread recycles (3 can be in use, see PolicySlot.in_use)


class WeightsFeeder:
    """Weights off the RT thread: receive, keep the newest, deliver (see the module docstring)."""

    def __init__(
        self,
        transport: Transport,
        run: str,
        slot: Any,
        obs_dim: int,
        act_dim: int,
        stop: threading.Event,
        *,
        query_every_s: float = 2.0,
        priority: int = 0,
    ) -> None:
        self.transport, self.run, self.slot = transport, run, slot
        self.priority = priority
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.stop = stop
        self.query_every_s = query_every_s
        self.receiver: Receiver[Weights] = Receiver(Weights, run=run, logger=log)
        self.inbox: Inbox[Weights] = Inbox(self.receiver, maxsize=8)
        self.version = -1
        self.received = 0
        self.stale = 0
        self.unfit = 0
        self.non_finite = 0  # versions refused: their policy's output is not finite
        self.failed = 0
        self._pool: list[Agent] = []
        self._pool_arch: tuple = ()
        self._sub = transport.subscribe(keys.weights(run), self.inbox.on_sample)
        self._thread = threading.Thread(target=self._run, name="ppor-actor-weights", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self.priority:
            log.debug("weights thread: %s", set_realtime_priority(self.priority))
        next_query = 0.0
        while not self.stop.is_set():
            got = self.inbox.get(timeout=0.05)
            timed = True
            if got is not None:
                newer = self.inbox.latest()
                got = newer or got
            elif self.version < 0 and time.monotonic() >= next_query:
                next_query = time.monotonic() + self.query_every_s
                got, timed = self._query(), False
            if got is not None:
                try:
                    self._consider(got, timed)
                except Exception:
                    self.failed += 1
                    log.exception("weights v%d could not be loaded", got.msg.version)

    def _query(self) -> Received[Weights] | None:
        key = keys.weights_latest(self.run)
        try:
            payload = self.transport.get(key, timeout=1.0)
        except TransportError as e:
            log.debug("get %s: %s", key, e)
            return None
        return None if payload is None else self.receiver.receive(payload, key)

    def _consider(self, got: Received[Weights], timed: bool) -> None:
        w = got.msg
        self.received += 1
        if w.version <= self.version:
            self.stale += 1
            return
        if (w.obs_dim, w.act_dim) != (self.obs_dim, self.act_dim):
            self.unfit += 1
            log.error(
                "weights v%d are for obs %d / act %d; this env has %d / %d: ignored",
                w.version,
                w.obs_dim,
                w.act_dim,
                self.obs_dim,
                self.act_dim,
            )
            return
        iteration = w.meta.get("iteration", w.version)
        iteration = int(iteration) if isinstance(iteration, (int, float)) else w.version
        self._deliver(w, iteration, got.env.t_ns if timed else None)
        self.version = w.version

    PROBES = True  # this feeder tries each policy (`_deliver`); the bus's leaves it to the loop

    def _deliver(self, w: Weights, iteration: int, t_ns: int | None) -> None:
        """Offer an Agent holding `w` to the slot (the in-process path)."""
        from ppor.actor.loop import PolicyHandle
        from ppor.policy.weights import acts_finitely

        agent = self._agent_with(w)
        if not acts_finitely(agent):
            self.non_finite += 1
            log.error("weights v%d refused: the policy's output is not finite", w.version)
            return
        self.slot.offer(PolicyHandle(agent, w.version, iteration, t_ns))

    def _agent_with(self, w: Weights) -> Agent:
        """An Agent holding `w`: a pooled one the loop no longer uses, refilled in place
        (0.1 ms) rather than a new one (3 ms of GIL-holding init), once the pool is full."""
        from ppor.policy.architecture import architecture_of
        from ppor.policy.weights import load_weights, weights_to_agent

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
        return {
            "weights_received": self.received,
            "weights_stale": self.stale,
            "weights_unfit": self.unfit,
            **({"weights_refused_non_finite": self.non_finite} if self.PROBES else {}),
        }

    def close(self) -> None:
        self._sub.close()
        self._thread.join(timeout=3.0)
