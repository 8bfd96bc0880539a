"""``ppor run``: the whole service on this machine, with the live status console.

The parent is the Zenoh hub, a router on loopback only (as ``ppor hub``), and the status
console; the replay server, the learner and N simulated actors (``--actors``; ids
``a0``..``a{N-1}``, seeds ``seed``..``seed+N-1``) are child processes in their own
sessions, so a Ctrl-C in the terminal reaches only the parent, which then stops them in a
safe order: every actor first (each arm stops, its unacknowledged chunks are flushed), then
the learner (its last completed iteration is checkpointed) and the replay server (its log
is closed). Any other ``ppor actor`` may join the run through the same router.

Lockstep with N actors: the learner's batch is B rows from all actors together, so each
actor waits for the next iteration's weights after B/N steps (B must divide by N). Then
every batch holds exactly one block of B/N rows per actor, all acted by the same weights,
as in a one-actor lockstep run, and the run compares with ``ppor train`` at equal
transitions. A lockstep actor that dies stalls the others: the next batch never fills.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ppor.actor.options import RUN_OWNED, ActorOptions, actor_argv
from ppor.cores import check_core, format_cores, usable_cores
from ppor.errors import PporError
from ppor.protocol import keys
from ppor.protocol.messages import Control, Encoder
from ppor.protocol.run_folder import claim_run_folder, stored_run_id
from ppor.protocol.transport import Transport, ZenohTransport
from ppor.service.hub import hub_endpoints, open_hub


@dataclass
class ServicePlan:
    env: str = "ur5-sim"
    variant: str = "replay"
    preset: str | None = None
    steps: int = 150_000
    seed: int = 0
    clock: str = "realtime"
    out: Path = Path("runs/service")
    lockstep: bool = False
    port: int = 7447
    actors: int = 1
    run: str = ""
    batch_size: int | None = None  # None: the preset's
    actor_connect: str | None = None  # where the actors reach the hub (default: endpoint)
    extra_learner: list[str] = field(default_factory=list)
    extra_replay: list[str] = field(default_factory=list)
    extra_actor: list[str] = field(default_factory=list)
    # every actor's flags off their defaults (options.run_flag_fields: field -> value)
    actor_flags: dict[str, Any] = field(default_factory=dict)
    # zenoh configs: of every child (clients; the file says where the hub is), of the hub
    zenoh_config: str | None = None
    hub_config: str | None = None
    # The core the actors' loops keep to, and every other process of the run (the hub, the
    # learner, the replay server, each actor's bus) keeps off: a core of their own for the
    # real-time loops (None: the scheduler places everything).
    loop_cpu: int | None = None

    def __post_init__(self) -> None:
        # The run id is stored in the folder (run.json), so a moved or copied folder keeps
        # it and its replay log; a new folder takes its name.
        if not self.run:
            stored = stored_run_id(self.out)
            self.run = stored or re.sub(r"[^A-Za-z0-9_.-]", "-", self.out.name)[:60] or "run"

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def hub_endpoints(self) -> list[str]:
        """Where the hub listens: its config file's endpoints, else loopback at ``port``."""
        return hub_endpoints([], self.hub_config) if self.hub_config else [self.endpoint]

    @property
    def actor_ids(self) -> list[str]:
        """``a0``..``a{N-1}``."""
        return [f"a{i}" for i in range(self.actors)]

    def actor_name(self, actor_id: str) -> str:
        """The process name (log file, exit codes) of one actor: ``actor`` when it is the
        only one, as before fleets, else ``actor-<id>``."""
        return "actor" if self.actors == 1 else f"actor-{actor_id}"

    def lockstep_batch(self, batch_size: int) -> int:
        """Steps each actor makes per iteration in lockstep: its share of the batch."""
        if batch_size % self.actors:
            raise PporError(
                f"--lockstep with {self.actors} actors needs a batch size divisible by "
                f"{self.actors}, not {batch_size}: each actor acts batch/N steps per iteration"
                f" (choose --actors dividing {batch_size})"
            )
        return batch_size // self.actors


def _die_with_parent() -> None:
    """In the child: get SIGTERM (a clean stop) if the ``ppor run`` parent dies (Linux)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def resolve_loop_core(spec: str, clock: str, actors: int = 1) -> int | None:
    """``--loop-core``: ``auto`` (the last core, for one realtime actor on a machine with
    two or more), ``off``, or a core number. ``auto`` leaves the rest to the scheduler: a
    fast clock's loops are busy loops, which one core would only slow down, and several
    realtime loops on one core spin (the last 2 ms before each deadline) in each other's way.
    Only cores this process may use count (`ppor.cores.usable_cores`: an outer ``taskset``)."""
    if spec == "off":
        return None
    if spec == "auto":
        if clock != "realtime" or actors != 1 or not hasattr(os, "sched_setaffinity"):
            return None
        cpus = sorted(usable_cores())
        return cpus[-1] if len(cpus) >= 2 else None
    try:
        core = int(spec)
    except ValueError:
        raise PporError(f"--loop-core {spec!r}: auto, off, or a core number") from None
    check_core(core, "--loop-core")
    return core


def loop_core_split(loop_cpu: int | None) -> tuple[set[int] | None, set[int] | None]:
    """(the actors' cores, everyone else's: the rest of `usable_cores`) for
    ``ServicePlan.loop_cpu``; (None, None) where there is no second core to keep the rest
    on, or no affinity on this platform."""
    if loop_cpu is None or not hasattr(os, "sched_setaffinity"):
        return None, None
    check_core(loop_cpu, "loop core")
    rest = set(usable_cores() - {loop_cpu})
    return ({loop_cpu}, rest) if rest else (None, None)


def _child_setup(cpus: set[int] | None) -> Callable[[], None] | None:
    """What a child runs between fork and exec: the parent-death signal, and its cores (set
    before it starts a thread, so that every thread it makes keeps to them)."""
    if not sys.platform.startswith("linux"):
        return None

    def setup() -> None:
        _die_with_parent()
        if cpus is not None:
            os.sched_setaffinity(0, cpus)

    return setup


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "ppor.cli", *args]


def child_commands(plan: ServicePlan, batch_size: int) -> dict[str, list[str]]:
    """Every process's command line (what a user would type on separate machines): the
    replay server, the learner and each actor, by process name."""
    where = ["--zenoh-config", plan.zenoh_config] if plan.zenoh_config else []
    bus = ["--run", plan.run, *(where or ["--connect", plan.endpoint])]
    preset = ["--preset", plan.preset] if plan.preset else []
    algo = ["--env", plan.env, "--variant", plan.variant, *preset]
    if plan.batch_size is not None:
        algo += ["--batch-size", str(plan.batch_size)]
    learner = [
        "learner", *algo, "--steps", str(plan.steps), "--seed", str(plan.seed),
        "--run-dir", str(plan.out), *bus, *plan.extra_learner,
    ]  # fmt: skip
    if (plan.out / "learner.pt").exists():
        learner.append("--resume")
    cmds = {
        "replay": _cmd("replay", *algo, "--run-dir", str(plan.out), *bus, *plan.extra_replay),
        "learner": _cmd(*learner),
    }
    for i, aid in enumerate(plan.actor_ids):
        argv = actor_argv(actor_options(plan, i, batch_size))
        cmds[plan.actor_name(aid)] = _cmd("actor", *argv, *plan.extra_actor)
    return cmds


def actor_options(plan: ServicePlan, index: int, batch_size: int) -> ActorOptions:
    """The options of the plan's actor number `index`: the user's actor flags
    (``plan.actor_flags``) and what ``ppor run`` sets per actor (``options.RUN_OWNED``)."""
    owned = sorted(plan.actor_flags.keys() & RUN_OWNED)
    if owned:
        raise PporError(f"ppor run sets the actor's {', '.join(owned)} itself, per actor")
    # the cores the rest of the run keeps to (`loop_core_split`; also once the hub is there)
    confined = plan.loop_cpu is not None and hasattr(os, "sched_setaffinity")
    rest = usable_cores() - {plan.loop_cpu} if confined else None
    return ActorOptions(
        **plan.actor_flags,
        env=plan.env,
        clock=plan.clock,
        run=plan.run,
        actor_id=plan.actor_ids[index],
        seed=plan.seed + index,
        run_dir=plan.out,
        zenoh_config=plan.zenoh_config,
        connect=[] if plan.zenoh_config else [plan.actor_connect or plan.endpoint],
        lockstep_batch=(
            plan.lockstep_batch(plan.batch_size or batch_size) if plan.lockstep else None
        ),
        bus_cores=format_cores(rest) if rest else None,  # off the loop's core
    )


class Service:
    """The running processes of one ``ppor run``."""

    def __init__(self, plan: ServicePlan, batch_size: int, start: bool = True) -> None:
        self.plan = plan
        self.batch_size = batch_size
        self.commands = child_commands(plan, batch_size)  # refuses a bad --lockstep first
        claim_run_folder(plan.out, plan.run)
        (plan.out / "logs").mkdir(exist_ok=True)
        self.actor_cpus, self.other_cpus = loop_core_split(plan.loop_cpu)
        self._own_cpus: set[int] | None = None
        if self.other_cpus is not None:  # the hub's threads, made from here on, keep off too
            self._own_cpus = os.sched_getaffinity(0)
            os.sched_setaffinity(0, self.other_cpus)
        try:
            # A router, so the children (clients) reach one another through it and any of
            # them, or an actor from elsewhere, can (re)start at any time.
            if plan.hub_config:
                self.hub: Transport = open_hub([], plan.hub_config)
            else:
                self.hub = ZenohTransport.open(listen=[plan.endpoint], mode="router")
        except Exception as exc:
            if self._own_cpus is not None:
                os.sched_setaffinity(0, self._own_cpus)
            if isinstance(exc, PporError):
                raise
            raise PporError(f"cannot listen on {plan.endpoint} (busy? try --port): {exc}") from None
        self.encoder = Encoder(plan.run, "run/supervisor")
        self.procs: dict[str, subprocess.Popen] = {}
        if start:
            for name in self.commands:
                self.start(name)

    @property
    def actor_names(self) -> list[str]:
        """The process names of this run's actors (``actor``, or ``actor-a0``, ...)."""
        return [self.plan.actor_name(a) for a in self.plan.actor_ids]

    def start(self, role: str) -> subprocess.Popen:
        """(Re)start one process by name; a learner with a checkpoint resumes from it."""
        cmd = child_commands(self.plan, self.batch_size)[role]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        cpus = self.actor_cpus if role in self.actor_names else self.other_cpus
        with open(self.plan.out / "logs" / f"{role}.out", "ab") as log:
            self.procs[role] = subprocess.Popen(
                cmd,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
                preexec_fn=_child_setup(cpus),
            )
        return self.procs[role]

    def kill(self, role: str) -> None:
        """SIGKILL one process: a crash, for fault tests."""
        p = self.procs[role]
        p.kill()
        p.wait()

    def exited(self) -> dict[str, int]:
        return {r: p.returncode for r, p in self.procs.items() if p.poll() is not None}

    def _control_key(self, name: str) -> str:
        if name in ("replay", "learner"):
            return keys.control(self.plan.run, name)
        aid = next(a for a in self.plan.actor_ids if self.plan.actor_name(a) == name)
        return keys.control(self.plan.run, "actor", aid)  # ours only, not joined actors

    def stop_roles(self, names: list[str], timeout: float) -> dict[str, int | None]:
        """Ask processes to stop together (Control over Zenoh, then SIGTERM, then SIGKILL),
        and wait for all of them."""
        procs = {n: self.procs[n] for n in names if n in self.procs}
        for name, p in procs.items():
            if p.poll() is None:
                msg = self.encoder.encode(Control(command="stop"))
                self.hub.publish(self._control_key(name), msg, block=True)
        deadline = time.monotonic() + timeout
        for p in procs.values():
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return {n: p.returncode for n, p in procs.items()}

    def stop_role(self, role: str, timeout: float) -> int | None:
        """Ask one process to stop (Control over Zenoh, then SIGTERM, then SIGKILL); None if
        it was never started."""
        return self.stop_roles([role], timeout).get(role)

    def stop_all(self) -> dict[str, int | None]:
        """Every actor first (together), then the learner, then the replay server."""
        codes = self.stop_roles(self.actor_names, 15.0)
        codes["learner"] = self.stop_role("learner", 15.0)
        codes["replay"] = self.stop_role("replay", 15.0)
        self.hub.close()
        if self._own_cpus is not None:  # this thread's cores as they were
            os.sched_setaffinity(0, self._own_cpus)
        return codes


def run_service(plan: ServicePlan, batch_size: int, show_status: bool = True) -> int:
    """Start everything, show the live status until the learner is done or Ctrl-C."""
    from rich.console import Console, Group

    def on_term(signum, frame):  # noqa: ARG001 - SIGTERM stops as cleanly as Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:  # started in the background
        signal.signal(signal.SIGINT, signal.default_int_handler)
    console = Console(stderr=True)
    svc = Service(plan, batch_size)
    console.print(
        f"[bold]ppor run[/] run={plan.run} env={plan.env} variant={plan.variant} "
        f"clock={plan.clock} steps={plan.steps} actors={plan.actors} "
        f"hub={','.join(plan.hub_endpoints)} "
        f"(router) loop-core={'off' if svc.actor_cpus is None else min(svc.actor_cpus)} "
        f"-> {plan.out}"
    )
    board = None
    live = None
    try:
        if show_status:
            from rich.live import Live

            from ppor.service.status import RunProgress, attach, render

            board = attach(svc.hub, plan.run)
            progress = RunProgress(plan.steps)

            def frame() -> Group:
                snap = board.snapshot()
                progress.update(snap, time.monotonic())
                return Group(progress.line(), render(snap))

            live = Live(frame(), console=console, refresh_per_second=2)
            live.start()
        reported: set[str] = set()
        while True:
            done = svc.exited()
            if done.get("learner") == 0:  # finished its steps
                break
            # One actor of a fleet may go; the run goes on while another acts.
            actors_gone = [r for r in svc.actor_names if r in done]
            fatal = {r: c for r, c in done.items() if r not in svc.actor_names}
            if not fatal and len(actors_gone) == len(svc.actor_names):
                fatal = {r: done[r] for r in actors_gone}
            if fatal:
                role, code = next(iter(fatal.items()))
                console.print(f"[red]{role} exited with code {code}; stopping the service[/]")
                console.print(f"[red]{role}: {last_error_line(plan.out, role)}[/]")
                break
            for role in set(actors_gone) - reported:
                reported.add(role)
                console.print(
                    f"[yellow]{role} exited with code {done[role]}; the other actors go on: "
                    f"{last_error_line(plan.out, role)}[/]"
                )
            if live is not None:
                live.update(frame())
            time.sleep(0.5)
    except KeyboardInterrupt:
        console.print("[yellow]Ctrl-C: stopping the actors, learner and replay server...[/]")
    finally:
        # A second Ctrl-C (or `timeout`, which signals the process and then its group) must
        # not abort the orderly stop halfway and leave the children running.
        def already_stopping(signum, frame):  # noqa: ARG001
            console.print("[yellow]already stopping; waiting for the processes to exit[/]")

        signal.signal(signal.SIGINT, already_stopping)
        signal.signal(signal.SIGTERM, already_stopping)
        if live is not None:
            live.update(frame())
            live.stop()
        codes = svc.stop_all()
    said = ", ".join(f"{role} {code}" for role, code in codes.items())
    console.print(f"exit codes: {said}; logs in {plan.out / 'logs'}")
    failed = [r for r, c in codes.items() if c != 0]
    for role in failed:
        console.print(
            f"[red]{role} failed (exit {codes[role]}): {last_error_line(plan.out, role)}[/]"
        )
    return 1 if failed else 0


def last_error_line(out: Path, role: str) -> str:
    """The line of a child's log that says why it failed: its last error, else its last line."""
    path = out / "logs" / f"{role}.out"
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return f"(no log at {path})"
    errors = [ln for ln in lines[-200:] if "error" in ln.lower() or "Traceback" in ln]
    if errors and errors[-1].startswith("Traceback"):
        return lines[-1]  # the exception line closes a traceback
    return (errors or lines or ["(empty log)"])[-1]
