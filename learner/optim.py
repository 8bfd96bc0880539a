"""Adam with per-network gradient-norm clipping, in one set of foreach kernels per step
(``GroupAdam``, PPO's), and Adam on one flat parameter buffer (``FlatAdam``, SAC's).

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

    @torch.no_grad()
    def clip_and_step(self, which: Sequence[int], max_norm: float | None) -> list[float]:
        """Clip each chosen group's gradient norm to ``max_norm``, then one Adam step on them.

        Returns the groups' gradient norms before clipping.
        """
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
        torch._foreach_lerp_(m, grads, 1.0 - self.b1)
        torch._foreach_mul_(v, self.b2)
        torch._foreach_addcmul_(v, grads, grads, 1.0 - self.b2)
        denom = torch._foreach_sqrt(v)
        torch._foreach_mul_(denom, denom_scales)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(params, m, denom, step_sizes)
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


def flatten_parameters(params: Sequence[torch.nn.Parameter]) -> torch.Tensor:
    """Move ``params`` into one contiguous buffer and make each a view of its slice.

    The parameters stay ordinary leaf tensors for autograd and ``load_state_dict``; an
    in-place update of the returned buffer updates all of them in one kernel, where a
    per-tensor update costs one dispatch per tensor (CPU foreach kernels loop per tensor).
    """
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    offset = 0
    for p in params:
        n = p.numel()
        p.data = flat[offset : offset + n].view_as(p)
        offset += n
    return flat


class FlatAdam:
    """torch's Adam (no weight decay, no amsgrad) on a flattened parameter buffer.

    The step takes the gradients as a list (as ``torch.autograd.grad`` returns them) and
    joins them into one flat tensor, then runs torch's fused CPU Adam kernel (one pass over
    the buffer; the arithmetic of ``torch.optim.Adam(fused=True)`` without its per-call
    bookkeeping), or, where a torch build lacks it, the same update in six element-wise
    kernels (``fused=False``).
    """

    def __init__(
        self,
        flat: torch.Tensor,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        fused: bool | None = None,
    ) -> None:
        self.flat = flat
        self.lr = float(lr)
        self.b1, self.b2 = betas
        self.eps = float(eps)
        self.fused = hasattr(torch, "_fused_adam_") if fused is None else bool(fused)
        self._step = torch.zeros((), dtype=torch.float32)  # the fused kernel reads it
        self.exp_avg = torch.zeros_like(flat)
        self.exp_avg_sq = torch.zeros_like(flat)

    @property
    def steps(self) -> int:
        return int(self._step)

    @torch.no_grad()
    def step(self, grads: Sequence[torch.Tensor]) -> None:
        g = torch.cat([x.reshape(-1) for x in grads]) if len(grads) > 1 else grads[0].reshape(-1)
        self._step += 1
        if self.fused:
            torch._fused_adam_(
                [self.flat], [g], [self.exp_avg], [self.exp_avg_sq], [], [self._step],
                lr=self.lr, beta1=self.b1, beta2=self.b2, weight_decay=0.0, eps=self.eps,
                amsgrad=False, maximize=False,
            )  # fmt: skip
            return
        t = self.steps
        bc1 = 1.0 - self.b1**t
        bc2 = 1.0 - self.b2**t
        self.exp_avg.lerp_(g, 1.0 - self.b1)
        self.exp_avg_sq.mul_(self.b2).addcmul_(g, g, value=1.0 - self.b2)
        denom = self.exp_avg_sq.sqrt().div_(math.sqrt(bc2)).add_(self.eps)
        self.flat.addcdiv_(self.exp_avg, denom, value=-self.lr / bc1)

    def state_dict(self) -> dict:
        return {
            "steps": self.steps,
            "exp_avg": self.exp_avg.clone(),
            "exp_avg_sq": self.exp_avg_sq.clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        self._step.fill_(int(state["steps"]))
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
