"""The `ppor` command line: a thin typer layer over the project's modules.

Each area registers its own commands (``register(app)``; every benchmark in
``bench.commands``), so that this file stays a table of contents and the heavy imports
(torch, mujoco, zenoh) happen only inside commands.
"""

from __future__ import annotations

import sys

import typer

from ppor.errors import PporError

app = typer.Typer(
    help="PPO with Replay: an asynchronous actor-learner service for real robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench = typer.Typer(help="Benchmarks that print timing figures.", no_args_is_help=True)
app.add_typer(
    bench,
    name="bench",
    help=(
        "Benchmarks and campaigns: recompute, learner, ess, env, floor, ur5-link, service, "
        "fleet, chaos, fuzz, partition, safety."
    ),
)


def _register_all() -> None:
    from ppor.actor import commands as actor_commands
    from ppor.bench import commands as bench_commands
    from ppor.experiments import commands as experiment_commands
    from ppor.learner import commands as learner_commands
    from ppor.service import commands as service_commands
    from ppor.service import processes as service_processes
    from ppor.ur5.link import commands as ur5_link_commands

    learner_commands.register(app)
    experiment_commands.register(app)
    service_processes.register(app)
    actor_commands.register(app)
    service_commands.register(app)
    ur5_link_commands.register(app)
    bench_commands.register(bench)


_register_all()


def main() -> None:
    """Entry point: one line on stderr and exit code 2 for every usage or PporError."""
    try:
        code = app(standalone_mode=False)
    except PporError as exc:
        print(f"ppor: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except typer.Abort:
        print("ppor: aborted", file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:
        sys.exit(130)
    except Exception as exc:
        if not _is_usage_error(exc):
            raise
        sys.exit(_report_usage_error(exc))
    sys.exit(code if isinstance(code, int) else 0)


def _is_usage_error(exc: Exception) -> bool:
    """typer's command-line errors, whether it vendors click (0.29+) or depends on it: they
    carry an exit code and a one-line message."""
    return hasattr(exc, "exit_code") and callable(getattr(exc, "format_message", None))


def _report_usage_error(exc: Exception) -> int:
    ctx = getattr(exc, "ctx", None)
    if type(exc).__name__ == "NoArgsIsHelpError" and ctx is not None:
        print(ctx.get_help())  # a bare `ppor` (or `ppor bench`): the help, not an error
        return 0
    where = ctx.command_path if ctx is not None else "ppor"
    message = " ".join(str(exc.format_message()).split())
    print(f"{where}: error: {message} (see {where} --help)", file=sys.stderr)
    return int(exc.exit_code) if exc.exit_code else 2


if __name__ == "__main__":
    main()
