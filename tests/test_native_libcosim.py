"""The native FMUs under DNV's OSP libcosim (C++, through libcosimpy): not FMPy and not
Python inside. The paper's scenario with the native cart, sensor, odometry and estimator,
and with two native sensors and the native fused estimator; the estimator's outputs equal
FMPy's on the inputs libcosim gave it, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from fmpy import read_model_description

from fmu_helpers import built_fmus

libcosim = pytest.importorskip("libcosimpy.CosimExecution")


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    return built_fmus(tmp_path_factory)


#: The paper's scenario: (source, output, destination, input).
SCENARIO = (("rig", "x", "sensor", "distance"), ("rig", "v", "odometry", "v_true"),
            ("sensor", "voltage", "estimator", "ir_voltage"), ("odometry", "v_odo", "estimator", "v_odo"))


def run_libcosim(paths: dict, seed: int, stop_s: float, step_ns: int = 10_000_000, connections=SCENARIO,
                 reals=("x_hat", "P", "K", "x_dr", "ir_voltage", "v_odo"), integers=("status", "bin"),
                 seeded=("sensor", "odometry")):
    """Run the units under libcosim; the estimator's ``reals`` and ``integers`` per step (and ``time_s``).

    The units ``seeded`` get the noise seed ``seed``.
    """
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    execution = libcosim.CosimExecution.from_step_size(step_ns)
    index, vr = {}, {}
    for name, path in paths.items():
        index[name] = execution.add_local_slave(CosimLocalSlave(fmu_path=str(path), instance_name=name))
        vr[name] = {v.name: v.valueReference for v in read_model_description(str(path)).modelVariables}
    for src, out, dst, inp in connections:
        assert execution.connect_real_variables(index[src], vr[src][out], index[dst], vr[dst][inp]) == 0  # C status
    for unit in seeded:
        assert execution.integer_initial_value(index[unit], vr[unit]["seed"], seed)
    observer = CosimObserver.create_time_series()
    execution.add_observer(observer)
    for name in reals:
        observer.start_time_series(index["estimator"], vr["estimator"][name], CosimVariableType.REAL)
    for name in integers:
        observer.start_time_series(index["estimator"], vr["estimator"][name], CosimVariableType.INTEGER)
    assert execution.simulate_until(int(round(stop_s * 1e9)))
    n = int(round(stop_s * 1e9 / step_ns))
    out = {}
    for name in reals:
        times, _, values = observer.time_series_real_samples(index["estimator"], vr["estimator"][name], 0, n)
        out[name] = np.array(values)
    for name in integers:
        _, _, values = observer.time_series_integer_samples(index["estimator"], vr["estimator"][name], 0, n)
        out[name] = np.array(values)
    out["time_s"] = np.array(times) / 1e9
    return out


def test_the_native_scenario_runs_under_libcosim_with_fmpys_results(fmus):
    """libcosim's fixed-step algorithm moves the values between the FMUs after each step (the
    observer samples first); the same calls made through FMPy give the same bits."""
    from ikf.core.scenarios import PaperScenario

    paths = {"rig": fmus["cart_c"], "sensor": fmus["sensor_c"], "odometry": fmus["odometry_c"],
             "estimator": fmus["estimator"]}
    out = run_libcosim(paths, seed=5, stop_s=12.0)
    n = out["time_s"].size
    assert n >= 1199 and out["time_s"][0] == 0.0
    # Step k used the inputs sampled at t_(k+1) (moved in after the samples of t_k); libcosim's
    # step in seconds is the difference of its time points in seconds.
    h = np.diff(out["time_s"])
    travelled = np.concatenate([[0.0], np.cumsum(h * out["v_odo"][1:])])
    np.testing.assert_array_equal(out["x_dr"], PaperScenario().start_m + travelled)
    values = replay(paths["estimator"], out, ["v_odo", "ir_voltage"], ["x_hat", "P", "K", "x_dr", "status", "bin"])
    for name, got in values.items():
        np.testing.assert_array_equal(out[name], got, err_msg=name)
    assert (out["status"] == 0).sum() > 800 and np.ptp(out["x_hat"]) > 0.5  # the cart moved, the filter saw it


def replay(path, out, inputs, outputs):
    """The estimator's ``outputs`` per step through FMPy on the ``inputs`` libcosim gave it
    (libcosim moves the values after each step's samples: step k computes on those of t_(k+1))."""
    from native_helpers import Native

    n = out["time_s"].size
    h = np.diff(out["time_s"])
    unit = Native(path, "estimator").start()
    values = {name: [] for name in outputs}
    for k in range(n):
        for name in inputs:
            unit.set(name, float(out[name][k]))
        for name in outputs:
            values[name].append(unit.get(name))
        if k + 1 < n:
            for name in inputs:
                unit.set(name, float(out[name][k + 1]))
            unit.step(float(out["time_s"][k]), float(h[k]))
    unit.free()
    return values


def test_the_native_fused_estimator_runs_under_libcosim_with_fmpys_results(fmus, tmp_path_factory):
    """Two sensors (an IR curve and an ultrasonic ranger that lags), each a native sensor FMU on the cart."""
    from ikf.cosim.build import build_fmu
    from test_fmu_fused import SETS, course, subset

    channels, _ = subset(*course(tmp_path_factory), SETS[2])
    names = [c.name for c in channels]
    folder = tmp_path_factory.mktemp("fused_libcosim")
    paths = {"rig": fmus["cart_c"], "odometry": fmus["odometry_c"],
             "estimator": build_fmu("estimator", folder / "fused.fmu", sensors=channels)}
    connections = [("rig", "v", "odometry", "v_true"), ("odometry", "v_odo", "estimator", "v_odo")]
    for c in channels:
        paths[c.name] = build_fmu("sensor_c", folder / f"{c.name}.fmu", sensor=c.sensor, table=c.table)
        connections += [("rig", "x", c.name, "distance"), (c.name, "voltage", "estimator", f"{c.name}_voltage")]
    inputs = ["v_odo", *(f"{n}_voltage" for n in names)]
    reals = ["x_hat", "P", "x_dr", *inputs, *(f"{n}_{o}" for n in names for o in ("K", "R", "innovation"))]
    integers = [f"{n}_status" for n in names]
    out = run_libcosim(paths, seed=5, stop_s=12.0, connections=connections, reals=reals, integers=integers,
                       seeded=("odometry", *names))
    assert out["time_s"].size >= 1199
    values = replay(paths["estimator"], out, inputs, [*reals[:3], *reals[3 + len(inputs):], *integers])
    for name, got in values.items():
        np.testing.assert_array_equal(out[name], got, err_msg=name)
    for name in names:  # each sensor observed the cart
        assert (out[f"{name}_status"] == 0).sum() > 300
    assert np.ptp(out["x_hat"]) > 0.5
