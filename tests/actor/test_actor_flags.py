"""`ppor actor`'s flags come from one table, the fields of ActorOptions."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import typer
from typer.testing import CliRunner

from ppor.actor.commands import with_actor_flags
from ppor.actor.options import RT_PRIORITY, ActorOptions


def _parse(args: list[str]) -> ActorOptions:
    got: list[ActorOptions] = []
    app = typer.Typer()
    app.command()(with_actor_flags(got.append))
    app.command("other")(lambda: None)  # a group, so the command is named as in ppor
    result = CliRunner().invoke(app, ["append", *args])
    assert result.exit_code == 0, result.output
    return got[0]


def test_no_flags_give_the_dataclass_defaults() -> None:
    assert _parse([]) == ActorOptions()
    assert ActorOptions().rt_priority == RT_PRIORITY


def test_every_flag_reaches_its_field() -> None:
    opts = _parse(
        ["--robot", "ur5", "--host", "10.0.0.2", "--resend", "0.5", "--flush", "2",
         "--listen", "tcp/0.0.0.0:1", "--listen", "tcp/0.0.0.0:2", "--run-dir", "out",
         "--lockstep-batch", "40", "--rt-priority", "0", "--audit"]
    )  # fmt: skip
    assert (opts.robot, opts.host, opts.resend_s, opts.flush_s) == ("ur5", "10.0.0.2", 0.5, 2.0)
    assert opts.listen == ["tcp/0.0.0.0:1", "tcp/0.0.0.0:2"] and opts.connect == []
    assert opts.run_dir == Path("out") and opts.lockstep_batch == 40
    assert opts.rt_priority == 0 and opts.audit


def test_the_help_lists_exactly_the_flagged_fields() -> None:
    def actor(opts: ActorOptions) -> None:
        pass

    app = typer.Typer()
    app.command()(with_actor_flags(actor))
    app.command("other")(lambda: None)
    text = CliRunner().invoke(app, ["actor", "--help"], env={"COLUMNS": "200"}).output
    flagged = [f for f in dataclasses.fields(ActorOptions) if "flag" in f.metadata]
    for f in flagged:
        name = f.metadata["flag"].name or "--" + f.name.replace("_", "-")
        assert name in text, name
    assert "--ring-rows" not in text and "--stats-s" not in text
    assert len(flagged) == 24


def test_actor_argv_is_the_way_back_to_the_options() -> None:
    from ppor.actor.options import actor_argv

    opts = ActorOptions(
        robot="ur5", host="10.0.0.2", connect=["tcp/a:1", "tcp/b:2"], run_dir=Path("out"),
        resend_s=0.5, rt_priority=0, audit=True, bus_cores="0-2", max_steps=7,
    )  # fmt: skip
    argv = actor_argv(opts)
    assert _parse(argv) == opts
    assert "--resend" in argv and "--audit" in argv and argv.count("--connect") == 2
    assert actor_argv(ActorOptions()) == []  # the defaults need no flag


def test_ppor_run_takes_the_actors_flags_but_the_ones_it_sets_itself() -> None:
    from ppor.actor.options import ARM_ONLY, RUN_OWNED, flag_fields, flag_name, run_flag_fields
    from ppor.cli import app

    text = CliRunner().invoke(app, ["run", "--help"], env={"COLUMNS": "200"}).output
    forwarded = {f.name for f in run_flag_fields()}
    assert forwarded == {f.name for f in flag_fields()} - RUN_OWNED - ARM_ONLY
    assert {"rt_priority", "chunk_max", "max_steps"} <= forwarded
    for f in run_flag_fields():
        assert flag_name(f) in text, flag_name(f)
    assert "Each actor's: SCHED_FIFO" in " ".join(text.split())
    for owned in (["--actor-id", "x"], ["--bus-cores", "0"], ["--host", "10.0.0.2"]):
        refused = CliRunner().invoke(app, ["run", *owned])
        assert refused.exit_code == 2 and "No such option" in refused.output, refused.output
