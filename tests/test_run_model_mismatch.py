"""A log run with another sensor's model, or a velocity in another unit, is a warning.

The filters follow a wrong curve silently (a GP2Y0A21YK log through the built-in
GP2Y0A02YK0F model: RMSE 53 cm, and the innovations look no worse). What gives it away
is how fast the range the model reads changes against the velocity's integral: a drive's
scale error keeps that rate near its scale (0.8-0.9 here), another sensor's curve
stretches it by 1.7 or 0.4. The oracle for the rate: the same Theil-Sen slope of the true
position on the velocity's integral.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from ikf.core.scenarios import RobotScenario
from ikf.estimation.fusion import FusedLog, SensorChannel, fuse
from ikf.estimation.study import RATE_RANGE, dead_reckoning, range_rate, replay, simulate_robot, speed_q
from ikf.models.calibration import calibrate
from ikf.models.defaults import default_noise_table, default_sensor
from ikf.models.log import Log
from ikf.models.sweeps import sweep, sweep_models

WAYPOINTS = (0.5, 0.12, 0.7, 0.2, 0.6)  # a GP2Y0A21YK's range


@pytest.fixture(scope="module")
def short_range():
    """A GP2Y0A21YK calibrated from a sweep, and a robot log of that sensor (one run)."""
    cal = calibrate(*sweep("GP2Y0A21YK", np.random.default_rng([5, 0]))[:2])
    batch = simulate_robot(RobotScenario(waypoints_m=WAYPOINTS), sweep_models()["GP2Y0A21YK"].curve, cal.table,
                           seed=3, runs=1)
    log = Log(batch.time_s, batch.v_odo_mps[:, 0], batch.voltage_v[:, 0], batch.x_ref_m[:, 0])
    return cal, log


def _rate_warnings(result):
    return [w for w in result.warnings if "times as fast as the velocity's integral" in w]


def test_the_rate_of_the_right_model_is_the_drives_scale(short_range):
    cal, log = short_range
    travel = dead_reckoning(log.time_s, log.v_odo_mps, 0.0, 0)
    truth = float(stats.theilslopes(log.x_ref_m[::5], travel[::5])[0])
    assert 0.8 <= truth <= 0.9  # the scenario's drive scale
    result = replay(log, cal.sensor, cal.table)
    used = result.estimates["conventional"].result
    assert range_rate(log.time_s, log.v_odo_mps, used.z, used.observed) == pytest.approx(truth, abs=0.03)
    assert _rate_warnings(result) == []


def test_another_sensors_model_is_a_warning_that_names_the_rate(short_range):
    _, log = short_range
    result = replay(log, default_sensor(), default_noise_table())
    (warning,) = _rate_warnings(result)
    used = result.estimates["conventional"].result
    rate = range_rate(log.time_s, log.v_odo_mps, used.z, used.observed)
    assert rate > RATE_RANGE[1] and f"changes {rate:.2f} times as fast" in warning
    assert "--table" in warning and "ikf calibrate" in warning
    # It is a warning: the filters still ran, as wrong as the model makes them.
    assert result.filters["proposed"].metrics.rmse_m > 0.2


def test_a_velocity_in_cm_per_s_below_the_units_check_is_a_warning(short_range):
    # 0.2 m/s written in cm/s reads as 20 m/s (refused); a slow rig's 0.05 m/s reads 5: accepted by the
    # units check, caught by the rate (0.01 of the right one).
    cal, log = short_range
    slow = Log(log.time_s, log.v_odo_mps * 100.0, log.voltage_v, log.x_ref_m)
    (warning,) = _rate_warnings(replay(slow, cal.sensor, cal.table, x0_m=float(log.x_ref_m[0])))
    assert "--velocity-scale" in warning


def test_too_little_motion_says_nothing(short_range):
    cal, log = short_range
    still = Log(log.time_s[:400], np.zeros(400), log.voltage_v[:400], log.x_ref_m[:400])
    used = replay(still, cal.sensor, cal.table, x0_m=float(log.x_ref_m[0])).estimates["conventional"].result
    assert range_rate(still.time_s, still.v_odo_mps, used.z, used.observed) is None


def test_fused_names_the_sensor_whose_model_is_another_sensors(short_range):
    cal, log = short_range
    fused = FusedLog(log.time_s, log.v_odo_mps, {"ir": log.voltage_v, "ir_copy": log.voltage_v}, log.x_ref_m)
    right = SensorChannel("ir", cal.sensor, cal.table)
    wrong = SensorChannel("ir_copy", default_sensor(), default_noise_table())
    result = fuse(fused, (right, wrong), q_m2=speed_q(log.v_odo_mps, log.time_s))
    (warning,) = [w for w in result.warnings if "as fast as the velocity's integral" in w]
    assert warning.startswith("sensor 'ir_copy': its range changes") and "the other sensors' does not" in warning
    assert not [w for w in fuse(fused, (right, right._replace(name="ir_copy")), q_m2=speed_q(log.v_odo_mps, log.time_s)).warnings
                if "velocity's integral" in w]


@pytest.fixture(scope="module")
def long_range_model():
    """A GP2Y0A710K0F calibrated from a sweep: it reads almost nothing of a GP2Y0A21YK's log."""
    return calibrate(*sweep("GP2Y0A710K0F", np.random.default_rng([5, 1]))[:2])


def _few_used(warnings):
    return [w for w in warnings if "readings the model can read" in w]


def test_a_model_that_reads_almost_nothing_is_a_warning(short_range, long_range_model):
    cal, log = short_range
    result = replay(log, long_range_model.sensor, long_range_model.table, x0_m=float(log.x_ref_m[0]))
    used = result.estimates["conventional"].result.observed.sum()
    (warning,) = _few_used(result.warnings)
    assert warning.startswith(f"the filters used {used} of the ") and "(--table)" in warning
    assert not _few_used(replay(log, cal.sensor, cal.table, x0_m=float(log.x_ref_m[0])).warnings)


def test_fused_names_the_sensor_whose_model_reads_almost_nothing(short_range, long_range_model):
    cal, log = short_range
    fused = FusedLog(log.time_s, log.v_odo_mps, {"ir": log.voltage_v, "ir_copy": log.voltage_v}, log.x_ref_m)
    right = SensorChannel("ir", cal.sensor, cal.table)
    wrong = SensorChannel("ir_copy", long_range_model.sensor, long_range_model.table)
    result = fuse(fused, (right, wrong), q_m2=speed_q(log.v_odo_mps, log.time_s), x0_m=float(log.x_ref_m[0]))
    alone = result.estimates["alone:ir_copy"].result
    used = int(alone.observed[:, _alone_index(result, "ir_copy")].sum())
    (warning,) = _few_used(result.warnings)
    assert warning.startswith(f"sensor 'ir_copy': its filter alone used {used} of the ")
    assert "--sensor ir_copy=COLUMN:MODEL.json" in warning
    assert not _few_used(fuse(fused, (right, right._replace(name="ir_copy")), q_m2=speed_q(log.v_odo_mps, log.time_s),
                              x0_m=float(log.x_ref_m[0])).warnings)


def _alone_index(result, name):
    return result.estimates[f"alone:{name}"].names.index(name)
