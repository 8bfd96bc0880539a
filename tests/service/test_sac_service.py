"""SAC as the service's learner: the three real processes on a loopback router, the actor
acting with SAC weights through its bus, and a killed learner that resumes."""

from __future__ import annotations

import time

import torch
from service_support import StatsWatch, learner_rows, plan

from ppor.learner.checkpoint import load_checkpoint
from ppor.policy.weights import architecture_of
from ppor.protocol import keys
from ppor.protocol.messages import Receiver, Weights
from ppor.service.run import Service

SMALL_SAC = ["--minibatch-size", "64", "--publish-every", "5"]


def test_killed_sac_learner_does_not_stall_the_actor_and_resumes_its_state(tmp_path) -> None:
    p = plan(
        tmp_path, variant="sac", clock="realtime", steps=10**6, batch_size=200,
        extra_learner=SMALL_SAC,
    )  # fmt: skip
    svc = Service(p, 200)
    watch = StatsWatch(svc)
    weights: list[Weights] = []
    wrx = Receiver(Weights, run=p.run)
    sub = svc.hub.subscribe(keys.weights(p.run), lambda k, b: weights.append(wrx.receive(b).msg))
    try:
        watch.wait(lambda: len(learner_rows(p.out)) >= 1, 120, "a first SAC progress row")
        watch.wait(lambda: watch.get("actor", "policy_version", 0) >= 2, 30, "new weights")
        # the actor acts with the SAC architecture, and the learner keeps the ratio
        assert architecture_of(weights[-1]).family == "sac"
        assert watch.get("learner", "update_to_data") > 0.9
        svc.kill("learner")
        saved = load_checkpoint(p.out / "learner.pt")
        time.sleep(1.5)
        version, steps = watch.get("actor", "policy_version"), watch.get("actor", "steps")
        # 7 s hold at most one reset (2.5 s: stop wait and the 2 s movej, no steps), so at
        # 25 Hz at least 4.5 s of stepping, 112 steps, with the weights it had
        time.sleep(7.0)
        assert watch.get("actor", "steps") > steps + 50
        assert watch.get("actor", "policy_version") == version
        assert svc.procs["actor"].poll() is None
        n_before = len(weights)
        svc.start("learner")  # resumes from learner.pt
        watch.wait(lambda: len(weights) > n_before, 90, "the resumed learner's weights")
        # its first weights are the checkpoint's actor, bit for bit, at the saved version
        first = weights[n_before]
        assert first.version == int(saved["version"])
        for name, arr in first.params.items():
            assert torch.equal(torch.tensor(arr), saved["agent"][name])
        # then numbered past every version the killed learner can have sent: the actor
        # takes them at once
        watch.wait(lambda: watch.get("actor", "policy_version", 0) > version, 30, "adoption")
        rows_then = len(learner_rows(p.out))
        watch.wait(lambda: len(learner_rows(p.out)) > rows_then, 120, "a resumed row")
        resumed = load_checkpoint(p.out / "learner.pt")
        # the optimisers, targets and temperature went on from the saved ones: Adam's step
        # count continues, and the saved updates plus the new ones make the run's total
        done = int(resumed["updater"]["updates"]) - int(saved["updater"]["updates"])
        assert done > 0
        for opt in ("critic_opt", "actor_opt", "alpha_opt"):
            steps_then, steps_now = (int(c["updater"][opt]["steps"]) for c in (saved, resumed))
            assert steps_now == steps_then + done
        assert not torch.equal(resumed["agent"]["log_alpha"], saved["agent"]["log_alpha"])
        assert "resumed at" in (p.out / "learner.log").read_text()
    finally:
        sub.close()
        watch.close()
        codes = svc.stop_all()
    assert codes == {"actor": 0, "learner": 0, "replay": 0}
