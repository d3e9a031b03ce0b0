"""The co-simulation: the paper's scenario against `ikf simulate`, the native C plant, a
plant from another model, the system file, SSP export, user errors and the CLI."""

from __future__ import annotations

import dataclasses
import json
import textwrap
import zipfile

import numpy as np
import pytest

from cosim.master import paper_system, quick_system, run_system
from cosim.ssp import export_ssp, read_ssp
from cosim.system import Connection, FmuSpec, Signal, System, load_system, to_toml
from estimation.metrics import METRIC_NAMES
from estimation.study import StudyConfig, run_study
from ikf.cli.main import main
from ikf.errors import CosimError
from models.defaults import default_noise_table, default_sensor
from models.rig import RigParams
from models.scenarios import PaperScenario
from test_fmu_common import built_fmus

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


@pytest.fixture(scope="session")
def paper(fmus):
    scenario = PaperScenario()
    system = paper_system(fmus, SEED, 0, scenario)
    study = run_study(StudyConfig(RigParams(default_sensor(), default_noise_table()), runs=1, seed=SEED))
    return system, run_system(system), study


@pytest.fixture(scope="session")
def spring(tmp_path_factory):
    from pythonfmu import FmuBuilder

    folder = tmp_path_factory.mktemp("spring")
    script = folder / "spring_plant.py"
    script.write_text(SPRING)
    return FmuBuilder.build_FMU(script, dest=folder / "spring.fmu")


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
    result = run_system(native)
    # Same motion as the python-control cart, same noise seeds: the same estimate.
    np.testing.assert_allclose(result.values["rig.x"], reference.values["rig.x"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.values["proposed.x_hat"], reference.values["proposed.x_hat"],
                               rtol=0, atol=1e-9)
    assert float(result.metrics["proposed"].rmse_m) < float(result.metrics["dead_reckoning"].max_abs_error_m) + 0.01
    assert float(result.metrics["proposed"].rmse_m) < 0.01


def test_against_a_plant_from_another_model_without_a_velocity_output(spring, tmp_path):
    # The sensor sits 1.4 m along the axis and looks back: distance = 1.4 - y.
    system = quick_system(spring, "y", tmp_path, offset=1.4, scale=-1.0, seed=2)
    result = run_system(system)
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
    with pytest.raises(CosimError, match=r"rig has no variable 'position'.*sensor has no variable 'dist'"):
        run_system(_with(system, connections=wrong))


def test_mismatched_types_are_refused(paper):
    system, _, _ = paper
    wrong = tuple(c for c in system.connections if c.dst_var != "distance") + (
        Connection("proposed", "bin", "sensor", "distance"),)
    with pytest.raises(CosimError, match=r"mismatched types, proposed.bin is Integer but sensor.distance is Real"):
        run_system(_with(system, connections=wrong))


def test_a_model_exchange_fmu_is_refused(paper, fmus, tmp_path):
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
    with pytest.raises(CosimError, match=r"rig: .*me_only.fmu is not a co-simulation FMU"):
        run_system(_with(system, fmus=(FmuSpec("rig", me, {}),) + system.fmus[1:]))


def test_a_refused_step_size_names_the_fmu(paper):
    system, _, _ = paper
    with pytest.raises(CosimError, match=r"rig: fmi2DoStep .*step size 0.015.*refuses the step size 0.015"):
        run_system(_with(system, step_s=0.015, stop_s=0.3))


def test_a_bad_parameter_names_the_fmu_and_the_parameter(paper):
    system, _, _ = paper
    bad = tuple(FmuSpec(s.name, s.path, dict(s.parameters, Q=-1.0)) if s.name == "proposed" else s
                for s in system.fmus)
    with pytest.raises(CosimError, match=r"proposed: .*parameter Q must be finite and > 0"):
        run_system(_with(system, fmus=bad))
    unknown = tuple(FmuSpec(s.name, s.path, dict(s.parameters, gain=1.0)) if s.name == "sensor" else s
                    for s in system.fmus)
    with pytest.raises(CosimError, match=r"sensor: no variable 'gain'"):
        run_system(_with(system, fmus=unknown))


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
    for part in ("[system] step is missing", "missing.fmu", "connection 0 to"):
        assert part in message


def test_cli_reports_a_user_error_in_one_line(tmp_path, capsys):
    assert main(["cosim", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ikf cosim: error:") and "no such system description" in err and "\n" not in err
    assert main(["cosim", "--position", "x"]) == 2
    assert "give a system description" in capsys.readouterr().err
