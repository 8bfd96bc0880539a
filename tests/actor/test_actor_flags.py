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
    assert len(flagged) == 23
