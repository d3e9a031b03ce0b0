"""Plant FMUs as Modelica tools export them: the state a ``local`` variable with a dotted
name, its derivative exported as ``der(...)``, lengths declared in mm.

OpenModelica and Dymola leave a model's states and most variables ``causality="local"``
(only top-level ``output`` connectors become outputs) and export each state's derivative
as a variable named ``der(state)``. FMI 2.0 lets fmi2GetReal read them after every step.
The plant here is a PythonFMU with that interface; its motion has a closed form, the oracle.
"""

from __future__ import annotations

import json
import math
import re
import zipfile

import numpy as np
import pytest

from ikf.cli.main import main
from ikf.core.errors import CosimError
from ikf.cosim.build import build_fmu
from ikf.cosim.estimates import run_with_metrics
from ikf.cosim.setups import quick_system
from ikf.cosim.system import System

from fmu_helpers import session_value

# These tests load Python FMUs: each runs in a forked process (see fmu_helpers).
pytestmark = pytest.mark.forked

S0, AMPLITUDE, OMEGA = 0.6, 0.3, 0.8

EXPORTED = f'''
import math
from pythonfmu import Fmi2Slave, Fmi2Causality, Fmi2Variability, Real
from pythonfmu.default_experiment import DefaultExperiment


class ExportedCart(Fmi2Slave):
    """cart.s = s0 + A sin(w t), cart.v = der(cart.s) = A w cos(w t); all local, as exported."""

    default_experiment = DefaultExperiment(start_time=0.0, stop_time=8.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.s0, self.amplitude, self.omega = {S0!r}, {AMPLITUDE!r}, {OMEGA!r}
        self.time = 0.0
        self.register_variable(Real("cart.s0", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.fixed,
                                    getter=lambda: self.s0, setter=lambda v: setattr(self, "s0", v)))
        for name, value in (("cart.s", self._s), ("cart.v", self._v), ("der(cart.s)", self._v)):
            self.register_variable(Real(name, causality=Fmi2Causality.local, getter=value))
        self.register_variable(Real("drive", causality=Fmi2Causality.input, getter=lambda: 0.0,
                                    setter=lambda v: None))
        self.register_variable(Real("power", causality=Fmi2Causality.output, getter=lambda: 0.0))

    def _s(self):
        return self.s0 + self.amplitude * math.sin(self.omega * self.time)

    def _v(self):
        return self.amplitude * self.omega * math.cos(self.omega * self.time)

    def do_step(self, current_time, step_size):
        self.time = current_time + step_size
        return True
'''


def _declare_mm(folder):
    """The plant of :data:`EXPORTED` with its lengths are declared in mm (its getters report mm), as a
    tool exporting a model in mm would."""
    source = (folder / "cart_mm.py")
    source.write_text(EXPORTED.replace("class ExportedCart", "class ExportedCartMm")
                      .replace("return self.s0 +", "return 1000.0 * (self.s0) + 1000.0 *")
                      .replace("return self.amplitude * self.omega", "return 1000.0 * self.amplitude * self.omega"))
    from pythonfmu import FmuBuilder

    built = FmuBuilder.build_FMU(source, dest=folder / "cart_mm_raw.fmu")
    return _with_units(built, folder / "cart_mm.fmu", {"cart.s": "mm", "cart.v": "mm/s", "der(cart.s)": "mm/s"})


def _with_units(built, out, units):
    """A copy of the FMU ``built`` whose modelDescription declares ``units`` (variable -> unit)."""
    with zipfile.ZipFile(built) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                for name, unit in units.items():
                    text = re.sub(rf'(<ScalarVariable name="{re.escape(name)}"[^>]*>\s*<Real)', rf'\1 unit="{unit}"',
                                  text)
                data = text.encode()
            dst.writestr(item, data)
    return out


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from pythonfmu import FmuBuilder

    def build():
        folder = tmp_path_factory.mktemp("exported")
        (folder / "cart.py").write_text(EXPORTED)
        return FmuBuilder.build_FMU(folder / "cart.py", dest=folder / "cart.fmu"), _declare_mm(folder)

    return session_value(tmp_path_factory, "exported_cart_fmus", build)


def _truth(time_s):
    return S0 + AMPLITUDE * np.sin(OMEGA * time_s)


def test_a_local_position_and_velocity_feed_the_estimator(exported, tmp_path):
    plant, _ = exported
    system = quick_system(plant, "cart.s", tmp_path, velocity="cart.v", seed=3)
    result = run_with_metrics(system)
    t = result.time_s
    np.testing.assert_allclose(result.values["plant.cart.s"], _truth(t), rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.values["sensor.distance"], _truth(t), rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.values["odometry.v_true"], AMPLITUDE * OMEGA * np.cos(OMEGA * t),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.truth, _truth(t), rtol=0, atol=1e-12)
    assert float(result.metrics["estimator"].rmse_m) < float(result.metrics["dead_reckoning"].rmse_m)


def test_an_exported_derivative_is_read_not_differenced(exported, tmp_path):
    # Without --velocity the quick form feeds der(position): the plant's own der(cart.s),
    # exact, where a backward difference lags by half a step (and is 0 at the start).
    plant, _ = exported
    result = run_with_metrics(quick_system(plant, "cart.s", tmp_path, seed=3))
    t = result.time_s
    exact = AMPLITUDE * OMEGA * np.cos(OMEGA * t)
    np.testing.assert_allclose(result.values["odometry.v_true"], exact, rtol=0, atol=1e-12)
    assert abs(result.values["odometry.v_true"][0] - exact[0]) < 1e-12 and exact[0] > 0.2
    # A variable the plant does not export as der(...) still gets the finite difference.
    odometry = build_fmu("odometry", tmp_path / "odometry.fmu")
    system = System.from_dict({"system": {"step": 0.01, "stop": 1.0, "record": ["plant.cart.v"]},
                               "fmus": {"plant": {"path": str(plant)}, "odometry": {"path": str(odometry)}},
                               "connections": [{"from": "der(plant.cart.v)", "to": "odometry.v_true"}]})
    result = run_with_metrics(system)
    v = result.values["plant.cart.v"]
    np.testing.assert_allclose(result.values["odometry.v_true"][1:], np.diff(v) / 0.01, rtol=0, atol=1e-9)


def test_truth_and_record_read_local_variables_and_parameters(exported, tmp_path):
    plant, _ = exported
    system = System.from_dict({"system": {"step": 0.05, "stop": 2.0, "truth": {"var": "plant.cart.s"},
                                          "record": ["plant.cart.v", "plant.cart.s0"]},
                               "fmus": {"plant": {"path": str(plant), "parameters": {"cart.s0": 0.9}}},
                               "connections": []})
    result = run_with_metrics(system)
    t = result.time_s
    expected = 0.9 + AMPLITUDE * np.sin(OMEGA * t)
    np.testing.assert_allclose(result.truth, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.values["plant.cart.v"], AMPLITUDE * OMEGA * np.cos(OMEGA * t), atol=1e-12)
    np.testing.assert_array_equal(result.values["plant.cart.s0"], np.full(t.size, 0.9))


def test_an_input_is_not_a_source(exported):
    plant, _ = exported
    system = System.from_dict({"system": {"step": 0.01, "stop": 0.1},
                               "fmus": {"plant": {"path": str(plant)}},
                               "connections": [{"from": "plant.drive", "to": "plant.drive"}]})
    with pytest.raises(CosimError, match=r"plant\.drive is an input, not an output or a local variable"):
        run_with_metrics(system)


def test_a_plant_in_mm_needs_and_takes_the_scale(exported, tmp_path, capsys):
    plant, plant_mm = exported
    with pytest.raises(CosimError, match=r"--position cart\.s: the plant declares it in mm, not m; "
                                         r"--scale 0\.001 converts it"):
        quick_system(plant_mm, "cart.s", tmp_path)
    # --scale is the conversion (with the sign): one that does not convert mm to m is refused.
    with pytest.raises(CosimError, match=r"--position cart\.s: .* in mm, not m; --scale -0\.01 does not convert it; "
                                         r"--scale -0\.001 converts it"):
        quick_system(plant_mm, "cart.s", tmp_path, scale=-0.01)
    (tmp_path / "mm").mkdir()
    (tmp_path / "m").mkdir()
    in_mm = run_with_metrics(quick_system(plant_mm, "cart.s", tmp_path / "mm", velocity="cart.v", scale=0.001,
                                          seed=4))
    in_m = run_with_metrics(quick_system(plant, "cart.s", tmp_path / "m", velocity="cart.v", seed=4))
    np.testing.assert_allclose(in_mm.values["sensor.distance"], in_m.values["sensor.distance"], rtol=1e-15,
                               atol=1e-15)
    np.testing.assert_allclose(in_mm.values["estimator.x_hat"], in_m.values["estimator.x_hat"], rtol=0, atol=1e-12)
    # The command line says the same in one line.
    assert main(["cosim", "--plant", str(plant_mm), "--position", "cart.s", "--stop", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--scale 0.001 converts it" in err[0]
    assert main(["cosim", "--plant", str(plant_mm), "--position", "cart.s", "--scale", "0.001", "--stop", "1",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["steps"] == 101 and math.isfinite(out["filters"]["estimator"]["rmse_m"])


def test_a_unit_that_says_nothing_is_no_unit(exported, tmp_path):
    # Some tools mark every variable "dimensionless" (or "1"): that says nothing of metres, so
    # neither the quick form nor the master's unit check refuses the plant for it.
    plant, _ = exported
    marked = _with_units(plant, tmp_path / "marked.fmu", {"cart.s": "dimensionless", "cart.v": "1"})
    (tmp_path / "m").mkdir()
    result = run_with_metrics(quick_system(marked, "cart.s", tmp_path / "m", velocity="cart.v", seed=3, stop=1.0))
    np.testing.assert_allclose(result.values["sensor.distance"], _truth(result.time_s), rtol=0, atol=1e-12)
