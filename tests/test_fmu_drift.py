"""The one-sensor estimator FMUs' two-state error model (``error_model``, ``ikf run --model scale|bias``):
native (FMI 2.0 and 3.0) and Python.

Oracles: :func:`ikf.estimation.study.replay` (what ``ikf run --model`` computes, its pass
:func:`ikf.estimation.filtering.fusion_pass` with a :class:`~ikf.estimation.filtering.Drift`) on the
same log, Q, start and prior, to the bit (the innovation of the update in volts within 1e-15 m, as
:func:`estimator_helpers.assert_is_estimate` allows); ``api.replay(tuned=...)`` for the FMU built
from a fit of ``ikf tune --model scale``; the closed form of one two-state prediction and update.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from fmpy.validation import validate_fmu

from ikf import api
from ikf.core.errors import CosimError
from ikf.core.kalman import DRIFT_PRIORS, predict_drift, update_drift
from ikf.cosim.build import build_fmu
from ikf.estimation.codegen import estimator_functions
from ikf.estimation.study import replay
from ikf.estimation.tuning import Tuned, scaled_table, tune
from ikf.models.log import Log
from estimator_helpers import (OUTPUTS, assert_is_estimate, assert_python_fmu_refuses, assert_state_restores,
                               run_estimator, validated_variables)
from estimator_helpers import drive as drive_outputs
from fmu_helpers import session_value
from native_helpers import Native
from test_fmu_drive_lag import BUILDS, robot_case, starts, unit_class

#: The FMU's error_model values.
MODELS = {"scale": 1, "bias": 2}
DRIFT_OUTPUTS = OUTPUTS + ("drift", "P_drift")


def drift_fmu(tmp_path_factory, name):
    """The robot model's estimator FMU (a continuous noise fit: noise mode 3 too), built for the scale model."""
    kind, fmi = BUILDS[name]
    _, model, _ = robot_case()
    return session_value(tmp_path_factory, f"drift_{name}", lambda: api.build_fmu(
        kind, tmp_path_factory.getbasetemp() / f"drift_{name}.fmu", model, fmi=fmi, error_model="scale", q1=3.0))


def drive(unit, log, k0=0, k1=None):
    return drive_outputs(unit, log, k0, k1, outputs=DRIFT_OUTPUTS)


def run_unit(name, path, log, **parameters):
    return run_estimator(unit_class(name), path, log, outputs=DRIFT_OUTPUTS, **parameters)


def assert_is_drift_estimate(out, est):
    assert_is_estimate(out, est)
    drift = est.result.drift
    np.testing.assert_array_equal(out["drift"], drift.drift_post[:, 0] if drift.drift_post.ndim > 1
                                  else drift.drift_post)
    np.testing.assert_array_equal(out["P_drift"], drift.p_drift_post[:, 0] if drift.p_drift_post.ndim > 1
                                  else drift.p_drift_post)


def short_robot(n=1200):
    log, model, x0 = robot_case()
    return Log(log.time_s[:n], log.v_odo_mps[:n], log.voltage_v[:n], log.x_ref_m[:n]), model, x0


def test_the_generated_drift_functions_are_the_closed_form():
    """One traced update_drift / predict_drift against the 2x2 Kalman algebra (NumPy matrices)."""
    _, model, _ = robot_case()
    functions = estimator_functions(model.sensor, model.table.n_bins, fit=model.table.continuous)
    err, drift, p, z, r, g, q, qd = 0.02, -0.1, 4e-4, 0.05, 1e-4, 0.003, 1e-7, 2e-8
    cov = np.array([[p, 1e-5], [1e-5, 0.03]])
    h = np.array([[1.0, 0.0]])
    gain = cov @ h.T / (h @ cov @ h.T + r)
    post = (np.eye(2) - gain @ h) @ cov
    mean = np.array([err, drift]) + gain[:, 0] * (z - err)
    got = update_drift(err, drift, cov[0, 0], cov[0, 1], cov[1, 1], z, r)
    np.testing.assert_allclose(got[:5], [mean[0], mean[1], post[0, 0], post[0, 1], post[1, 1]], rtol=1e-12)
    f = np.array([[1.0, g], [0.0, 1.0]])
    ahead = f @ post @ f.T + np.diag([q, qd])
    pred = functions["predict_drift"](got[0], got[1], got[2], got[3], got[4], g, q, qd)
    np.testing.assert_allclose([float(x) for x in pred], [got[0] + g * got[1], got[1], ahead[0, 0], ahead[0, 1],
                                                          ahead[1, 1]], rtol=1e-12)
    assert [float(x) for x in pred] == list(predict_drift(*got[:5], g, q, qd))


CASES = [(m, u, n) for m in MODELS for u in ("distance", "voltage") for n in (1, 3)] + \
        [("scale", "distance", 0), ("bias", "voltage", 2)]


@pytest.mark.forked  # the Python FMU's case
@pytest.mark.parametrize("name", list(BUILDS))
def test_error_model_is_ikf_run_model_to_the_bit(tmp_path_factory, name):
    log, model, x0 = short_robot()
    path = drift_fmu(tmp_path_factory, name)
    start = starts(path)
    assert int(start["error_model"]) == 1 and float(start["drift_q"]) == DRIFT_PRIORS["scale"][0]
    p0 = float(start["P0"])
    for error_model, update, mode in CASES:
        out = run_unit(name, path, log, x0=x0, error_model=MODELS[error_model], update=["distance", "voltage"].index(
            update), noise_mode=mode)
        rule = "continuous" if mode == 3 else "per-bin"
        run = replay(log, model.sensor, model.table, x0_m=x0, p0_m2=p0, q0_m2=float(start["Q"]), q1=3.0, error_model=error_model,
                         update=update, r_rule=rule)
        est = run.estimates["conventional" if mode == 0 else "proposed"]
        if mode == 2:  # the paper's literal rule (R of the reading's bin): no replay filter; its mode 1 twin moves
            assert int((out["status"] == 0).sum()) > 300
            continue
        assert_is_drift_estimate(out, est)
        assert int((out["status"] == 0).sum()) > 300, (error_model, update, mode)
        assert np.abs(out["drift"][-1]) > 0, (error_model, update, mode)  # the drift was estimated


@pytest.mark.forked
@pytest.mark.parametrize("name", list(BUILDS))
def test_drift_q_and_p_drift0_are_ikf_runs_and_error_model_0_is_the_random_walk(tmp_path_factory, name):
    log, model, x0 = short_robot(800)
    path = drift_fmu(tmp_path_factory, name)
    start = starts(path)
    p0 = float(start["P0"])
    out = run_unit(name, path, log, x0=x0, error_model=2, drift_q=4e-6, update=0)
    run = replay(log, model.sensor, model.table, x0_m=x0, p0_m2=p0, q0_m2=float(start["Q"]), q1=3.0, error_model="bias",
                     update="distance", drift_q_per_s=4e-6)
    assert_is_drift_estimate(out, run.estimates["proposed"])
    assert out["P_drift"][0] < DRIFT_PRIORS["bias"][1] ** 2 + 4e-6  # the bias prior, not scale's
    plain = run_unit(name, path, log, x0=x0, error_model=0, update=0)
    walk = replay(log, model.sensor, model.table, x0_m=x0, p0_m2=p0, q0_m2=float(start["Q"]), q1=3.0, update="distance")
    assert_is_estimate(plain, walk.estimates["proposed"])
    assert np.isnan(plain["drift"]).all() and np.isnan(plain["P_drift"]).all()
    # A given prior variance is the one used: the first update's drift variance follows it.
    wide = run_unit(name, path, log, x0=x0, error_model=2, P_drift0=0.01, update=0)
    assert wide["P_drift"][0] != out["P_drift"][0] and wide["P_drift"][0] <= 0.01


@pytest.mark.forked
@pytest.mark.parametrize("name", list(BUILDS))
def test_state_get_set_and_serialize_restore_the_drift(tmp_path_factory, name):
    log, model, x0 = short_robot(600)
    path = drift_fmu(tmp_path_factory, name)
    Unit = unit_class(name)
    unit = Unit(path, "a").start(x0=x0)
    drive(unit, log, 0, 300)
    other = Unit(path, "b", unzipdir=unit.unzipdir).start(x0=x0)  # another drift
    drive(other, Log(log.time_s, log.v_odo_mps * 1.2, log.voltage_v, None), 0, 200)
    assert_state_restores(unit, other, lambda u: drive(u, log, 300, 600))
    unit.free()
    other.free()


BAD = [("error_model", 3, r"parameter error_model must be 0 \(random walk\), 1 \(scale.*\) or 2 \(bias.*got 3"),
       ("error_model", -1, r"parameter error_model must be 0 .*got -1"),
       ("drift_q", 0.0, r"parameter drift_q must be finite and > 0 .*got 0"),
       ("drift_q", float("nan"), r"parameter drift_q must be finite and > 0 .*got nan"),
       ("P_drift0", -1.0, r"parameter P_drift0 must be finite and >= 0 .*got -1")]


@pytest.mark.parametrize("name", ["c2", "c3"])
@pytest.mark.parametrize("parameter, value, message", BAD)
def test_a_bad_drift_parameter_is_an_error_naming_it(tmp_path_factory, name, parameter, value, message):
    unit = Native(drift_fmu(tmp_path_factory, name), "est")
    unit.refused_start(parameter, value, message)
    unit.free()


@pytest.mark.forked
@pytest.mark.parametrize("parameter, value, message", BAD)
def test_the_python_fmu_refuses_a_bad_drift_parameter_naming_it(tmp_path_factory, parameter, value, message):
    assert_python_fmu_refuses(drift_fmu(tmp_path_factory, "py"), message, **{parameter: value}).free()


@pytest.mark.parametrize("name", ["c2", "c3"])
def test_error_model_is_fixed_after_initialisation(tmp_path_factory, name):
    from fmpy.fmi1 import FMICallException

    log, _, x0 = short_robot(10)
    unit = Native(drift_fmu(tmp_path_factory, name), "est").start(x0=x0)
    drive(unit, log)
    with pytest.raises(FMICallException):
        unit.set("error_model", 2)
    assert any("parameter error_model is fixed after initialisation" in m for m in unit.errors()), unit.messages
    unit.free()


def test_the_drift_parameters_are_described_alike_and_the_fmus_validate(tmp_path_factory):
    described = validated_variables({name: drift_fmu(tmp_path_factory, name) for name in BUILDS})
    for name, v in described.items():
        for parameter, causality, variability in (("error_model", "parameter", "fixed"),
                                                  ("drift_q", "parameter", "tunable"),
                                                  ("P_drift0", "parameter", "fixed"), ("drift", "output", "discrete"),
                                                  ("P_drift", "output", "discrete")):
            got, want = v[parameter], described["py"][parameter]
            assert (got.causality, got.variability) == (causality, variability), (name, parameter)
            assert got.description == want.description and got.start == want.start, (name, parameter)
    with pytest.raises(CosimError, match="error_model must be one of random-walk, scale, bias, got 'drift'"):
        build_fmu("estimator_py", tmp_path_factory.getbasetemp() / "never.fmu", error_model="drift")
    with pytest.raises(CosimError, match="drift_q_per_s must be a finite number > 0, got -1"):
        build_fmu("estimator", tmp_path_factory.getbasetemp() / "never.fmu", drift_q_per_s=-1)


# -- built from a fit of ikf tune --model scale ---------------------------------------------------

def fitted_scale(tmp_path_factory):
    def compute():
        log, model, x0 = robot_case()
        fit = tune(log, model.sensor, model.table, x0_m=x0, error_model="scale")
        path = tmp_path_factory.getbasetemp() / "robot_tuned_scale.json"
        path.write_text(json.dumps(fit.to_json(), indent=2) + "\n", encoding="utf-8")
        return path
    return session_value(tmp_path_factory, "robot_tuned_scale", compute)


@pytest.mark.forked
@pytest.mark.parametrize("name", list(BUILDS))
def test_an_fmu_built_with_a_scale_fit_is_ikf_run_tuned_to_the_bit(tmp_path_factory, name):
    log, model, x0 = robot_case()
    fit_path = fitted_scale(tmp_path_factory)
    fit = Tuned(**json.loads(fit_path.read_text()))
    assert fit.error_model == "scale" and fit.drift_q_per_s is not None and math.isfinite(fit.drift_q_per_s)
    kind, fmi = BUILDS[name]
    path = session_value(tmp_path_factory, f"tuned_scale_{name}", lambda: api.build_fmu(
        kind, tmp_path_factory.getbasetemp() / f"tuned_scale_{name}.fmu", model, fmi=fmi, tuned=fit_path))
    assert validate_fmu(str(path)) == [], name
    start = starts(path)
    assert (int(start["error_model"]), float(start["drift_q"])) == (1, fit.drift_q_per_s)
    assert (float(start["Q"]), float(start["q1"]), float(start["drive_lag"])) == (fit.q0_m2, fit.q1, fit.drive_lag_s)
    scaled = scaled_table(model.table, fit.r_scale)
    assert [float(start[f"std_v[{i}]"]) for i in range(scaled.n_bins)] == list(scaled.std_v)
    out = run_unit(name, path, log, x0=x0)
    run = api.replay(log, model, tuned=fit_path, x0_m=x0, p0_m2=float(start["P0"]))
    assert run.error_model == "scale"
    assert_is_drift_estimate(out, run.estimates["proposed"])
    assert int((out["status"] == 0).sum()) > 500


def test_ikf_fmu_build_model_sets_the_error_models_start(tmp_path, capsys):
    from ikf.cli.main import main

    out = tmp_path / "bias.fmu"
    assert main(["fmu", "build", "estimator_py", "--model", "bias", "-o", str(out)]) == 0
    assert "fmpy validate: ok" in capsys.readouterr().out
    start = starts(out)
    assert (int(start["error_model"]), float(start["drift_q"])) == (2, DRIFT_PRIORS["bias"][0])
    assert main(["fmu", "build", "sensor", "--model", "bias", "-o", str(tmp_path / "never.fmu")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--model goes with the estimator FMU, not the sensor FMU" in err[0], err
    assert not (tmp_path / "never.fmu").exists()
