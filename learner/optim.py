"""Adam with per-network gradient-norm clipping, in one set of foreach kernels per step.

``torch.optim.Adam`` runs its multi-tensor kernel once per parameter group and adds hook and
state bookkeeping per call; at minibatch 40 on 64×64 networks that overhead is a quarter of
a PPO step. This does the same arithmetic (Adam without weight decay or amsgrad, as in
torch) over all updated tensors at once, with a bias correction per group so that a
value-only or policy-only step leaves the other network and its moments untouched.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


class GroupAdam:
    def __init__(
        self,
        groups: Sequence[Sequence[torch.nn.Parameter]],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.groups = [list(g) for g in groups]
        self.lr = float(lr)
        self.b1, self.b2 = betas
        self.eps = float(eps)
        self.steps = [0 for _ in self.groups]
        self.exp_avg = [[torch.zeros_like(p) for p in g] for g in self.groups]
        self.exp_avg_sq = [[torch.zeros_like(p) for p in g] for g in self.groups]

    def zero_grad(self) -> None:
        for g in self.groups:
            for p in g:
                p.grad = None

    def _gather(self, which: Sequence[int]) -> tuple[list, ...]:
        """Advance the chosen groups' step counts; their tensors and per-tensor Adam scalars."""
        params, grads, m, v, step_sizes, denom_scales, sizes = [], [], [], [], [], [], []
        for gi in which:
            self.steps[gi] += 1
            t = self.steps[gi]
            bc1 = 1.0 - self.b1**t
            bc2 = 1.0 - self.b2**t
            g = self.groups[gi]
            params += g
            grads += [p.grad for p in g]
            m += self.exp_avg[gi]
            v += self.exp_avg_sq[gi]
            step_sizes += [-self.lr / bc1] * len(g)
            denom_scales += [1.0 / math.sqrt(bc2)] * len(g)
            sizes.append(len(g))
        return params, grads, m, v, step_sizes, denom_scales, sizes

    def _adam(self, params, grads, m, v, step_sizes, denom_scales) -> None:
        torch._foreach_lerp_(m, grads, 1.0 - self.b1)
        torch._foreach_mul_(v, self.b2)
        torch._foreach_addcmul_(v, grads, grads, 1.0 - self.b2)
        denom = torch._foreach_sqrt(v)
        torch._foreach_mul_(denom, denom_scales)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(params, m, denom, step_sizes)

    @torch.no_grad()
    def step(self, which: Sequence[int]) -> None:
        """One Adam step on the chosen groups, without clipping or computing norms."""
        params, grads, m, v, step_sizes, denom_scales, _ = self._gather(which)
        self._adam(params, grads, m, v, step_sizes, denom_scales)

    @torch.no_grad()
    def clip_and_step(self, which: Sequence[int], max_norm: float | None) -> list[float]:
        """Clip each chosen group's gradient norm to ``max_norm``, then one Adam step on them.

        Returns the groups' gradient norms before clipping.
        """
        params, grads, m, v, step_sizes, denom_scales, sizes = self._gather(which)
        norms_t = torch.stack(torch._foreach_norm(grads))
        group_norms, coefs, start = [], [], 0
        for n in sizes:
            gn = norms_t[start : start + n].square().sum().sqrt()
            group_norms.append(gn)
            start += n
        gnorms = torch.stack(group_norms).tolist()
        if max_norm is not None:
            for gn, n in zip(gnorms, sizes, strict=True):
                coefs += [min(1.0, max_norm / (gn + 1e-6))] * n
            torch._foreach_mul_(grads, coefs)
        self._adam(params, grads, m, v, step_sizes, denom_scales)
        return gnorms

    def state_dict(self) -> dict:
        return {
            "steps": list(self.steps),
            "exp_avg": [[t.clone() for t in g] for g in self.exp_avg],
            "exp_avg_sq": [[t.clone() for t in g] for g in self.exp_avg_sq],
        }

    def load_state_dict(self, state: dict) -> None:
        self.steps = [int(s) for s in state["steps"]]
        for dst, src in ((self.exp_avg, state["exp_avg"]), (self.exp_avg_sq, state["exp_avg_sq"])):
            for dg, sg in zip(dst, src, strict=True):
                for d, s in zip(dg, sg, strict=True):
                    d.copy_(s)
