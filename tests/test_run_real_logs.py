"""`ikf run` on logs written as real rigs write them: the mistakes that used to give a silent wrong answer.

Each case is refused in one line naming the cause and an existing option (or fix), and the
same log written right runs.
"""

import json

import numpy as np
import pytest

from ikf.cli.main import main
from ikf.core.scenarios import PaperScenario
from ikf.io import model_to_json
from ikf.models.rig import simulate


def run_cli(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *patterns):
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    for pattern in patterns:
        assert pattern in err, err


@pytest.fixture(scope="module")
def paper_log(rig):
    return simulate(PaperScenario(), rig, seed=4)


def write_log(path, log, velocity=None, empty_column=False):
    """The log as a logger writes it: t, v_odo, ir_v, x_enc (and an empty sensor column)."""
    velocity = log.v_odo_mps if velocity is None else velocity
    lines = ["t,v_odo,ir_v,x_enc" + (",ir2" if empty_column else "")]
    for t, v, ir, x in zip(log.time_s, velocity, log.voltage_v, log.x_ref_m):
        reading = "" if np.isnan(ir) else repr(float(ir))
        lines.append(f"{float(t)!r},{float(v)!r},{reading},{float(x)!r}" + ("," if empty_column else ""))
    path.write_text("\n".join(lines) + "\n")
    return path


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


@pytest.mark.parametrize("factor, unit, divide", [(1e3, "milliseconds", "1000"), (1e6, "microseconds", "1e6")])
def test_time_in_ms_or_us_is_refused_naming_its_unit(capsys, paper_log, files, factor, unit, divide):
    folder, model = files
    path = folder / f"t{factor:g}.csv"
    text = write_log(path, paper_log).read_text().splitlines()
    rows = [text[0]] + [",".join([repr(float(r.split(",")[0]) * factor)] + r.split(",")[1:]) for r in text[1:]]
    path.write_text("\n".join(rows) + "\n")
    code, _, err = run_cli(capsys, "run", path, *RUN, "--voltage", "ir_v", "--table", model)
    assert_one_line_error(code, err, f"look like {unit}: ikf expects s", f"divide the column by {divide}")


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
