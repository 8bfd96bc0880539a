"""``ppor bench ess``: how the value sampler's ESS depends on the trajectory-ratio horizon.

The paper leaves the horizon of the trajectory ratio open. Longer horizons correct more of
the return's off-policyness but multiply more ratios, so the resampling distribution
concentrates on few rows (low ESS). This measures that trade-off on a real buffer from a
serial replay run's checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import typer

from ppor.bench.common import report
from ppor.errors import PporError
from ppor.learner.checkpoint import buffer_from_state, load_checkpoint
from ppor.learner.families import run_spec_from_dict
from ppor.policy.evaluation import evaluate_buffer
from ppor.replaymath.buffer import ReplayBuffer
from ppor.replaymath.recompute import recompute


def command(
    run: Path = typer.Option(..., help="a `ppor train --variant replay` run folder"),
    horizons: str = typer.Option("1,2,4,8,16,32,0", help="comma list; 0 = to the segment end"),
    clips: str = typer.Option("0,1,2", help="comma list of trajectory-ratio caps; 0 = none"),
    json_out: bool = typer.Option(False, "--json", help="one JSON line"),
) -> None:
    """ESS of the value (trajectory-ratio) and policy (ρ) samplers for several horizons."""
    st = load_checkpoint(run / "checkpoint.pt")
    spec = run_spec_from_dict(json.loads((run / "config.json").read_text()))
    if not st["buffer"]:
        raise PporError(f"{run} has an empty replay buffer (a ppo run?)")
    buf = ReplayBuffer(spec.config.buffer_size)
    buffer_from_state(buf, st["buffer"])
    flat = buf.flat()
    obs_dim, act_dim = flat.obs.shape[1], flat.actions.shape[1]
    agent = spec.config.build_agent(obs_dim, act_dim)
    agent.load_state_dict(st["agent"])
    logp, values, end_values = evaluate_buffer(agent, flat)
    rows, out = [], {"bench": "ess", "run": str(run), "size": len(buf), "horizons": {}}
    caps = [float(x) for x in clips.split(",") if x.strip()]
    for h in [int(x) for x in horizons.split(",") if x.strip()]:
        fracs = []
        for cap in caps:
            rc = dataclasses.replace(
                spec.config.recompute, traj_horizon=h or None, traj_clip=cap or None
            )
            res = recompute(flat, buf.ages(), logp, values, end_values, rc)
            fracs.append(res.value_sampler().stats.ess_fraction)
        out["horizons"][str(h)] = {f"cap_{c:g}": f for c, f in zip(caps, fracs, strict=True)}
        cells = "  ".join(
            f"{'cap ' + format(c, 'g') if c else 'no cap'}: {f:.3f}"
            for c, f in zip(caps, fracs, strict=True)
        )
        rows.append((f"value ESS, horizon {h or 'segment'}", cells))
    out["ess_frac_policy"] = res.policy_sampler().stats.ess_fraction
    rows.append(("policy ESS (by ρ)", f"{out['ess_frac_policy']:.3f}"))
    rho = np.exp(res.log_rho)
    out["rho_p50"], out["rho_p99"] = float(np.median(rho)), float(np.quantile(rho, 0.99))
    rows.append(("ρ median / p99", f"{out['rho_p50']:.3f} / {out['rho_p99']:.3f}"))
    report(f"ESS fraction, buffer of {len(buf)} ({buf.num_batches} batches)", rows, out, json_out)
