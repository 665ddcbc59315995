"""Every `--help` of the `sopra` command line answers and exits 0."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from webapp.cli import build_parser, main


def _command_paths(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list:
    """Every sub-command path of `parser`, e.g. ("bridge", "sim"), depth first."""
    paths = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                paths.append((*prefix, name))
                paths += _command_paths(sub, (*prefix, name))
    return paths


COMMANDS = _command_paths(build_parser())


def test_top_level_help_exits_0() -> None:
    """`sopra --help` prints every command group and exits 0 (its help strings are %-safe)."""
    result = subprocess.run(
        [sys.executable, "-m", "webapp.cli", "--help"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    for group in {path[0] for path in COMMANDS}:
        assert group in result.stdout


def test_the_command_tree_is_the_documented_one() -> None:
    """The commands the README names are all there."""
    for path in [("serve",), ("bridge", "sim"), ("monitor",), ("workspace",), ("bench",)]:
        assert path in COMMANDS
    assert ("experiment", "tracking") in COMMANDS
    for action in ("list", "info", "recover"):
        assert ("recording", action) in COMMANDS
    assert ("router",) in COMMANDS and ("replay",) in COMMANDS


@pytest.mark.parametrize("path", COMMANDS, ids=[" ".join(p) for p in COMMANDS])
def test_every_sub_command_help_exits_0(
    path: tuple[str, ...], capsys: pytest.CaptureFixture[str]
) -> None:
    """`sopra <command …> --help` exits 0 and says what the command is for."""
    with pytest.raises(SystemExit) as stop:
        main([*path, "--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: sopra " + " ".join(path))
    assert len(out.splitlines()) > 3
