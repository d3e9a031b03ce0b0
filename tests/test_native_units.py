"""The counter-based noise (C against Python, bit for bit), the native sensor and odometry
FMUs against the Python model, and the paper's scenario with no Python FMU at all."""

from __future__ import annotations

import ctypes
import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from ikf.core import counter_noise as cn
from ikf.core.odometry import OdometryParams, odometry_velocity
from ikf.core.readings import ir_reading
from ikf.cosim.build import HERE
from ikf.models.defaults import default_noise_table, default_sensor
from fmu_helpers import built_fmus
from native_helpers import Native

CC = shutil.which("cc") or shutil.which("gcc")


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    return built_fmus(tmp_path_factory)


@pytest.fixture(scope="module")
def c_noise(tmp_path_factory):
    """ikf_noise.h compiled alone, its functions exported for ctypes."""
    if CC is None:
        pytest.skip("no C compiler")
    folder = tmp_path_factory.mktemp("noise")
    (folder / "noise.c").write_text('#include "ikf_noise.h"\n'
                                    "uint64_t key(uint64_t s, uint64_t r, uint64_t t) { return ikf_stream_key(s, r, t); }\n"
                                    "double normal(uint64_t key, uint64_t k) { return ikf_normal(key, k); }\n"
                                    "double log_unit(double s) { return ikf_log_unit(s); }\n")
    subprocess.run([CC, "-shared", "-fPIC", "-O2", "-std=c99", "-ffp-contract=off", f"-I{HERE / 'native'}",
                    str(folder / "noise.c"), "-o", str(folder / "libnoise.so"), "-lm"], check=True,
                   capture_output=True)
    lib = ctypes.CDLL(str(folder / "libnoise.so"))
    lib.key.restype, lib.key.argtypes = ctypes.c_uint64, [ctypes.c_uint64] * 3
    lib.normal.restype, lib.normal.argtypes = ctypes.c_double, [ctypes.c_uint64, ctypes.c_uint64]
    lib.log_unit.restype, lib.log_unit.argtypes = ctypes.c_double, [ctypes.c_double]
    return lib


def test_the_c_generator_and_the_python_one_agree_bit_for_bit(c_noise):
    for seed, run, stream in ((0, 0, 0), (0, 0, 1), (3, 7, 1), (2 ** 63 + 5, 2 ** 40, 0)):
        key = cn.stream_key(seed, run, stream)
        assert c_noise.key(seed, run, stream) == key
        in_c = np.array([c_noise.normal(key, k) for k in range(5000)])
        np.testing.assert_array_equal(in_c, [cn.normal(key, k) for k in range(5000)])
        np.testing.assert_array_equal(in_c, cn.normals(seed, run, stream, 5000))  # NumPy, whole arrays
        assert c_noise.normal(key, 2 ** 62) == cn.normal(key, 2 ** 62)  # far along a stream
    s = np.concatenate([np.random.default_rng(1).uniform(0, 1, 2000), [1.0, 0.5, 2.0 ** -1000, 5e-324]])
    np.testing.assert_array_equal([c_noise.log_unit(x) for x in s], [cn.log_unit(x) for x in s])


def test_the_counter_noise_is_standard_normal_and_its_streams_independent():
    from scipy import stats

    a, b = cn.normals(11, 0, cn.IR, 50_000), cn.normals(11, 0, cn.ODOMETRY, 50_000)
    assert stats.kstest(a, "norm").pvalue > 1e-3 and stats.kstest(b, "norm").pvalue > 1e-3
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.02 and abs(np.corrcoef(a[1:], a[:-1])[0, 1]) < 0.02
    assert not np.array_equal(cn.normals(11, 1, cn.IR, 10), a[:10])  # another run, another stream
    np.testing.assert_array_equal(cn.normals(11, 0, cn.IR, 10, start=5), a[5:15])  # counter-based
    s = np.random.default_rng(2).uniform(1e-300, 1.0, 5000)
    assert max(abs(cn.log_unit(x) - math.log(x)) / max(1.0, abs(math.log(x))) for x in s) < 1e-14


def test_stream_parameters_are_checked():
    from ikf.core.errors import InputValueError

    with pytest.raises(InputValueError, match="run must be a whole number"):
        cn.stream_key(0, -1, 0)


def _drive(unit, inputs, name_in, name_out, h=0.01, k0=0):
    out = []
    for k, x in enumerate(inputs, start=k0):
        unit.set(name_in, float(x))
        out.append(unit.get(name_out))
        unit.step(k * h, h)
    return np.array(out)


@pytest.mark.parametrize("kind", ["sensor_c", "odometry_c"])
def test_the_native_units_pass_fmpy_validate(fmus, kind):
    assert validate_fmu(str(fmus[kind])) == []


def test_the_native_sensor_is_the_python_model_with_the_counter_noise(fmus):
    sensor, table = default_sensor(), default_noise_table()
    distance = np.concatenate([np.linspace(0.0, 2.5, 600), np.random.default_rng(3).uniform(0, 3, 400)])
    unit = Native(fmus["sensor_c"], "ir").start(seed=4, run=2)
    got = _drive(unit, distance, "distance", "voltage")
    expected = ir_reading(distance, cn.normals(4, 2, cn.IR, distance.size), sensor, table)
    np.testing.assert_array_equal(got, expected)
    unit.free()


def test_the_native_odometry_is_the_python_model_with_the_counter_noise(fmus):
    params = OdometryParams(noise_std_mps=0.03, bias_mps=-0.001, scale_error=0.02)
    v = np.sin(np.linspace(0, 6, 800)) * 0.2
    unit = Native(fmus["odometry_c"], "odo").start(seed=9, noise_std_mps=0.03, bias_mps=-0.001, scale_error=0.02)
    got = _drive(unit, v, "v_true", "v_odo")
    np.testing.assert_array_equal(got, odometry_velocity(v, cn.normals(9, 0, cn.ODOMETRY, v.size), params))
    unit.free()


def test_the_native_units_restore_their_counter_and_refuse_bad_parameters(fmus):
    unit = Native(fmus["sensor_c"], "ir").start(seed=1)
    _drive(unit, np.full(50, 0.8), "distance", "voltage")
    state = unit.get_state()
    blob = unit.serialize(state)
    ahead = _drive(unit, np.full(20, 0.8), "distance", "voltage", k0=50)
    other = Native(fmus["sensor_c"], "ir2", unzipdir=unit.unzipdir).start()
    other.set_state(other.deserialize(blob))
    assert other.get("seed") == 1
    np.testing.assert_array_equal(_drive(other, np.full(20, 0.8), "distance", "voltage", k0=50), ahead)
    unit.free()
    other.free()
    bad = Native(fmus["odometry_c"], "odo")
    bad.fmu.setupExperiment(startTime=0.0)
    bad.set("noise_std_mps", -1.0)
    bad.set("seed", -3)
    bad.fmu.enterInitializationMode()
    with pytest.raises(FMICallException) as failure:
        bad.fmu.exitInitializationMode()
    assert failure.value.status == 3
    errors = " | ".join(bad.errors())
    assert re.search(r"parameter seed must be >= 0, got -3", errors)
    assert re.search(r"parameter noise_std_mps must be finite and >= 0, got -1", errors)
    bad.free()


def test_the_paper_scenario_runs_with_native_fmus_only_and_equals_the_in_process_filter(fmus, tmp_path):
    """Cart, sensor, odometry and two estimators, all native; each estimate equals ``estimate``
    on the voltages and velocities the co-simulation recorded (to rounding: the master's
    step h is not exactly the difference of its recorded times, which dead reckoning on a
    log integrates over; test_native_fmu feeds those differences and compares bits)."""
    import dataclasses

    from ikf.core.noise import BinnedR, ConstantR, branch_readings, observe, pooled_r
    from ikf.core.scenarios import PaperScenario
    from ikf.cosim.estimates import run_with_metrics
    from ikf.cosim.setups import paper_system
    from ikf.cosim.system import FmuSpec, Signal
    from ikf.core.kalman import DEFAULT_UPDATE
    from ikf.estimation.study import default_q, estimate, voltage_rule
    from ikf.models.log import Log
    from ikf.models.rig import RigParams

    scenario = PaperScenario()
    paths = {"rig": fmus["cart_c"], "sensor": fmus["sensor_c"], "odometry": fmus["odometry_c"],
             "estimator": fmus["estimator"]}
    system = paper_system(paths, 5, 1, scenario)
    system = dataclasses.replace(system, fmus=(FmuSpec("rig", Path(paths["rig"]), {"mode": 1, "x0": scenario.start_m}),)
                                 + system.fmus[1:], truth=Signal("rig", "x"))
    result = run_with_metrics(system)
    sensor, table = default_sensor(), default_noise_table()
    voltage, v_odo = result.values["sensor.voltage"], result.values["odometry.v_odo"]
    np.testing.assert_array_equal(voltage, ir_reading(result.values["rig.x"], cn.normals(5, 1, cn.IR, voltage.size),
                                                      sensor, table))
    log = Log(result.time_s, v_odo, voltage, result.truth)
    observations = observe(voltage, sensor, table)
    q = default_q(RigParams(sensor, table), scenario)
    for name, model in (("proposed", BinnedR.from_table(sensor, table)),
                        ("conventional", ConstantR(pooled_r(sensor, table)))):
        # The proposed estimator's update is its start value, ikf run's default (the conventional: distance).
        oracle = estimate(log, observations, model, q, scenario.start_m, 0.01 ** 2, gate=9.0,
                          branch=branch_readings(voltage, sensor, table),
                          voltage=voltage_rule(sensor, table, DEFAULT_UPDATE) if name == "proposed" else None)
        np.testing.assert_allclose(result.values[f"{name}.x_hat"], oracle.x_hat_m, rtol=0, atol=1e-13)
        np.testing.assert_array_equal(result.values[f"{name}.status"], oracle.result.status)
        np.testing.assert_allclose(result.values[f"{name}.P"], oracle.result.p_post, rtol=1e-13, atol=0)
    assert float(result.metrics["proposed"].rmse_m) < float(result.metrics["dead_reckoning"].rmse_m)


@pytest.mark.parametrize("which", ["default", "sharp", "linear"])
def test_the_generated_forward_model_is_the_sensor_models_to_the_bit(tmp_path, which):
    from ikf.estimation.codegen import generate_sensor_c
    from test_native_fmu import _CFunction, _other_models

    if CC is None:
        pytest.skip("no C compiler")
    sensor, table = (default_sensor(), default_noise_table()) if which == "default" else _other_models()[which]
    gen = generate_sensor_c(tmp_path, sensor, table)
    subprocess.run([CC, "-shared", "-fPIC", "-O2", "-std=c99", "-ffp-contract=off", str(gen.source), "-o",
                    str(tmp_path / "libunits.so"), "-lm"], check=True, capture_output=True)
    lib = ctypes.CDLL(str(tmp_path / "libunits.so"))
    voltage, velocity = _CFunction(lib, gen.functions["sensor"]), _CFunction(lib, gen.functions["odometry"])
    rng = np.random.default_rng(4)
    distance = np.concatenate([rng.uniform(0.0, 5.0, 3000), sensor.knot_distance_m, sensor.foldback_distance_m,
                               [0.0, np.inf]])
    n = rng.normal(size=distance.size)
    np.testing.assert_array_equal([voltage(d, x)[0] for d, x in zip(distance, n)],
                                  ir_reading(distance, n, sensor, table))
    params = OdometryParams(0.01, 0.002, -0.03)
    v = rng.uniform(-1, 1, 500)
    np.testing.assert_array_equal([velocity(a, x, *params)[0] for a, x in zip(v, n)],
                                  odometry_velocity(v, n[:500], params))


@pytest.fixture(scope="module")
def fmi3_units(tmp_path_factory):
    """The native sensor and odometry FMUs built for FMI 3.0 (the same source as FMI 2.0's)."""
    from ikf.cosim.build import build_fmu

    folder = tmp_path_factory.mktemp("fmi3_units")
    return {kind: build_fmu(kind, folder / f"{kind}.fmu", fmi=3) for kind in ("sensor_c", "odometry_c")}


@pytest.mark.parametrize("kind", ["sensor_c", "odometry_c"])
def test_the_fmi3_units_pass_fmpy_validate_and_carry_their_sources(fmus, fmi3_units, kind):
    import zipfile

    from fmpy import read_model_description

    path = fmi3_units[kind]
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert md.fmiVersion == "3.0" and md.coSimulation is not None and md.modelExchange is None
    names = set(zipfile.ZipFile(path).namelist())
    identifier = md.coSimulation.modelIdentifier
    assert {"sources/noise_unit.c", "sources/fmi_shell.h", "sources/ikf_noise.h", "sources/ikf_units.c",
            "sources/buildDescription.xml", f"binaries/x86_64-linux/{identifier}.so"} <= names
    assert not [n for n in names if n.endswith(".py")]
    build = zipfile.ZipFile(path).read("sources/buildDescription.xml").decode()
    define = "IKF_UNIT_SENSOR" if kind == "sensor_c" else "IKF_UNIT_ODOMETRY"
    assert f'<PreprocessorDefinition name="{define}"/>' in build and '<PreprocessorDefinition name="IKF_FMI3"/>' in build
    two = {v.name: v for v in read_model_description(str(fmus[kind])).modelVariables}
    three = {v.name: v for v in md.modelVariables if v.causality != "independent"}
    assert set(two) == set(three)
    kinds = {"Real": "Float64", "Integer": "Int32"}
    for name, v in two.items():
        w = three[name]
        assert (kinds[v.type], v.causality, v.variability, v.unit, v.valueReference) == \
            (w.type, w.causality, w.variability, w.unit, w.valueReference), name


def test_the_fmi3_sensor_is_the_fmi2_one_and_the_python_model_bit_for_bit(fmus, fmi3_units):
    sensor, table = default_sensor(), default_noise_table()
    distance = np.concatenate([np.linspace(0.0, 2.5, 600), np.random.default_rng(5).uniform(0, 3, 400)])
    three = Native(fmi3_units["sensor_c"], "ir3").start(seed=4, run=2)
    assert three.version == 3
    got = _drive(three, distance, "distance", "voltage")
    two = Native(fmus["sensor_c"], "ir2").start(seed=4, run=2)
    np.testing.assert_array_equal(got, _drive(two, distance, "distance", "voltage"))
    np.testing.assert_array_equal(got, ir_reading(distance, cn.normals(4, 2, cn.IR, distance.size), sensor, table))
    assert three.get("seed") == 4 and three.get("run") == 2
    three.free()
    two.free()


def test_the_fmi3_odometry_is_the_fmi2_one_and_the_python_model_bit_for_bit(fmus, fmi3_units):
    params = OdometryParams(noise_std_mps=0.03, bias_mps=-0.001, scale_error=0.02)
    v = np.sin(np.linspace(0, 6, 800)) * 0.2
    chosen = {"seed": 9, "run": 3, "noise_std_mps": 0.03, "bias_mps": -0.001, "scale_error": 0.02}
    three = Native(fmi3_units["odometry_c"], "odo3").start(**chosen)
    got = _drive(three, v, "v_true", "v_odo")
    two = Native(fmus["odometry_c"], "odo2").start(**chosen)
    np.testing.assert_array_equal(got, _drive(two, v, "v_true", "v_odo"))
    np.testing.assert_array_equal(got, odometry_velocity(v, cn.normals(9, 3, cn.ODOMETRY, v.size), params))
    three.free()
    two.free()


def test_the_fmi3_units_restore_and_serialize_their_state(fmi3_units):
    unit = Native(fmi3_units["odometry_c"], "odo3").start(seed=2, noise_std_mps=0.05)
    _drive(unit, np.full(30, 0.1), "v_true", "v_odo")
    state = unit.get_state()
    blob = unit.serialize(state)
    ahead = _drive(unit, np.full(25, 0.1), "v_true", "v_odo", k0=30)
    unit.set_state(state)  # back to sample 30 in the same instance
    np.testing.assert_array_equal(_drive(unit, np.full(25, 0.1), "v_true", "v_odo", k0=30), ahead)
    unit.free_state(state)
    other = Native(fmi3_units["odometry_c"], "other", unzipdir=unit.unzipdir).start()
    other.set_state(other.deserialize(blob))
    assert other.get("seed") == 2 and other.get("noise_std_mps") == 0.05
    np.testing.assert_array_equal(_drive(other, np.full(25, 0.1), "v_true", "v_odo", k0=30), ahead)
    with pytest.raises(FMICallException) as failure:
        other.deserialize(blob[:-8])
    assert failure.value.status == 3 and any("a serialized state of this FMU has" in m for m in other.errors())
    unit.free()
    other.free()


@pytest.mark.parametrize("kind, name, value, message", [
    ("odometry_c", "noise_std_mps", -1.0, r"^unit: parameter noise_std_mps must be finite and >= 0, got -1$"),
    ("odometry_c", "bias_mps", math.inf, r"^unit: parameter bias_mps must be finite, got inf$"),
    ("sensor_c", "seed", -3, r"^unit: parameter seed must be >= 0, got -3$"),
    ("sensor_c", "run", -1, r"^unit: parameter run must be >= 0, got -1$")])
def test_a_bad_parameter_of_an_fmi3_unit_is_fmi3error_naming_it(fmi3_units, kind, name, value, message):
    bad = Native(fmi3_units[kind], "unit")
    bad.enter()
    bad.set(name, value)
    with pytest.raises(FMICallException) as failure:
        bad.fmu.exitInitializationMode()
    assert failure.value.status == 3  # fmi3Error
    assert any(re.search(message, m) for m in bad.errors()), bad.messages
    bad.free()


def test_an_fmi3_unit_refuses_the_wrong_calling_sequence_and_a_fixed_parameter_later(fmi3_units):
    unit = Native(fmi3_units["sensor_c"], "ir")
    with pytest.raises(FMICallException):
        unit.step(0.0, 0.01)
    assert any("ir: fmi3DoStep before fmi3EnterInitializationMode is not allowed" in m for m in unit.errors())
    unit.enter()
    unit.fmu.exitInitializationMode()
    unit.step(0.0, 0.01)
    with pytest.raises(FMICallException):
        unit.step(0.5, 0.01)
    assert any("fmi3DoStep at currentCommunicationPoint 0.5 s, but the FMU is at t = 0.01 s" in m for m in unit.errors())
    with pytest.raises(FMICallException):
        unit.set("seed", 3)
    assert any("parameter seed is fixed after initialisation" in m for m in unit.errors())
    with pytest.raises(FMICallException):
        unit.fmu.getFloat32([0])
    assert any("fmi3GetFloat32 is not supported by this FMU" in m for m in unit.errors())
    assert unit.fmu.getFloat64([unit.vr["time"]])[0] == 0.0 + 0.01  # FMI 3.0's independent variable
    unit.free()


def test_the_fmi3_unit_compiles_from_its_sources_and_build_description_alone(fmi3_units, tmp_path):
    """FMPy's build of an FMU's sources (CMake, from buildDescription.xml) in another folder
    gives the same outputs as the shipped binary."""
    import zipfile

    from fmpy.build import build_platform_binary

    if shutil.which("cmake") is None or CC is None:
        pytest.skip("no cmake or C compiler")
    unzipped = tmp_path / "sensor"
    with zipfile.ZipFile(fmi3_units["sensor_c"]) as archive:
        archive.extractall(unzipped)
    shipped = unzipped / "binaries" / "x86_64-linux" / "IkfSensor.so"
    shipped.unlink()
    (tmp_path / "build").mkdir()
    build_platform_binary(unzipped, build_dir=tmp_path / "build")
    assert shipped.is_file()
    distance = np.linspace(0.1, 2.0, 300)
    rebuilt = Native(fmi3_units["sensor_c"], "ir", unzipdir=str(unzipped)).start(seed=7)
    np.testing.assert_array_equal(_drive(rebuilt, distance, "distance", "voltage"),
                                  ir_reading(distance, cn.normals(7, 0, cn.IR, distance.size), default_sensor(),
                                             default_noise_table()))
    rebuilt.free()
