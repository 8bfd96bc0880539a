"""CLI registration of ``ppor actor`` (the real-time actor process of the service).

Its flags are the fields of `ActorOptions` made with `options.flag` (``actor.options``):
`with_actor_flags` turns each into a typer option (its flag, type, default, help and
bounds), and the command receives them as one `ActorOptions`; `with_run_actor_flags` adds
the ones ``ppor run`` forwards to its actors (``options.run_flag_fields``) to that command.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import logging
import typing
from collections.abc import Callable
from typing import Any

import typer

from ppor.actor.options import (
    ActorOptions,
    Flag,
    default_of,
    flag_fields,
    flag_name,
    run_flag_fields,
)
from ppor.cores import parse_cores
from ppor.errors import PporError


def _flag_params(chosen: list[dataclasses.Field], prefix: str = "") -> list[inspect.Parameter]:
    """One keyword-only typer parameter per flagged field (flag, type, default, help, bounds)."""
    hints = typing.get_type_hints(ActorOptions)
    params = []
    for f in chosen:
        spec: Flag = f.metadata["flag"]
        option = typer.Option(
            default_of(f), flag_name(f), help=prefix + spec.help, min=spec.min, max=spec.max
        )
        params.append(
            inspect.Parameter(
                f.name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=hints[f.name]
            )  # fmt: skip
        )
    return params


def _plain(given: dict[str, Any]) -> dict[str, Any]:
    """Typer's values as the dataclass's (a repeated option arrives as a tuple)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in given.items()}


def with_actor_flags(fn: Callable[[ActorOptions], None]) -> Callable[..., None]:
    """A typer command taking every flag of `ActorOptions`, which calls ``fn(options)``."""
    params = _flag_params(flag_fields())

    @functools.wraps(fn)
    def command(**given: Any) -> None:
        fn(ActorOptions(**_plain(given)))

    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    return command


def with_run_actor_flags(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Adds the actor's flags that ``ppor run`` forwards (`options.run_flag_fields`) to a
    typer command, which receives them as one ``actor_flags`` dict (field -> value)."""
    sig = inspect.signature(fn, eval_str=True)
    own = [p for p in sig.parameters.values() if p.name != "actor_flags"]
    extra = _flag_params(run_flag_fields(), prefix="Each actor's: ")
    clash = {p.name for p in own} & {p.name for p in extra}
    if clash:
        raise TypeError(f"{fn.__name__}: its own options shadow the actor's {sorted(clash)}")
    added = {p.name for p in extra}

    @functools.wraps(fn)
    def command(*args: Any, **kwargs: Any) -> Any:
        flags = _plain({k: kwargs.pop(k) for k in added if k in kwargs})
        return fn(*args, actor_flags=flags, **kwargs)

    params = own + extra
    command.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    return command


def actor(opts: ActorOptions) -> None:
    """Run the real-time actor: act with the newest weights, stream rollouts to the replay
    server, publish cycle-time stats; Ctrl-C or a stop command stops the arm cleanly."""
    from ppor.actor.loop_side.process import run_actor

    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if opts.audit and opts.run_dir is None:
        raise PporError("--audit writes into --run-dir: give one")
    check_link_flags(opts.state, opts.firmware)
    if opts.bus_cores is not None:
        parse_cores(opts.bus_cores, "--bus-cores")  # refused here, before anything starts
    code = run_actor(opts)
    if code:
        raise typer.Exit(code)


def check_link_flags(state: str, firmware: str | None) -> None:
    """Refuse a bad ``--state`` or ``--firmware`` before anything connects (one line, exit 2).

    The version stays text here: the link keys it as a tuple, since 3.10 is no float 3.1."""
    from ppor.ur5.link.faults import STATE_SOURCES
    from ppor.ur5.link.versions import VersionError, parse_version

    if state not in STATE_SOURCES:
        raise PporError(f"--state {state!r}: choose from {', '.join(STATE_SOURCES)}")
    if firmware is not None:
        try:
            parse_version(firmware)
        except VersionError as exc:
            raise PporError(f"--firmware: {exc}") from None


def register(app: typer.Typer) -> None:
    """Add ``ppor actor`` to ``app``."""
    app.command(name="actor", help="Run the real-time actor process (sim or a real UR5).")(
        with_actor_flags(actor)
    )
