"""Adam with per-network gradient-norm clipping over one flat buffer per network
(``GroupAdam``, PPO's), and Adam on one flat parameter buffer (``FlatAdam``, SAC's).

``torch.optim.Adam`` runs its multi-tensor kernel once per parameter group and adds hook and
state bookkeeping per call, and CPU foreach kernels still loop per tensor; at minibatch 40 on
64×64 networks that overhead is a large share of a PPO step. ``GroupAdam`` moves each
network's parameters and gradients into one contiguous buffer, so a step is one norm and
one scale per network and one fused Adam kernel over the networks it updates, with a step
count per network so that a value-only or policy-only step leaves the other network and its
moments untouched.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


class GroupAdam:
    """Adam (no weight decay, no amsgrad, as torch's) over groups of parameters, each group
    clipped to its own gradient norm. The parameters become views of the group's flat
    buffer and their ``.grad`` views of a flat gradient buffer (``grad_flat``), which a
    hand-written backward may fill directly."""

    def __init__(
        self,
        groups: Sequence[Sequence[torch.nn.Parameter]],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        fused: bool | None = None,
    ) -> None:
        self.groups = [list(g) for g in groups]
        self.lr = float(lr)
        self.b1, self.b2 = betas
        self.eps = float(eps)
        self.fused = hasattr(torch, "_fused_adam_") if fused is None else bool(fused)
        self.flat = [flatten_parameters(g) for g in self.groups]
        self.grad_flat = [torch.zeros_like(f) for f in self.flat]
        self.grad_views = [_views(gf, g) for gf, g in zip(self.grad_flat, self.groups, strict=True)]
        for g, views in zip(self.groups, self.grad_views, strict=True):
            for p, v in zip(g, views, strict=True):
                p.grad = v
        self._steps = [torch.zeros((), dtype=torch.float32) for _ in self.groups]
        self._m = [torch.zeros_like(f) for f in self.flat]
        self._v = [torch.zeros_like(f) for f in self.flat]
        self.exp_avg = [_views(m, g) for m, g in zip(self._m, self.groups, strict=True)]
        self.exp_avg_sq = [_views(v, g) for v, g in zip(self._v, self.groups, strict=True)]

    @property
    def steps(self) -> list[int]:
        return [int(s) for s in self._steps]

    def zero_grad(self) -> None:
        for gf in self.grad_flat:
            gf.zero_()

    def _gather(self, gi: int) -> None:
        """Bring gradients that autograd put elsewhere (a ``.grad`` it replaced) into the flat
        buffer; a missing one counts as zero."""
        for p, view in zip(self.groups[gi], self.grad_views[gi], strict=True):
            if p.grad is not view:
                if p.grad is None:
                    view.zero_()
                else:
                    view.copy_(p.grad)
                p.grad = view

    @torch.no_grad()
    def clip_and_step(self, which: Sequence[int], max_norm: float | None) -> list[float]:
        """Clip each chosen group's gradient norm to ``max_norm``, then one Adam step on them.

        Returns the groups' gradient norms before clipping.
        """
        gnorms = []
        for gi in which:
            self._gather(gi)
            g = self.grad_flat[gi]
            gn = float(torch.linalg.vector_norm(g))
            gnorms.append(gn)
            if max_norm is not None:
                coef = max_norm / (gn + 1e-6)
                if coef < 1.0:
                    g.mul_(coef)
        params = [self.flat[gi] for gi in which]
        grads = [self.grad_flat[gi] for gi in which]
        m = [self._m[gi] for gi in which]
        v = [self._v[gi] for gi in which]
        steps = [self._steps[gi] for gi in which]
        if self.fused:
            torch._foreach_add_(steps, 1.0)
            torch._fused_adam_(
                params, grads, m, v, [], steps, lr=self.lr, beta1=self.b1, beta2=self.b2,
                weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False,
            )  # fmt: skip
            return gnorms
        for p, g, mi, vi, st in zip(params, grads, m, v, steps, strict=True):
            st += 1
            t = int(st)
            bc1 = 1.0 - self.b1**t
            bc2 = 1.0 - self.b2**t
            mi.lerp_(g, 1.0 - self.b1)
            vi.mul_(self.b2).addcmul_(g, g, value=1.0 - self.b2)
            denom = vi.sqrt().div_(math.sqrt(bc2)).add_(self.eps)
            p.addcdiv_(mi, denom, value=-self.lr / bc1)
        return gnorms

    def state_dict(self) -> dict:
        return {
            "steps": self.steps,
            "exp_avg": [[t.clone() for t in g] for g in self.exp_avg],
            "exp_avg_sq": [[t.clone() for t in g] for g in self.exp_avg_sq],
        }

    def load_state_dict(self, state: dict) -> None:
        for st, n in zip(self._steps, state["steps"], strict=True):
            st.fill_(int(n))
        for dst, src in ((self.exp_avg, state["exp_avg"]), (self.exp_avg_sq, state["exp_avg_sq"])):
            for dg, sg in zip(dst, src, strict=True):
                for d, s in zip(dg, sg, strict=True):
                    d.copy_(s)


def _views(flat: torch.Tensor, like: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """Views of consecutive slices of ``flat`` shaped as ``like``."""
    out, offset = [], 0
    for p in like:
        n = p.numel()
        out.append(flat[offset : offset + n].view_as(p))
        offset += n
    return out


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
