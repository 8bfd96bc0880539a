"""CLI registration of ``ppor actor`` (the real-time actor process of the service).

Its flags are the fields of `ActorOptions` made with `options.flag` (``actor.options``):
`with_actor_flags` turns each into a typer option (its flag, type, default, help and
bounds), and the command receives them as one `ActorOptions`.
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

from ppor.actor.options import ActorOptions, Flag
from ppor.errors import PporError


def with_actor_flags(fn: Callable[[ActorOptions], None]) -> Callable[..., None]:
    """A typer command taking every flag of `ActorOptions`, which calls ``fn(options)``."""
    hints = typing.get_type_hints(ActorOptions)
    params = []
    for f in dataclasses.fields(ActorOptions):
        spec: Flag | None = f.metadata.get("flag")
        if spec is None:
            continue
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default  # type: ignore[misc]
        name = spec.name or "--" + f.name.replace("_", "-")
        option = typer.Option(default, name, help=spec.help, min=spec.min, max=spec.max)
        params.append(
            inspect.Parameter(
                f.name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=hints[f.name]
            )  # fmt: skip
        )

    @functools.wraps(fn)
    def command(**given: Any) -> None:
        fn(ActorOptions(**{k: list(v) if isinstance(v, tuple) else v for k, v in given.items()}))

    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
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
