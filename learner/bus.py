"""What every learner process (each family's) shares: its run folder, progress log and bus.

Contract: a learner is one ``learner`` node with its Stats; it answers ``weights/latest``
with the newest weights it published (an actor that joins or restarts asks there), takes
Control ``stop`` (and ``checkpoint``, which calls its ``save``) on its control key, refusing
a replayed command, and reports its refusals by reason. ``close`` releases all of that; the
checkpoint is the subclass's (its last one is on disk already).

Start-up order, fixed here for every family: the subclass makes its networks, counters and
receivers (everything its ``_stats`` reads), then calls ``LearnerBus.__init__``, which
resumes from the run folder's checkpoint (``_resume``) or refuses to overwrite one, writes
``config.json``, opens ``progress.csv``, and only then joins the bus, whose Stats thread
calls ``_stats`` from that moment on; the subclass then publishes its first weights.
"""

from __future__ import annotations

import json
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ppor.errors import PporError
from ppor.learner.progress import ProgressLog
from ppor.protocol import keys
from ppor.protocol.messages import (
    CONTROL_REPLAY_WINDOW,
    Control,
    Message,
    Receiver,
    refusal_counts,
)
from ppor.protocol.node import Node
from ppor.protocol.transport import Declaration, Transport

CHECKPOINT = "learner.pt"  # in the run folder, for every family


@dataclass(frozen=True)
class LearnerSetup:
    """What ``ppor learner`` gives any family's learner process (``learner.families``)."""

    cfg: Any  # the family's config
    obs_dim: int
    act_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    total_steps: int
    seed: int
    run_dir: Path
    env: str = ""  # for config.json: what `ppor eval` rebuilds the env from
    preset: str = ""
    max_policy_lag: int | None = None  # PPO's
    publish_every: int | None = None  # SAC's


class LearnerBus(ABC):
    """The base of a learner process; see the module docstring for the order it starts in."""

    CHECKPOINT = CHECKPOINT
    state: str  # what it is doing now ("done" or "stopped" at a clean end), for Stats

    def __init__(
        self,
        transport: Transport,
        run: str,
        run_dir: Path,
        config: dict[str, Any],
        resume: bool,
        process_id: str,
        progress_fields: list[str],
    ) -> None:
        self.t = transport
        self.run = run
        self._t0 = time.monotonic()
        self.wall_offset = 0.0  # wall time of earlier sessions of this run
        self._stop = threading.Event()
        self.control_rx = Receiver(
            Control, run=run, name="control", replay_window=CONTROL_REPLAY_WINDOW
        )
        run_dir = Path(run_dir)
        self.resumed = self._open_run_folder(run_dir, config, resume)
        self.progress = ProgressLog(run_dir, append=self.resumed, extra_fields=progress_fields)
        self._weights_payload = b""
        self.node = Node(transport, run, "learner", process_id, self._stats)
        self._decls: list[Declaration] = [
            transport.queryable(keys.weights_latest(run), lambda _p: self._weights_payload),
            transport.subscribe(keys.control(run, "learner"), self._on_control),
        ]

    def _open_run_folder(self, run_dir: Path, config: dict[str, Any], resume: bool) -> bool:
        """Resume from the folder's checkpoint (with ``resume``) or refuse to overwrite one,
        and write ``config.json``; whether it resumed."""
        self.ckpt = run_dir / self.CHECKPOINT
        resumed = resume and self.ckpt.exists()
        if resumed:
            self._resume()
        elif self.ckpt.exists():
            raise PporError(f"{run_dir} already holds a learner checkpoint; pass --resume")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        return resumed

    @abstractmethod
    def _resume(self) -> None:
        """Load the checkpoint ``self.ckpt`` (its ``wall_s`` into ``wall_offset``)."""

    @abstractmethod
    def _stats(self) -> tuple[int, dict]:
        """(weights version, Stats values); called from the Stats thread."""

    @abstractmethod
    def save(self) -> None:
        """Write the checkpoint."""

    @abstractmethod
    def run_forever(self) -> None:
        """Learn until the run's transitions are learnt from, or a stop arrives."""

    def publish_payload(self, payload: bytes) -> None:
        """Publish encoded weights, and answer ``weights/latest`` with them from now on."""
        self._weights_payload = payload
        self.t.publish(keys.weights(self.run), payload, block=True)

    def query(self, key: str, msg: Message, timeout: float) -> bytes | None:
        """One query round trip on the bus, stamped by this learner's node."""
        return self.t.get(key, self.node.encoder.encode(msg), timeout)

    def refusals(self, **receivers: Receiver[Any]) -> dict[str, int]:
        """``refused.<what>.<reason>`` of these receivers and of the control key's."""
        return refusal_counts({**receivers, "control": self.control_rx})

    def wall_s(self) -> float:
        """Wall time of this run over all of the learner's sessions."""
        return self.wall_offset + time.monotonic() - self._t0

    def _on_control(self, key: str, payload: bytes) -> None:
        got = self.control_rx.receive(payload, key)
        if got is None:
            return
        if got.msg.command == "stop":
            self._stop.set()
        elif got.msg.command == "checkpoint":
            self.save()

    def stop(self) -> None:
        self._stop.set()

    def stopping(self) -> bool:
        """Whether a stop was asked for (by Control or a signal)."""
        return self._stop.is_set()

    def close(self) -> None:
        """Release the bus; the learner's last checkpoint is already on disk."""
        for d in self._decls:
            d.close()
        self.progress.close()
        self.node.publish_stats()
        self.node.close()
