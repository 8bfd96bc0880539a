"""`ppor status`: a live console of one run, from any process on the Zenoh network.

`StatusBoard` holds what is known about each process (its last Stats, whether its
liveliness token is there, when it last reported), fed by decoded Stats and token events
from any thread. `snapshot()` freezes it into plain rows, and `render(snapshot)` (a pure
function) turns those into rich tables, so both are testable without a terminal or a
network. `attach(transport, run)` wires a board to a transport.

A process is DEAD (red) when its token went away, SILENT (yellow) when it has sent no Stats
for `silent_after` seconds, LIVE otherwise. Each actor's row shows its weights lag (the
newest learner's weights version minus the version it acts with); with several actors a
fleet row closes their table (`fleet_totals`).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from ppor.protocol import keys
from ppor.protocol.messages import Received, Receiver, Scalar, Stats
from ppor.protocol.transport import Declaration, Transport

LIVE, SILENT, DEAD = "LIVE", "SILENT", "DEAD"
PIPE_WIDTH = 240  # columns of a snapshot printed into a file or a pipe
STATE_STYLE = {LIVE: "bold green", SILENT: "bold yellow", DEAD: "bold red"}
ROLE_ORDER = {"actor": 0, "replay": 1, "learner": 2}

# (stat key, column header) per role; anything else a process sends goes to "details"
COLUMNS: dict[str, tuple[tuple[str, str], ...]] = {
    "actor": (
        ("steps", "steps"),
        ("episodes", "episodes"),
        ("return_mean_100", "return (100)"),
        ("success_mean_100", "success"),
        ("cycle_p99_ms", "cycle p99 ms"),
        ("jitter_p99_ms", "jitter p99 ms"),
        ("overruns", "overruns"),
        ("policy_version", "policy v"),
        ("weights_lag", "lag v"),
        ("weights_latency_p99_ms", "w-latency p99 ms"),
        ("unacked", "unacked"),
        ("idle_fraction", "idle"),
    ),
    "replay": (
        ("size", "size"),
        ("batches", "batches"),
        ("recompute_ms", "recompute ms"),
        ("ess_frac_policy", "ESS policy"),
        ("ess_frac_value", "ESS value"),
        ("chunks_accepted", "chunks"),
        ("chunks_duplicate", "duplicates"),
        ("refused", "refused"),
        ("buffer_version", "buffer v"),
    ),
    "learner": (
        ("state", "state"),
        ("iteration", "iteration"),
        ("policy_loss", "policy loss"),
        ("value_loss", "value loss"),
        ("approx_kl", "KL"),
        ("clip_fraction", "clip frac"),
        ("updates_per_s", "updates/s"),
        ("explained_variance", "expl. var"),
        # sac's (a column shows only when a process sends it)
        ("updates", "updates"),
        ("update_to_data", "UTD"),
        ("alpha", "alpha"),
        ("q_mean", "Q mean"),
    ),
}
# what the actor also sends but the console does not need to spell out
QUIET: dict[str, frozenset[str]] = {
    "actor": frozenset(
        {
            "cycles",
            "chunks",
            "held",
            "swaps",
            "dt_ms",
            "cycle_mean_ms",
            "cycle_max_ms",
            "jitter_p50_ms",
            "jitter_max_ms",
            "act_p99_ms",
            "return_last",
            "policy_iteration",
            "weights_latency_p50_ms",
            "weights_latency_max_ms",
            "weights_wait_s",
            "lockstep_wait_s",
            "backpressure_wait_s",
            "pause_wait_s",
            "wall_s",
            "outbox_len",
            "sent",
            "acked",
            "acked_rows",
            "outbox_full",
            "encode_errors",
            "weights_received",
            "weights_stale",
            "weights_unfit",
            "uptime_s",
            "robot",
            "env",
            "resent",
            "refused",
            # the actor's bus and shared-memory bookkeeping (ppor bench service reports it)
            "bus_pid",
            "ring_chunks",
            "ring_rows_waiting",
            "rows_written",
            "row_write_p50_us",
            "row_write_p99_us",
            "row_write_max_us",
            "weights_copies",
            "weights_copy_mean_ms",
            "weights_copy_max_ms",
            "weights_copy_last_ms",
            "weights_generation",
            "weights_build_ms",
            "weights_arrival_latency_p50_ms",
            "weights_arrival_latency_p99_ms",
            "weights_arrival_latency_max_ms",
            "stats_thread_ms_max",
            "stats_thread_ms_mean",
            "gc_collections",
            "gc_pause_max_ms",
        }
    ),  # fmt: skip
}
DETAILS_MAX = 8
# The actors table's fleet row: how each column adds up over the actors.
FLEET_TOTALS: dict[str, str] = {
    "steps": "sum",
    "episodes": "sum",
    "unacked": "sum",
    "overruns": "sum",
    "return_mean_100": "mean",
    "success_mean_100": "mean",
    "weights_lag": "max",
    "cycle_p99_ms": "max",
    "jitter_p99_ms": "max",
}


@dataclass
class _Proc:
    role: str
    pid: str
    first_seen: float
    weights_version: int = -1
    values: dict[str, Scalar] = field(default_factory=dict)
    last_stats: float | None = None
    token: bool | None = None  # None: no liveliness news about it yet
    stats_count: int = 0


@dataclass(frozen=True)
class ProcessRow:
    """One process as the console shows it."""

    role: str
    pid: str
    state: str
    weights_version: int
    age_s: float | None  # since its last Stats (None: never)
    values: dict[str, Scalar]
    token: bool | None


@dataclass(frozen=True)
class Snapshot:
    """The board at one moment: what `render` draws."""

    run: str
    rows: tuple[ProcessRow, ...]
    refused: int = 0
    note: str = ""

    def row(self, role: str, pid: str) -> ProcessRow | None:
        return next((r for r in self.rows if r.role == role and r.pid == pid), None)


class StatusBoard:
    """Everything known about a run's processes; feed it from any thread."""

    def __init__(
        self,
        run: str,
        *,
        silent_after: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.run = run
        self.silent_after = silent_after
        self.clock = clock
        self.receiver: Receiver[Stats] = Receiver(Stats, run=run, name="stats")
        self.note = ""
        self.declarations: list[Declaration] = []  # what `attach` subscribed for it
        self._procs: dict[tuple[str, str], _Proc] = {}
        self._lock = threading.Lock()

    def _proc(self, role: str, pid: str, now: float) -> _Proc:
        p = self._procs.get((role, pid))
        if p is None:
            p = self._procs[(role, pid)] = _Proc(role, pid, now)
        return p

    def on_stats(self, got: Received[Stats], now: float | None = None) -> None:
        """A decoded Stats message."""
        now = self.clock() if now is None else now
        m = got.msg
        with self._lock:
            p = self._proc(m.role, m.process_id, now)
            p.weights_version = m.weights_version
            p.values = dict(m.values)
            p.last_stats = now
            p.stats_count += 1

    def on_stats_payload(self, key: str, payload: bytes) -> None:
        """Transport callback: decode (refusals are counted) and record."""
        got = self.receiver.receive(payload, key)
        if got is not None:
            self.on_stats(got)

    def on_token(self, key: str, alive: bool, now: float | None = None) -> None:
        """A liveliness token of this run appeared (alive) or went away."""
        try:
            run, role, pid = keys.parse_alive(key)
        except ValueError:
            return
        if run != self.run:
            return
        now = self.clock() if now is None else now
        with self._lock:
            self._proc(role, pid, now).token = alive

    def state_of(self, p: _Proc, now: float) -> str:
        if p.token is False:
            return DEAD
        since = p.last_stats if p.last_stats is not None else p.first_seen
        return SILENT if now - since > self.silent_after else LIVE

    def snapshot(self, now: float | None = None) -> Snapshot:
        """Frozen rows, ordered actor, replay, learner, then by id."""
        now = self.clock() if now is None else now
        with self._lock:
            rows = [
                ProcessRow(
                    role=p.role,
                    pid=p.pid,
                    state=self.state_of(p, now),
                    weights_version=p.weights_version,
                    age_s=None if p.last_stats is None else now - p.last_stats,
                    values=dict(p.values),
                    token=p.token,
                )
                for p in self._procs.values()
            ]
        rows.sort(key=lambda r: (ROLE_ORDER.get(r.role, 9), r.role, r.pid))
        refused = self.receiver.counts()["refused"]
        return Snapshot(self.run, tuple(rows), refused, self.note)


def attach(transport: Transport, run: str, *, silent_after: float = 5.0) -> StatusBoard:
    """A board fed by `transport`: every Stats of `run`, and its liveliness tokens."""
    board = StatusBoard(run, silent_after=silent_after)
    board.declarations = [
        transport.subscribe(keys.stats(run), board.on_stats_payload),
        transport.watch_tokens(keys.alive(run), board.on_token, history=True),
    ]
    return board


# --------------------------------------------------------------------------------------
# rendering


def fmt(v: Scalar | None) -> str:
    """Short text of one stat value."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != 0.0 and (abs(v) >= 1e5 or abs(v) < 1e-3):
            return f"{v:.2e}"
        return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def _details(row: ProcessRow, shown: set[str]) -> str:
    """What a process reports beyond its columns, the non-zero values only: a counter at
    zero says nothing an operator must act on (``--json``/Stats keep every value)."""
    quiet = QUIET.get(row.role, frozenset())
    extra = [
        (k, v)
        for k, v in sorted(row.values.items())
        if k not in shown and k not in quiet and not k.startswith("refused.") and v not in (0, "")
    ]
    text = " ".join(f"{k}={fmt(v)}" for k, v in extra[:DETAILS_MAX])
    if len(extra) > DETAILS_MAX:
        text += f" (+{len(extra) - DETAILS_MAX})"
    # every refusal by what was refused and why, first: an operator must see them
    refused = [
        f"{k[len('refused.') :]}={fmt(v)}"
        for k, v in sorted(row.values.items())
        if k.startswith("refused.") and v
    ]
    if refused:
        text = ("refused " + " ".join(refused) + (" | " + text if text else "")).strip()
    return text


def learner_version(rows: tuple[ProcessRow, ...] | list[ProcessRow]) -> int | None:
    """The newest weights version any learner of the run reported (None: none yet)."""
    versions = [r.weights_version for r in rows if r.role == "learner" and r.weights_version >= 0]
    return max(versions) if versions else None


def with_weights_lag(row: ProcessRow, learner_v: int | None) -> ProcessRow:
    """An actor row with ``weights_lag``: the learner's weights version minus the version
    the actor acts with, in versions (unknown until both are known)."""
    acting = row.values.get("policy_version", row.weights_version)
    if learner_v is None or not isinstance(acting, int) or acting < 0:
        return row
    return replace(row, values={**row.values, "weights_lag": max(0, learner_v - acting)})


def fleet_totals(rows: list[ProcessRow]) -> dict[str, Scalar]:
    """The fleet row of the actors table (``FLEET_TOTALS``), over every actor reported,
    dead ones included: their steps were made. A column no actor reports stays out."""
    out: dict[str, Scalar] = {}
    for key, how in FLEET_TOTALS.items():
        vals = [
            v
            for r in rows
            if isinstance(v := r.values.get(key), (int, float)) and not isinstance(v, bool)
        ]
        vals = [v for v in vals if v == v]  # NaN: nothing measured yet
        if not vals:
            continue
        if how == "sum":
            out[key] = sum(vals)
        elif how == "max":
            out[key] = max(vals)
        else:
            out[key] = float(sum(vals)) / len(vals)
    return out


def _role_table(role: str, rows: list[ProcessRow]) -> Table:
    cols = COLUMNS.get(role, ())
    present = {k for r in rows for k in r.values}
    cols = tuple((k, h) for k, h in cols if k in present or k in ("steps", "iteration", "size"))
    table = Table(title=f"{role} ({len(rows)})", title_justify="left", expand=False)
    table.add_column("id", style="bold")
    table.add_column("state")
    table.add_column("weights v", justify="right")
    table.add_column("last stats", justify="right")
    for _, header in cols:
        table.add_column(header, justify="right")
    table.add_column("details", overflow="fold", max_width=60)
    shown = {k for k, _ in cols}
    for r in rows:
        age = "never" if r.age_s is None else f"{r.age_s:.1f} s ago"
        table.add_row(
            r.pid,
            Text(r.state, style=STATE_STYLE[r.state]),
            "-" if r.weights_version < 0 else str(r.weights_version),
            age,
            *(fmt(r.values.get(k)) for k, _ in cols),
            _details(r, shown),
        )
    if role == "actor" and len(rows) > 1:
        totals = fleet_totals(rows)
        live = sum(r.state == LIVE for r in rows)
        table.add_section()
        table.add_row(
            Text("fleet", style="bold"),
            f"{live}/{len(rows)} live",
            "",
            "",
            *(fmt(totals[k]) if k in totals else "" for k, _ in cols),
            "sums; return and success: mean; lag and p99: max",
        )
    return table


@dataclass
class RunProgress:
    """``ppor run``'s progress line: the learner's transitions of the run's target, the rate
    over the last minute, the time left at that rate, and the actors' mean return now and
    when the run passed each quarter of its target."""

    target: int
    window_s: float = 60.0
    _samples: list[tuple[float, int]] = field(default_factory=list)
    _quarters: dict[int, float] = field(default_factory=dict)
    steps: int = 0
    ret: float | None = None

    def update(self, snapshot: Snapshot, now: float) -> None:
        learners = [r for r in snapshot.rows if r.role == "learner"]
        steps = [v for r in learners if isinstance(v := r.values.get("steps"), int)]
        returns = [
            float(v)
            for r in snapshot.rows
            if r.role == "actor" and isinstance(v := r.values.get("return_mean_100"), (int, float))
            and v == v
        ]  # fmt: skip
        if returns:
            self.ret = sum(returns) / len(returns)
        if not steps:
            return
        self.steps = max(steps)
        self._samples.append((now, self.steps))
        while len(self._samples) > 2 and now - self._samples[0][0] > self.window_s:
            self._samples.pop(0)
        for q in (1, 2, 3):
            if (
                q not in self._quarters
                and self.steps >= q * self.target / 4
                and self.ret is not None
            ):
                self._quarters[q] = self.ret

    @property
    def rate(self) -> float:
        """Transitions per second over the window (0 until two samples differ)."""
        (t0, s0), (t1, s1) = self._samples[0], self._samples[-1]
        return (s1 - s0) / (t1 - t0) if len(self._samples) > 1 and t1 > t0 else 0.0

    def line(self) -> Text:
        done = min(self.steps, self.target) / max(self.target, 1)
        rate = self.rate if self._samples else 0.0
        left = (self.target - self.steps) / rate if rate > 0 else None
        eta = "-" if left is None else _clock(left)
        text = Text.assemble(
            ("progress ", "bold"),
            f"{self.steps:,} / {self.target:,} transitions ({100 * done:.1f} %)  "
            f"{rate:.1f}/s  ETA {eta}",
        )
        if self.ret is not None:
            text.append(f"  return {self.ret:.1f}")
            marks = [f"{25 * q} %: {r:.1f}" for q, r in sorted(self._quarters.items())]
            if marks:
                text.append(" (" + ", ".join(marks) + ")")
        return text


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def render(snapshot: Snapshot) -> RenderableType:
    """The console: a header line and one table per role present."""
    counts = {s: sum(r.state == s for r in snapshot.rows) for s in (LIVE, SILENT, DEAD)}
    head = Text.assemble(
        ("ppor status", "bold"),
        f"  run {snapshot.run}  processes {len(snapshot.rows)}: ",
        (f"{counts[LIVE]} live", STATE_STYLE[LIVE]),
        ", ",
        (f"{counts[SILENT]} silent", STATE_STYLE[SILENT]),
        ", ",
        (f"{counts[DEAD]} dead", STATE_STYLE[DEAD]),
    )
    if snapshot.refused:
        head.append(f"  ({snapshot.refused} stats messages refused)", style="yellow")
    parts: list[RenderableType] = [head]
    if snapshot.note:
        parts.append(Text(snapshot.note, style="yellow"))
    if not snapshot.rows:
        parts.append(Text("no process of this run seen yet", style="dim"))
    roles: dict[str, list[ProcessRow]] = {}
    learner_v = learner_version(snapshot.rows)
    for r in snapshot.rows:
        if r.role == "actor":
            r = with_weights_lag(r, learner_v)
        roles.setdefault(r.role, []).append(r)
    for role, rows in roles.items():
        parts.append(_role_table(role, rows))
    return Group(*parts)


# --------------------------------------------------------------------------------------
# the command


def run_status(
    run: str,
    connect: list[str],
    zenoh_config: str | None,
    once: float | None,
    refresh_s: float = 0.5,
) -> int:
    """Attach to `run` and show it live until Ctrl-C, or print one snapshot after `once` s."""
    from rich.console import Console
    from rich.live import Live

    from ppor.errors import PporError
    from ppor.protocol.node import open_transport

    try:
        keys.check_id(run, "run id")
    except ValueError as e:
        raise PporError(str(e)) from None
    # into a file or a pipe the tables keep their width (rich would squash them to 80 columns)
    console = Console() if sys.stdout.isatty() else Console(width=PIPE_WIDTH)
    t0 = time.monotonic()
    try:
        transport = open_transport(
            None, connect, zenoh_config, retry_s=once if once is not None else 3600.0
        )
    except PporError:
        if once is not None:  # a script asked for a snapshot: show the empty board, then fail
            board = StatusBoard(run)
            board.note = "no zenoh hub reachable"
            console.print(render(board.snapshot()))
        raise
    try:
        board = attach(transport, run)
        if once is not None:
            time.sleep(max(0.0, once - (time.monotonic() - t0)))
            console.print(render(board.snapshot()))
            return 0
        with Live(render(board.snapshot()), console=console, refresh_per_second=4) as live:
            try:
                while True:
                    time.sleep(refresh_s)
                    live.update(render(board.snapshot()))
            except KeyboardInterrupt:
                pass
        return 0
    finally:
        transport.close()
