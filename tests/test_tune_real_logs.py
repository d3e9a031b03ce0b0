"""`ikf tune` (and `ikf report --log`) on logs written as real rigs write them: refused or warned
of exactly as `ikf run` refuses or warns of the same log, in the same words.

Every case runs `ikf run` and `ikf tune` with the same options on the same file and compares
what they print on stderr after the command's name; each case would pass `tune` (exit 0,
silently, or with another message) without the check under test.
"""

from __future__ import annotations

import numpy as np
import pytest

import ikf
from ikf.core.scenarios import PaperScenario
from ikf.io import model_to_json
from ikf.models.rig import simulate
from log_helpers import assert_one_line_error, run_cli, write_log

COLUMNS = ("--time", "t", "--velocity", "v_odo", "--truth", "x_enc")
MODES = {"one sensor": lambda model: ("--voltage", "ir_v", "--table", model),
         "fused": lambda model: ("--sensor", f"ir=ir_v:{model}")}


@pytest.fixture(scope="module")
def paper_log(rig):
    return simulate(PaperScenario(), rig, seed=4)


@pytest.fixture(scope="module")
def slow_log(rig):
    return simulate(PaperScenario(speed_mps=0.05), rig, seed=4)  # a slow cart: 24 s


@pytest.fixture(scope="module")
def folder(tmp_path_factory, sensor, table):
    folder = tmp_path_factory.mktemp("tune_real")
    (folder / "model.json").write_text(model_to_json(sensor, table))
    return folder


def _position(folder, log, slow):
    return write_log(folder / "position.csv", slow, velocity=slow.x_ref_m), ("--x0", float(slow.x_ref_m[0]))


def _milliseconds(folder, log, slow):
    return write_log(folder / "ms.csv", log, time=1000 * log.time_s), ()


def _cm_per_s(folder, log, slow):
    return write_log(folder / "cmps.csv", log, velocity=100 * log.v_odo_mps), ()


def _truth_cm(folder, log, slow):
    return write_log(folder / "truth_cm.csv", log, truth=100 * log.x_ref_m), ()


def _millivolts(folder, log, slow):
    from ikf.models.log import Log

    mv = Log(log.time_s, log.v_odo_mps, 1000 * log.voltage_v, log.x_ref_m)
    return write_log(folder / "mv.csv", mv), ()


def _x0_cm(folder, log, slow):
    return write_log(folder / "x0.csv", log), ("--x0", 100 * float(log.x_ref_m[0]))


#: (log, what the refusal says in each mode)
REFUSED = {
    "a position as the velocity": (_position, {"one sensor": "is the column a position or an encoder count",
                                               "fused": "is the column a position or an encoder count"}),
    "time in ms": (_milliseconds, {"one sensor": "look like milliseconds", "fused": "look like milliseconds"}),
    "velocity in cm/s": (_cm_per_s, {"one sensor": "--velocity-scale 0.01 for cm/s",
                                     "fused": "--velocity-scale 0.01 for cm/s"}),
    "truth in cm": (_truth_cm, {"one sensor": "give --truth-unit cm", "fused": "give --truth-unit cm"}),
    "readings in mV": (_millivolts, {"one sensor": "voltage values up to", "fused": "no reading of sensor 'ir' is usable"}),
    "--x0 in cm": (_x0_cm, {"one sensor": "centimetres? --x0 is in m", "fused": "centimetres? --x0 is in m"}),
}


def _tail(err: str, command: str) -> str:
    assert err.startswith(f"ikf {command}: "), err
    return err[len(f"ikf {command}: "):]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", REFUSED)
def test_tune_refuses_what_run_refuses_in_the_same_words(capsys, folder, paper_log, slow_log, case, mode):
    write, expected = REFUSED[case]
    path, extra = write(folder, paper_log, slow_log)
    options = (*COLUMNS, *MODES[mode](folder / "model.json"), *extra)
    code, _, run_err = run_cli(capsys, "run", path, *options)
    assert_one_line_error(code, run_err, expected[mode], str(path))
    code, _, tune_err = run_cli(capsys, "tune", path, *options, "-o", folder / "fit.json")
    assert_one_line_error(code, tune_err, expected[mode])
    assert _tail(tune_err, "tune") == _tail(run_err, "run")
    assert not (folder / "fit.json").exists()


@pytest.mark.parametrize("mode", MODES)
def test_tune_takes_trust_units_as_run_does(capsys, folder, paper_log, slow_log, mode):
    path, extra = _position(folder, paper_log, slow_log)
    options = (*COLUMNS, *MODES[mode](folder / "model.json"), *extra, "--trust-units")
    code, _, err = run_cli(capsys, "run", path, *options, "--json")
    assert code == 0, err
    out = folder / f"trusted-{mode.replace(' ', '_')}.json"
    code, _, err = run_cli(capsys, "tune", path, *options, "-o", out)
    assert code == 0 and out.exists(), err


def test_tune_refuses_an_empty_sensor_column_as_run_does(capsys, folder, paper_log):
    path = write_log(folder / "empty.csv", paper_log, empty_column=True)
    model = folder / "model.json"
    options = (*COLUMNS, "--sensor", f"ir=ir_v:{model}", "--sensor", f"ir2=ir2:{model}")
    errors = []
    for command in ("run", "tune"):
        code, _, err = run_cli(capsys, command, path, *options, *(("-o", folder / "e.json") if command == "tune" else ()))
        assert_one_line_error(code, err, "sensor 'ir2': column 'ir2' has no reading", "leave that --sensor out")
        errors.append(_tail(err, command))
    assert errors[0] == errors[1]


def test_tune_refuses_voltage_and_table_beside_sensor_as_run_does(capsys, folder, paper_log):
    path = write_log(folder / "both.csv", paper_log)
    model = folder / "model.json"
    options = (*COLUMNS, "--sensor", f"ir=ir_v:{model}", "--voltage", "ir_v")
    for command in ("run", "tune"):
        code, _, err = run_cli(capsys, command, path, *options, *(("-o", folder / "b.json") if command == "tune" else ()))
        assert_one_line_error(code, err, "--sensor replaces --voltage and --table")


def _reversed(folder, log):
    return write_log(folder / "reversed.csv", log, velocity=-log.v_odo_mps), ()


def _far_x0(folder, log):
    return write_log(folder / "far.csv", log), ("--x0", float(log.x_ref_m[0]) + 0.8)


#: (log, a warning both commands give, in each mode)
WARNED = {
    "a reversed velocity": (_reversed, "the velocity points the wrong way"),
}


@pytest.mark.parametrize("mode", MODES)
def test_a_far_x0_is_a_warning_for_run_and_nothing_to_fit_for_tune(capsys, folder, paper_log, mode):
    # 0.8 m from the start the readings lie off the predicted branch: run warns and dead-reckons,
    # tune would write the defaults back as a fit from no reading at all.
    path, extra = _far_x0(folder, paper_log)
    options = (*COLUMNS, *MODES[mode](folder / "model.json"), *extra)
    code, _, run_err = run_cli(capsys, "run", path, *options)
    assert code == 0 and any("m from the 1.0" in w for w in _warnings(run_err)), run_err
    out = folder / "far.json"
    code, _, tune_err = run_cli(capsys, "tune", path, *options, "-o", out)
    assert_one_line_error(code, tune_err, "only 0 readings enter the likelihood", "nothing to fit: a start (--x0, or the one the readings suggest) far")
    assert not out.exists()


def _warnings(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("warning: ")]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", WARNED)
def test_tune_warns_of_what_run_warns_of_in_the_same_words(capsys, folder, paper_log, case, mode):
    write, expected = WARNED[case]
    path, extra = write(folder, paper_log)
    options = (*COLUMNS, *MODES[mode](folder / "model.json"), *extra)
    code, _, run_err = run_cli(capsys, "run", path, *options)
    assert code == 0, run_err
    out = folder / "warned.json"
    code, _, tune_err = run_cli(capsys, "tune", path, *options, "-o", out)
    assert code == 0 and out.exists(), tune_err
    assert any(expected in w for w in _warnings(run_err)), run_err
    assert _warnings(tune_err) == _warnings(run_err)
    # the right log: no warning from either
    right = write_log(folder / "right.csv", paper_log)
    code, _, err = run_cli(capsys, "tune", right, *COLUMNS, *MODES[mode](folder / "model.json"), "-o", out)
    assert code == 0 and not _warnings(err), err


def test_tune_from_python_checks_the_log_as_replay_does(folder, paper_log, slow_log):
    model = folder / "model.json"
    columns = dict(time="t", velocity="v_odo", truth="x_enc")
    path, _ = _reversed(folder, paper_log)
    found = ikf.tune(path, model, voltage="ir_v", **columns)
    assert found.warnings == ikf.replay(path, model, voltage="ir_v", **columns).warnings
    assert any("points the wrong way" in w for w in found.warnings)
    sensors = [ikf.FusedSensor("ir", "ir_v", model)]
    found = ikf.tune_fused(path, sensors, **columns)
    assert found.warnings == ikf.replay_fused(path, sensors, **columns).warnings
    assert set(found.fit.r_scale) == {"ir"}
    path, (_, x0) = _position(folder, paper_log, slow_log)
    with pytest.raises(ikf.LogError, match=r"position\.csv: column 'v_odo': the velocity integrates"):
        ikf.tune(path, model, voltage="ir_v", x0_m=x0, **columns)
    with pytest.raises(ikf.LogError, match=r"position\.csv: column 'v_odo': the velocity integrates"):
        ikf.tune_fused(path, sensors, x0_m=x0, **columns)
    assert np.isfinite(ikf.tune(path, model, voltage="ir_v", x0_m=x0, check_units=False, **columns).fit.q0_m2)


REPORT_LOG = ("--time", "t", "--velocity", "v_odo", "--voltage", "ir_v", "--truth", "x_enc")


@pytest.mark.parametrize("case", ["a position as the velocity", "truth in cm", "velocity in cm/s", "readings in mV"])
def test_report_refuses_a_log_as_run_does_before_any_work(capsys, folder, paper_log, slow_log, case):
    """`ikf report --log` replays the log as `ikf run` does: refused first, in run's words, naming its options."""
    write, expected = REFUSED[case]
    path, _ = write(folder, paper_log, slow_log)
    model = folder / "model.json"
    code, _, run_err = run_cli(capsys, "run", path, *REPORT_LOG, "--table", model)
    assert_one_line_error(code, run_err, expected["one sensor"], str(path))
    pdf = folder / "report.pdf"
    code, _, err = run_cli(capsys, "report", "-o", pdf, "--table", model, "--log", path, *REPORT_LOG, "--quick",
                           "--quiet")
    assert_one_line_error(code, err)
    assert _tail(err, "report") == _tail(run_err, "run")
    assert not pdf.exists()


def test_report_records_the_truth_unit_and_velocity_scale_in_its_command(tmp_path):
    from ikf.cli.main import build_parser
    from ikf.cli.report import content_command

    args = build_parser().parse_args(["report", "--log", "run.csv", *REPORT_LOG, "--truth-unit", "cm",
                                      "--velocity-scale", "0.01"])
    assert content_command(args, 20).endswith("--truth x_enc --truth-unit cm --velocity-scale 0.01")
    args = build_parser().parse_args(["report", "--log", "run.csv", *REPORT_LOG])
    assert "--truth-unit" not in content_command(args, 20) and "--velocity-scale" not in content_command(args, 20)
