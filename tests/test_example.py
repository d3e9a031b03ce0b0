"""`ikf example`'s files run the README's commands as they are written.

Every `.venv/bin/ikf ...` command of the README that reads one of the example files is run
in the folder `ikf example` wrote, in-process: it must succeed without a warning (a
warning on the project's own example would teach a new user to ignore them), and the
replays must beat dead reckoning (their `--json` figures).
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from ikf.cli.main import main

README = Path(__file__).resolve().parent.parent / "README.md"
EXAMPLE_FILES = ("samples.csv", "experiment.csv", "course-sweep.csv", "course.csv")


def readme_commands() -> list[list[str]]:
    """The README's shell commands (continuation lines joined) that read an example file, in order."""
    text = README.read_text(encoding="utf-8")
    commands = []
    for block in re.findall(r"```sh\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line)
            if words[:1] == [".venv/bin/ikf"] and len(words) > 2 and words[2] in EXAMPLE_FILES:
                commands.append(words[1:])
    return commands


def test_the_readme_names_the_example_commands():
    kinds = [(c[0], c[1]) for c in readme_commands()]
    assert ("calibrate", "samples.csv") in kinds and ("run", "experiment.csv") in kinds
    assert ("calibrate", "course-sweep.csv") in kinds and ("run", "course.csv") in kinds
    assert ("tune", "course.csv") in kinds


def test_example_files_run_every_readme_command(tmp_path, monkeypatch, capsys):
    assert main(["example", "-o", str(tmp_path / "ikf-example"), "--seed", "0"]) == 0
    out = capsys.readouterr().out
    assert all(f"wrote {tmp_path / 'ikf-example' / name}" in out for name in EXAMPLE_FILES)
    monkeypatch.chdir(tmp_path / "ikf-example")
    for command in readme_commands():
        code = main(command)
        captured = capsys.readouterr()
        assert code == 0, (command, captured.err)
        assert "warning" not in captured.err, (command, captured.err)
        if command[0] == "run" and "--truth" in command:
            assert main(command + ["--json"]) == 0
            filters = json.loads(capsys.readouterr().out)["filters"]
            assert filters["proposed"]["rmse_m"] < filters["dead_reckoning"]["rmse_m"] / 3, command


def test_the_same_seed_writes_the_same_bytes(tmp_path, capsys):
    for folder in ("a", "b"):
        assert main(["example", "-o", str(tmp_path / folder), "--seed", "3"]) == 0
    for name in EXAMPLE_FILES:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert main(["example", "-o", str(tmp_path / "c"), "--seed", "4"]) == 0
    assert (tmp_path / "c" / "course.csv").read_bytes() != (tmp_path / "a" / "course.csv").read_bytes()


@pytest.mark.parametrize("argv, message", [(["--seed", "-1"], "--seed"), (["--seed", "x"], "--seed")])
def test_a_bad_seed_is_one_line(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        main(["example", "-o", str(tmp_path / "d"), *argv])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and message in err


def test_existing_files_are_never_overwritten(tmp_path, capsys):
    own = tmp_path / "rig" / "experiment.csv"
    own.parent.mkdir()
    own.write_text("t,v,ir\n0,0,1\n")
    assert main(["example", "-o", str(own.parent)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "experiment.csv exists; ikf example does not overwrite files" in err
    assert own.read_text() == "t,v,ir\n0,0,1\n" and not (own.parent / "samples.csv").exists()
