"""FMI 3.0 co-simulation FMUs in the master, beside FMI 2.0 ones.

The oracle: the native sensor, odometry and estimator FMUs are built for FMI 2.0 and for
FMI 3.0 from one C source, so the paper's scenario co-simulated with the FMI 3.0 builds
(around the FMI 2.0 C cart) must give the FMI 2.0 system's values bit for bit; its Integer
and Boolean outputs go through FMI 3.0's Int32 and one-byte Boolean. No Python FMU: no fork.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ikf.cli.main import main
from ikf.core.errors import CosimError
from ikf.core.scenarios import PaperScenario
from ikf.cosim.build import build_fmu
from ikf.cosim.estimates import run_with_metrics
from ikf.cosim.setups import paper_system
from ikf.cosim.system import FmuSpec, Signal, System, to_toml

from fmu_helpers import built_fmus

SEED, RUN = 7, 2


@pytest.fixture(scope="module")
def systems(tmp_path_factory):
    """The paper's scenario on the C cart with FMI 2.0 units, and with FMI 3.0 units."""
    fmus = built_fmus(tmp_path_factory)
    folder = tmp_path_factory.mktemp("fmi3")
    three = {kind: build_fmu(kind, folder / f"{kind}.fmu", fmi=3) for kind in ("sensor_c", "odometry_c", "estimator")}
    scenario = PaperScenario()

    def system(sensor, odometry, estimator):
        s = paper_system({"rig": fmus["cart_c"], "sensor": sensor, "odometry": odometry, "estimator": estimator},
                         SEED, RUN, scenario)
        rig = FmuSpec("rig", Path(fmus["cart_c"]), {"mode": 1, "x0": scenario.start_m})
        return dataclasses.replace(s, fmus=(rig,) + s.fmus[1:], truth=Signal("rig", "x"))

    return (system(fmus["sensor_c"], fmus["odometry_c"], fmus["estimator"]),
            system(three["sensor_c"], three["odometry_c"], three["estimator"]), three)


def test_fmi3_units_give_the_fmi2_systems_values_bit_for_bit(systems):
    two, three, _ = systems
    a, b = run_with_metrics(two), run_with_metrics(three)
    assert sorted(a.values) == sorted(b.values)
    for name, values in a.values.items():
        np.testing.assert_array_equal(b.values[name], values, err_msg=name)
    # The Integer and Boolean outputs are really exercised: they change along the run.
    for name in ("proposed.status", "proposed.bin", "proposed.observed"):
        assert np.unique(a.values[name]).size > 1, name
    assert float(b.metrics["proposed"].rmse_m) == float(a.metrics["proposed"].rmse_m)
    assert float(b.metrics["proposed"].rmse_m) < float(b.metrics["dead_reckoning"].rmse_m)


def test_an_fmi3_parameter_error_names_the_fmu_the_call_and_the_parameter(systems):
    _, three, _ = systems
    bad = [spec._replace(parameters={**spec.parameters, "Q": -1.0}) if spec.name == "proposed" else spec
           for spec in three.fmus]
    with pytest.raises(CosimError, match=r"proposed: fmi3ExitInitializationMode returned error: .*Q"):
        run_with_metrics(dataclasses.replace(three, fmus=tuple(bad)))


def test_an_fmi3_system_file_runs_from_the_command_line(systems, tmp_path, capsys):
    _, three, _ = systems
    path = tmp_path / "system.toml"
    path.write_text(to_toml(dataclasses.replace(three, stop_s=2.0).to_dict()))
    assert main(["cosim", str(path), "-o", str(tmp_path / "out.csv")]) == 0
    header = (tmp_path / "out.csv").read_text().splitlines()[0].split(",")
    assert "proposed.observed" in header and "proposed.x_hat" in header


def test_an_unsupported_fmi3_type_is_refused_by_name(systems, tmp_path):
    _, _, three = systems
    system = System.from_dict({"system": {"step": 0.01, "stop": 0.1},
                               "fmus": {"a": {"path": str(three["estimator"])}},
                               "connections": [{"from": "a.time", "to": "a.v_odo"}]})
    with pytest.raises(CosimError, match=r"a\.time is an independent, not an output or a local variable"):
        run_with_metrics(system)


@pytest.mark.parametrize("fmi", [2, 3])
def test_an_fmu_without_a_binary_for_this_platform_is_one_line(tmp_path, capsys, fmi):
    # A Windows-only export, say: its binaries/ holds nothing this platform loads.
    import zipfile

    built = build_fmu("odometry_c", tmp_path / "odometry.fmu", fmi=fmi)
    stripped = tmp_path / "no_binary.fmu"
    with zipfile.ZipFile(built) as src, zipfile.ZipFile(stripped, "w") as dst:
        for item in src.infolist():
            if not item.filename.startswith("binaries/"):
                dst.writestr(item, src.read(item.filename))
    (tmp_path / "s.toml").write_text(f'[system]\nstep = 0.01\nstop = 0.1\n[fmus.odo]\npath = "{stripped}"\n')
    assert main(["cosim", str(tmp_path / "s.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "odo: " in err and "binary cannot be loaded" in err and "Cannot find shared library" in err
