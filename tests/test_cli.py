import json
import subprocess
import sys

import numpy as np
import pytest

from ikf.cli.main import main
from ikf.io import read_model
from ikf.models.rig import simulate
from ikf.core.scenarios import PaperScenario


def run_cli(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def write_csv(path, header, rows):
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(str(x) for x in row) for row in rows) + "\n")
    return path


@pytest.fixture(scope="module")
def log_csv(tmp_path_factory, rig):
    log = simulate(PaperScenario(), rig, seed=9)
    path = tmp_path_factory.mktemp("logs") / "run.csv"
    rows = zip(log.time_s, log.v_odo_mps, log.voltage_v, log.x_ref_m)
    return write_csv(path, ["t", "v_odo", "ir_v", "x_enc"], [[repr(float(c)) for c in r] for r in rows])


@pytest.fixture(scope="module")
def calibration_csv(tmp_path_factory, sensor, table):
    rng = np.random.default_rng(12)
    distance = sensor.distance(rng.uniform(0.5, 2.5, 40_000))
    clean = sensor.voltage(distance)
    voltage = clean + table.nearest_std(clean) * rng.standard_normal(distance.size)
    path = tmp_path_factory.mktemp("cal") / "cal.csv"
    return write_csv(path, ["dist_m", "volts"], zip(distance, voltage))


def test_simulate_json_has_the_documented_names(capsys):
    code, out, err = run_cli(capsys, "simulate", "--seeds", "20", "--seed", "3", "--json")
    assert code == 0
    data = json.loads(out)
    for name in ("conventional", "proposed", "oracle"):
        assert set(data["filters"][name]) >= {"mean_error_m", "mean_abs_error_m", "rmse_m", "max_abs_error_m",
                                              "missed_fraction"}
    assert data["best_constant"]["r_m2"] > 0 and data["runs"] == 20 and data["seed"] == 3
    assert data["r_conventional_m2"] > 0 and data["q_m2"] > 0


def test_simulate_prints_the_table_beside_the_papers_figures(capsys):
    code, out, _ = run_cli(capsys, "simulate", "--seeds", "10")
    assert code == 0
    assert "Table 1 analog" in out and "-3.1809" in out and "-0.6032" in out
    assert "conventional R" in out and "pooled variance" in out and "best constant" in out


def test_calibrate_then_run_with_the_table(capsys, tmp_path, calibration_csv, log_csv, sensor):
    model = tmp_path / "model.json"
    code, out, err = run_cli(capsys, "calibrate", str(calibration_csv), "--distance", "dist_m",
                             "--voltage", "volts", "-o", str(model))
    assert code == 0, err
    assert f"wrote {model}" in out and "std mV" in out
    fitted, noise = read_model(model)
    assert noise.n_bins == 10 and fitted.distance_span_m[0] > 0.19
    out_csv = tmp_path / "estimates.csv"
    code, out, err = run_cli(capsys, "run", str(log_csv), "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v",
                             "--truth", "x_enc", "--table", str(model), "-o", str(out_csv), "--json")
    assert code == 0, err
    data = json.loads(out)
    assert set(data["filters"]) >= {"conventional", "proposed", "dead_reckoning"}
    # The calibrated model does about as well as the true one (the built-in table) on the same log.
    code, out, err = run_cli(capsys, "run", str(log_csv), "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v",
                             "--truth", "x_enc", "--json")
    builtin = json.loads(out)["filters"]["proposed"]["rmse_m"]
    assert data["filters"]["proposed"]["rmse_m"] < 1.5 * builtin
    header = out_csv.read_text().splitlines()[0].split(",")
    assert {"time_s", "x_hat_proposed_m", "sigma_proposed_m", "x_hat_conventional_m", "truth_m",
            "status_proposed"} <= set(header)


def test_run_without_truth_gives_estimates_only(capsys, tmp_path, log_csv):
    out_csv = tmp_path / "e.csv"
    code, out, _ = run_cli(capsys, "run", str(log_csv), "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v",
                           "-o", str(out_csv))
    assert code == 0 and "no --truth column" in out and out_csv.exists()
    code, out, _ = run_cli(capsys, "run", str(log_csv), "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v",
                           "--json")
    assert "filters" not in json.loads(out)


def sensor_distance_of_one_volt():
    from ikf.models.defaults import default_sensor

    return default_sensor().distance(1.0)


def test_dropped_voltages_are_missed_observations(capsys, tmp_path):
    rows = [[0.01 * k, 0.0, "" if k % 3 == 0 else 1.0, 0.611] for k in range(30)]
    path = write_csv(tmp_path / "gaps.csv", ["t", "v", "V", "x"], rows)
    code, out, _ = run_cli(capsys, "run", str(path), "--time", "t", "--velocity", "v", "--voltage", "V",
                           "--truth", "x", "--json")
    assert code == 0
    data = json.loads(out)
    assert data["missed_readings"] == {"dropped sample": 10}
    # ten dropped; the robust start takes the median of the first readings, all still measurements
    assert data["filters"]["proposed"]["missed_fraction"] == pytest.approx(10 / 30)
    assert data["start"]["x0_m"] == pytest.approx(float(sensor_distance_of_one_volt()), abs=1e-9)


def bad_log(tmp_path, kind):
    header = ["t", "v", "V", "x"]
    rows = [[0.01 * k, 0.1, 1.0, 0.6] for k in range(10)]
    if kind == "unsorted":
        rows[5][0] = 0.01
    elif kind == "duplicate":
        rows[5][0] = rows[4][0]
    elif kind == "nan velocity":
        rows[6][1] = "nan"
    elif kind == "commented":  # comment and blank lines still count as lines
        rows[6][1] = "nan"
        path = write_csv(tmp_path / "commented.csv", header, rows)
        path.write_text("# rig 3, run 7\n\n" + path.read_text().replace("\n", "\n# a note\n", 1))
        return path
    elif kind == "text cell":
        rows[2][2] = "1,2".replace(",", ";")
    elif kind == "empty":
        return (tmp_path / "empty.csv").write_text("") or tmp_path / "empty.csv"
    elif kind == "header only":
        return write_csv(tmp_path / "h.csv", header, [])
    return write_csv(tmp_path / f"{kind.replace(' ', '_')}.csv", header, rows)


@pytest.mark.parametrize("kind, column, message", [
    ("missing column", "speed", r"no column 'speed'; the file has columns 't', 'v', 'V', 'x'"),
    ("unsorted", "v", r"line 7: column 't': time must increase strictly, but 0\.01 s \(decreasing\) follows 0\.04 s"),
    ("duplicate", "v", r"line 7: column 't': time must increase strictly, but 0\.04 s \(duplicate\) follows 0\.04 s"),
    ("commented", "v", r"line 11: column 'v' is empty or NaN"),
    ("nan velocity", "v", r"line 8: column 'v' is empty or NaN"),
    ("text cell", "v", r"line 4: column 'V' holds '1;2', not a number"),
    ("empty", "v", r"the file is empty"),
    ("header only", "v", r"has a header but no data rows"),
])
def test_bad_logs_end_in_one_line_and_exit_2(capsys, tmp_path, kind, column, message):
    path = bad_log(tmp_path, kind)
    code, out, err = run_cli(capsys, "run", str(path), "--time", "t", "--velocity", column, "--voltage", "V",
                             "--truth", "x")
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("ikf run: error: ") and "Traceback" not in err
    assert __import__("re").search(message, err), err


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["noise_table"].update(edges_v=d["noise_table"]["edges_v"][::-1]), "bin edges must be strictly increasing"),
    (lambda d: d["noise_table"]["variance_v2"].__setitem__(2, -1e-4), "bin 2 has a negative variance"),
    (lambda d: d.pop("sensor"), "missing section 'sensor'"),
    (lambda d: d.update(format="something"), "not an ikf sensor model"),
])
def test_bad_tables_end_in_one_line(capsys, tmp_path, log_csv, edit, message):
    from ikf.io import model_to_json
    from ikf.models.defaults import default_noise_table, default_sensor

    document = json.loads(model_to_json(default_sensor(), default_noise_table()))
    edit(document)
    path = tmp_path / "table.json"
    path.write_text(json.dumps(document))
    code, _, err = run_cli(capsys, "run", str(log_csv), "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v",
                           "--table", str(path))
    assert code == 2 and message in err and err.count("\n") == 1


def test_other_user_mistakes(capsys, tmp_path, log_csv, calibration_csv):
    code, _, err = run_cli(capsys, "run", str(tmp_path / "nope.csv"), "--time", "t", "--velocity", "v",
                           "--voltage", "V")
    assert code == 2 and "no such file" in err
    (tmp_path / "broken.json").write_text("{not json")
    code, _, err = run_cli(capsys, "simulate", "--table", str(tmp_path / "broken.json"))
    assert code == 2 and "not valid JSON" in err
    code, _, err = run_cli(capsys, "calibrate", str(calibration_csv), "--distance", "dist_m", "--voltage", "volts",
                           "-o", str(tmp_path / "missing-folder" / "m.json"))
    assert code == 2 and "folder" in err and "does not exist" in err
    code, _, err = run_cli(capsys, "calibrate", str(calibration_csv), "--distance", "dist_m", "--voltage", "volts",
                           "--vmax", "2.7", "--min-count", "5000", "-o", str(tmp_path / "m.json"))
    assert code == 2 and "too few samples" in err and "bin 9" in err
    assert not (tmp_path / "m.json").exists()
    with pytest.raises(SystemExit) as exit_info:
        main(["simulate", "--seeds", "0"])
    assert exit_info.value.code == 2
    assert "expected a whole number >= 1, got 0" in capsys.readouterr().err


def test_console_script_runs():
    done = subprocess.run([sys.executable, "-m", "ikf.cli.main", "--version"], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.startswith("ikf ")


def test_run_counts_per_filter_and_the_gate_option(capsys, log_csv):
    base = ["run", str(log_csv), "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v", "--truth", "x_enc", "--json"]
    code, out, _ = run_cli(capsys, *base)
    gated = json.loads(out)
    counts = gated["counts"]["proposed"]
    assert set(counts) == {"readings_used", "rejected_by_gate", "not_observable_by_prediction", "foldback_resolved",
                           "off_branch_outliers", "mean_nis"}
    assert gated["filters"]["proposed"]["counts"] == counts and gated["gate"] == 9.0
    code, out, _ = run_cli(capsys, *base, "--gate", "off")
    off = json.loads(out)
    assert code == 0 and off["gate"] is None and off["counts"]["proposed"]["rejected_by_gate"] == 0
    assert off["counts"]["proposed"]["readings_used"] >= counts["readings_used"]
    with pytest.raises(SystemExit) as exit_info:
        main(base + ["--gate", "-3"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and "--gate" in err


def test_velocity_scale_undoes_a_flipped_column_and_the_warning_names_it(capsys, tmp_path, log_csv):
    lines = log_csv.read_text().splitlines()
    flipped = [lines[0]] + [",".join([r.split(",")[0], repr(-float(r.split(",")[1])), *r.split(",")[2:]])
                            for r in lines[1:]]
    path = tmp_path / "flipped.csv"
    path.write_text("\n".join(flipped) + "\n")
    base = ["run", str(path), "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v", "--truth", "x_enc", "--json"]
    code, out, err = run_cli(capsys, *base)
    assert code == 0 and "wrong way" in err and "--velocity-scale -1" in err
    code, out, err = run_cli(capsys, *base, "--velocity-scale", "-1")
    fixed = json.loads(out)
    code, out, _ = run_cli(capsys, "run", str(log_csv), "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v",
                           "--truth", "x_enc", "--json")
    assert "wrong way" not in err
    assert fixed["filters"]["proposed"]["rmse_m"] == pytest.approx(json.loads(out)["filters"]["proposed"]["rmse_m"],
                                                                    rel=1e-12)


def test_simulate_robot_scenario_and_noise_scale(capsys):
    code, out, err = run_cli(capsys, "simulate", "--scenario", "robot", "--seeds", "3", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert {"proposed_no_gate", "conventional_no_gate", "dead_reckoning"} <= set(data["filters"])
    assert data["filters"]["proposed"]["rmse_m"] < data["filters"]["dead_reckoning"]["rmse_m"]
    code, out, _ = run_cli(capsys, "simulate", "--seeds", "3", "--noise-scale", "4", "--gate", "off", "--json")
    noisy = json.loads(out)
    code, out, _ = run_cli(capsys, "simulate", "--seeds", "3", "--gate", "off", "--json")
    # four times the voltage noise: sixteen times every bin's R
    np.testing.assert_allclose(noisy["r_bins_m2"], 16 * np.array(json.loads(out)["r_bins_m2"]), rtol=1e-12)


def test_tune_then_run_with_the_tuned_noise(capsys, tmp_path):
    from ikf.core.scenarios import RobotScenario
    from ikf.estimation.study import simulate_robot
    from ikf.models.defaults import default_noise_table, default_sensor

    log = simulate_robot(RobotScenario(), default_sensor(), default_noise_table(), seed=2, runs=1).run(0)
    rows = zip(log.time_s, log.v_odo_mps, log.voltage_v, log.x_ref_m)
    path = write_csv(tmp_path / "robot.csv", ["t", "v", "V", "x"],
                     [[repr(float(c)) if np.isfinite(c) else "" for c in r] for r in rows])
    tuned = tmp_path / "tuned.json"
    code, out, err = run_cli(capsys, "tune", str(path), "--time", "t", "--velocity", "v", "--voltage", "V",
                             "--x0", repr(float(log.x_ref_m[0])), "-o", str(tuned))
    assert code == 0, err
    fit = json.loads(tuned.read_text())
    assert fit["neg_log_likelihood"] <= fit["default_neg_log_likelihood"]
    code, out, err = run_cli(capsys, "run", str(path), "--time", "t", "--velocity", "v", "--voltage", "V",
                             "--truth", "x", "--x0", repr(float(log.x_ref_m[0])), "--tuned", str(tuned))
    assert code == 0, err and "tuned" in out and "default" in out
    # a fit for the scale-error model carries its model and its drift's Q; run takes both from it
    scaled = tmp_path / "scale.json"
    code, out, err = run_cli(capsys, "tune", str(path), "--time", "t", "--velocity", "v", "--voltage", "V",
                             "--x0", repr(float(log.x_ref_m[0])), "--model", "scale", "-o", str(scaled))
    assert code == 0, err
    fit = json.loads(scaled.read_text())
    assert fit["error_model"] == "scale" and fit["drift_q_per_s"] > 0 and "drift Q /s" in out
    code, out, err = run_cli(capsys, "run", str(path), "--time", "t", "--velocity", "v", "--voltage", "V",
                             "--x0", repr(float(log.x_ref_m[0])), "--tuned", str(scaled))
    assert code == 0, err
    assert "drift at the end (scale)" in out
    code, _, err = run_cli(capsys, "run", str(path), "--time", "t", "--velocity", "v", "--voltage", "V",
                           "--tuned", str(scaled), "--model", "bias")
    assert code == 2 and err.count("\n") == 1 and "fitted for the error model 'scale', not 'bias'" in err
    for change, message in (({"drift_q_per_s": None}, "drift_q_per_s must be a number with the error model 'scale'"),
                            ({"error_model": "drift"}, "error_model must be one of random-walk, scale, bias"),
                            ({"drift_q_per_s": -1.0}, "drift_q_per_s must be a finite number > 0")):
        broken = tmp_path / "broken.json"
        broken.write_text(json.dumps(dict(fit, **change)))
        code, _, err = run_cli(capsys, "run", str(path), "--time", "t", "--velocity", "v", "--voltage", "V",
                               "--tuned", str(broken))
        assert code == 2 and err.count("\n") == 1 and message in err, err
    bad = tmp_path / "bad.json"
    bad.write_text('{"q0_m2": -1}')
    code, _, err = run_cli(capsys, "run", str(path), "--time", "t", "--velocity", "v", "--voltage", "V",
                           "--tuned", str(bad))
    assert code == 2 and err.count("\n") == 1 and "ikf tune" in err


def sweep_csv(tmp_path, kind, seed=(0,), **changes):
    """A synthetic sweep as a user's log: time order, empty cells where readings dropped."""
    from ikf.models.sweeps import sweep

    sw = sweep(kind, np.random.default_rng([*seed, len(kind)]), **changes)
    rows = [(f"{i / 17:.3f}", f"{d:.4f}", "" if np.isnan(v) else f"{v:.4f}")
            for i, (d, v) in enumerate(zip(sw.distance_m, sw.reading))]
    return write_csv(tmp_path / f"{kind}.csv", ["t_s", "laser_m", "sensor"], rows)


@pytest.mark.parametrize("kind", ["GP2Y0A02YK0F", "GP2Y0A21YK", "GP2Y0A41SK", "GP2Y0A710K0F", "ultrasonic"])
def test_calibrate_with_defaults_succeeds_on_every_sensor_kind(capsys, tmp_path, kind):
    data = sweep_csv(tmp_path, kind)
    model = tmp_path / "model.json"
    code, out, err = run_cli(capsys, "calibrate", str(data), "--distance", "laser_m", "--voltage", "sensor",
                             "-o", str(model))
    assert code == 0, err
    assert "valid branch" in out and "curve:" in out and "spikes %" in out
    document = json.loads(model.read_text())
    section = document["calibration"]
    assert section["sensor_kind"] == ("linear" if kind == "ultrasonic" else "ir")
    assert section["curve_form"] == document["sensor"]["form"]
    assert section["command"].startswith(f"ikf calibrate {data} --distance laser_m --voltage sensor")
    assert section["samples"]["dropped_not_finite"] > 0
    assert len(section["spike_fraction"]) == len(document["noise_table"]["std_v"])
    assert document["noise_table"]["continuous_std"]["form"] == "exp-polynomial"
    sensor, noise = read_model(model)
    assert sensor.distance_span_m == pytest.approx((section["valid_branch"]["near_m"],
                                                    section["valid_branch"]["far_m"]))


def test_calibrate_makes_fewer_bins_when_the_branch_is_short_of_samples(capsys, tmp_path):
    # The course log's layout: a 4-30 cm sensor swept over 0.1-3.3 m, 3,000 rows of which
    # about 250 lie on its branch: no 10 bins of 30. The default makes the most they fill.
    data = sweep_csv(tmp_path, "GP2Y0A41SK", sweep_m=(0.1, 3.3))
    model = tmp_path / "model.json"
    code, out, err = run_cli(capsys, "calibrate", str(data), "--distance", "laser_m", "--voltage", "sensor",
                             "-o", str(model))
    assert code == 0, err
    section = json.loads(model.read_text())["calibration"]
    n = section["bins"]["count"]
    assert 3 <= n < 10 and f"bins: {n}, count ({n} bins, not 10: the valid branch's" in out
    assert section["bins"]["note"] in out and "--bins " not in section["command"]
    code, _, err = run_cli(capsys, "calibrate", str(data), "--distance", "laser_m", "--voltage", "sensor",
                           "--bins", "10", "-o", str(tmp_path / "ten.json"))
    assert code == 2 and "too few samples (--min-count 30): bin" in err and err.count("\n") == 1


def test_calibrate_draws_its_plot_and_the_model_runs(capsys, tmp_path, log_csv):
    data = sweep_csv(tmp_path, "GP2Y0A02YK0F")
    model, png, pdf = tmp_path / "m.json", tmp_path / "cal.png", tmp_path / "cal.pdf"
    for plot, magic in ((png, b"\x89PNG"), (pdf, b"%PDF")):
        code, out, err = run_cli(capsys, "calibrate", str(data), "--distance", "laser_m", "--voltage", "sensor",
                                 "--curve", "sharp", "--plot", str(plot), "-o", str(model))
        assert code == 0, err
        assert plot.read_bytes()[:4] == magic and f"drew {plot}" in out
    assert read_model(model)[0].form == "sharp"
    code, out, err = run_cli(capsys, "run", str(log_csv), "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v",
                             "--truth", "x_enc", "--table", str(model), "--json")
    assert code == 0, err
    code, _, err = run_cli(capsys, "calibrate", str(data), "--distance", "laser_m", "--voltage", "sensor",
                           "--plot", str(tmp_path / "cal.svg"), "-o", str(model))
    assert code == 2 and "--plot" in err and ".png or .pdf" in err and err.count("\n") == 1


def test_a_version_1_model_file_still_loads(tmp_path, sensor, table):
    old = {"format": "ikf-sensor-model", "version": 1,
           "sensor": {"name": "old", "knot_distance_m": sensor.knot_distance_m.tolist(),
                      "knot_voltage_v": sensor.knot_voltage_v.tolist()},
           "noise_table": {key: value for key, value in table.to_dict().items() if key != "continuous_std"}}
    path = tmp_path / "old.json"
    path.write_text(json.dumps(old))
    loaded, noise = read_model(path)
    assert loaded.form == "spline" and noise.continuous is None
    np.testing.assert_array_equal(noise.std_v, table.std_v)
    path.write_text(json.dumps(old | {"version": 99}))
    with pytest.raises(ValueError, match='"version" is 99; this ikf reads versions 1 to 2'):
        read_model(path)
