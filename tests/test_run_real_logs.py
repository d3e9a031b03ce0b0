"""`ikf run` on logs written as real rigs write them: the mistakes that used to give a silent wrong answer.

Each case is refused in one line naming the cause and an existing option (or fix), and the
same log written right runs.
"""

import json

import numpy as np
import pytest

from ikf.core.scenarios import PaperScenario
from ikf.io import model_to_json
from ikf.models.rig import simulate
from log_helpers import assert_one_line_error, run_cli, write_log


@pytest.fixture(scope="module")
def paper_log(rig):
    return simulate(PaperScenario(), rig, seed=4)


@pytest.fixture(scope="module")
def files(tmp_path_factory, paper_log, sensor, table):
    folder = tmp_path_factory.mktemp("real")
    model = folder / "model.json"
    model.write_text(model_to_json(sensor, table))
    return folder, model


RUN = ("--time", "t", "--velocity", "v_odo", "--truth", "x_enc")


def test_a_start_far_from_the_first_readings_is_named(capsys, paper_log, files):
    folder, model = files
    path = write_log(folder / "run.csv", paper_log)
    true_x0 = float(paper_log.x_ref_m[0])
    code, out, err = run_cli(capsys, "run", path, *RUN, "--voltage", "ir_v", "--table", model, "--x0", true_x0,
                             "--json")
    assert code == 0, err
    assert json.loads(out)["filters"]["proposed"]["rmse_m"] < 0.05
    assert "--x0" not in err
    # x0 far off (the filter then rejects every reading and prints dead reckoning's RMSE as the
    # filters'): a warning, since the readings may be what is wrong (fold-back, another column)
    for options in (("--voltage", "ir_v", "--table", model), ("--sensor", f"ir=ir_v:{model}")):
        code, out, err = run_cli(capsys, "run", path, *RUN, *options, "--x0", true_x0 + 0.8, "--json")
        assert code == 0, err
        warned = [w for w in json.loads(out)["warnings"] if w.startswith(f"--x0 {true_x0 + 0.8:g} m is")]
        assert len(warned) == 1 and "leave out --x0" in warned[0] and f"warning: {warned[0]}" in err
    # x0 in centimetres: no sensor reads that far, an error
    code, _, err = run_cli(capsys, "run", path, *RUN, "--voltage", "ir_v", "--table", model, "--x0", 100 * true_x0)
    assert_one_line_error(code, err, "centimetres? --x0 is in m")
    code, _, err = run_cli(capsys, "run", path, *RUN, "--sensor", f"ir=ir_v:{model}", "--x0", 100 * true_x0)
    assert_one_line_error(code, err, "first readings of sensor 'ir'", "centimetres? --x0 is in m")
    code, out, err = run_cli(capsys, "run", path, *RUN, "--sensor", f"ir=ir_v:{model}", "--x0", true_x0, "--json")
    assert code == 0 and "--x0" not in err, err


def test_a_position_given_as_the_velocity_is_refused(capsys, rig, files):
    folder, model = files
    paper_log = simulate(PaperScenario(speed_mps=0.05), rig, seed=4)  # a slow cart: 24 s
    # a cumulative position (m) in the velocity column: plausible values in m/s, so no unit check sees it
    path = write_log(folder / "position.csv", paper_log, velocity=paper_log.x_ref_m)
    travel = float(np.sum(np.diff(paper_log.time_s) * paper_log.x_ref_m[:-1]))
    assert travel > 10 * max(paper_log.x_ref_m.max(), 1.0)  # the premise: far more than the sensor's range
    for sensor_options in (("--voltage", "ir_v", "--table", model), ("--sensor", f"ir=ir_v:{model}")):
        code, _, err = run_cli(capsys, "run", path, *RUN, *sensor_options, "--x0", float(paper_log.x_ref_m[0]))
        assert_one_line_error(code, err, "is the column a position or an encoder count", "--trust-units")
        code, _, err = run_cli(capsys, "run", path, *RUN, *sensor_options, "--trust-units", "--json")
        assert code == 0, err


def test_a_sensor_column_with_no_reading_is_refused(capsys, paper_log, files):
    folder, model = files
    path = write_log(folder / "empty.csv", paper_log, empty_column=True)
    code, _, err = run_cli(capsys, "run", path, *RUN, "--sensor", f"ir=ir_v:{model}", "--sensor", f"ir2=ir2:{model}")
    assert_one_line_error(code, err, "sensor 'ir2': column 'ir2' has no reading", "leave that --sensor out")
    code, _, err = run_cli(capsys, "run", path, *RUN, "--sensor", f"ir=ir_v:{model}", "--json")
    assert code == 0, err


def test_a_velocity_in_cm_per_s_runs_with_velocity_scale(capsys, paper_log, files):
    folder, model = files
    metres = write_log(folder / "m.csv", paper_log)
    centimetres = write_log(folder / "cm.csv", paper_log, velocity=100 * paper_log.v_odo_mps)
    code, _, err = run_cli(capsys, "run", centimetres, *RUN, "--voltage", "ir_v", "--table", model)
    assert_one_line_error(code, err, "looks like cm/s or mm/s", "--velocity-scale 0.01 for cm/s")
    results = []
    for path, scale in ((metres, 1.0), (centimetres, 0.01)):  # the scale is applied before the units check
        code, out, err = run_cli(capsys, "run", path, *RUN, "--voltage", "ir_v", "--table", model,
                                 "--velocity-scale", scale, "--json")
        assert code == 0, err
        results.append(json.loads(out)["filters"])
    for name in ("conventional", "proposed", "dead_reckoning"):
        assert results[1][name]["rmse_m"] == pytest.approx(results[0][name]["rmse_m"], rel=1e-9)


@pytest.mark.parametrize("factor, unit, option", [(1e3, "milliseconds", "ms"), (1e6, "microseconds", "us"),
                                                  (1e9, "nanoseconds", "ns")])
def test_time_in_ms_or_us_is_refused_naming_its_unit(capsys, paper_log, files, factor, unit, option):
    folder, model = files
    path = folder / f"t{factor:g}.csv"
    text = write_log(path, paper_log).read_text().splitlines()
    rows = [text[0]] + [",".join([repr(float(r.split(",")[0]) * factor)] + r.split(",")[1:]) for r in text[1:]]
    path.write_text("\n".join(rows) + "\n")
    code, _, err = run_cli(capsys, "run", path, *RUN, "--voltage", "ir_v", "--table", model)
    assert_one_line_error(code, err, f"look like {unit}: ikf expects s", f"give --time-unit {option}")
    # the option it names reads the log as the same log in seconds
    results = []
    for log, unit_options in ((write_log(folder / "s.csv", paper_log), ()), (path, ("--time-unit", option))):
        code, out, err = run_cli(capsys, "run", log, *RUN, "--voltage", "ir_v", "--table", model, *unit_options,
                                 "--json")
        assert code == 0, err
        results.append(json.loads(out)["filters"])
    for name in ("conventional", "proposed", "dead_reckoning"):
        assert results[1][name]["rmse_m"] == pytest.approx(results[0][name]["rmse_m"], rel=1e-6)


def test_a_fused_run_warns_of_a_reversed_velocity_or_a_sensor_read_backwards(capsys, paper_log, files):
    folder, model = files
    reversed_velocity = write_log(folder / "reversed.csv", paper_log, velocity=-paper_log.v_odo_mps)
    code, _, err = run_cli(capsys, "run", reversed_velocity, *RUN, "--sensor", f"ir=ir_v:{model}")
    assert code == 0 and "warning: the velocity points the wrong way" in err and "--velocity-scale -1" in err, err
    code, _, err = run_cli(capsys, "run", write_log(folder / "right.csv", paper_log), *RUN, "--sensor", f"ir=ir_v:{model}")
    assert code == 0 and "warning" not in err, err
    # a second column whose reading rises with distance (a ranger's), given the IR sensor's falling model
    path = folder / "ranger.csv"
    lines = write_log(path, paper_log).read_text().splitlines()
    ranger = paper_log.x_ref_m + np.random.default_rng(5).normal(0.0, 0.01, paper_log.n_steps)
    path.write_text("\n".join([lines[0] + ",us"] + [f"{row},{float(r)!r}" for row, r in zip(lines[1:], ranger)]) + "\n")
    code, _, err = run_cli(capsys, "run", path, *RUN, "--sensor", f"ir=ir_v:{model}", "--sensor", f"us=us:{model}")
    assert code == 0 and "warning: sensor 'us': its range is anti-correlated" in err, err
    assert "sensor 'ir'" not in err and "velocity points" not in err, err


def test_a_model_in_another_unit_than_the_log_is_refused(capsys, paper_log, files, tmp_path):
    """A model calibrated from readings in mV, given the log in V: no reading falls on its branch."""
    import ikf
    from ikf.models.sweeps import sweep

    folder, _ = files
    sw = sweep("GP2Y0A02YK0F", np.random.default_rng(2))
    keep = np.isfinite(sw.reading)
    millivolts = ikf.save_model(tmp_path / "mv.json", ikf.calibrate({"distance": sw.distance_m[keep],
                                                                      "voltage": 1000 * sw.reading[keep]}))
    assert ikf.load_model(millivolts).sensor.unit != "V"  # the premise: a model in raw units
    path = write_log(folder / "volts.csv", paper_log)
    for options in (("--voltage", "ir_v", "--table", millivolts), ("--sensor", f"ir=ir_v:{millivolts}")):
        for x0 in ((), ("--x0", float(paper_log.x_ref_m[0]))):  # with --x0 it failed on a NaN p0
            code, _, err = run_cli(capsys, "run", path, *RUN, *options, *x0)
            assert_one_line_error(code, err, "is usable: they span", "a model calibrated in another unit")
    # Beside a sensor whose model reads the log, it is a warning: it contributes nothing.
    lines = path.read_text().splitlines()  # the same readings twice, one column per sensor
    both = folder / "both.csv"
    both.write_text("\n".join([lines[0] + ",ir_copy"] + [f"{row},{row.split(',')[2]}" for row in lines[1:]]) + "\n")
    code, _, err = run_cli(capsys, "run", both, *RUN, "--sensor", f"ok=ir_v:{files[1]}", "--sensor",
                           f"mv=ir_copy:{millivolts}", "--x0", float(paper_log.x_ref_m[0]))
    assert code == 0 and "warning: no reading of sensor 'mv' is usable" in err and "contributes nothing" in err, err


def test_replay_from_python_refuses_a_position_as_velocity_as_the_command_does(rig, files):
    """`ikf.replay` and `ikf.replay_fused` (a file or a log) make the travel check of `ikf run`, with its opt-out."""
    import ikf

    folder, model = files
    slow = simulate(PaperScenario(speed_mps=0.05), rig, seed=4)
    path = write_log(folder / "position_api.csv", slow, velocity=slow.x_ref_m)
    columns = dict(time="t", velocity="v_odo", truth="x_enc")
    x0 = float(slow.x_ref_m[0])
    with pytest.raises(ikf.LogError, match=r"position_api\.csv: column 'v_odo': the velocity integrates to a travel"):
        ikf.replay(path, model, voltage="ir_v", x0_m=x0, **columns)
    with pytest.raises(ikf.LogError, match=r"position_api\.csv: column 'v_odo': the velocity integrates to a travel"):
        ikf.replay_fused(path, [ikf.FusedSensor("ir", "ir_v", model)], x0_m=x0, **columns)
    log = ikf.read_log(path, voltage="ir_v", **columns)  # a Log read apart: checked all the same
    with pytest.raises(ikf.LogError, match="is the column a position or an encoder count"):
        ikf.replay(log, model, x0_m=x0)
    assert ikf.replay(path, model, voltage="ir_v", x0_m=x0, check_units=False, **columns).filters is not None
    assert ikf.replay(log, model, x0_m=x0, check_units=False).filters is not None
    assert ikf.replay_fused(path, [ikf.FusedSensor("ir", "ir_v", model)], x0_m=x0, check_units=False,
                            **columns).filters is not None


def _figures(capsys, path, options, *extra):
    code, out, err = run_cli(capsys, "run", path, *RUN, *options, *extra, "--json")
    assert code == 0, err
    return {name: f["rmse_m"] for name, f in json.loads(out)["filters"].items()}


@pytest.mark.parametrize("fused", [False, True], ids=["one sensor", "fused"])
def test_a_truth_in_cm_or_mm_runs_with_truth_unit(capsys, paper_log, files, fused):
    folder, model = files
    options = ("--sensor", f"ir=ir_v:{model}") if fused else ("--voltage", "ir_v", "--table", model)
    metres = write_log(folder / "truth_m.csv", paper_log)
    expected = _figures(capsys, metres, options)
    for unit, factor in (("cm", 100.0), ("mm", 1000.0)):
        path = write_log(folder / f"truth_{unit}.csv", paper_log, truth=factor * paper_log.x_ref_m)
        code, _, err = run_cli(capsys, "run", path, *RUN, *options)
        assert_one_line_error(code, err, f"truth_{unit}.csv: column 'x_enc'", "give --truth-unit cm or --truth-unit mm")
        figures = _figures(capsys, path, options, "--truth-unit", unit)  # the same as the log in metres
        assert figures.keys() == expected.keys()
        for name, rmse in expected.items():
            assert figures[name] == pytest.approx(rmse, rel=1e-9), name
    # metres read as millimetres: implausibly near, refused naming the way out
    code, _, err = run_cli(capsys, "run", metres, *RUN, *options, "--truth-unit", "mm")
    assert_one_line_error(code, err, "column 'x_enc'", "read as mm", "leave out --truth-unit mm")
    # a units row that says cm under a truth read in m
    path = write_log(folder / "truth_row.csv", paper_log, truth=100 * paper_log.x_ref_m, units_row="s,m/s,V,cm")
    code, _, err = run_cli(capsys, "run", path, *RUN, *options)
    assert_one_line_error(code, err, "the units row gives 'cm' for column 'x_enc'", "give --truth-unit cm")
    assert _figures(capsys, path, options, "--truth-unit", "cm").keys() == expected.keys()


def test_the_truth_unit_option_is_documented_as_calibrates_distance_unit(capsys):
    for command in ("run", "tune", "report"):
        with pytest.raises(SystemExit):
            run_cli(capsys, command, "--help")
        out = capsys.readouterr().out
        assert "--truth-unit {m,cm,mm}" in out and "the unit of the --truth column (default m)" in " ".join(out.split())


def test_a_filter_locked_out_of_a_short_range_sensor_by_its_own_spread_is_told_to_tune(capsys, tmp_path):
    # As on a real course log with a GP2Y0A02YK0F: the robot drives far beyond a short range
    # sensor's branch on a commanded velocity; with the default process noise the spread grows
    # wider than the range, no prediction then lies far enough inside it, and the filter rides
    # dead reckoning to the end, though the robot comes back into range.
    from ikf.estimation.study import NOT_OBSERVABLE, replay
    from ikf.models.calibration import calibrate
    from ikf.models.log import Log
    from ikf.models.sweeps import sweep

    rng = np.random.default_rng(3)
    sw = sweep("GP2Y0A41SK", rng)
    found = calibrate(sw.distance_m, sw.reading)
    t = np.arange(0.0, 80.0, 1 / 17)
    x = 1.6 - 1.45 * np.cos(2 * np.pi * t / 80.0)  # from 0.15 m out to 3.05 m and back
    v_true = np.gradient(x, t)
    clean = sw.model.clean(x)
    noisy = clean + sw.model.noise_std(clean) * rng.standard_normal(t.size)
    voltage = np.round(noisy / sw.model.step) * sw.model.step
    log = Log(t, 0.85 * v_true, voltage, x)
    default = replay(log, found.sensor, found.table)
    locked = [w for w in default.warnings if "took no reading" in w]
    assert len(locked) == 1 and "`ikf tune`" in locked[0], default.warnings
    status = default.estimates["proposed"].result.status
    back = (t > 60.0) & (x < found.branch.far_m - 0.05)  # the robot back inside the branch, its last 6 s
    assert back.sum() > 80 and np.all(status[back] == NOT_OBSERVABLE)
    small = replay(log, found.sensor, found.table, q1=0.01)  # a process noise of the drive's size
    assert not any("took no reading" in w for w in small.warnings)
    assert np.mean(small.estimates["proposed"].result.status[back] == 0) > 0.5
    errors = [np.abs(r.estimates["proposed"].x_hat_m[back] - x[back]).mean() for r in (small, default)]
    assert errors[0] < errors[1], errors
