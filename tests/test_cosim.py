"""The co-simulation: the paper's scenario against `ikf simulate`, the native C plant, a
plant from another model, the system file, SSP export, user errors and the CLI."""

from __future__ import annotations

import dataclasses
import json
import textwrap
import zipfile

import numpy as np
import pytest

from ikf.cosim.estimates import run_with_metrics
from ikf.cosim.setups import paper_cosim, paper_system, quick_system
from ikf.cosim.ssp import export_ssp, read_ssp
from ikf.cosim.system import Connection, FmuSpec, Signal, System, load_system, to_toml
from ikf.estimation.metrics import METRIC_NAMES
from ikf.estimation.study import StudyConfig, run_study
from ikf.cli.main import main
from ikf.core.errors import CosimError
from ikf.core.kalman import DEFAULT_UPDATE
from ikf.models.defaults import default_noise_table, default_sensor
from ikf.models.rig import RigParams
from ikf.core.scenarios import PaperScenario
from fmu_helpers import built_fmus, session_value

# These tests load Python FMUs: each runs in a forked process (see fmu_helpers).
pytestmark = pytest.mark.forked

SEED = 5

SPRING = '''
import math
from pythonfmu import Fmi2Slave, Fmi2Causality, Fmi2Variability, Real
from pythonfmu.default_experiment import DefaultExperiment


class SpringPlant(Fmi2Slave):
    """An undamped mass on a spring, exact solution: y = y0 + A cos(w t). Position only."""

    default_experiment = DefaultExperiment(start_time=0.0, stop_time=6.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.amplitude = 0.25
        self.omega = 1.5
        self.y0 = 0.55
        self.y = self.y0 + self.amplitude
        self.time = 0.0
        for name in ("amplitude", "omega", "y0"):
            self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.fixed))
        self.register_variable(Real("y", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        self.time = current_time + step_size
        self.y = self.y0 + self.amplitude * math.cos(self.omega * self.time)
        return True
'''


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    return built_fmus(tmp_path_factory)


def _paper(fmus):
    system = paper_system(fmus, SEED, 0, PaperScenario())
    # The estimator FMU's update is the one run and simulate default to (its start value): so is its twin's.
    study = run_study(StudyConfig(RigParams(default_sensor(), default_noise_table()), runs=1, seed=SEED))
    assert study.config.update == DEFAULT_UPDATE
    return system, run_with_metrics(system), study


@pytest.fixture(scope="session")
def paper(fmus, tmp_path_factory):
    return session_value(tmp_path_factory, "paper_cosim", lambda: _paper(fmus))


@pytest.fixture(scope="session")
def spring(tmp_path_factory):
    from pythonfmu import FmuBuilder

    def build():
        folder = tmp_path_factory.mktemp("spring")
        script = folder / "spring_plant.py"
        script.write_text(SPRING)
        return FmuBuilder.build_FMU(script, dest=folder / "spring.fmu")

    return session_value(tmp_path_factory, "spring_fmu", build)


def test_paper_scenario_as_cosimulation_reproduces_the_study_run(paper):
    system, result, study = paper
    log = study.log
    np.testing.assert_array_equal(result.values["rig.x_ref"], log.x_ref_m[:, 0])
    np.testing.assert_allclose(result.values["sensor.voltage"], log.voltage_v[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.values["odometry.v_odo"], log.v_odo_mps[:, 0], rtol=0, atol=1e-12)
    for name in ("proposed", "conventional"):
        oracle = study.estimates[name]
        np.testing.assert_allclose(result.values[f"{name}.x_hat"], oracle.x_hat_m[:, 0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(result.values[f"{name}.P"], oracle.result.p_post[:, 0], rtol=1e-12)
        figures = study.filters[name].metrics
        for metric in METRIC_NAMES:
            assert float(getattr(result.metrics[name], metric)) == pytest.approx(
                float(getattr(figures, metric)[0]), rel=1e-9, abs=1e-12), (name, metric)
    assert result.time_s.size == log.n_steps
    out = result.to_json()
    assert set(out["filters"]) == {"proposed", "conventional", "dead_reckoning"}
    assert set(out["filters"]["proposed"]) == set(METRIC_NAMES)


def test_per_bin_rmse_of_the_cosimulation_equals_the_in_process_run(paper, tmp_path):
    """Per-bin figures are by the bin of the reading (as ikf.estimation.study), not the predicted bin."""
    _, _, study = paper
    result = paper_cosim(SEED, tmp_path)
    assert (result.values["proposed.bin"] != result.values["proposed.reading_bin"]).any()  # they differ
    for name in ("proposed", "conventional"):
        expected = np.asarray(study.filters[name].metrics.per_bin_rmse_m)  # pooled over the one run
        got = np.asarray(result.metrics[name].per_bin_rmse_m)
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)  # NaN for a bin without readings
    assert load_system(tmp_path / "paper.toml").connections == result.system.connections


def test_result_is_immutable(paper):
    _, result, _ = paper
    with pytest.raises(ValueError):
        result.values["rig.x"][0] = 1.0
    with pytest.raises(TypeError):
        result.values["new"] = np.zeros(3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.metrics = None


def test_against_the_native_c_plant(paper, fmus):
    system, reference, _ = paper
    cart = FmuSpec("rig", fmus["cart_c"], {"mode": 1, "x0": PaperScenario().start_m})
    native = dataclasses.replace(system, fmus=(cart,) + system.fmus[1:], truth=Signal("rig", "x"))
    result = run_with_metrics(native)
    # Same motion as the python-control cart, same noise seeds: the same estimate.
    np.testing.assert_allclose(result.values["rig.x"], reference.values["rig.x"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.values["proposed.x_hat"], reference.values["proposed.x_hat"],
                               rtol=0, atol=1e-9)
    assert float(result.metrics["proposed"].rmse_m) < float(result.metrics["dead_reckoning"].max_abs_error_m) + 0.01
    assert float(result.metrics["proposed"].rmse_m) < 0.01


def test_against_a_plant_from_another_model_without_a_velocity_output(spring, tmp_path):
    # The sensor sits 1.4 m along the axis and looks back: distance = 1.4 - y.
    system = quick_system(spring, "y", tmp_path, offset=1.4, scale=-1.0, seed=2)
    result = run_with_metrics(system)
    y = result.values["plant.y"]
    np.testing.assert_allclose(result.values["sensor.distance"], 1.4 - y, rtol=0, atol=1e-15)
    np.testing.assert_allclose(result.truth, 1.4 - y, rtol=0, atol=1e-15)
    # The odometry sees the finite difference of the distance.
    np.testing.assert_allclose(result.values["odometry.v_true"][1:], -np.diff(y) / 0.01, rtol=0, atol=1e-9)
    assert result.values["estimator.x_dr"][0] == pytest.approx(1.4 - y[0])
    m = result.metrics["estimator"]
    assert float(m.missed_fraction) < 0.05
    assert float(m.rmse_m) < 0.01
    assert result.time_s[-1] == pytest.approx(6.0)


def test_a_plant_at_rest_beyond_the_span_is_no_worse_than_dead_reckoning(tmp_path):
    """The issue's external-plant case: a target at rest 3 cm beyond the table's far span
    edge. Accepted by the reading, the estimator kept only readings pulled inside the span
    and drifted; accepted by the prediction (the default) it dead-reckons and says so."""
    from pythonfmu import FmuBuilder

    from ikf.core.noise import branch_readings

    script = tmp_path / "rest_plant.py"
    script.write_text(SPRING.replace("self.amplitude = 0.25", "self.amplitude = 0.0")
                      .replace("self.y0 = 0.55", "self.y0 = 0.0").replace("stop_time=6.0", "stop_time=30.0"))
    plant = FmuBuilder.build_FMU(script, dest=tmp_path / "rest.fmu")
    sensor, table = default_sensor(), default_noise_table()
    far = branch_readings(np.array([1.0]), sensor, table).span_m[1]
    result = run_with_metrics(quick_system(plant, "y", tmp_path, offset=far + 0.03, seed=3))
    error = result.values["estimator.x_hat"] - result.truth
    dr_error = result.values["estimator.x_dr"] - result.truth
    assert float(result.metrics["estimator"].rmse_m) <= float(result.metrics["dead_reckoning"].rmse_m) + 1e-9
    assert np.all(np.abs(error) <= np.abs(dr_error) + 1e-9)
    sigma = np.sqrt(result.values["estimator.P"])
    assert np.mean(np.abs(error) < 3 * sigma) > 0.99
    assert np.mean(result.values["estimator.status"] == 2) > 0.99  # not observable by prediction


def test_system_file_round_trip_and_cli(paper, tmp_path, capsys):
    system, reference, _ = paper
    (tmp_path / "paper.toml").write_text(to_toml(system.to_dict()))
    loaded = load_system(tmp_path / "paper.toml")
    assert loaded.connections == system.connections
    assert main([ "cosim", str(tmp_path / "paper.toml"), "-o", str(tmp_path / "out.csv"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["filters"]["proposed"]["rmse_m"] == pytest.approx(float(reference.metrics["proposed"].rmse_m),
                                                                 rel=1e-12)
    header = (tmp_path / "out.csv").read_text().splitlines()[0].split(",")
    assert {"time_s", "truth_m", "proposed.x_hat", "sensor.distance", "odometry.v_odo"} <= set(header)


def test_quick_form_on_the_command_line(spring, capsys):
    assert main(["cosim", "--plant", str(spring), "--position", "y", "--offset", "1.4", "--scale", "-1",
                 "--stop", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["steps"] == 201 and set(out["filters"]["estimator"]) == set(METRIC_NAMES)


def test_fmu_build_on_the_command_line(tmp_path, capsys):
    assert main(["fmu", "build", "sensor", "-o", str(tmp_path / "s.fmu")]) == 0
    assert "fmpy validate: ok" in capsys.readouterr().out


def test_fmu_without_a_subcommand_prints_its_own_help(capsys):
    assert main(["fmu"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: ikf fmu") and "build" in err and "ikf cosim" not in err
    with pytest.raises(SystemExit):
        main(["--help"])
    listing = " ".join(capsys.readouterr().out.split())
    from ikf.cli.cosim import FMU_KINDS

    assert f"({', '.join(FMU_KINDS)})" in listing and "sensor_c" in FMU_KINDS


def test_building_the_native_cart_keeps_cmake_quiet(tmp_path, capfd):
    assert main(["fmu", "build", "cart_c", "-o", str(tmp_path / "cart.fmu")]) == 0
    out, err = capfd.readouterr()
    assert out.strip().startswith("wrote ") and len(out.strip().splitlines()) == 1 and err == ""


def test_the_native_cart_builds_to_a_relative_path(tmp_path, monkeypatch, capfd):
    # As the README writes it, `-o cart.fmu` in the current folder (CMake reads the sources by path).
    monkeypatch.chdir(tmp_path)
    assert main(["fmu", "build", "cart_c", "-o", "cart.fmu"]) == 0, capfd.readouterr().err
    assert (tmp_path / "cart.fmu").is_file()


def test_a_failing_cmake_shows_the_end_of_its_output_in_one_line(tmp_path, capfd, monkeypatch):
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "cmake").write_text("#!/bin/sh\necho '-- configuring'\necho 'CMake Error: no compiler' >&2\nexit 1\n")
    (fake / "cmake").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}:{__import__('os').environ['PATH']}")
    assert main(["fmu", "build", "cart_c", "-o", str(tmp_path / "cart.fmu")]) == 2
    out, err = capfd.readouterr()
    assert out == "" and err.count("\n") == 1
    assert err.startswith("ikf fmu: error: compiling the native cart FMU failed")
    assert err.rstrip().endswith("build output ends: -- configuring | CMake Error: no compiler")


def test_ssp_export_holds_the_whole_system(paper, spring, tmp_path):
    system, _, _ = paper
    ssp = export_ssp(system, tmp_path / "paper.ssp")
    read = read_ssp(ssp)  # validated against the SSP 1.0 schema
    assert [c.name for c in read.system.elements] == [s.name for s in system.fmus]
    assert len(read.system.connections) == len(system.connections)
    names = zipfile.ZipFile(ssp).namelist()
    assert "SystemStructure.ssd" in names and "resources/estimator.fmu" in names
    quick = quick_system(spring, "y", tmp_path, offset=1.4, scale=-1.0)
    text = zipfile.ZipFile(export_ssp(quick, tmp_path / "quick.ssp")).read("SystemStructure.ssd").decode()
    assert 'factor="-1.0"' in text and 'offset="1.4"' in text
    read_ssp(tmp_path / "quick.ssp")


# -- errors a user makes ------------------------------------------------------------------

def _with(system, **changes):
    return dataclasses.replace(system, **changes)


def test_unknown_variable_names_fmu_and_variable(paper):
    system, _, _ = paper
    wrong = system.connections + (Connection("rig", "position", "sensor", "dist"),)
    with pytest.raises(CosimError, match=r"connection 7 \(rig.position -> sensor.dist\): rig has no variable "
                                         r"'position'.*connection 7 \(rig.position -> sensor.dist\): sensor has "
                                         r"no variable 'dist'"):
        run_with_metrics(_with(system, connections=wrong))


def test_mismatched_types_are_refused(paper):
    system, _, _ = paper
    wrong = tuple(c for c in system.connections if c.dst_var != "distance") + (
        Connection("proposed", "bin", "sensor", "distance"),)
    with pytest.raises(CosimError, match=r"mismatched types, proposed.bin is Integer but sensor.distance is Real"):
        run_with_metrics(_with(system, connections=wrong))


def test_a_model_exchange_fmu_without_its_functions_is_refused(paper, fmus, tmp_path):
    # A model-exchange-only FMU runs (tests/test_cosim_model_exchange.py); one whose
    # modelDescription.xml declares model exchange over a co-simulation binary is refused,
    # naming the interface and the missing function.
    system, _, _ = paper
    source = zipfile.ZipFile(fmus["cart_c"])
    me = tmp_path / "me_only.fmu"
    with zipfile.ZipFile(me, "w") as out:
        for item in source.namelist():
            data = source.read(item)
            if item == "modelDescription.xml":
                data = data.replace(b"<CoSimulation", b"<ModelExchange").replace(b"</CoSimulation>", b"</ModelExchange>")
                data = data.replace(b'canInterpolateInputs="false"', b"").replace(b'maxOutputDerivativeOrder="0"', b"")
                data = data.replace(b'canRunAsynchronuously="false"', b"")
            out.writestr(item, data)
    with pytest.raises(CosimError, match=r"rig: .*me_only.fmu's binary cannot be loaded as the model-exchange FMU "
                                         r"its modelDescription.xml declares \(.*undefined symbol: fmi2\w+\)"):
        run_with_metrics(_with(system, fmus=(FmuSpec("rig", me, {}),) + system.fmus[1:], truth=Signal("rig", "x")))


def test_a_refused_step_size_names_the_fmu(paper):
    system, _, _ = paper
    with pytest.raises(CosimError, match=r"rig: fmi2DoStep .*step size 0.015.*refuses the step size 0.015"):
        run_with_metrics(_with(system, step_s=0.015, stop_s=0.3))


def test_a_bad_parameter_names_the_fmu_and_the_parameter(paper):
    system, _, _ = paper
    bad = tuple(FmuSpec(s.name, s.path, dict(s.parameters, Q=-1.0)) if s.name == "proposed" else s
                for s in system.fmus)
    with pytest.raises(CosimError, match=r"proposed: .*parameter Q must be finite and > 0"):
        run_with_metrics(_with(system, fmus=bad))
    unknown = tuple(FmuSpec(s.name, s.path, dict(s.parameters, gain=1.0)) if s.name == "sensor" else s
                    for s in system.fmus)
    with pytest.raises(CosimError, match=r"sensor: no variable 'gain'"):
        run_with_metrics(_with(system, fmus=unknown))


def test_system_file_problems_are_collected_together(tmp_path):
    (tmp_path / "bad.toml").write_text(textwrap.dedent("""
        [system]
        stop = 1.0
        [fmus.plant]
        path = "missing.fmu"
        [[connections]]
        from = "plant.x"
        to = "sensor"
    """))
    with pytest.raises(CosimError) as failure:
        load_system(tmp_path / "bad.toml")
    message = str(failure.value)
    for part in ("[system] step is missing", "missing.fmu", "connection 1 (plant.x -> sensor) to"):
        assert part in message


def test_unknown_keys_are_refused_at_every_level_all_at_once(fmus, tmp_path):
    (tmp_path / "typos.toml").write_text(textwrap.dedent(f"""
        [system]
        step = 0.01
        stpo = 5
        truth = {{ var = "rig.x_ref", ofset = 0.1 }}
        [fmus.rig]
        path = {str(fmus["rig"])!r}
        parameter = {{ mode = 1 }}
        [fmus.sensor]
        path = {str(fmus["sensor"])!r}
        [[connection]]
        from = "rig.x"
        to = "sensor.distance"
    """))
    with pytest.raises(CosimError) as failure:
        load_system(tmp_path / "typos.toml")
    message = str(failure.value)
    assert "\n" not in message
    for part in ("[system]: unknown key 'stpo' (accepted: name, step, stop, start, truth, estimates, record); "
                 "did you mean 'stop'?",
                 "[system] stop is missing",
                 "[system] truth: unknown key 'ofset' (accepted: var, offset, scale)",
                 "[fmus.rig]: unknown key 'parameter' (accepted: path, parameters, tolerance); did you mean 'parameters'?",
                 "the top level: unknown key 'connection' (accepted: system, fmus, connections); "
                 "did you mean 'connections'?",
                 "no connections: the 2 FMUs would run unconnected"):
        assert part in message, part
    (tmp_path / "conn.toml").write_text(textwrap.dedent(f"""
        [system]
        step = 0.01
        stop = 1
        [fmus.rig]
        path = {str(fmus["rig"])!r}
        [fmus.sensor]
        path = {str(fmus["sensor"])!r}
        [[connections]]
        from = "rig.x"
        to = "sensor.distance"
        [[connections]]
        from = "rig.x"
        too = "sensor.distance"
        scael = -1
    """))
    with pytest.raises(CosimError, match=r"connection 2 \(rig.x -> \?\): unknown key 'too' \(accepted: from, to, "
                                         r"offset, scale\).*connection 2 .*unknown key 'scael'"):
        load_system(tmp_path / "conn.toml")


def test_connections_are_numbered_from_one_with_their_text(paper, tmp_path):
    system, _, _ = paper
    twice = {"system": {"step": 0.01, "stop": 1.0},
             "fmus": {s.name: {"path": str(s.path)} for s in system.fmus},
             "connections": ["rig.x -> sensor.distance", "rig.v -> odometry.v_true", "rig.x -> sensor.distance",
                             "rig.x -> nowhere.y"]}
    with pytest.raises(CosimError) as failure:
        System.from_dict(twice, tmp_path)
    message = str(failure.value)
    assert "connection 4 (rig.x -> nowhere.y): the destination FMU 'nowhere' is not in [fmus]" in message
    assert ("sensor.distance is connected twice (connection 1 (rig.x -> sensor.distance) and "
            "connection 3 (rig.x -> sensor.distance))") in message


def test_an_estimate_without_its_inputs_connected_is_refused(paper):
    system, _, _ = paper
    cut = tuple(c for c in system.connections if c.dst_fmu != "proposed")
    with pytest.raises(CosimError, match=r"estimate proposed: inputs v_odo, ir_voltage are not connected"):
        run_with_metrics(_with(system, connections=cut))
    half = tuple(c for c in system.connections if (c.dst_fmu, c.dst_var) != ("conventional", "ir_voltage"))
    with pytest.raises(CosimError, match=r"estimate conventional: input ir_voltage is not connected"):
        run_with_metrics(_with(system, connections=half))


FAULTY = '''
from pythonfmu import Fmi2Slave
from ikf.cosim import fmu_support as fs


class FaultyUnit(Fmi2Slave):
    """A unit whose step raises at t >= 0.02 s, through the ikf slaves' guard."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.y = 0.0
        fs.register(self, "Real", "y", causality=fs.OUTPUT, variability=fs.CONTINUOUS, getter=lambda: self.y)

    def problems(self):
        return []

    def do_step(self, current_time, step_size):
        return fs.guarded_step(self, self._advance, current_time, step_size)

    def _advance(self, current_time, step_size):
        if current_time >= 0.02:
            raise ValueError("deliberate failure\\nwith a second line")
        return True
'''


@pytest.fixture(scope="session")
def faulty(tmp_path_factory):
    """A slave of somebody else's, bundled by ikf's own bundler (the shell helpers come along)."""
    from pythonfmu import FmuBuilder

    from ikf.cosim.bundle import stage_bundle

    def build():
        folder = tmp_path_factory.mktemp("faulty")
        script = folder / "faulty_unit.py"
        script.write_text(FAULTY)
        bundle = stage_bundle(script, folder / "stage")
        return FmuBuilder.build_FMU(bundle.script, dest=folder / "faulty.fmu", project_files=[bundle.package])

    return session_value(tmp_path_factory, "faulty_fmu", build)


def test_a_failing_step_is_one_line_for_the_user_and_a_traceback_in_the_log(faulty, tmp_path, capsys):
    from fmu_helpers import Harness

    (tmp_path / "faulty.toml").write_text(f"[system]\nstep = 0.01\nstop = 0.1\n"
                                          f"[fmus.unit]\npath = {str(faulty)!r}\n")
    assert main(["cosim", str(tmp_path / "faulty.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("ikf cosim: error: unit: fmi2DoStep at t = 0.02 s")
    assert err.rstrip().endswith("step at t = 0.02 s failed: ValueError: deliberate failure with a second line")
    unit = Harness(faulty, "unit").start()
    unit.fmu.doStep(0.0, 0.01)
    unit.fmu.doStep(0.01, 0.01)
    with pytest.raises(Exception):
        unit.fmu.doStep(0.02, 0.01)
    logged = "\n".join(m for _, m in unit.messages)
    assert "Traceback (most recent call last)" in logged and 'raise ValueError("deliberate failure' in logged
    unit.free()


def test_cli_reports_a_user_error_in_one_line(tmp_path, capsys):
    assert main(["cosim", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ikf cosim: error:") and "no such system description" in err and "\n" not in err
    assert main(["cosim", "--position", "x"]) == 2
    assert "give a system description" in capsys.readouterr().err
