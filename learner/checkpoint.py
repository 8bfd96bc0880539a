"""Checkpoints: the agent (normaliser included), optimisers, replay buffer and counters.

Written with torch.save and read with ``weights_only=True``, so loading a checkpoint can
never run code; numpy arrays travel as tensors for that reason.
"""

from __future__ import annotations

import os
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppor.errors import PporError
from ppor.replaymath.buffer import Batch, ReplayBuffer


def buffer_to_state(buffer: ReplayBuffer) -> list[dict[str, torch.Tensor]]:
    return [
        {f.name: torch.from_numpy(np.ascontiguousarray(getattr(b, f.name))) for f in fields(Batch)}
        for b in buffer.batches()
    ]


def buffer_from_state(buffer: ReplayBuffer, state: list[dict[str, torch.Tensor]]) -> None:
    buffer.clear()
    for b in state:
        buffer.add(Batch(**{k: v.numpy() for k, v in b.items()}))


def _to_tensors(obj: Any) -> Any:
    """numpy → torch throughout a nested structure (for weights_only loading)."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj.copy())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: _to_tensors(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_tensors(v) for v in obj)
    return obj


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Atomic write: a crash mid-save leaves the previous checkpoint intact."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(_to_tensors(state), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, require: tuple[str, ...] = ("agent",)) -> dict[str, Any]:
    """The checkpoint's state; a missing, damaged or foreign file is one PporError line."""
    if not path.exists():
        raise PporError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # corrupt or foreign file
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        detail = detail.split(". ")[0].rstrip(".")[:100]  # torch's first sentence says it
        why = type(exc).__name__ + (f": {detail}" if detail else "")
        raise PporError(
            f"cannot read checkpoint {path}: damaged or not a ppor checkpoint ({why})"
        ) from None
    if not isinstance(state, dict) or any(k not in state for k in require):
        missing = [k for k in require if not isinstance(state, dict) or k not in state]
        raise PporError(f"{path} is not a ppor checkpoint (no {', '.join(missing)} entry)")
    return state


def load_agent_state(agent: torch.nn.Module, state: dict[str, Any], path: Path) -> None:
    """Load a checkpoint's agent, or say in one line why it does not fit this run."""
    try:
        agent.load_state_dict(state["agent"])
    except (RuntimeError, KeyError) as exc:
        first = str(exc).strip().splitlines()[0][:160]
        raise PporError(f"checkpoint {path} does not fit this run's networks: {first}") from None


def refuse_config_change(path: Path, saved: dict[str, Any], mine: dict[str, Any]) -> None:
    """PporError naming the first hyper-parameter this learner has other than the
    checkpoint's run: a run cannot change them halfway."""
    differ = [k for k in mine if k in saved and _plain(saved[k]) != _plain(mine[k])]
    if differ:
        k = differ[0]
        raise PporError(
            f"{path} was trained with {k}={saved[k]!r}, this learner has {mine[k]!r}; "
            "drop the flag to continue that run, or start a new one in another --run-dir"
        )


def _plain(v: Any) -> Any:
    """A config value as JSON would give it back (tuples are lists)."""
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v
