"""The master's batched stepping loop against a plain FMPy loop over the same native FMUs, one
variable per call: the same trajectories, bit for bit (no Python FMU, so no fork)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from ikf.core.scenarios import PaperScenario
from ikf.cosim.master import run_system
from ikf.cosim.setups import paper_system
from ikf.cosim.system import Connection, FmuSpec, Signal, System
from fmu_helpers import built_fmus


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    return built_fmus(tmp_path_factory)


def plain_loop(system: System, workdir: Path) -> dict[str, np.ndarray]:
    """Every output and connected input at each communication point, from FMPy's per-variable
    ``getReal``/``setReal`` in the FMUs' order in ``system`` (each FMU's inputs come from FMUs
    before it), following FMI 2.0's calling sequence; ``der(x)``: the backward difference."""
    slaves, md = {}, {}
    for spec in system.fmus:
        md[spec.name] = read_model_description(str(spec.path))
        slave = FMU2Slave(guid=md[spec.name].guid, unzipDirectory=extract(str(spec.path), str(workdir / spec.name)),
                          modelIdentifier=md[spec.name].coSimulation.modelIdentifier, instanceName=spec.name)
        slave.instantiate()
        slaves[spec.name] = slave
    var = {name: {v.name: v for v in m.modelVariables} for name, m in md.items()}

    def get(fmu, name):
        v = var[fmu][name]
        getter = {"Real": slaves[fmu].getReal, "Integer": slaves[fmu].getInteger,
                  "Boolean": slaves[fmu].getBoolean}[v.type]
        return getter([v.valueReference])[0]

    def put(fmu, name, value):
        v = var[fmu][name]
        setter = {"Real": slaves[fmu].setReal, "Integer": slaves[fmu].setInteger,
                  "Boolean": slaves[fmu].setBoolean}[v.type]
        setter([v.valueReference], [value])

    for spec in system.fmus:
        slaves[spec.name].setupExperiment(startTime=system.start_s, stopTime=system.stop_s)
        for key, value in spec.parameters.items():
            put(spec.name, key, value)
        slaves[spec.name].enterInitializationMode()
    for spec in system.fmus:
        for c in system.connections:
            if c.dst_fmu == spec.name and var[c.dst_fmu][c.dst_var].causality == "parameter":
                value = get(c.src_fmu, c.src_var)
                put(c.dst_fmu, c.dst_var, c.offset + c.scale * value if var[c.dst_fmu][c.dst_var].type == "Real"
                    else value)
    outputs = {s.name: [v.name for v in md[s.name].modelVariables if v.causality == "output"] for s in system.fmus}
    rows: dict[str, list] = {}
    last: dict[tuple[str, str], float] = {}

    def point(k: int, record: bool) -> None:
        now = {}
        for spec in system.fmus:
            for c in system.connections:
                if c.dst_fmu != spec.name or var[c.dst_fmu][c.dst_var].causality != "input":
                    continue
                if c.difference_of:
                    x = now[c.src_fmu, c.difference_of]
                    value = 0.0 if k == 0 else (x - last[c.src_fmu, c.difference_of]) / system.step_s
                else:
                    value = now.get((c.src_fmu, c.src_var))
                    if value is None:  # a parameter as the source
                        value = get(c.src_fmu, c.src_var)
                value = c.offset + c.scale * value
                put(c.dst_fmu, c.dst_var, value)
                if record:
                    rows.setdefault(f"{c.dst_fmu}.{c.dst_var}", []).append(value)
            for name in outputs[spec.name]:
                now[spec.name, name] = get(spec.name, name)
                if record:
                    rows.setdefault(f"{spec.name}.{name}", []).append(now[spec.name, name])
        last.update(now)

    point(0, False)
    for spec in system.fmus:
        slaves[spec.name].exitInitializationMode()
    for k in range(system.n_steps + 1):
        point(k, True)
        if k < system.n_steps:
            for spec in system.fmus:
                slaves[spec.name].doStep(currentCommunicationPoint=system.start_s + k * system.step_s,
                                         communicationStepSize=system.step_s)
    for slave in slaves.values():
        slave.terminate()
        slave.freeInstance()
    return {name: np.array(values, dtype=float) for name, values in rows.items()}


def _same(result, expected):
    assert sorted(result.values) == sorted(expected)
    for name, values in expected.items():
        got = result.values[name]
        assert got.dtype == np.float64, name
        np.testing.assert_array_equal(got, values, err_msg=name)
        assert np.array_equal(np.signbit(got), np.signbit(values)), name


def test_the_paper_scenario_equals_a_per_variable_fmpy_loop_bit_for_bit(fmus, tmp_path):
    scenario = PaperScenario()
    system = paper_system({"rig": fmus["cart_c"], "sensor": fmus["sensor_c"], "odometry": fmus["odometry_c"],
                           "estimator": fmus["estimator"]}, 5, 1, scenario)
    system = dataclasses.replace(system, fmus=(FmuSpec("rig", Path(fmus["cart_c"]), {"mode": 1, "x0": scenario.start_m}),)
                                 + system.fmus[1:], truth=Signal("rig", "x"))
    expected = plain_loop(system, tmp_path)
    result = run_system(system)
    _same(result, expected)
    assert result.points == system.n_steps + 1 > 1024  # more than one of the master's chunks
    assert np.ptp(result.values["proposed.status"]) > 0 and np.ptp(result.values["rig.x"]) > 0.5


def test_differences_parameter_sources_scales_and_parameter_connections_equal_the_plain_loop(fmus, tmp_path):
    """A cart driven by another cart's acceleration (scaled), a sensor reading a parameter, the
    odometry on a finite difference, the estimator's start from a parameter connection, a
    second estimator's (Integer) noise mode from the first's."""
    cart, sensor, odometry = Path(fmus["cart_c"]), Path(fmus["sensor_c"]), Path(fmus["odometry_c"])
    system = System("mixed", (FmuSpec("cmd", cart, {"mode": 1, "speed_mps": 0.2}),
                              FmuSpec("rig", cart, {"mode": 0, "x0": 1.2, "v0": -0.05}),
                              FmuSpec("ir2", sensor, {"seed": 5}),
                              FmuSpec("ir", sensor, {"seed": 4}),
                              FmuSpec("odo", odometry, {"seed": 1, "bias_mps": 0.01}),
                              FmuSpec("est", Path(fmus["estimator"]), {"noise_mode": 2}),
                              FmuSpec("est2", Path(fmus["estimator"]), {"noise_mode": 0})),
                    (Connection("cmd", "a", "rig", "drive", 0.0, -0.5),
                     Connection("cmd", "x0", "ir2", "distance", 0.3, 1.0),
                     Connection("rig", "x", "ir", "distance"),
                     Connection("rig", "der(x)", "odo", "v_true", 0.01, 2.0),
                     Connection("rig", "x0", "est", "x0"),
                     Connection("odo", "v_odo", "est", "v_odo"),
                     Connection("ir", "voltage", "est", "ir_voltage"),
                     Connection("est", "noise_mode", "est2", "noise_mode"),
                     Connection("odo", "v_odo", "est2", "v_odo"),
                     Connection("ir", "voltage", "est2", "ir_voltage")),
                    0.02, 30.0, 0.0, Signal("rig", "x"), ("est",))
    expected = plain_loop(system, tmp_path)
    result = run_system(system, output=tmp_path / "mixed.csv", record=True)
    _same(result, expected)
    assert np.all(result.values["ir2.distance"] == 1.05 + 0.3)  # cmd.x0's start, read every point
    assert result.values["odo.v_true"][0] == 0.01 and np.ptp(result.values["odo.v_true"]) > 0
    r = result.values["est2.R"]
    assert np.unique(r[np.isfinite(r)]).size > 1  # R of the bins (noise mode 2), not mode 0's one constant R
