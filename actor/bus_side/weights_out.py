"""The bus's writer of the weights segments: each valid version, into shared memory.

The feeder's thread hands every new valid version to :meth:`WeightsOut.deliver`; it goes
into the current generation's segment (a new one, and a bumped ``WEIGHTS_GEN``, when the
architecture changed), where the loop copies it out at its next cycle boundary. The bus's
main thread calls :meth:`WeightsOut.collect` to remove the generations the loop has left
(see ``actor.shared_memory``).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ppor.actor.shared_memory import (
    LOOP_GEN,
    WEIGHTS_GEN,
    ActorBlock,
    Manifest,
    WeightsSegment,
    architecture_meta,
)
from ppor.protocol.messages import Weights

log = logging.getLogger("ppor.actor")


class WeightsOut:
    """One version at a time into the current generation's segment (see the module docstring)."""

    def __init__(self, block: ActorBlock) -> None:
        self.block = block
        self.generation = int(block.bus[WEIGHTS_GEN])
        self._segments: dict[int, WeightsSegment] = {}
        self._key: tuple[Any, ...] | None = None
        self._out: NDArray[np.uint64] | None = None
        self._lock = threading.Lock()  # the feeder's thread writes, the bus's main one collects
        self.written = 0

    def write(
        self,
        version: int,
        iteration: int,
        sent_ns: int | None,
        arrived_ns: int,
        meta: Mapping[str, Any],
        params: Mapping[str, NDArray[Any]],
        mean: NDArray[Any],
        var: NDArray[Any],
        count: float,
    ) -> int:
        """Publish a validated version; its generation (new if the architecture changed)."""
        with self._lock:
            arch = architecture_meta(meta)
            manifest: Manifest = [(k, tuple(int(x) for x in a.shape)) for k, a in params.items()]
            key = (json.dumps(arch, sort_keys=True), tuple(manifest))
            if key != self._key:
                self.generation += 1
                name = self.block.segment_name(self.generation)
                seg = WeightsSegment.create(
                    name, self.generation, self.block.obs_dim, self.block.act_dim, arch, manifest
                )
                self._segments[self.generation] = seg
                self._key = key
                self._out = np.zeros(seg.words, np.uint64)
            seg = self._segments[self.generation]
            assert self._out is not None
            seg.pack(self._out, version, iteration, sent_ns, arrived_ns, params, mean, var, count)
            seg.record.write(self._out)
            self.block.bus[WEIGHTS_GEN] = self.generation  # after its first version is in
            self.written += 1
            return self.generation

    def deliver(self, w: Weights, iteration: int, t_ns: int | None) -> None:
        """A validated version from the feeder, stamped with its arrival on this host."""
        before = self.generation
        gen = self.write(
            w.version,
            iteration,
            t_ns,
            time.monotonic_ns(),
            w.meta,
            w.params,
            w.norm_mean,
            w.norm_var,
            w.norm_count,
        )
        if gen != before:
            hidden = w.meta.get("hidden", "64,64")
            log.info("weights v%d: architecture %s (generation %d)", w.version, hidden, gen)

    def collect(self) -> None:
        """Remove the segments of generations the loop has moved past."""
        seen = int(self.block.loop[LOOP_GEN])
        with self._lock:
            for g in [g for g in self._segments if g < seen]:
                self._segments.pop(g).close()

    def close(self) -> None:
        """Remove every segment (the loop keeps its mapping of the one it uses)."""
        with self._lock:
            for seg in self._segments.values():
                seg.close()
            self._segments.clear()
