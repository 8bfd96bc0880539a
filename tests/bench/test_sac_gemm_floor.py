"""bench learner --variant sac: its matrix-product floor is the step's own products."""

from __future__ import annotations

import numpy as np
from torch.profiler import ProfilerActivity, profile

from ppor.bench.learner import SAC_ACT, SAC_OBS, _sac_transitions, gemm_floor, sac_gemms
from ppor.learner.sac.presets import SACConfig
from ppor.learner.sac.updater import SACLearner

MATMULS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"}


def _matmul_flops(fn) -> int:  # type: ignore[no-untyped-def]
    with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        fn()
    return sum(e.flops for e in prof.key_averages() if e.key in MATMULS and e.flops)


def test_the_floor_does_the_matrix_products_of_one_real_sac_step() -> None:
    cfg = SACConfig()
    ours = SACLearner(cfg.build_agent(SAC_OBS, SAC_ACT), cfg, seed=0)
    ours.replay.add(**_sac_transitions(1000, np.random.default_rng(0)))
    ours.train(2)  # past the first calls' set-up
    step = _matmul_flops(lambda: ours.train(1))
    gemms = sac_gemms(SAC_OBS, SAC_ACT, cfg.minibatch_size, tuple(cfg.hidden))
    listed = 2 * sum(m * k * n for m, k, n in gemms)
    # the listed products are the step's to within the outer products done as multiplies
    assert abs(listed - step) <= 0.01 * step, (listed, step)
    assert abs(_matmul_flops(gemm_floor(gemms)) - listed) <= 0.001 * listed
    # the tolerance tells a missing part: the policy loss's way back through both critics
    batch, sizes = cfg.minibatch_size, [SAC_OBS + SAC_ACT, *cfg.hidden, 1]
    back = 2 * 2 * sum(batch * b * a for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    assert abs(listed - back - step) > 0.05 * step
