"""Every Zenoh key expression of the service, in one place: `ppor/<run>/v1/...`.

The `v1` segment is the wire-protocol generation: a future incompatible protocol gets new
keys, so old and new processes on one network never see each other's messages. Ids that
become key segments are checked here, because a `/` or `*` in an actor id would silently
widen or split a subscription.
"""

from __future__ import annotations

import re

PREFIX = "ppor"
PROTOCOL = "v1"
ROLES = ("actor", "replay", "learner")
ANY = "*"

ID_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}"
ID_RE = re.compile(ID_PATTERN)
SENDER_RE = re.compile(rf"{ID_PATTERN}(/{ID_PATTERN})?")


def check_id(value: str, what: str = "id", *, wildcard: bool = False) -> str:
    """Return `value` if it is a valid key segment (or `*` when `wildcard`), else ValueError."""
    if wildcard and value == ANY:
        return value
    if not isinstance(value, str) or not ID_RE.fullmatch(value):
        raise ValueError(
            f"{what} {value!r} must match {ID_PATTERN} (letters, digits, '_', '.', '-')"
        )
    return value


def root(run: str) -> str:
    """`ppor/<run>/v1`: the prefix of every key of one run."""
    return f"{PREFIX}/{check_id(run, 'run id')}/{PROTOCOL}"


def everything(run: str) -> str:
    """Every key of one run (a monitor's subscription)."""
    return f"{root(run)}/**"


def rollouts(run: str, actor_id: str = ANY) -> str:
    """Pub/sub: an actor's RolloutChunks (`*` = all actors, for the replay server)."""
    return f"{root(run)}/rollouts/{check_id(actor_id, 'actor id', wildcard=True)}"


def acks(run: str, actor_id: str = ANY) -> str:
    """Pub/sub: the replay server's RolloutAcks to one actor."""
    return f"{root(run)}/acks/{check_id(actor_id, 'actor id', wildcard=True)}"


def weights(run: str) -> str:
    """Pub/sub: each new Weights version, from the learner to the actors."""
    return f"{root(run)}/weights"


def weights_latest(run: str) -> str:
    """Queryable: the newest Weights, for an actor that joins (or restarts) mid-run."""
    return f"{root(run)}/weights/latest"


def batches(run: str) -> str:
    """Pub/sub: full OnPolicyBatches, from the replay server to the learner."""
    return f"{root(run)}/batches"


def batch_query(run: str) -> str:
    """Queryable: an OnPolicyBatch on request (lockstep learners, or one that restarts)."""
    return f"{root(run)}/batches/query"


def sample(run: str) -> str:
    """Queryable: SampleRequest -> SampleReply (importance-resampled minibatches)."""
    return f"{root(run)}/replay/sample"


def transitions(run: str) -> str:
    """Queryable: TransitionRequest -> TransitionReply (uniform draws, for SAC)."""
    return f"{root(run)}/replay/transitions"


def _role_pid(role: str, process_id: str) -> str:
    if role != ANY and role not in ROLES:
        raise ValueError(f"role {role!r} must be one of {ROLES} or '*'")
    return f"{role}/{check_id(process_id, 'process id', wildcard=True)}"


def stats(run: str, role: str = ANY, process_id: str = ANY) -> str:
    """Pub/sub: periodic Stats of one process (`*`s for the status console)."""
    return f"{root(run)}/stats/{_role_pid(role, process_id)}"


def control(run: str, role: str = ANY, process_id: str = ANY) -> str:
    """Pub/sub: Control commands; publish on `*` segments to reach every matching process."""
    return f"{root(run)}/control/{_role_pid(role, process_id)}"


def alive(run: str, role: str = ANY, process_id: str = ANY) -> str:
    """Liveliness token of one process; it vanishes when the process or its link dies."""
    return f"{root(run)}/alive/{_role_pid(role, process_id)}"


ALL_RUNS_ALIVE = f"{PREFIX}/*/{PROTOCOL}/alive/*/*"


def parse_alive(key: str) -> tuple[str, str, str]:
    """`ppor/<run>/v1/alive/<role>/<pid>` -> (run, role, pid); ValueError otherwise."""
    parts = key.split("/")
    if len(parts) != 6 or parts[0] != PREFIX or parts[2] != PROTOCOL or parts[3] != "alive":
        raise ValueError(f"not a liveliness key of this protocol: {key!r}")
    return parts[1], parts[4], parts[5]
