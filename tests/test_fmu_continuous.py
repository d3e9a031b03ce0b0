"""The one-sensor estimator FMUs' continuous R rule (noise mode 3, ``ikf run --r-rule continuous``):
native (FMI 2.0 and 3.0) and Python, against ``replay`` bit for bit in both updates; the fit's
parameters (start values from the model, refused by name when bad); validation; FMU state.

Oracle: :func:`ikf.estimation.study.replay` (what ``ikf run`` computes) with ``r_rule="continuous"``
on the same log, Q, start and prior; for the generated fine bins, :func:`ikf.core.noise.continuous_r`
and :func:`~ikf.core.noise.reading_rule`. The models are calibrated by ``ikf calibrate``'s code
from simulated sweeps (seeded): an IR sensor (a fit of the reading) and an ultrasonic ranger (a
linear model, a fit of the distance).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from ikf.core import kalman
from ikf.core.kalman import UPDATES
from ikf.core.noise import CONTINUOUS_BINS, continuous_r, reading_rule
from ikf.core.noise_table import NoiseFit, NoiseTable
from ikf.core.scenarios import PaperScenario
from ikf.cosim.build import build_fmu
from ikf.estimation.study import replay
from ikf.models.calibration import calibrate
from ikf.models.log import Log
from ikf.models.rig import RigParams, simulate_batch
from ikf.models.sweeps import sweep
from estimator_helpers import OUTPUTS, Stepper, assert_is_estimate, drive, run_estimator
from fmu_helpers import built_fmus, session_value
from native_helpers import CFunction, Native

CONTINUOUS = 3
#: The builds: (model, FMU kind, FMI version).
BUILDS = {"ir2": ("GP2Y0A02YK0F", "estimator", 2), "ir3": ("GP2Y0A02YK0F", "estimator", 3),
          "ir_py": ("GP2Y0A02YK0F", "estimator_py", 2), "sonar2": ("ultrasonic", "estimator", 2),
          "sonar_py": ("ultrasonic", "estimator_py", 2)}


def calibrated(kind):
    """A model with a continuous noise fit, from a simulated sweep (seed 31)."""
    found = sweep(kind, np.random.default_rng(31))
    model = calibrate(found.distance_m, found.reading)
    assert model.table.continuous is not None
    return model.sensor, model.table


def fit_fmu(tmp_path_factory, name):
    kind, fmu_kind, fmi = BUILDS[name]

    def compute():
        sensor, table = calibrated(kind)
        return build_fmu(fmu_kind, tmp_path_factory.getbasetemp() / f"continuous_{name}.fmu", sensor=sensor,
                         table=table, fmi=fmi)
    return session_value(tmp_path_factory, f"continuous_{name}", compute)


def log_of(kind):
    """A paper-scenario run of the model's sensor with dropped readings and a burst of outliers."""
    sensor, table = calibrated(kind)
    scenario = PaperScenario(rest_s=0.2, dwell_s=0.2, forward_m=0.9, back_m=0.5)
    sim = simulate_batch(scenario, RigParams(sensor, table), seed=5, runs=1).run(0)
    reading = sim.voltage_v.copy()
    reading[[5, 40, 41]] = np.nan
    reading[400:420] += 0.5  # the gate rejects, then re-acquires
    return Log(sim.time_s, sim.v_odo_mps, reading, sim.x_ref_m), scenario, sensor, table


def assert_is_replay(out, log, scenario, sensor, table, path, update):
    """The FMU's outputs are ``replay``'s proposed filter with ``--r-rule continuous``, to the bit."""
    starts = {v.name: v.start for v in read_model_description(str(path)).modelVariables}
    run = replay(log, sensor, table, q_m2=float(starts["Q"]), x0_m=scenario.start_m, p0_m2=float(starts["P0"]),
                 r_rule="continuous", update=update)
    est = run.estimates["proposed"]
    result = est.result
    assert_is_estimate(out, est, innovation_atol=1e-15 if update == "voltage" else 0.0)
    same = np.testing.assert_array_equal
    # The bin whose R was used: the fine distance bin of the predicted position.
    edges = continuous_r(sensor, table).distance_edges_m
    fine = [kalman.predicted_bin(x - e, edges) for x, e in zip(est.x_dr_m, result.err_prior)]
    same(out["bin"], np.where(result.observed, fine, -1))
    assert {kalman.USED, kalman.MISSED, kalman.GATED} <= set(result.status.tolist())
    assert len(set(out["bin"][out["observed"] != 0].tolist())) > 20  # the filter walks across many fine bins
    # Not the per-bin rule under another name.
    per_bin = replay(log, sensor, table, q_m2=float(starts["Q"]), x0_m=scenario.start_m, p0_m2=float(starts["P0"]),
                     update=update).estimates["proposed"]
    assert not np.array_equal(per_bin.result.p_post, result.p_post)


@pytest.mark.parametrize("update", UPDATES)
@pytest.mark.parametrize("name", ["ir2", "ir3", "sonar2"])
def test_native_noise_mode_3_is_ikf_run_r_rule_continuous_to_the_bit(tmp_path_factory, name, update):
    log, scenario, sensor, table = log_of(BUILDS[name][0])
    path = fit_fmu(tmp_path_factory, name)
    out = run_estimator(Native, path, log, noise_mode=CONTINUOUS, update=UPDATES.index(update), x0=scenario.start_m)
    assert_is_replay(out, log, scenario, sensor, table, path, update)


@pytest.mark.forked
@pytest.mark.parametrize("update", UPDATES)
@pytest.mark.parametrize("name", ["ir_py", "sonar_py"])
def test_python_noise_mode_3_is_ikf_run_r_rule_continuous_to_the_bit(tmp_path_factory, name, update):
    log, scenario, sensor, table = log_of(BUILDS[name][0])
    path = fit_fmu(tmp_path_factory, name)
    out = run_estimator(Stepper, path, log, noise_mode=CONTINUOUS, update=UPDATES.index(update), x0=scenario.start_m)
    assert_is_replay(out, log, scenario, sensor, table, path, update)


def test_the_fit_parameters_start_at_the_models_fit_and_match_between_native_and_python(tmp_path_factory):
    for model, names in (("GP2Y0A02YK0F", ("ir2", "ir3", "ir_py")), ("ultrasonic", ("sonar2", "sonar_py"))):
        fit = calibrated(model)[1].continuous
        described = {}
        for name in names:
            path = fit_fmu(tmp_path_factory, name)
            assert validate_fmu(str(path)) == [], name
            v = {x.name: x for x in read_model_description(str(path)).modelVariables}
            described[name] = v
            assert [float(v[f"fit_coefficients[{i}]"].start) for i in range(len(fit.coefficients))] == \
                list(fit.coefficients)
            assert (float(v["fit_span[0]"].start), float(v["fit_span[1]"].start)) == fit.span
            assert f"fit_coefficients[{len(fit.coefficients)}]" not in v
            assert v["fit_span[0]"].unit == ("V" if fit.variable == "reading" else "m")
            assert all(v[n].variability == "tunable" and v[n].causality == "parameter"
                       for n in v if n.startswith("fit_"))
        native, python = described[names[0]], described[names[-1]]
        assert set(native) == set(python)
        for n, x in python.items():
            w = native[n]
            assert (w.type, w.causality, w.variability, w.unit, w.description) == \
                (x.type, x.causality, x.variability, x.unit, x.description), n


def test_a_build_without_a_fit_has_no_fit_parameters_and_refuses_noise_mode_3(tmp_path_factory):
    fmus = built_fmus(tmp_path_factory)  # the default table: no continuous fit
    for name in ("estimator", "estimator_fmi3"):
        assert not [v for v in read_model_description(str(fmus[name])).modelVariables if v.name.startswith("fit_")]
        unit = Native(fmus[name], "est")
        unit.refused_start("noise_mode", 3, r"parameter noise_mode 3 \(R of the continuous noise fit\) needs a model "
                                            r"with a continuous noise fit")
        unit.free()


BAD = [("fit_coefficients[1]", float("nan"), r"parameter fit_coefficients\[1\] must be finite, got nan"),
       ("fit_coefficients[0]", float("inf"), r"parameter fit_coefficients\[0\] must be finite, got inf"),
       ("fit_span[0]", float("-inf"), r"parameter fit_span\[0\] must be finite, got -inf"),
       ("fit_span[1]", 0.3, r"parameter fit_span\[1\] = 0\.3 must be above fit_span\[0\] = 0\.52"),
       ("fit_coefficients[2]", 800.0, r"parameters fit_coefficients and fit_span give the continuous noise fit's "
                                      r"fine bin 0 \(at 0\.1\d+ m\) an R that is not finite and > 0")]


@pytest.mark.parametrize("name", ["ir2", "ir3"])
@pytest.mark.parametrize("parameter, value, message", BAD)
def test_a_bad_fit_parameter_is_an_error_naming_it(tmp_path_factory, name, parameter, value, message):
    unit = Native(fit_fmu(tmp_path_factory, name), "est")
    unit.set("noise_mode", CONTINUOUS)
    unit.refused_start(parameter, value, message)
    unit.free()


@pytest.mark.forked
@pytest.mark.parametrize("parameter, value, message", BAD)
def test_the_python_fmu_refuses_a_bad_fit_parameter_naming_it(tmp_path_factory, parameter, value, message):
    import re

    unit = Stepper(fit_fmu(tmp_path_factory, "ir_py"), "est").start(noise_mode=CONTINUOUS, **{parameter: value})
    errors = [m for status, m in unit.messages if status == 3]
    assert any(re.search(message, m) for m in errors), unit.messages
    with pytest.raises(FMICallException) as failure:
        unit.step(0.0, 0.01)
    assert failure.value.status == 2  # fmi2Discard (pythonfmu cannot return fmi2Error: see ikf.cosim.fmu_support)
    assert np.isnan(unit.get("x_hat"))
    unit.free()


def test_a_bad_fit_parameter_set_while_stepping_refuses_the_step_and_mending_it_goes_on(tmp_path_factory):
    unit = Native(fit_fmu(tmp_path_factory, "ir2"), "est").start(noise_mode=CONTINUOUS)
    unit.set("ir_voltage", 1.0)
    unit.step(0.0, 0.01)
    good = unit.get("fit_span[1]")
    unit.set("fit_span[1]", float("nan"))
    assert np.isnan(unit.get("x_hat"))
    with pytest.raises(FMICallException) as failure:
        unit.step(0.01, 0.01)
    assert failure.value.status == 3 and "parameter fit_span[1] must be finite, got nan" in unit.errors()[-1]
    unit.set("fit_span[1]", good)
    unit.step(0.01, 0.01)
    assert np.isfinite(unit.get("x_hat"))
    unit.free()


@pytest.mark.forked  # the Python FMU's case
@pytest.mark.parametrize("name", ["ir2", "ir3", "ir_py"])
def test_state_get_set_and_serialize_restore_everything_in_noise_mode_3(tmp_path_factory, name):
    log, scenario, _, _ = log_of("GP2Y0A02YK0F")
    path = fit_fmu(tmp_path_factory, name)
    Unit = Stepper if BUILDS[name][1] == "estimator_py" else Native
    unit = Unit(path, "a").start(noise_mode=CONTINUOUS, x0=scenario.start_m)
    drive(unit, log, 0, 380)
    state = unit.get_state()
    blob = unit.serialize(state)
    first = drive(unit, log, 380, 460)  # through the outlier burst: the gate's run is state too
    # A changed fit, restored with the state (parameters travel with it).
    span = unit.get("fit_span[0]")
    unit.set("fit_coefficients[2]", unit.get("fit_coefficients[2]") + 0.5)
    unit.set_state(state)
    again = drive(unit, log, 380, 460)
    for n in OUTPUTS:
        np.testing.assert_array_equal(again[n], first[n], err_msg=n)
    unit.free_state(state)
    other = Unit(path, "b", unzipdir=unit.unzipdir).start(noise_mode=1, x0=0.3)
    other.set("fit_span[0]", span - 0.1)
    restored = other.deserialize(blob)
    other.set_state(restored)
    assert other.get("noise_mode") == CONTINUOUS and other.get("fit_span[0]") == span
    later = drive(other, log, 380, 460)
    for n in OUTPUTS:
        np.testing.assert_array_equal(later[n], first[n], err_msg=n)
    other.free_state(restored)
    unit.free()
    other.free()


# -- the generated fine bins alone, against the NumPy statement ---------------------------------

CC = shutil.which("cc") or shutil.which("gcc")


@pytest.mark.skipif(CC is None, reason="no C compiler")
@pytest.mark.parametrize("kind", ["GP2Y0A02YK0F", "ultrasonic"])
def test_the_generated_fine_bins_are_continuous_r_and_reading_rule_to_the_bit(tmp_path, kind, rng):
    from ikf.estimation.codegen import generate_estimator_c

    sensor, table = calibrated(kind)
    gen = generate_estimator_c(tmp_path, sensor, table.n_bins, fit=table.continuous)
    lib = tmp_path / "libikf.so"
    subprocess.run([CC, "-shared", "-fPIC", "-O2", "-std=c99", "-ffp-contract=off", str(gen.source), "-o", str(lib),
                    "-lm"], check=True, capture_output=True)
    configure = CFunction(ctypes.CDLL(str(lib)), gen.functions["configure_fit"])
    fit = table.continuous
    for trial in range(30):  # the model's fit, then perturbed coefficients, spans and edges
        coefficients = np.asarray(fit.coefficients) + (rng.normal(0, 0.3, len(fit.coefficients)) if trial else 0)
        lo, hi = fit.span
        span = np.sort(rng.uniform(lo - 0.2, hi + 0.2, 2)) if trial else np.asarray(fit.span)
        shift = np.concatenate([[rng.uniform(0, 0.01)], rng.uniform(-0.005, 0.005, table.n_bins - 1),
                                [-rng.uniform(0, 0.01)]])  # the outer edges inwards: still on the branch
        edges = table.edges_v + (shift if trial else 0)
        moved = NoiseTable(edges, table.mean_v, table.std_v, table.count,
                           continuous=NoiseFit(tuple(coefficients), tuple(span), fit.variable))
        fine_edges, fine_r, fine_var = configure(moved.edges_v, coefficients, span)
        rule, volts = continuous_r(sensor, moved), reading_rule(sensor, moved, "continuous")
        assert fine_edges.shape == (CONTINUOUS_BINS + 1,)
        np.testing.assert_array_equal(fine_edges, rule.distance_edges_m)
        np.testing.assert_array_equal(fine_r, rule.r_bins)
        np.testing.assert_array_equal(fine_edges, volts.distance_edges_m)
        np.testing.assert_array_equal(fine_var, volts.var_by_bin)


@pytest.mark.parametrize("update", UPDATES)
def test_native_noise_mode_3_is_the_ikf_run_command_line_to_the_bit(tmp_path_factory, tmp_path, capsys, update):
    """``ikf run LOG --table MODEL --r-rule continuous -o OUT.csv``: its proposed filter's column."""
    from ikf.cli.main import main
    from ikf.io import model_to_json

    log, scenario, sensor, table = log_of("GP2Y0A02YK0F")
    path = fit_fmu(tmp_path_factory, "ir2")
    starts = {v.name: v.start for v in read_model_description(str(path)).modelVariables}
    (tmp_path / "model.json").write_text(model_to_json(sensor, table))
    cell = lambda x: "" if np.isnan(x) else repr(float(x))  # noqa: E731 - an empty cell: a dropped sample
    rows = ["t,v,ir"] + [f"{t!r},{v!r},{cell(u)}" for t, v, u in zip(log.time_s.tolist(), log.v_odo_mps.tolist(),
                                                                     log.voltage_v)]
    (tmp_path / "log.csv").write_text("\n".join(rows) + "\n")
    assert main(["run", str(tmp_path / "log.csv"), "--time", "t", "--velocity", "v", "--voltage", "ir", "--table",
                 str(tmp_path / "model.json"), "--r-rule", "continuous", "--update", update, "--q", starts["Q"],
                 "--x0", repr(scenario.start_m), "--p0", starts["P0"], "-o", str(tmp_path / "out.csv")]) == 0
    capsys.readouterr()
    written = np.genfromtxt(tmp_path / "out.csv", delimiter=",", names=True)
    out = run_estimator(Native, path, log, noise_mode=CONTINUOUS, update=UPDATES.index(update), x0=scenario.start_m)
    np.testing.assert_array_equal(out["x_hat"], written["x_hat_proposed_m"])
    np.testing.assert_array_equal(out["x_dr"], written["x_dr_m"])
