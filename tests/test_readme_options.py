"""The README's command table and the command line agree: every option the table shows
exists on its command, and every option a command takes is in its row (``-o`` stands for
``--output``; ``-h`` needs no row)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from ikf.cli.main import build_parser

README = Path(__file__).resolve().parent.parent / "README.md"
OPTION = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*|-o)(?![\w-])")


def _subcommands(parser: argparse.ArgumentParser, prefix: str = "") -> dict[str, argparse.ArgumentParser]:
    """Every (sub-)subcommand's parser by its words (``fmu build``)."""
    found = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                words = f"{prefix} {name}".strip()
                nested = _subcommands(sub, words)
                found.update(nested or {words: sub})
    return found


def _documented() -> dict[str, set[str]]:
    """The options of the README's table rows, by command (rows of one command joined)."""
    rows = re.findall(r"^\| `ikf ([a-z]+(?: build)?)\b([^`]*)` \|", README.read_text(encoding="utf-8"), re.M)
    documented: dict[str, set[str]] = {}
    for command, rest in rows:
        documented.setdefault(command, set()).update(OPTION.findall(rest))
    return documented


def _options(parser: argparse.ArgumentParser) -> set[str]:
    names = {s for a in parser._actions for s in a.option_strings if s not in ("-h", "--help")}
    return {"-o" if s == "--output" else s for s in names if s.startswith("--") or s == "-o"}


COMMANDS = _subcommands(build_parser())


def test_the_table_has_a_row_for_every_command():
    assert set(_documented()) == set(COMMANDS)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_option_is_in_the_table_and_every_documented_one_exists(command):
    documented, accepted = _documented()[command], _options(COMMANDS[command])
    assert not documented - accepted, f"the README shows options `ikf {command}` does not take"
    assert not accepted - documented, f"`ikf {command}` takes options its README row does not show"
