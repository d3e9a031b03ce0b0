"""The one-sensor estimator FMUs' drive lag (``drive_lag``, ``ikf run --drive-lag``) and their build
from a fit of ``ikf tune`` (``ikf fmu build estimator --tuned``): native (FMI 2.0 and 3.0) and Python.

Oracles: :func:`ikf.estimation.study.replay` (what ``ikf run`` computes) with ``drive_lag_s`` on the
same log, Q, start and prior, to the bit; :func:`ikf.api.replay` with ``tuned=`` for the FMU built
from the same fit; the closed-form step response of a first-order lag for
:func:`ikf.core.odometry.lag_step`.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from ikf import api
from ikf.core.errors import CosimError, InputValueError
from ikf.core.odometry import dead_reckoning, lag_step, lagged_velocity
from ikf.core.scenarios import PaperScenario, RobotScenario
from ikf.cosim.build import build_fmu
from ikf.estimation.study import replay, simulate_robot
from ikf.estimation.tuning import Tuned, scaled_table, tune
from ikf.models.defaults import default_noise_table, default_sensor
from ikf.models.log import Log
from ikf.models.rig import RigParams, simulate_batch
from estimator_helpers import (Stepper, assert_is_estimate, assert_python_fmu_refuses, assert_state_restores,
                               drive, run_estimator, validated_variables)
from fmu_helpers import session_value
from native_helpers import Native

LAG_S, Q1 = 0.3, 3.0
#: The builds: (FMU kind, FMI version).
BUILDS = {"c2": ("estimator", 2), "c3": ("estimator", 3), "py": ("estimator_py", 2)}


def unit_class(name):
    return Stepper if BUILDS[name][0] == "estimator_py" else Native


def lag_fmu(tmp_path_factory, name):
    kind, fmi = BUILDS[name]
    return session_value(tmp_path_factory, f"drive_lag_{name}", lambda: build_fmu(
        kind, tmp_path_factory.getbasetemp() / f"drive_lag_{name}.fmu", fmi=fmi, drive_lag_s=LAG_S, q1=Q1))


def paper_log():
    """A paper-scenario run (seed 5) of the built-in sensor, with dropped readings and an outlier burst."""
    sensor, table = default_sensor(), default_noise_table()
    scenario = PaperScenario(rest_s=0.2, dwell_s=0.2, forward_m=0.9, back_m=0.5)
    sim = simulate_batch(scenario, RigParams(sensor, table), seed=5, runs=1).run(0)
    reading = sim.voltage_v.copy()
    reading[[5, 40, 41]] = np.nan
    reading[400:420] += 0.5
    return Log(sim.time_s, sim.v_odo_mps, reading, sim.x_ref_m), scenario.start_m


def starts(path):
    return {v.name: v.start for v in read_model_description(str(path)).modelVariables}


def run_unit(name, path, log, **parameters):
    return run_estimator(unit_class(name), path, log, **parameters)


# -- the drive lag ------------------------------------------------------------------------------

def test_lag_step_is_the_first_order_lags_step_response():
    """A constant command v from y0: y(t) = v + (y0 - v) exp(-t / tau), step by step and through lagged_velocity."""
    tau, v, y0 = 0.3, 0.2, -0.05
    time = np.cumsum(np.r_[0.0, np.random.default_rng(7).uniform(0.005, 0.05, 200)])
    command = np.r_[y0, np.full(time.size - 1, v)]  # lagged_velocity starts at the first command
    lagged = lagged_velocity(time, command, tau)
    t = time - time[1]  # the drive answers from sample 1 on (it follows the previous sample's command)
    np.testing.assert_allclose(lagged[1:], v + (y0 - v) * np.exp(-t[1:] / tau), rtol=0, atol=1e-15)
    assert lag_step(y0, v, 0.1, tau) == pytest.approx(v + (y0 - v) * math.exp(-0.1 / tau), abs=1e-16)
    np.testing.assert_array_equal(lagged_velocity(time, command, 0.0), command)


@pytest.mark.forked  # the Python FMU's case
@pytest.mark.parametrize("name", list(BUILDS))
def test_drive_lag_is_ikf_run_drive_lag_to_the_bit(tmp_path_factory, name):
    log, x0 = paper_log()
    path = lag_fmu(tmp_path_factory, name)
    start = starts(path)
    assert float(start["drive_lag"]) == LAG_S and float(start["q1"]) == Q1
    out = run_unit(name, path, log, x0=x0)
    run = replay(log, default_sensor(), default_noise_table(), q0_m2=float(start["Q"]), q1=Q1, x0_m=x0,
                 p0_m2=float(start["P0"]), drive_lag_s=LAG_S)
    assert_is_estimate(out, run.estimates["proposed"])
    # The lag moved dead reckoning (by centimetres at the starts and stops), and Q's speed term with it.
    plain = dead_reckoning(log.time_s, log.v_odo_mps, x0)
    assert np.abs(out["x_dr"] - plain).max() > 0.01
    unlagged = replay(log, default_sensor(), default_noise_table(), q0_m2=float(start["Q"]), q1=Q1, x0_m=x0,
                      p0_m2=float(start["P0"])).estimates["proposed"]
    assert not np.array_equal(out["P"], unlagged.result.p_post)
    # drive_lag 0 is the estimator without it, to the bit.
    out0 = run_unit(name, path, log, x0=x0, drive_lag=0.0)
    assert_is_estimate(out0, unlagged)


@pytest.mark.forked
@pytest.mark.parametrize("name", list(BUILDS))
def test_state_get_set_and_serialize_restore_the_drive_lag(tmp_path_factory, name):
    log, x0 = paper_log()
    path = lag_fmu(tmp_path_factory, name)
    Unit = unit_class(name)
    unit = Unit(path, "a").start(x0=x0)
    drive(unit, log, 0, 150)
    other = Unit(path, "b", unzipdir=unit.unzipdir).start(x0=x0)  # its drive at another velocity
    drive(other, Log(log.time_s, log.v_odo_mps + 0.1, log.voltage_v, None), 0, 40)
    # The cart starts and stops in steps 150-300: the drive's state matters.
    assert_state_restores(unit, other, lambda u: drive(u, log, 150, 300))
    unit.free()
    other.free()


BAD_LAG = [(-0.1, r"parameter drive_lag must be finite and >= 0 s \(0 = none\), got -0\.1"),
           (float("nan"), r"parameter drive_lag must be finite and >= 0 s \(0 = none\), got nan")]


@pytest.mark.parametrize("name", ["c2", "c3"])
@pytest.mark.parametrize("value, message", BAD_LAG)
def test_a_bad_drive_lag_is_an_error_naming_it(tmp_path_factory, name, value, message):
    unit = Native(lag_fmu(tmp_path_factory, name), "est")
    unit.refused_start("drive_lag", value, message)
    unit.free()


@pytest.mark.forked
@pytest.mark.parametrize("value, message", BAD_LAG)
def test_the_python_fmu_refuses_a_bad_drive_lag_naming_it(tmp_path_factory, value, message):
    assert_python_fmu_refuses(lag_fmu(tmp_path_factory, "py"), message, drive_lag=value).free()


def test_the_drive_lag_is_fixed_and_described_alike_and_the_fmus_validate(tmp_path_factory):
    described = validated_variables({name: lag_fmu(tmp_path_factory, name) for name in BUILDS})
    for name, v in described.items():
        lag = v["drive_lag"]
        assert (lag.causality, lag.variability, lag.unit, float(lag.start)) == ("parameter", "fixed", "s", LAG_S), name
        w = described["py"]["drive_lag"]
        assert lag.description == w.description and lag.type == {2: "Real", 3: "Float64"}[BUILDS[name][1]], name
    with pytest.raises(CosimError, match="drive_lag_s must be a finite number >= 0, got -1"):
        build_fmu("estimator_py", tmp_path_factory.getbasetemp() / "never.fmu", drive_lag_s=-1)


# -- built from a fit of ikf tune ---------------------------------------------------------------

def robot_case():
    """A robot run (seed 3) of a calibrated IR sensor (with a continuous noise fit): the odometry
    column is the command, which the drive follows with a lag of 0.3 s; 40 s of it."""
    from test_fmu_continuous import calibrated

    sensor, table = calibrated("GP2Y0A02YK0F")
    full = simulate_robot(RobotScenario(), sensor, table, seed=3, runs=1)
    n = 2000
    log = Log(full.time_s[:n], full.v_odo_mps[:n, 0], full.voltage_v[:n, 0], full.x_ref_m[:n, 0])
    return log, api.SensorModel(sensor, table), float(full.x_ref_m[0, 0])


def fitted(tmp_path_factory):
    """``ikf tune``'s fit of the robot run (its code: :func:`ikf.estimation.tuning.tune`), written as it writes it."""
    def compute():
        log, model, x0 = robot_case()
        fit = tune(log, model.sensor, model.table, x0_m=x0)
        path = tmp_path_factory.getbasetemp() / "robot_tuned.json"
        path.write_text(json.dumps(fit.to_json(), indent=2) + "\n", encoding="utf-8")
        return path
    return session_value(tmp_path_factory, "robot_tuned", compute)


def tuned_fmu(tmp_path_factory, name):
    kind, fmi = BUILDS[name]
    _, model, _ = robot_case()
    return session_value(tmp_path_factory, f"tuned_{name}", lambda: api.build_fmu(
        kind, tmp_path_factory.getbasetemp() / f"tuned_{name}.fmu", model, fmi=fmi,
        tuned=fitted(tmp_path_factory)))


@pytest.mark.forked
@pytest.mark.parametrize("name", list(BUILDS))
def test_an_fmu_built_with_a_fit_starts_at_the_fit_and_is_ikf_run_tuned_to_the_bit(tmp_path_factory, name):
    log, model, x0 = robot_case()
    fit_path = fitted(tmp_path_factory)
    fit = Tuned(**json.loads(fit_path.read_text()))
    assert fit.drive_lag_s > 0.1 and fit.r_scale != 1.0 and fit.q1 != 0.0  # a fit that moves every start value
    path = tuned_fmu(tmp_path_factory, name)
    assert validate_fmu(str(path)) == [], name
    start = starts(path)
    assert (float(start["Q"]), float(start["q1"]), float(start["drive_lag"])) == (fit.q0_m2, fit.q1, fit.drive_lag_s)
    scaled = scaled_table(model.table, fit.r_scale)
    assert [float(start[f"std_v[{i}]"]) for i in range(scaled.n_bins)] == list(scaled.std_v)
    assert [float(start[f"fit_coefficients[{i}]"]) for i in range(len(scaled.continuous.coefficients))] == \
        list(scaled.continuous.coefficients)
    assert scaled.continuous.coefficients != model.table.continuous.coefficients
    # Noise mode 1 (the build's start): ikf run --tuned's proposed filter; noise mode 3: with --r-rule continuous.
    for mode, rule in ((1, "per-bin"), (3, "continuous")):
        out = run_unit(name, path, log, x0=x0, noise_mode=mode)
        run = api.replay(log, model, tuned=fit_path, x0_m=x0, p0_m2=float(start["P0"]), r_rule=rule)
        assert_is_estimate(out, run.estimates["proposed"])
        assert int((out["status"] == 0).sum()) > 500, rule  # the sensor is used all along


def test_a_fit_for_a_drift_model_starts_the_drift_and_its_values_given_twice_are_refused(tmp_path_factory, tmp_path):
    log, model, x0 = robot_case()
    fit = Tuned(**json.loads(fitted(tmp_path_factory).read_text()))
    drift = tmp_path / "scale.json"
    drift.write_text(json.dumps(fit._replace(error_model="scale", drift_q_per_s=2e-6).to_json()), encoding="utf-8")
    path = api.build_fmu("estimator_py", tmp_path / "scale.fmu", model, tuned=drift)
    start = starts(path)  # the drift state (tests/test_fmu_drift.py runs it)
    assert (int(start["error_model"]), float(start["drift_q"]), float(start["Q"])) == (1, 2e-6, fit.q0_m2)
    with pytest.raises(InputValueError, match=r"--tuned \(tuned=\) sets Q \(q_m2=\), the drive lag \(drive_lag_s=\); give either the fit or them"):
        api.build_fmu("estimator", tmp_path / "never.fmu", model, tuned=fitted(tmp_path_factory), q_m2=1e-6,
                      drive_lag_s=0.1)
    with pytest.raises(InputValueError, match=r"--tuned \(tuned=\) sets the error model \(--model, error_model=\); give either the fit or it"):
        api.build_fmu("estimator", tmp_path / "never.fmu", model, tuned=drift, error_model="bias")
    with pytest.raises(InputValueError, match="goes with the estimator FMU, not the sensor FMU"):
        api.build_fmu("sensor", tmp_path / "never.fmu", model, tuned=fitted(tmp_path_factory))
    assert not (tmp_path / "never.fmu").exists()


def test_ikf_fmu_build_tuned_writes_the_fits_fmu_with_its_error_model(tmp_path_factory, tmp_path, capsys):
    from ikf.cli.main import main

    log, model, x0 = robot_case()
    model_path = tmp_path / "ir.json"
    api.save_model(model_path, model)
    fit_path = fitted(tmp_path_factory)
    out = tmp_path / "tuned.fmu"
    assert main(["fmu", "build", "estimator_py", "--table", str(model_path), "--tuned", str(fit_path),
                 "-o", str(out)]) == 0
    assert "fmpy validate: ok" in capsys.readouterr().out
    assert starts(out) == starts(tuned_fmu(tmp_path_factory, "py"))  # the same start values as api.build_fmu's
    assert int(starts(out)["error_model"]) == 0
    fit = Tuned(**json.loads(fit_path.read_text()))
    drift = tmp_path / "bias.json"
    drift.write_text(json.dumps(fit._replace(error_model="bias", drift_q_per_s=3e-6).to_json()), encoding="utf-8")
    biased = tmp_path / "bias.fmu"
    assert main(["fmu", "build", "estimator_py", "--table", str(model_path), "--tuned", str(drift),
                 "-o", str(biased)]) == 0
    assert "fmpy validate: ok" in capsys.readouterr().out
    assert (int(starts(biased)["error_model"]), float(starts(biased)["drift_q"])) == (2, 3e-6)
