"""Weights from the bus: receive, validate, keep the newest, hand on; never on the RT thread.

`WeightsFeeder` subscribes to `keys.weights(run)`, decodes on zenoh's thread (a `Receiver`
refuses bad messages with a counted reason), and on a thread of its own drops stale
versions and those for other dimensions, then hands the newest to its `Delivery`. Until
the first weights arrive it also asks `keys.weights_latest(run)` every `query_every_s`, so
an actor that starts after the learner does not wait for the next publication. Latency is
timed only for published weights (a stored reply's timestamp says when it was made, not
when it was sent).

In the actor's bus process the delivery is `bus_side.weights_out.WeightsOut`: the
parameters go into shared memory, and the loop tries each policy after its copy. In one
process (tests) it is `loop_side.policy_slot.AgentOffers`, which builds an Agent and offers
it to a `PolicySlot`. This module imports no torch: the bus has none.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

from ppor.protocol import keys
from ppor.protocol.messages import Inbox, Received, Receiver, Weights
from ppor.protocol.transport import Transport, TransportError

log = logging.getLogger("ppor.actor")


class Delivery(Protocol):
    """Where the feeder hands each new valid version, on its thread."""

    def deliver(self, w: Weights, iteration: int, t_ns: int | None) -> None: ...


class WeightsFeeder:
    """Weights off the RT thread: receive, keep the newest, deliver (see the module docstring)."""

    def __init__(
        self,
        transport: Transport,
        run: str,
        delivery: Delivery,
        obs_dim: int,
        act_dim: int,
        stop: threading.Event,
        *,
        query_every_s: float = 2.0,
    ) -> None:
        self.transport, self.run, self.delivery = transport, run, delivery
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.stop = stop
        self.query_every_s = query_every_s
        self.receiver: Receiver[Weights] = Receiver(Weights, run=run, logger=log)
        self.inbox: Inbox[Weights] = Inbox(self.receiver, maxsize=8)
        self.version = -1
        self.received = 0
        self.stale = 0
        self.unfit = 0
        self.failed = 0
        self._sub = transport.subscribe(keys.weights(run), self.inbox.on_sample)
        self._thread = threading.Thread(target=self._run, name="ppor-actor-weights", daemon=True)
        self._thread.start()

    def _run(self) -> None:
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
        self.delivery.deliver(w, iteration, got.env.t_ns if timed else None)
        self.version = w.version

    def stats(self) -> dict[str, int]:
        return {
            "weights_received": self.received,
            "weights_stale": self.stale,
            "weights_unfit": self.unfit,
        }

    def close(self) -> None:
        self._sub.close()
        self._thread.join(timeout=3.0)
