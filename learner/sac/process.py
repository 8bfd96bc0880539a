"""``ppor learner --variant sac``: SAC as the learner process of the service.

Contract: the learner paces itself by the transitions the replay server has stored (its
``added`` count), not by batches: it runs gradient steps until ``updates`` equals the
update-to-data ratio times the transitions stored beyond ``learning_starts`` (SB3's
schedule, counted against the server's FIFO), at most ``publish_every`` steps per round
trip, and publishes the actor's weights after every ``publish_every``-th step. A sample
request never waits for ingest (the server's FIFO lock is held only for the copy), and the
actors never wait for the learner: when it falls behind, the ratio sags, and the stats say
by how much (``update_to_data``).

Every ``batch_size`` transitions it writes one progress row and a checkpoint (networks,
target critics, temperature, the three optimisers' moments, its RNGs and counters; the rows
stay in the server's durable log), and it checkpoints again when it stops. A killed learner
resumes from its last checkpoint, numbers its weights past any version it may have sent
before it died, and catches up on the transitions stored meanwhile.

The server's actions are the actors', in the env's units; the learner maps them back into
the squashed space with the same Box its weights carry (``ActionScale``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppor.errors import PporError
from ppor.learner.bus import LearnerBus
from ppor.learner.checkpoint import (
    load_agent_state,
    load_checkpoint,
    refuse_config_change,
    save_checkpoint,
)
from ppor.learner.sac.presets import SACConfig
from ppor.learner.sac.trainer import SAC_FIELDS
from ppor.learner.sac.updater import SACUpdater
from ppor.policy.sac_networks import ActionScale
from ppor.policy.weights import sac_to_weights
from ppor.protocol import keys
from ppor.protocol.messages import (
    Receiver,
    TransitionReply,
    TransitionRequest,
    new_request_id,
)
from ppor.protocol.transport import Transport
from ppor.replaymath.uniform import TransitionBatch

log = logging.getLogger("ppor.learner")

SERVICE_SAC_FIELDS = [*SAC_FIELDS, "version", "update_to_data", "sample_wait_s"]


@dataclass(frozen=True)
class SACLearnerSpec:
    cfg: SACConfig
    obs_dim: int
    act_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    total_steps: int
    seed: int
    run_dir: Path
    publish_every: int = 10  # gradient steps between weights (and per round trip)
    env: str = ""
    preset: str = ""

    def to_dict(self, run: str) -> dict[str, Any]:
        """``config.json`` of a service run folder (``ppor train``'s keys where they apply)."""
        return {
            "kind": "service", "run": run, "env": self.env, "total_steps": self.total_steps,
            "seed": self.seed, "preset": self.preset, "publish_every": self.publish_every,
            "obs_dim": self.obs_dim, "act_dim": self.act_dim, "config": self.cfg.to_dict(),
        }  # fmt: skip


def updates_due(cfg: SACConfig, stored: int) -> int:
    """Gradient steps SB3's schedule has made once ``stored`` transitions were collected:
    ``gradient_steps`` after each ``train_freq``-th transition beyond ``learning_starts``."""
    if stored <= cfg.learning_starts:
        return 0
    first = cfg.learning_starts + 1  # SB3 trains once more than learning_starts are stored
    rounds = stored // cfg.train_freq - (first - 1) // cfg.train_freq
    return max(0, rounds) * cfg.gradient_steps


class SACLearnerProcess(LearnerBus):
    def __init__(
        self,
        transport: Transport,
        run: str,
        spec: SACLearnerSpec,
        resume: bool = False,
        process_id: str = "learner",
    ) -> None:
        self.spec = spec
        self.cfg = spec.cfg.validate()
        if spec.publish_every < 1:
            raise PporError("--publish-every must be >= 1")
        torch.manual_seed(spec.seed)
        self.agent = self.cfg.build_agent(spec.obs_dim, spec.act_dim)
        self.updater = SACUpdater(self.agent, self.cfg, spec.seed)
        self.scale = ActionScale(np.array(spec.action_low), np.array(spec.action_high))
        self.rng = np.random.default_rng(spec.seed + 1)
        self.version = 0
        self.iteration = 0
        self.steps = 0  # transitions stored at the last progress row
        self.stored = 0  # the server's newest count
        self.episodes = 0
        self.return_mean = float("nan")
        self.state = "starting"
        self.wait_s = 0.0
        self.last_stats: dict[str, float] = {}
        self.rx = Receiver(TransitionReply, run=run, name="transition reply")
        super().__init__(
            transport, run, spec.run_dir, spec.to_dict(run), resume, process_id, SERVICE_SAC_FIELDS
        )
        self._renumber = self.resumed  # the first weights after a resume skip versions
        self.publish_weights()

    # -- weights and checkpoints --------------------------------------------------------------
    def publish_weights(self) -> None:
        w = sac_to_weights(
            self.agent,
            self.scale.low,
            self.scale.high,
            self.version,
            iteration=self.iteration,
            updates=self.updater.updates,
        )
        self.publish_payload(self.node.encoder.encode(w))

    def _resume(self) -> None:
        st = load_checkpoint(self.ckpt, require=("agent", "updater"))
        refuse_config_change(self.ckpt, st.get("config", {}), self.cfg.to_dict())
        load_agent_state(self.agent, st, self.ckpt)
        self.updater.load_state_dict(st["updater"])
        self.rng.bit_generator.state = st["rng"]
        self.version, self.iteration = int(st["version"]), int(st["iteration"])
        self.steps = int(st["steps"])
        self.wall_offset = float(st.get("wall_s", 0.0))
        log.info(
            "resumed at %d updates (weights v%d, %d transitions)",
            self.updater.updates,
            self.version,
            self.steps,
        )

    def save(self) -> None:
        save_checkpoint(
            self.ckpt,
            {
                "agent": self.agent.state_dict(),
                "updater": self.updater.state_dict(),
                "rng": self.rng.bit_generator.state,
                "version": self.version,
                "iteration": self.iteration,
                "steps": self.steps,
                "wall_s": self.wall_s(),
                "config": self.cfg.to_dict(),
            },
        )

    # -- the server's FIFO --------------------------------------------------------------------
    def ask(self, rows: int, timeout: float = 5.0) -> TransitionReply | None:
        """One round trip: ``rows`` uniform draws (0: only the counts), or None (no answer)."""
        seed = int(self.rng.integers(2**31)) if rows else None
        req = TransitionRequest(request_id=new_request_id(), batch_size=rows, seed=seed)
        raw = self.query(keys.transitions(self.run), req, timeout)
        got = None if raw is None else self.rx.receive(raw)
        if got is None:
            return None
        r = got.msg
        self.stored = r.added
        self.episodes = r.episodes
        self.return_mean = float("nan") if r.return_mean_100 is None else r.return_mean_100
        return r

    def _minibatches(self, r: TransitionReply, n: int) -> list[TransitionBatch]:
        m = self.cfg.minibatch_size
        # one copy of the decoded (read-only) rows, which torch then shares
        obs, next_obs, reward = np.array(r.obs), np.array(r.next_obs), np.array(r.reward)
        actions = self.scale.from_env(np.asarray(r.action))
        term = np.asarray(r.terminated, np.float32)
        return [
            TransitionBatch(
                obs[i : i + m],
                next_obs[i : i + m],
                actions[i : i + m],
                reward[i : i + m],
                term[i : i + m],
            )
            for i in range(0, n * m, m)
        ]

    # -- loop ---------------------------------------------------------------------------------
    def step(self) -> bool:
        """Catch up by at most ``publish_every`` gradient steps; False when none were due."""
        r = self.ask(0, timeout=2.0)
        if r is None or r.error is not None:
            self.state = "waiting for the replay server"
            return False
        due = updates_due(self.cfg, min(r.added, self.spec.total_steps))
        n = min(self.spec.publish_every, due - self.updater.updates)
        if n <= 0:
            self.state = "waiting for transitions"
            self._maybe_log()
            return False
        if self._renumber:
            self._skip_versions(due)
        # up to the next multiple of publish_every: the weights go out every K steps
        n = min(n, self.spec.publish_every - self.updater.updates % self.spec.publish_every)
        self.state = "updating"
        t0 = time.monotonic()
        r = self.ask(n * self.cfg.minibatch_size)
        self.wait_s += time.monotonic() - t0
        if r is None or r.error is not None or len(r) < n * self.cfg.minibatch_size:
            return False
        for batch in self._minibatches(r, n):
            self.updater.update(batch)
        if self.updater.updates % self.spec.publish_every == 0:
            self.version += 1
            self.publish_weights()
        self._maybe_log()
        return True

    def _skip_versions(self, due: int) -> None:
        """After a resume: the killed learner may have published versions past the
        checkpoint's, one per ``publish_every`` steps at most, and never more steps than were
        due; number on from above all of them, so actors take the resumed weights at once."""
        self._renumber = False
        behind = max(0, due - self.updater.updates)
        self.version += behind // self.spec.publish_every + 1
        self.publish_weights()
        log.info("resumed weights go out as v%d (%d steps to catch up)", self.version, behind)

    def _maybe_log(self) -> None:
        """A checkpoint and a progress row for each ``batch_size`` transitions now covered
        by the updates they were due. The checkpoint goes first (as in the PPO learner), so
        a row on disk always has its checkpoint: a reader who sees the row reads the state
        it reports, and a learner killed between the two resumes without a duplicate row."""
        b = self.cfg.batch_size
        while True:
            nxt = (self.iteration + 1) * b
            if nxt > self.spec.total_steps:
                nxt = self.spec.total_steps
                if self.steps >= nxt:
                    return
            if self.stored < nxt or self.updater.updates < updates_due(self.cfg, nxt):
                return
            self.iteration += 1
            self._write_row(nxt)

    def _write_row(self, steps: int) -> None:
        now = self.wall_s()
        dt = now - self.last_stats.get("wall_s", self.wall_offset)
        stats = self.updater.take_stats()
        stats.update(
            iteration=self.iteration, steps=steps, episodes=self.episodes,
            mean_return_100=self.return_mean, lr=self.cfg.lr,
            updates=float(self.updater.updates), replay_size=float(self.stored),
            version=self.version, update_to_data=self.update_to_data(),
            sample_wait_s=self.wait_s, iteration_s=dt,
            steps_per_s=(steps - self.steps) / max(dt, 1e-9), wall_s=now,
        )  # fmt: skip
        self.steps = steps
        self.save()
        self.progress.write(stats)
        self.last_stats = stats
        self.node.publish_stats()
        log.info(
            "iteration %d: %d transitions, %d updates, alpha %.4f, return %.1f",
            self.iteration,
            steps,
            self.updater.updates,
            stats["alpha"],
            self.return_mean,
        )

    def update_to_data(self) -> float:
        """Gradient steps per transition stored beyond ``learning_starts`` (the target is
        ``gradient_steps / train_freq``)."""
        data = min(self.stored, self.spec.total_steps) - self.cfg.learning_starts
        return self.updater.updates / data if data > 0 else float("nan")

    @property
    def done(self) -> bool:
        return self.steps >= self.spec.total_steps

    def run_forever(self) -> None:
        """Learn until ``total_steps`` transitions are learnt from, or a stop arrives."""
        while not self._stop.is_set() and not self.done:
            if not self.step():
                self._stop.wait(0.01)
        self.state = "done" if self.done else "stopped"
        self.save()

    def _stats(self) -> tuple[int, dict]:
        elapsed = max(1e-9, time.monotonic() - self._t0)
        values = {
            "state": self.state,
            "iteration": self.iteration,
            "steps": self.stored,
            "weights_version": self.version,
            "updates": self.updater.updates,
            "updates_per_s": self.updater.updates / elapsed,
            "update_to_data": self.update_to_data(),
            "sample_wait_s": self.wait_s,
            **{
                k: v
                for k, v in self.last_stats.items()
                if k in ("alpha", "q_mean", "value_loss", "policy_loss", "entropy")
            },
            **self.refusals(transitions=self.rx),
        }
        return self.version, values
