"""docs/guide.md stays true: each of its `stackgrasp` commands parses against the current CLI, and the
blocks marked `<!-- run -->` run as written (their `runs/` folder moved to a temporary one)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from stackgrasp.cli import main

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "guide.md"
BLOCK = re.compile(r"(<!-- run -->\s*)?```bash\n(.*?)```", re.S)


def _blocks() -> list[tuple[bool, list[str]]]:
    text = GUIDE.read_text()
    out = []
    for m in BLOCK.finditer(text):
        lines = [ln.split("#")[0].strip() if ln.lstrip().startswith("stackgrasp") and " #" in ln else ln.strip()
                 for ln in m.group(2).splitlines()]
        out.append((bool(m.group(1)), [ln for ln in lines if ln.startswith("stackgrasp ")]))
    return out


def _commands() -> list[str]:
    return [c for _, cmds in _blocks() for c in cmds]


def test_the_guide_has_commands_and_examples():
    assert len(_commands()) >= 15
    assert sum(run for run, _ in _blocks()) == 2
    for d, n in (("cornell-10", 10), ("dota-10", 10)):
        assert len(list((ROOT / "docs" / "examples" / d).glob("**/*.png"))) == n


def _parse(args: list[str]) -> None:
    """Resolve the subcommand chain and parse the leaf's arguments (types, choices, required options)
    without running it."""
    cmd: click.Command = main
    ctx = click.Context(main, info_name="stackgrasp")
    rest = list(args)
    while isinstance(cmd, click.Group):
        name, rest = rest[0], rest[1:]
        sub = cmd.get_command(ctx, name)
        assert sub is not None, f"no command {name!r} in: stackgrasp {' '.join(args)}"
        cmd = sub
        if isinstance(cmd, click.Group):
            ctx = click.Context(cmd, info_name=name, parent=ctx)
    with cmd.make_context(cmd.name, rest, parent=ctx) as leaf:
        assert leaf.params is not None


@pytest.mark.parametrize("command", _commands(), ids=lambda c: c[:60])
def test_every_command_parses(command):
    _parse(shlex.split(command)[1:])


@pytest.mark.parametrize("block", [i for i, (run, _) in enumerate(_blocks()) if run])
def test_the_marked_blocks_run_as_written(block, tmp_path, monkeypatch, one_torch_thread):
    monkeypatch.chdir(ROOT)
    runner = CliRunner()
    for command in _blocks()[block][1]:
        args = [a.replace("runs/", f"{tmp_path}/") for a in shlex.split(command)[1:]]
        result = runner.invoke(main, args)
        assert result.exit_code == 0, (command, result.output, result.exception)
