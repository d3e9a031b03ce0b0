"""Property-based fuzzing of the command line (issue 13): malformed CSV logs, JSON model
files, TOML/JSON system files and option values, run in-process through
:func:`ikf.cli.main.main`.

Every refused input must end with exit status 2 and exactly one line on stderr, no
traceback, and no output file created or changed. The normal suite runs a few examples
per property; ``IKF_FUZZ_EXAMPLES=2000 python -m pytest tests/test_fuzz.py -n 2`` runs
them long (see CONTRIBUTING.md).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ikf.cli.main import main
from ikf.io import model_to_json

EXAMPLES = int(os.environ.get("IKF_FUZZ_EXAMPLES", "8"))
fuzz = settings(max_examples=EXAMPLES, deadline=None, derandomize=EXAMPLES <= 50,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

#: What a pre-existing output holds before a refused command: it must still hold it after.
KEPT = "an older result the user still needs\n"
HEADER = ["t", "v_odo", "ir_v", "x_enc"]
RUN_COLUMNS = ["--time", "t", "--velocity", "v_odo", "--voltage", "ir_v", "--truth", "x_enc"]


def valid_rows(n: int = 12) -> list[list[str]]:
    return [[f"{0.01 * k:.2f}", "0.1", f"{1.2 - 0.01 * k:.3f}", f"{0.8 + 0.001 * k:.3f}"] for k in range(n)]


def cli(capsys, folder: Path, argv: list, outputs: list[Path]):
    """Run ``ikf argv``; return (status, stderr) after checking the outputs were kept as they were."""
    for path in outputs:
        path.write_text(KEPT)
    before = sorted(p.name for p in folder.iterdir())
    try:
        status = main([str(a) for a in argv])
    except SystemExit as stop:  # argparse
        status = stop.code
    _, err = capsys.readouterr()
    if status != 0:
        assert all(p.read_text() == KEPT for p in outputs), "a refused command changed its output file"
        assert sorted(p.name for p in folder.iterdir()) == before, "a refused command left a file behind"
    return status, err


def assert_refused(status, err):
    assert status == 2, err
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err and err.startswith("ikf"), err


def scratch(tmp_path: Path) -> Path:
    return Path(tempfile.mkdtemp(dir=tmp_path))


# -- CSV logs ---------------------------------------------------------------------------------

cell_text = st.one_of(
    st.sampled_from(["1_0", "inf", "-inf", "nan", "", " ", "1e999", "0x10", "1,5", "١", "½", "NaN", "1e",
                     "--1", "1..2", "\x00", "\"", "#", "\n", "\r", "é", "\ufeff"]),
    st.text(max_size=8))


@st.composite
def broken_logs(draw):
    """A small log with at least one mutation that makes it unusable, as bytes."""
    rows = valid_rows(draw(st.integers(2, 12)))
    header = list(HEADER)
    kind = draw(st.sampled_from(["cell", "time order", "duplicate header", "extra cells", "missing column",
                                 "header only", "empty", "latin-1", "utf-16", "binary", "truncated gzip"]))
    if kind == "cell":  # a required cell that is not a finite number
        k = draw(st.integers(0, len(rows) - 1))
        column = draw(st.sampled_from([0, 1, 3]))
        bad = draw(cell_text.filter(lambda c: not _finite_ascii_number(c)
                                    and not (column == 0 and c.lstrip().startswith("#"))))  # a comment line
        rows[k][column] = '"' + bad.replace('"', '""') + '"'
    elif kind == "time order":
        k = draw(st.integers(1, len(rows) - 1))
        rows[k][0] = rows[k - 1][0]
    elif kind == "duplicate header":
        header[draw(st.integers(1, 3))] = "t"
    elif kind == "extra cells":
        rows[draw(st.integers(0, len(rows) - 1))].append(draw(st.sampled_from(["1", "x", "0.5"])))
    elif kind == "missing column":
        header[draw(st.integers(0, 3))] = draw(st.sampled_from(["time", "T", "v", "x enc", ""]))
    elif kind == "header only":
        rows = []
    text = ",".join(header) + "\n" + "".join(",".join(r) + "\n" for r in rows)
    if kind == "empty":
        return draw(st.sampled_from([b"", b"\n\n", b"# only a comment\n", b"\xef\xbb\xbf"]))
    if kind == "latin-1":
        return ("# température\n" + text).encode("latin-1")
    if kind == "utf-16":
        return text.encode("utf-16")
    if kind == "binary":
        return b"\xff\xfe\x00" + draw(st.binary(max_size=64))
    if kind == "truncated gzip":
        import gzip

        packed = gzip.compress(text.encode())
        return packed[:draw(st.integers(2, len(packed) - 9))]
    return text.encode()


def _finite_ascii_number(text: str) -> bool:
    import math
    import re

    text = text.strip()
    return bool(re.fullmatch(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?", text, re.ASCII)) and math.isfinite(float(text))


@fuzz
@given(data=broken_logs(), command=st.sampled_from(["run", "calibrate", "report"]))
def test_a_broken_log_is_refused_in_one_line_and_touches_no_output(capsys, tmp_path, data, command):
    folder = scratch(tmp_path)
    log = folder / "log.csv"
    log.write_bytes(data)
    out = folder / ("out.pdf" if command == "report" else "out.file")
    argv = {"run": ["run", log, *RUN_COLUMNS, "-o", out],
            "calibrate": ["calibrate", log, "--distance", "x_enc", "--voltage", "ir_v", "-o", out],
            "report": ["report", "--log", log, *RUN_COLUMNS, "--quiet", "-o", out]}[command]
    assert_refused(*cli(capsys, folder, argv, [out]))


@fuzz
@given(data=st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_arbitrary_bytes_as_a_log_never_crash(capsys, tmp_path, data):
    folder = scratch(tmp_path)
    (folder / "log.csv").write_bytes(data)
    status, err = cli(capsys, folder, ["run", folder / "log.csv", *RUN_COLUMNS, "-o", folder / "o.csv"],
                      [folder / "o.csv"])
    assert_refused(status, err)  # no header with these columns can arise from 200 random bytes


# -- JSON model files -------------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12)


def _leaves(document, path=()):
    if isinstance(document, dict):
        for key, value in document.items():
            yield from _leaves(value, path + (key,))
    elif isinstance(document, list):
        for i, value in enumerate(document):
            yield from _leaves(value, path + (i,))
    yield path


@st.composite
def broken_models(draw, sensor, table):
    """The built-in model file with one part replaced by a random JSON value, or damaged text."""
    document = json.loads(model_to_json(sensor, table))
    kind = draw(st.sampled_from(["replace", "text", "constant"]))
    if kind == "text":
        text = model_to_json(sensor, table)
        cut = draw(st.integers(0, len(text) - 2))
        return (text[:cut] + draw(st.sampled_from(["", "}", ",", "]", "\x00", "NaN"]))).encode()
    if kind == "constant":
        return model_to_json(sensor, table).replace("0.95", draw(st.sampled_from(["NaN", "Infinity", "-Infinity"])),
                                                    1).encode()
    paths = [p for p in _leaves(document) if p and p[0] not in ("calibration",)]
    path = draw(st.sampled_from(paths))
    value = draw(json_values)
    target = document
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return json.dumps(document).encode()


@fuzz
@given(data=st.data())
def test_a_damaged_model_file_never_crashes(capsys, tmp_path, sensor, table, data):
    folder = scratch(tmp_path)
    model = folder / "model.json"
    model.write_bytes(data.draw(broken_models(sensor, table)))
    log = folder / "log.csv"
    log.write_text(",".join(HEADER) + "\n" + "".join(",".join(r) + "\n" for r in valid_rows()))
    out = folder / "out.csv"
    status, err = cli(capsys, folder, ["run", log, *RUN_COLUMNS, "--table", model, "-o", out], [out])
    if status != 0:  # a replaced name or source text can leave a valid model
        assert_refused(status, err)


# -- system files -----------------------------------------------------------------------------

SYSTEM = """[system]
name = "paper"
step = 0.01
stop = 1.0
truth = "rig.x_ref"

[fmus.rig]
path = "rig.fmu"
parameters = { mode = 1 }

[fmus.sensor]
path = "sensor.fmu"
parameters = { seed = 3, run = 0 }

[[connections]]
from = "rig.x"
to = "sensor.distance"
"""


@st.composite
def broken_systems(draw):
    """A system description (TOML or JSON) whose FMU files do not exist, damaged at random."""
    text = SYSTEM
    for _ in range(draw(st.integers(0, 3))):
        at = draw(st.integers(0, len(text)))
        text = text[:at] + draw(st.sampled_from(["", "=", "[", "]", "\"", "\n", "nan", "1e999", "true", "-1",
                                                 "4294967296", "x", "\x00", "é", "{", "}", ".", "->"])) + \
            text[at + draw(st.integers(0, 4)):]
    if draw(st.booleans()):
        return ".toml", text.encode()
    document = {"system": {"step": draw(json_values), "stop": draw(json_values)},
                "fmus": draw(st.dictionaries(st.text(max_size=5), json_values, max_size=3)),
                "connections": draw(json_values)}
    return ".json", json.dumps(document).encode()


@fuzz
@given(system=broken_systems())
def test_a_broken_system_file_is_refused_in_one_line(capsys, tmp_path, system):
    folder = scratch(tmp_path)
    suffix, data = system
    path = folder / f"system{suffix}"
    path.write_bytes(data)
    out = folder / "out.csv"
    assert_refused(*cli(capsys, folder, ["cosim", path, "-o", out], [out]))


# -- option values ----------------------------------------------------------------------------

bad_numbers = st.one_of(st.sampled_from(["nan", "inf", "-inf", "0", "-0", "-1", "1e999", "", " ", "1_0e-3",
                                         "abc", "0x1p-3", "--", "1e", "NaN"]),
                        st.floats(max_value=0.0).map(repr),
                        st.text(max_size=6).filter(lambda t: not _finite_ascii_number(t)))
bad_counts = st.one_of(st.sampled_from(["0", "-1", "1.5", "1e3", "", "abc", "99999999999999999999999999" * 200]),
                       st.integers(max_value=0).map(str))
bad_seeds = st.one_of(st.sampled_from(["-1", "1.0", "", "x", "4294967296", str(2 ** 31)]),
                      st.integers(max_value=-1).map(str), st.integers(min_value=2 ** 31).map(str))


@st.composite
def bad_options(draw):
    """A command with one option given a value it must refuse (before any work)."""
    which = draw(st.sampled_from(["simulate:q", "simulate:r", "simulate:seeds", "run:x0", "run:p0", "cosim:step",
                                  "cosim:stop", "cosim:seed", "report:seed", "calibrate:bins", "simulate:seed",
                                  "simulate:noise-scale", "simulate:max-hours", "cosim:max-hours", "gains:dt",
                                  "gains:q", "gains:r"]))
    command, option = which.split(":")
    value = draw({"seeds": bad_counts, "bins": bad_counts,
                  "seed": bad_seeds if command in ("cosim", "report") else bad_counts.filter(lambda v: v != "0")}
                 .get(option, bad_numbers))
    base = {"simulate": ["simulate"], "run": ["run", "LOG", *RUN_COLUMNS], "cosim": ["cosim", "SYS"],
            "report": ["report", "--quiet"], "calibrate": ["calibrate", "LOG", "--distance", "x_enc",
                                                           "--voltage", "ir_v"], "gains": ["gains"]}[command]
    return base + ["-o", "OUT"] * (command != "simulate") + [f"--{option}={value}"]


@fuzz
@given(argv=bad_options())
def test_a_bad_option_value_is_refused_in_one_line(capsys, tmp_path, argv):
    folder = scratch(tmp_path)
    places = {"LOG": folder / "log.csv", "SYS": folder / "s.toml", "OUT": folder / "out.file"}
    places["LOG"].write_text(",".join(HEADER) + "\n" + "".join(",".join(r) + "\n" for r in valid_rows()))
    places["SYS"].write_text(SYSTEM)
    assert_refused(*cli(capsys, folder, [places.get(a, a) for a in argv], [places["OUT"]]))

