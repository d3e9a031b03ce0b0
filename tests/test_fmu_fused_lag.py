"""The fused estimator FMUs' drive lag (``drive_lag``, ``ikf run --sensor ... --drive-lag``) and their
build from a fit of ``ikf tune --sensor ...`` (``ikf fmu build estimator --sensor ... --tuned``):
native (FMI 2.0 and 3.0) and Python.

Oracles: :func:`ikf.api.replay_fused` (what ``ikf run --sensor`` computes) with ``drive_lag_s``,
and with ``tuned=`` for the FMU built from the same fit (``ikf tune --sensor``'s, on the same log), on
the same log, Q, start and prior, to the bit; :func:`ikf.core.odometry.dead_reckoning` of the unlagged velocity to show the lag at work.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from ikf import api
from ikf.cli.main import main
from ikf.core.errors import CosimError, InputValueError, ModelError
from ikf.core.kalman import GATED, MISSED
from ikf.core.odometry import dead_reckoning
from ikf.cosim.build import build_fmu
from ikf.estimation.fusion import FusedLog, calibrated_channels, simulate_course
from ikf.estimation.study import speed_q
from ikf.estimation.tuning import Tuned, TunedFused, read_tuned, tune_fused
from ikf.io import model_to_json
from estimator_helpers import Stepper, assert_python_fmu_refuses, assert_state_restores, validated_variables
from fmu_helpers import session_value
from native_helpers import Native
from test_fmu_drive_lag import BAD_LAG
from test_native_fused import assert_same_as_pass, drive

#: Two IR models and an ultrasonic ranger (in m) that lags.
SET = (("ir_mid", "GP2Y0A02YK0F", 0.0), ("ir_short", "GP2Y0A21YK", 0.0), ("sonar", "ultrasonic", 0.3))
NAMES = tuple(name for name, _, _ in SET)
LAG_S, Q1, P0_M2, STEPS = 0.3, 3.0, 1e-4, 1000
#: The builds: (FMU kind, FMI version).
BUILDS = {"c2": ("estimator", 2), "c3": ("estimator", 3), "py": ("estimator_py", 2)}


def unit_class(name):
    return Stepper if BUILDS[name][0] == "estimator_py" else Native


def case(tmp_path_factory):
    """The calibrated sensors and 1,000 steps of the multi-sensor course (seed 5) with readings
    missing (a gap per sensor, one step none reads) and an outlier burst of two sensors."""
    def compute():
        channels = calibrated_channels(SET, seed=3)
        full = simulate_course(SET, seed=5, runs=1)
        readings = {}
        for s, name in enumerate(NAMES):
            values = full.readings[name][:STEPS, 0].copy()
            values[60 + 45 * s: 66 + 45 * s] = np.nan
            values[300] = np.nan
            readings[name] = values
        readings["ir_mid"][200:220] += 0.5  # V
        readings["sonar"][400:412] += 0.4  # m
        log = FusedLog(full.time_s[:STEPS], full.v_odo_mps[:STEPS, 0], readings, full.x_ref_m[:STEPS, 0])
        return channels, log
    return session_value(tmp_path_factory, "fused_lag_case", compute)


def q0(log):
    """``ikf run``'s default q0 on the log (its Q without --q is q0 + q1 (v dt)^2)."""
    return float(speed_q(np.zeros(log.n_steps), log.time_s, None, 0.0)[0])


def lag_fmu(tmp_path_factory, name):
    kind, fmi = BUILDS[name]

    def compute():
        channels, log = case(tmp_path_factory)
        return build_fmu(kind, tmp_path_factory.getbasetemp() / f"fused_lag_{name}.fmu", sensors=channels, fmi=fmi,
                         q_m2=q0(log), q1=Q1, drive_lag_s=LAG_S)
    return session_value(tmp_path_factory, f"fused_lag_{name}", compute)


def sensors_of(channels, lags=True):
    """The ``FusedSensor`` list of ``ikf run --sensor`` (the logged column is the sensor's name)."""
    return [api.FusedSensor(c.name, c.name, api.SensorModel(c.sensor, c.table), c.lag_s if lags else 0.0)
            for c in channels]


def run_unit(name, path, log, **parameters):
    unit = unit_class(name)(path, "fused").start(**parameters)
    assert not [m for status, m in unit.messages if status >= 2], unit.messages
    out = drive(unit, log, NAMES)
    unit.free()
    return out


def starts(path):
    return {v.name: v.start for v in read_model_description(str(path)).modelVariables}


# -- the drive lag ------------------------------------------------------------------------------

@pytest.mark.forked  # the Python FMU's case
@pytest.mark.parametrize("name", list(BUILDS))
def test_drive_lag_is_ikf_run_sensor_drive_lag_to_the_bit(tmp_path_factory, name):
    channels, log = case(tmp_path_factory)
    path = lag_fmu(tmp_path_factory, name)
    start = starts(path)
    assert (float(start["drive_lag"]), float(start["q1"]), float(start["Q"])) == (LAG_S, Q1, q0(log))
    x0 = float(log.x_ref_m[0])
    out = run_unit(name, path, log, x0=x0, P0=P0_M2)
    run = api.replay_fused(log, sensors_of(channels), q1=Q1, x0_m=x0, p0_m2=P0_M2, drive_lag_s=LAG_S, search=False)
    proposed = run.estimates["proposed"]
    assert_same_as_pass(out, proposed.x_dr_m, proposed.result, NAMES)
    status = proposed.result.status
    assert (status[300] == MISSED).all() and (status[[60, 105, 150], [0, 1, 2]] == MISSED).all()  # the gaps
    assert (status[200:220, 0] == GATED).any() and (status[400:412, 2] == GATED).any()  # the bursts
    # The lag moved dead reckoning (by centimetres at the starts and stops), and Q's speed term with it.
    assert np.abs(out["x_dr"] - dead_reckoning(log.time_s, log.v_odo_mps, x0)).max() > 0.01
    unlagged = api.replay_fused(log, sensors_of(channels), q1=Q1, x0_m=x0, p0_m2=P0_M2, search=False)
    assert not np.array_equal(out["P"], unlagged.estimates["proposed"].result.p_post)
    # drive_lag 0 is the estimator without it, to the bit.
    out0 = run_unit(name, path, log, x0=x0, P0=P0_M2, drive_lag=0.0)
    assert_same_as_pass(out0, unlagged.estimates["proposed"].x_dr_m, unlagged.estimates["proposed"].result, NAMES)


@pytest.mark.forked
@pytest.mark.parametrize("name", list(BUILDS))
def test_state_get_set_and_serialize_restore_the_drive_lag(tmp_path_factory, name):
    channels, log = case(tmp_path_factory)
    path = lag_fmu(tmp_path_factory, name)
    Unit = unit_class(name)
    x0 = float(log.x_ref_m[0])
    unit = Unit(path, "a").start(x0=x0, P0=P0_M2)
    drive(unit, log, NAMES, 0, 150)
    other = Unit(path, "b", unzipdir=unit.unzipdir).start(x0=x0, P0=P0_M2)  # its drive at another velocity
    drive(other, FusedLog(log.time_s, log.v_odo_mps + 0.1, log.readings, None), NAMES, 0, 40)
    # The robot turns in steps 150-300: the drive's state matters.
    assert_state_restores(unit, other, lambda u: drive(u, log, NAMES, 150, 300))
    unit.free()
    other.free()


@pytest.mark.parametrize("name", ["c2", "c3"])
@pytest.mark.parametrize("value, message", BAD_LAG)
def test_a_bad_drive_lag_is_an_error_naming_it(tmp_path_factory, name, value, message):
    unit = Native(lag_fmu(tmp_path_factory, name), "est")
    unit.refused_start("drive_lag", value, message)
    assert np.isnan(unit.get("x_hat"))
    with pytest.raises(FMICallException):
        unit.step(0.0, 0.05)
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
        assert lag.description == described["py"]["drive_lag"].description, name
    unit = Native(lag_fmu(tmp_path_factory, "c2"), "est").start()
    unit.step(0.0, 0.05)
    with pytest.raises(FMICallException):
        unit.set("drive_lag", 0.1)
    assert "parameter drive_lag is fixed after initialisation" in unit.errors()[-1]
    unit.free()
    channels, _ = case(tmp_path_factory)
    with pytest.raises(CosimError, match="drive_lag_s must be a finite number >= 0, got -1"):
        build_fmu("estimator_py", tmp_path_factory.getbasetemp() / "never.fmu", sensors=channels, drive_lag_s=-1)


# -- built from a fit of ikf tune --sensor ------------------------------------------------------

def fitted(tmp_path_factory):
    """``ikf tune --sensor ...``'s fit of the case (its code: :func:`ikf.estimation.tuning.tune_fused`, every
    lag starting at 0, from the true start), written as it writes it."""
    def compute():
        channels, log = case(tmp_path_factory)
        unlagged = [c._replace(lag_s=0.0) for c in channels]
        return write_fit(tmp_path_factory, tune_fused(log, unlagged, float(log.x_ref_m[0]), P0_M2), "fused_tuned")
    return session_value(tmp_path_factory, "fused_tuned", compute)


def write_fit(tmp_path_factory, fit, name):
    path = tmp_path_factory.getbasetemp() / f"{name}.json"
    path.write_text(json.dumps(fit.to_json(), indent=2) + "\n", encoding="utf-8")
    return path


def fit_of(tmp_path_factory):
    return read_tuned(fitted(tmp_path_factory), TunedFused)


def tuned_fmu(tmp_path_factory, name):
    kind, fmi = BUILDS[name]

    def compute():
        channels, _ = case(tmp_path_factory)
        return api.build_fmu(kind, tmp_path_factory.getbasetemp() / f"fused_tuned_{name}.fmu", fmi=fmi,
                             sensors=[(c.name, api.SensorModel(c.sensor, c.table)) for c in channels],
                             tuned=fitted(tmp_path_factory))
    return session_value(tmp_path_factory, f"fused_tuned_{name}", compute)


@pytest.mark.forked
@pytest.mark.parametrize("name", ["c2", "py"])
def test_a_fused_fmu_built_with_a_fit_starts_at_the_fit_and_is_ikf_run_tuned_to_the_bit(tmp_path_factory, name):
    channels, log = case(tmp_path_factory)
    fit = fit_of(tmp_path_factory)
    # A fit that moves every start value: the drive's lag (the course's is 0.3 s) and the sonar's found.
    assert abs(fit.drive_lag_s - 0.3) < 0.05 and abs(fit.lag_s["sonar"] - 0.3) < 0.05 and fit.q1 > 0
    assert all(scale != 1.0 for scale in fit.r_scale.values()) and fit.error_model == "random-walk"
    path = tuned_fmu(tmp_path_factory, name)
    assert validate_fmu(str(path)) == [], name
    start = starts(path)
    assert (float(start["Q"]), float(start["q1"]), float(start["drive_lag"])) == (fit.q0_m2, fit.q1, fit.drive_lag_s)
    assert {n: float(start[f"{n}.lag"]) for n in NAMES} == fit.lag_s
    x0 = float(log.x_ref_m[0])
    out = run_unit(name, path, log, x0=x0, P0=P0_M2)
    run = api.replay_fused(log, sensors_of(channels, lags=False), tuned=fitted(tmp_path_factory), x0_m=x0,
                           p0_m2=P0_M2, search=False)
    proposed = run.estimates["proposed"]
    assert_same_as_pass(out, proposed.x_dr_m, proposed.result, NAMES)
    # The R scales are at work: with the fit's Q, lags and drive lag but the unscaled tables, another estimate.
    unscaled = [c._replace(lag_s=fit.lag_s[c.name]) for c in channels]
    plain = api.replay_fused(log, sensors_of(unscaled), q1=fit.q1, x0_m=x0, p0_m2=P0_M2, drive_lag_s=fit.drive_lag_s,
                             search=False).estimates["proposed"]
    np.testing.assert_array_equal(plain.x_dr_m, out["x_dr"])
    assert not np.array_equal(plain.result.p_post, out["P"])


def test_a_fit_for_other_sensors_or_a_drift_model_is_refused(tmp_path_factory, tmp_path, capsys):
    channels, _ = case(tmp_path_factory)
    sensors = [(c.name, api.SensorModel(c.sensor, c.table)) for c in channels]
    fit = fit_of(tmp_path_factory)
    other = fit._replace(r_scale={"ir_mid": 1.0, "front": 1.0}, lag_s={"ir_mid": 0.0, "front": 0.0})
    other_path = write_fit(tmp_path_factory, other, "fused_other")
    with pytest.raises(InputValueError, match=r"has no fit for sensor\(s\) 'ir_short', 'sonar' \(it has 'ir_mid', "
                                              r"'front'\): run `ikf tune` with the same --sensor options"):
        api.build_fmu("estimator", tmp_path / "never.fmu", sensors=sensors, tuned=other_path)
    drift_path = write_fit(tmp_path_factory, fit._replace(error_model="scale"), "fused_drift")
    with pytest.raises(InputValueError, match="fitted for the error model 'scale': the fused estimator FMU has no "
                                              "drift state"):
        api.build_fmu("estimator_py", tmp_path / "never.fmu", sensors=sensors, tuned=drift_path)
    with pytest.raises(InputValueError, match=r"--tuned \(tuned=\) sets Q \(q_m2=\), the drive lag \(drive_lag_s=\); give either the fit or them"):
        api.build_fmu("estimator", tmp_path / "never.fmu", sensors=sensors, tuned=fit, q_m2=1e-6, drive_lag_s=0.1)
    wobble = write_fit(tmp_path_factory, fit._replace(error_model="wobble"), "fused_wobble")
    with pytest.raises(ModelError, match="error_model must be one of random-walk, scale, bias, got 'wobble'"):
        api.build_fmu("estimator_py", tmp_path / "never.fmu", sensors=sensors, tuned=wobble)
    one = tmp_path / "one.json"
    one.write_text(json.dumps(Tuned(1e-6, 3.0, 1.0, 0.0, 0.0, 1).to_json()), encoding="utf-8")
    with pytest.raises(ModelError, match="made by `ikf tune` for one sensor"):
        api.build_fmu("estimator", tmp_path / "never.fmu", sensors=sensors, tuned=one)
    assert not (tmp_path / "never.fmu").exists()
    # The command line: one line, exit status 2, no FMU.
    args = []
    for c in channels:
        (tmp_path / f"{c.name}.json").write_text(model_to_json(c.sensor, c.table))
        args += ["--sensor", f"{c.name}={tmp_path / (c.name + '.json')}"]
    for bad, message in ((other_path, "has no fit for sensor(s) 'ir_short', 'sonar'"),
                         (drift_path, "the fused estimator FMU has no drift state")):
        code = main(["fmu", "build", "estimator_py", *args, "--tuned", str(bad), "-o", str(tmp_path / "x.fmu")])
        err = capsys.readouterr().err
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "x.fmu").exists()


def test_ikf_fmu_build_sensor_tuned_writes_the_fits_fmu(tmp_path_factory, tmp_path, capsys):
    channels, _ = case(tmp_path_factory)
    args = []
    for c in channels:
        (tmp_path / f"{c.name}.json").write_text(model_to_json(c.sensor, c.table))
        args += ["--sensor", f"{c.name}={tmp_path / (c.name + '.json')}"]
    out = tmp_path / "tuned.fmu"
    assert main(["fmu", "build", "estimator_py", *args, "--tuned", str(fitted(tmp_path_factory)), "-o",
                 str(out)]) == 0
    assert "fmpy validate: ok" in capsys.readouterr().out
    assert starts(out) == starts(tuned_fmu(tmp_path_factory, "py"))  # the same start values as api.build_fmu's
    # A lag given on the command line wins over the fit's, as ikf run --sensor --tuned takes it.
    assert main(["fmu", "build", "estimator_py", *args, "--lag", "sonar=0.5", "--tuned",
                 str(fitted(tmp_path_factory)), "-o", str(tmp_path / "lag.fmu")]) == 0
    capsys.readouterr()
    start = starts(tmp_path / "lag.fmu")
    assert (float(start["sonar.lag"]), float(start["ir_short.lag"])) == (0.5, fit_of(tmp_path_factory).lag_s["ir_short"])
