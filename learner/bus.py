"""What both learner processes (PPO's and SAC's) are on the bus, in one place.

Contract: a learner is one ``learner`` node with its Stats; it answers ``weights/latest``
with the newest weights it published (an actor that joins or restarts asks there), takes
Control ``stop`` (and ``checkpoint``, which calls its ``save``) on its control key, refusing
a replayed command, and reports its refusals by reason. ``close`` releases all of that; the
checkpoint is the subclass's (its last one is on disk already).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

from ppor.errors import PporError
from ppor.protocol import keys
from ppor.protocol.messages import CONTROL_REPLAY_WINDOW, Control, Receiver, refusal_counts
from ppor.protocol.node import Node
from ppor.protocol.transport import Declaration, Transport


class LearnerBus:
    """Mixed into a learner process; ``open_bus`` comes after its receivers are made."""

    _stop: threading.Event
    _t0: float
    wall_offset: float
    node: Node
    progress: Any

    def open_bus(self, transport: Transport, run: str, process_id: str) -> None:
        self.node = Node(transport, run, "learner", process_id, self._stats)
        self.control_rx = Receiver(
            Control, run=run, name="control", replay_window=CONTROL_REPLAY_WINDOW
        )
        self._weights_payload = b""
        self._decls: list[Declaration] = [
            transport.queryable(keys.weights_latest(run), lambda _p: self._weights_payload),
            transport.subscribe(keys.control(run, "learner"), self._on_control),
        ]

    CHECKPOINT = "learner.pt"

    def open_run_folder(self, run_dir: Path, config: dict[str, Any], resume: bool) -> bool:
        """Resume from the folder's checkpoint (with ``resume``) or refuse to overwrite one,
        and write ``config.json``; whether it resumed."""
        self.ckpt = Path(run_dir) / self.CHECKPOINT
        resumed = resume and self.ckpt.exists()
        if resumed:
            self._resume()
        elif self.ckpt.exists():
            raise PporError(f"{run_dir} already holds a learner checkpoint; pass --resume")
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        (Path(run_dir) / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        return resumed

    def _resume(self) -> None:
        raise NotImplementedError

    def _stats(self) -> tuple[int, dict]:
        raise NotImplementedError

    def save(self) -> None:
        raise NotImplementedError

    def refusals(self, **receivers: Receiver[Any] | None) -> dict[str, int]:
        """``refused.<what>.<reason>`` of these receivers and of the control key's (those
        made yet: the node may report before the subclass's ``__init__`` is done)."""
        made = {**receivers, "control": getattr(self, "control_rx", None)}
        return refusal_counts({k: rx for k, rx in made.items() if rx is not None})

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

    def close(self) -> None:
        """Release the bus; the learner's last checkpoint is already on disk."""
        for d in self._decls:
            d.close()
        self.progress.close()
        self.node.publish_stats()
        self.node.close()
