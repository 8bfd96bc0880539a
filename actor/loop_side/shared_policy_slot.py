"""The loop's policy slot over the bus's shared memory: a new version, copied at a cycle boundary.

Per cycle `SharedPolicySlot.take` checks one word (``WEIGHTS_GEN``) and one record number
(``actor.shared_memory``) and, when a new version is there, copies it into the spare of two
pooled Agents (one tensor copy: their parameters are views of one flat tensor); the swap
itself is the loop's usual reference swap. A new weights *generation* (another
architecture) makes `take` build two Agents of it (about 1-3 ms each, once per
architecture; the first happens while the loop waits for weights). Weights whose
parameters do not fit the Agent their architecture names are refused for the whole
generation, counted as ``weights_refused_arch``; a version whose policy's output is not
finite is refused as ``weights_refused_non_finite`` (the bus does not try them: it has no
torch).
"""

from __future__ import annotations

import logging
import time
import types

import numpy as np
import torch

from ppor.actor.loop_side.policy_slot import PolicyHandle
from ppor.actor.shared_memory import LOOP_GEN, WEIGHTS_GEN, ActorBlock, WeightsSegment
from ppor.policy.architecture import architecture_of
from ppor.policy.weights import ActingPolicy, acts_finitely, build_policy

log = logging.getLogger("ppor.actor")


class SharedPolicySlot:
    """The loop's policy slot over the bus's weights segments (see the module docstring)."""

    def __init__(self, block: ActorBlock) -> None:
        self.block = block
        self._gen = 0
        self._seg: WeightsSegment | None = None
        self._refused = False
        self._seen = 0  # record number last taken
        self._version = -1
        self._agents: list[ActingPolicy] = []
        self._flat: list[torch.Tensor] = []  # each agent's parameters, views of one tensor
        self._next = 0
        self._failed_gen = 0  # a generation that could not be attached (logged once)
        self.copies = 0
        self.copy_ns_total = 0
        self.copy_ns_max = 0
        self.copy_ns_last = 0
        self.refused_arch = 0
        self.refused_non_finite = 0
        self.build_ms = float("nan")

    def take(self) -> PolicyHandle | None:
        """The newest version as a policy, if one arrived since the last take."""
        gen = int(self.block.bus[WEIGHTS_GEN])
        if gen != self._gen:
            self._switch(gen)
        seg = self._seg
        if seg is None or self._refused or seg.record.newest == self._seen:
            return None
        t0 = time.perf_counter_ns()
        got = seg.record.read()
        if got is None:  # overtaken twice while copying: look again next cycle
            return None
        number, words = got
        self._seen = number
        f = seg.unpack(words)
        if f["version"] <= self._version:
            return None
        agent = self._agents[self._next]
        with torch.no_grad():  # one copy: the parameters are views of the flat tensor
            self._flat[self._next].copy_(torch.from_numpy(f["params"]))
        agent.normalizer.load_arrays(f["norm_mean"], f["norm_var"], f["norm_count"])
        self._version = f["version"]
        if not acts_finitely(agent):  # the spare is overwritten by the next version
            self.refused_non_finite += 1
            log.error("weights v%d refused: the policy's output is not finite", f["version"])
            return None
        self._next ^= 1
        ns = time.perf_counter_ns() - t0
        self.copies += 1
        self.copy_ns_total += ns
        self.copy_ns_max = max(self.copy_ns_max, ns)
        self.copy_ns_last = ns
        return PolicyHandle(agent, f["version"], f["iteration"], f["sent_ns"], f["arrived_ns"])

    def _switch(self, gen: int) -> None:
        """Attach generation `gen` and build its two Agents."""
        t0 = time.perf_counter()
        try:
            seg = WeightsSegment.attach(self.block.segment_name(gen))
        except (FileNotFoundError, ValueError) as exc:  # not visible yet: again next cycle
            if self._failed_gen != gen:
                self._failed_gen = gen
                log.warning("weights generation %d cannot be read yet: %s", gen, exc)
            return
        self._gen = gen
        self.block.loop[LOOP_GEN] = gen  # the bus may now remove the older ones
        old, self._seg, self._refused, self._seen = self._seg, seg, False, 0
        if old is not None:
            old.close()
        try:
            arch = architecture_of(
                types.SimpleNamespace(meta=seg.arch, version=gen)  # type: ignore[arg-type]
            )
            agents = [build_policy(arch, seg.obs_dim, seg.act_dim) for _ in "ab"]
            own = {name: tuple(p.shape) for name, p in agents[0].named_parameters()}
            if own != dict(seg.manifest):
                raise ValueError(
                    f"parameters {sorted(set(own) ^ dict(seg.manifest).keys())[:4]}"
                    " or their shapes do not fit"
                )
        except ValueError as exc:
            self._refused = True
            self.refused_arch += 1
            log.error("weights generation %d refused (architecture %s): %s", gen, seg.arch, exc)
            return
        offsets, at = {}, 0
        for name, shape in seg.manifest:
            n = int(np.prod(shape))
            offsets[name] = (at, n)
            at += n
        self._flat = []
        with torch.no_grad():
            for a in agents:
                flat = torch.empty(at, dtype=torch.float32)
                for name, p in a.named_parameters():
                    i, n = offsets[name]
                    p.data = flat[i : i + n].view(p.shape)  # in the manifest's order
                self._flat.append(flat)
                a.eval()
        self._agents = agents
        self._next = 0
        self.build_ms = (time.perf_counter() - t0) * 1e3

    def ready(self) -> bool:
        """Whether `take` may have something new."""
        seg = self._seg
        return int(self.block.bus[WEIGHTS_GEN]) != self._gen or (
            seg is not None and not self._refused and seg.record.newest != self._seen
        )

    def wait(self, timeout: float) -> bool:
        """Sleep `timeout` s (holds only: the bus cannot wake us); whether something came."""
        time.sleep(timeout)
        return self.ready()

    def stats(self) -> dict[str, float | int]:
        out: dict[str, float | int] = {
            "weights_copies": self.copies,
            "weights_generation": self._gen,
            "weights_refused_arch": self.refused_arch,
            "weights_refused_non_finite": self.refused_non_finite,
            "weights_build_ms": self.build_ms,
        }
        if self.copies:
            out["weights_copy_mean_ms"] = self.copy_ns_total / self.copies / 1e6
            out["weights_copy_max_ms"] = self.copy_ns_max / 1e6
            out["weights_copy_last_ms"] = self.copy_ns_last / 1e6
        return out

    def close(self) -> None:
        if self._seg is not None:
            self._seg.close()
            self._seg = None
