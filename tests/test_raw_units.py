"""Readings in their own unit: an IR sensor logged as raw ADC counts, a ranger in cm.

Real rigs log what the converter gives (0-1023 counts on a 10-bit, 5 V board) and rangers
report centimetres. Calibrated and replayed in that unit, the model must give the same
distances and the same noise in metres as the same data in volts and metres.
"""

import json

import numpy as np
import pytest

from ikf.cli.main import main
from ikf.core.scenarios import RobotScenario
from ikf.estimation.study import simulate_robot
from ikf.models.defaults import default_noise_table, default_sensor
from ikf.models.sweeps import sweep

COUNTS_PER_VOLT = 1023 / 5.0


def run_cli(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def cell(value: float) -> str:
    return "" if np.isnan(value) else repr(float(value))


def write(path, columns: dict):
    rows = zip(*columns.values())
    path.write_text(",".join(columns) + "\n" + "".join(",".join(map(cell, r)) + "\n" for r in rows))
    return path


def calibrate(capsys, tmp_path, data, column):
    model = tmp_path / f"{column}.json"
    code, out, err = run_cli(capsys, "calibrate", data, "--distance", "d", "--voltage", column, "-o", model)
    assert code == 0, err
    return json.loads(model.read_text()), out


@pytest.mark.parametrize("kind", ["GP2Y0A02YK0F", "GP2Y0A710K0F"])
def test_an_ir_sensor_in_adc_counts_calibrates_as_in_volts(capsys, tmp_path, kind):
    sw = sweep(kind, np.random.default_rng([7, len(kind)]))
    data = write(tmp_path / "sweep.csv", {"d": sw.distance_m, "volts": sw.reading,
                                          "counts": np.round(sw.reading * COUNTS_PER_VOLT)})
    volts, _ = calibrate(capsys, tmp_path, data, "volts")
    counts, out = calibrate(capsys, tmp_path, data, "counts")
    assert volts["sensor"]["unit"] == "V" and counts["sensor"]["unit"] == "raw"
    assert counts["calibration"]["sensor_kind"] == "ir" and "raw" in out
    branch_v, branch_c = volts["calibration"]["valid_branch"], counts["calibration"]["valid_branch"]
    for end in ("near_m", "far_m"):  # rounding to counts is ~one ADC step, as the volts already are
        assert branch_c[end] == pytest.approx(branch_v[end], abs=0.03 * (branch_v["far_m"] - branch_v["near_m"]))
    # The noise in metres per bin (what the filter uses) does not depend on the reading's unit.
    r_v, r_c = np.array(volts["calibration"]["r_bins_m2"]), np.array(counts["calibration"]["r_bins_m2"])
    assert r_c.shape == r_v.shape
    np.testing.assert_allclose(r_c, r_v, rtol=0.25)
    std_v = np.array(volts["noise_table"]["std_v"]) * COUNTS_PER_VOLT
    np.testing.assert_allclose(np.array(counts["noise_table"]["std_v"]), std_v, rtol=0.15)


def test_a_log_in_adc_counts_replays_as_well_as_in_volts(capsys, tmp_path):
    sw = sweep("GP2Y0A02YK0F", np.random.default_rng(5))
    data = write(tmp_path / "sweep.csv", {"d": sw.distance_m, "volts": sw.reading,
                                          "counts": np.round(sw.reading * COUNTS_PER_VOLT)})
    calibrate(capsys, tmp_path, data, "volts")
    calibrate(capsys, tmp_path, data, "counts")
    log = simulate_robot(RobotScenario(), default_sensor(), default_noise_table(), seed=2, runs=1).run(0)
    path = write(tmp_path / "robot.csv", {"t": log.time_s, "v": log.v_odo_mps, "volts": log.voltage_v,
                                          "counts": np.round(log.voltage_v * COUNTS_PER_VOLT), "x": log.x_ref_m})
    rmse = {}
    for column in ("volts", "counts"):
        code, out, err = run_cli(capsys, "run", path, "--time", "t", "--velocity", "v", "--voltage", column,
                                 "--table", tmp_path / f"{column}.json", "--truth", "x", "--json")
        assert code == 0, err
        rmse[column] = {k: v["rmse_m"] for k, v in json.loads(out)["filters"].items()}
    for name in ("conventional", "proposed"):
        assert rmse["counts"][name] == pytest.approx(rmse["volts"][name], rel=0.1)
        assert rmse["counts"][name] < 0.5 * rmse["counts"]["dead_reckoning"]


def test_a_ranger_in_centimetres_is_labelled_and_keeps_its_noise(capsys, tmp_path):
    sw = sweep("ultrasonic", np.random.default_rng(11))
    data = write(tmp_path / "sweep.csv", {"d": sw.distance_m, "metres": sw.reading, "cm": 100 * sw.reading})
    metres, _ = calibrate(capsys, tmp_path, data, "metres")
    cm, out = calibrate(capsys, tmp_path, data, "cm")
    assert metres["sensor"]["unit"] == "m" and cm["sensor"]["unit"] == "cm"
    assert cm["sensor"]["form"] == "linear" and "std cm" in out
    np.testing.assert_allclose(cm["calibration"]["r_bins_m2"], metres["calibration"]["r_bins_m2"], rtol=0.05)
