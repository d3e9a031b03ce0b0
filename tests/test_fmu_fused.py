"""The Python fused estimator FMU (``ikf fmu build estimator_py --sensor NAME=MODEL.json ...``):
the FMU against the in-process fused filter, its FMI state, its parameter checks, and the CLI
(whose ``estimator --sensor`` builds the native one, tests/test_native_fused.py)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from ikf.cli.main import main
from ikf.core.delay import delayed, value_at
from ikf.core.kalman import DEFAULT_PATIENCE, GATED, USED
from ikf.core.noise import observe
from ikf.core.sensor import SensorCurve
from ikf.cosim.build import build_fmu
from ikf.estimation.filtering import Channel, fusion_pass
from ikf.estimation.fusion import (
    FusedLog,
    calibrated_channels,
    fused_estimate,
    fused_models,
    simulate_course,
)
from ikf.io import model_to_json
from fmu_helpers import Harness, session_value

#: Six sensors: four Sharp IR models and two ultrasonic rangers that lag.
SIX = (("ir_tiny", "GP2Y0A41SK", 0.0), ("ir_short", "GP2Y0A21YK", 0.0), ("ir_mid", "GP2Y0A02YK0F", 0.0),
       ("ir_far", "GP2Y0A710K0F", 0.0), ("sonar", "ultrasonic", 0.3), ("sonar_slow", "ultrasonic", 0.44))
SETS = {1: ("ir_mid",), 2: ("ir_mid", "sonar"), 6: tuple(name for name, _, _ in SIX)}
Q_M2, P0_M2 = 4e-6, 1e-4
STEPS = 260  # past the first turn (about 4 s in) at 17 Hz


def course(tmp_path_factory):
    """The six calibrated sensors and one run of the multi-sensor course with them (shared by the forked tests)."""
    def compute():
        channels = calibrated_channels(SIX, seed=3)
        log = simulate_course(SIX, seed=5, runs=1)
        n = STEPS
        return channels, FusedLog(log.time_s[:n], log.v_odo_mps[:n, 0], {k: v[:n, 0] for k, v in log.readings.items()},
                                  log.x_ref_m[:n, 0])
    return session_value(tmp_path_factory, "fused_fmu_course", compute)


def fused_fmu(tmp_path_factory, count):
    """The FMU of sensor set ``count`` (Q = Q_M2), built once per test session into its base temporary folder."""
    def compute():
        channels, _ = subset(*course(tmp_path_factory), SETS[count])
        return build_fmu("estimator_py", tmp_path_factory.getbasetemp() / f"fused{count}.fmu", sensors=channels,
                         q_m2=Q_M2)
    return session_value(tmp_path_factory, f"fused_fmu_{count}", compute)


def subset(channels, log, names):
    chosen = tuple(c for c in channels if c.name in names)
    return chosen, FusedLog(log.time_s, log.v_odo_mps, {c.name: log.readings[c.name] for c in chosen}, log.x_ref_m)


def run_fused(path, log, names, steps=None, **parameters):
    """Drive the FMU through the log; every output per step."""
    unit = Harness(path, "fused").start(**parameters)
    assert not [m for status, m in unit.messages if status >= 2], unit.messages
    n = log.n_steps if steps is None else steps
    names_out = ["x_hat", "err_hat", "P", "x_dr"] + [f"{s}_{o}" for s in names for o in ("status", "R", "K", "innovation")]
    out = {name: np.empty(n) for name in names_out}
    for k in range(n):
        unit.set("v_odo", float(log.v_odo_mps[k]))
        for s in names:
            unit.set(f"{s}_voltage", float(log.readings[s][k]))
        for name in out:
            out[name][k] = unit.get(name)
        if k + 1 < n:
            unit.fmu.doStep(float(log.time_s[k]), float(log.time_s[k + 1] - log.time_s[k]))
    unit.free()
    return out


def assert_equal_to_pass(out, x_dr, result, names):
    """The FMU's outputs against a fused pass (its FusionResult), to 1e-12."""
    np.testing.assert_allclose(out["x_dr"], x_dr, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["x_hat"], x_dr - result.err_post, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["err_hat"], result.err_post, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["P"], result.p_post, rtol=1e-12, atol=0)
    for s, name in enumerate(names):
        np.testing.assert_array_equal(out[f"{name}_status"], result.status[:, s])
        np.testing.assert_allclose(out[f"{name}_K"], result.gain[:, s], rtol=0, atol=1e-12)
        np.testing.assert_allclose(out[f"{name}_innovation"], result.innovation[:, s], rtol=0, atol=1e-12)
        used = result.observed[:, s]
        np.testing.assert_allclose(out[f"{name}_R"][used], result.r[used, s], rtol=1e-12, atol=0)
        assert np.isnan(out[f"{name}_R"][~used]).all()


@pytest.mark.forked
@pytest.mark.parametrize("count", sorted(SETS))
def test_fused_fmu_equals_fused_estimate_in_both_modes_with_lag_and_gate(tmp_path_factory, count):
    channels, log = subset(*course(tmp_path_factory), SETS[count])
    names = tuple(c.name for c in channels)
    path = fused_fmu(tmp_path_factory, count)
    assert validate_fmu(str(path)) == []
    x0 = float(log.x_ref_m[0])
    for mode, kind, rule in ((1, "proposed", "per-bin"), (0, "conventional", "per-bin"), (2, "proposed", "continuous")):
        oracle = fused_estimate(log, channels, fused_models(channels, kind, r_rule=rule), Q_M2, x0, P0_M2, gate=9.0)
        out = run_fused(path, log, names, noise_mode=mode, x0=x0, P0=P0_M2, gate=9.0)
        np.testing.assert_allclose(out["x_hat"], oracle.x_hat_m, rtol=0, atol=1e-12)
        assert_equal_to_pass(out, oracle.x_dr_m, oracle.result, names)
        status = oracle.result.status
        assert (status == USED).any(axis=0).all()  # every sensor observed somewhere
        if count == 6 and mode == 1:
            assert (status == GATED).any()  # the gate was at work
    if count > 1:
        # The lags are exercised: without them the same readings give another estimate.
        no_lag = [c._replace(lag_s=0.0) for c in channels]
        other = fused_estimate(log, no_lag, fused_models(no_lag, "conventional"), Q_M2, x0, P0_M2, gate=9.0)
        assert np.abs(other.x_hat_m - out["x_hat"]).max() > 1e-4


def by_reading_pass(channels, log, x0, gate):
    """``(x_dr, FusionResult)``: the fused pass with acceptance by the reading (the paper's rule)
    and the proposed R rule, built from its parts."""
    x_dr = x0 + np.concatenate([[0.0], np.cumsum(np.diff(log.time_s) * log.v_odo_mps[:-1])])
    parts = []
    for c, model in zip(channels, fused_models(channels, "proposed")):
        plain = observe(log.readings[c.name], c.sensor, c.table)
        x_dr_s = delayed(log.time_s, x_dr, c.lag_s)
        parts.append(Channel(x_dr_s - plain.distance_m, model.r_sequence(plain), (x_dr_s, *model.prediction_rule),
                             None, gate))
    return x_dr, fusion_pass(parts, Q_M2, 0.0, P0_M2, patience=DEFAULT_PATIENCE)


@pytest.mark.forked
def test_acceptance_by_the_reading_and_the_gate_off_equal_the_fused_pass(tmp_path_factory):
    channels, log = subset(*course(tmp_path_factory), SETS[2])
    names = tuple(c.name for c in channels)
    path = fused_fmu(tmp_path_factory, 2)
    x0 = float(log.x_ref_m[0])
    for gate in (0.0, 4.0):
        x_dr, result = by_reading_pass(channels, log, x0, gate)
        out = run_fused(path, log, names, accept=0, gate=gate, x0=x0, P0=P0_M2)
        assert_equal_to_pass(out, x_dr, result, names)


@pytest.mark.forked
def test_state_save_and_restore_reproduce_the_continuation(tmp_path_factory):
    channels, log = subset(*course(tmp_path_factory), SETS[2])
    names = tuple(c.name for c in channels)
    path = fused_fmu(tmp_path_factory, 2)
    x0 = float(log.x_ref_m[0])
    unit = Harness(path, "a").start(x0=x0, P0=P0_M2)
    watched = ["x_hat", "err_hat", "P", "x_dr"] + [f"{s}_{o}" for s in names for o in ("status", "K", "innovation")]

    def advance(h, k0, k1):
        rows = []
        for k in range(k0, k1):
            h.set("v_odo", float(log.v_odo_mps[k]))
            for s in names:
                h.set(f"{s}_voltage", float(log.readings[s][k]))
            rows.append([h.get(n) for n in watched])
            h.fmu.doStep(float(log.time_s[k]), float(log.time_s[k + 1] - log.time_s[k]))
        return np.array(rows)

    advance(unit, 0, 100)
    state = unit.fmu.getFMUstate()
    blob = unit.fmu.serializeFMUstate(state)
    first = advance(unit, 100, 200)
    unit.fmu.setFMUstate(state)
    np.testing.assert_array_equal(advance(unit, 100, 200), first)
    unit.fmu.freeFMUstate(state)
    # Into a fresh instance started elsewhere: the estimate, covariance, gate runs and lag history travel.
    other = Harness(path, "b", unzipdir=unit.unzipdir).start(x0=x0 + 0.5, P0=1.0)
    restored = other.fmu.deSerializeFMUstate(blob)
    other.fmu.setFMUstate(restored)
    assert other.get("x0") == x0 and other.get("sonar.lag") == channels[1].lag_s
    np.testing.assert_array_equal(advance(other, 100, 200), first)
    other.fmu.freeFMUstate(restored)
    unit.free()
    other.free()
    # And the continuation is the whole run's: the oracle from the start.
    oracle = fused_estimate(log, channels, fused_models(channels, "proposed"), Q_M2, x0, P0_M2)
    np.testing.assert_allclose(first[:, 0], oracle.x_hat_m[100:200], rtol=0, atol=1e-12)


@pytest.mark.forked
@pytest.mark.parametrize("name, value, message", [
    ("Q", -1.0, "parameter Q must be finite and > 0"),
    ("q1", -1.0, "parameter q1 must be finite and >= 0"),
    ("noise_mode", 3, "parameter noise_mode must be"),
    ("accept", 5, "parameter accept must be"),
    ("gate", -1.0, "parameter gate must be"),
    ("P0", 0.0, "parameter P0 must be finite and > 0"),
    ("sonar.lag", -0.1, r"parameter sonar\.lag must be finite and >= 0"),
])
def test_a_bad_parameter_is_named_and_refuses_the_step(tmp_path_factory, name, value, message):
    channels, _ = subset(*course(tmp_path_factory), SETS[2])
    path = fused_fmu(tmp_path_factory, 2)
    unit = Harness(path, "est").start(**{name: value})
    errors = [m for status, m in unit.messages if status == 3]
    assert any(re.search(message, m) for m in errors), unit.messages
    with pytest.raises(FMICallException) as failure:
        unit.fmu.doStep(0.0, 0.05)
    assert failure.value.status == 2  # fmi2Discard (see ikf.cosim.fmu_support)
    assert math.isnan(unit.get("x_hat"))
    unit.free()


@pytest.mark.forked
def test_calling_sequence_and_a_fixed_lag(tmp_path_factory):
    channels, _ = subset(*course(tmp_path_factory), SETS[2])
    path = fused_fmu(tmp_path_factory, 2)
    unit = Harness(path, "est")
    unit.fmu.setupExperiment(startTime=0.0)
    with pytest.raises(FMICallException):  # before initialisation
        unit.fmu.doStep(0.0, 0.05)
    assert any("calling sequence" in m for _, m in unit.messages)
    unit.fmu.enterInitializationMode()
    unit.fmu.exitInitializationMode()
    unit.fmu.doStep(0.0, 0.05)
    with pytest.raises(FMICallException):  # not where the last step ended
        unit.fmu.doStep(1.0, 0.05)
    unit.set("sonar.lag", 1.0)  # the lag history was kept for the lag at initialisation
    with pytest.raises(FMICallException):
        unit.fmu.doStep(0.05, 0.05)
    assert any("parameter sonar.lag is fixed" in m for _, m in unit.messages)
    unit.set("sonar.lag", channels[1].lag_s)
    unit.fmu.doStep(0.05, 0.05)
    unit.free()


def test_lag_rule_interpolates_and_holds_at_the_ends():
    t = np.array([0.0, 0.1, 0.2, 0.4])
    x = np.array([1.0, 2.0, 4.0, 0.0])
    assert value_at(t, x, 0.05) == pytest.approx(1.5)
    assert value_at(t, x, 0.3) == pytest.approx(2.0)
    assert value_at(t, x, -1.0) == 1.0 and value_at(t, x, 9.0) == 0.0 and value_at(t[:1], x[:1], 5.0) == 1.0
    np.testing.assert_allclose(delayed(t, x, 0.1), [1.0, 1.0, 2.0, 2.0], rtol=0, atol=1e-15)
    batch = np.stack([x, -x], axis=1)
    np.testing.assert_allclose(delayed(t, batch, 0.1), np.stack([[1.0, 1.0, 2.0, 2.0], [-1.0, -1.0, -2.0, -2.0]],
                                                                 axis=1), rtol=0, atol=1e-15)
    # The FMU's bounded history (the samples from the last one at or before t - lag) gives the same values.
    for k in range(t.size):
        keep = np.flatnonzero(t[: k + 1] <= t[k] - 0.15)
        first = keep[-1] if keep.size else 0
        assert value_at(t[first:k + 1], x[first:k + 1], t[k] - 0.15) == value_at(t, x, t[k] - 0.15)


#: Today's one-sensor estimator variables (the --table build), apart from the table's bins.
ONE_SENSOR_NAMES = {"v_odo", "ir_voltage", "Q", "q1", "noise_mode", "R_const", "gate", "accept", "update", "x0", "P0",
                    "err0", "x_hat", "err_hat", "P", "K", "bin", "reading_bin", "innovation", "observed", "x_dr",
                    "ir_distance", "R", "status", "drive_lag", "error_model", "drift_q", "P_drift0", "drift",
                    "P_drift"}


def test_the_one_sensor_build_keeps_its_names_and_sensors_get_theirs(tmp_path, tmp_path_factory, capsys):
    channels, _ = course(tmp_path_factory)
    ir, sonar = channels[2], channels[4]
    (tmp_path / "ir.json").write_text(model_to_json(ir.sensor, ir.table))
    in_cm = SensorCurve.from_dict({**sonar.sensor.to_dict(), "unit": "cm"})  # a ranger in its own unit
    (tmp_path / "sonar.json").write_text(model_to_json(in_cm, sonar.table))
    assert main(["fmu", "build", "estimator", "--table", str(tmp_path / "ir.json"), "-o", str(tmp_path / "one.fmu")]) == 0
    names = {v.name for v in read_model_description(str(tmp_path / "one.fmu")).modelVariables}
    n = ir.table.n_bins
    bins = {f"{k}[{i}]" for k, m in (("edges_v", n + 1), ("mean_v", n), ("std_v", n)) for i in range(m)}
    # A calibrated model has a continuous noise fit: its parameters (noise mode 3) too.
    fit = {f"fit_coefficients[{i}]" for i in range(len(ir.table.continuous.coefficients))} | {"fit_span[0]",
                                                                                               "fit_span[1]"}
    assert names == ONE_SENSOR_NAMES | bins | fit
    assert main(["fmu", "build", "estimator", "--sensor", f"front={tmp_path / 'ir.json'}", "--sensor",
                 f"back={tmp_path / 'sonar.json'}", "--lag", "back=0.25", "-o", str(tmp_path / "two.fmu")]) == 0
    assert "fmpy validate: ok" in capsys.readouterr().out
    md = read_model_description(str(tmp_path / "two.fmu"))
    v = {x.name: x for x in md.modelVariables}
    per_sensor = {f"{s}_{o}" for s in ("front", "back") for o in ("voltage", "status", "R", "K", "innovation")}
    assert set(v) == {"v_odo", "Q", "q1", "noise_mode", "gate", "accept", "x0", "P0", "err0", "drive_lag", "x_hat",
                      "err_hat", "P", "x_dr", "front.lag", "back.lag"} | per_sensor
    assert (v["front_voltage"].unit, v["back_voltage"].unit, v["front_R"].unit) == ("V", "cm", "m2")
    assert float(v["back.lag"].start) == 0.25 and float(v["front.lag"].start) == 0.0
    assert v["back.lag"].variability == "fixed" and v["Q"].variability == "tunable"
    deps = {u.variable.name: {d.name for d in u.dependencies} for u in md.outputs}
    assert deps["x_hat"] == {"front_voltage", "back_voltage"} and deps["x_dr"] == set()
    assert deps["front_K"] == {"front_voltage"} and deps["back_K"] == {"front_voltage", "back_voltage"}


@pytest.mark.parametrize("args, message", [
    (["--sensor", "a=missing.json"], "missing.json: no such file"),
    (["--sensor", "a=MODEL", "--sensor", "a=MODEL"], "sensor names must be unique, 'a' repeats"),
    (["--sensor", "a=MODEL", "--lag", "b=0.1"], "--lag names no sensor: 'b'"),
    (["--sensor", "a b=MODEL"], "cannot name FMU variables"),
    (["--sensor", "a=MODEL", "--table", "MODEL"], "--sensor replaces --table"),
    (["--lag", "a=0.1"], "--lag goes with --sensor"),
])
def test_fused_build_errors_are_one_line(tmp_path, tmp_path_factory, capsys, args, message):
    channels, _ = course(tmp_path_factory)
    model = tmp_path / "m.json"
    model.write_text(model_to_json(channels[2].sensor, channels[2].table))
    args = [a.replace("MODEL", str(model)).replace("missing.json", str(tmp_path / "missing.json")) for a in args]
    code = main(["fmu", "build", "estimator", *args, "-o", str(tmp_path / "x.fmu")])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x.fmu").exists()
