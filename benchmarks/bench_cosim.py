"""Benchmark (run on demand, not a test): the estimator FMU under FMPy, and the paper's
scenario as a co-simulation at 100 Hz, native FMUs side by side with the Python ones.

    python benchmarks/bench_cosim.py [--steps N] [--repeat R]

Prints the steps per second of the native estimator FMU and of the Python one (set both
inputs, read the outputs, doStep: one communication step of a master) and their ratio,
the same for the fused estimator with six sensors (native and Python),
and the real-time factor (simulated s per wall-clock s) of the paper's scenario as a
co-simulation with the Python FMUs and with the native ones (one and two estimators),
with the ratios. The first run of each set-up (instantiation and first calls) is
reported separately. Issue 12's aims: the estimator alone at 50,000 steps/s, the
four-FMU scenario at 200x real time.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ikf.cosim.build import KINDS, build_fmu
from ikf.cosim.fmi import fmi_callbacks
from ikf.cosim.estimates import run_with_metrics
from ikf.cosim.setups import paper_system
from ikf.cosim.system import FmuSpec, Signal
from ikf.core.scenarios import PaperScenario


def estimator_steps_per_second(path: Path, steps: int, inputs: dict | None = None,
                               outputs=("x_hat", "err_hat", "P", "K", "innovation")) -> tuple[float, float]:
    """Steps per wall-clock second and per CPU second of this process.

    ``inputs``: each input's value per step (cycled); default ``v_odo`` 0.05 m/s and
    uniform ``ir_voltage`` readings.
    """
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2Real, fmi2ValueReference

    if inputs is None:
        inputs = {"v_odo": np.full(steps, 0.05), "ir_voltage": np.random.default_rng(0).uniform(0.7, 2.3, steps)}
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path)),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bench")
    messages = []
    fmu.instantiate(callbacks=fmi_callbacks(messages))
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    n_in, n_out = len(inputs), len(outputs)
    refs_in = (fmi2ValueReference * n_in)(*[vr[n] for n in inputs])
    refs_out = (fmi2ValueReference * n_out)(*[vr[n] for n in outputs])
    table = np.stack([np.resize(np.asarray(v, dtype=float), steps) for v in inputs.values()], axis=1)
    rows = [(fmi2Real * n_in)(*row) for row in table]
    out = (fmi2Real * n_out)()
    start, cpu = time.perf_counter(), time.process_time()
    for k in range(steps):
        fmu.fmi2SetReal(fmu.component, refs_in, n_in, rows[k])
        fmu.fmi2GetReal(fmu.component, refs_out, n_out, out)
        fmu.fmi2DoStep(fmu.component, k * 0.01, 0.01, 1)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    fmu.terminate()
    fmu.freeInstance()
    return steps / elapsed, steps / cpu


def fmi_calls_alone(system, points: int) -> dict[str, float]:
    """CPU seconds per communication point of the FMI calls the master makes for each FMU of
    ``system`` (one set per type of its connected inputs, one get per type of its outputs, a
    doStep; raw ctypes calls, no master around them), per FMU: where a point's time goes."""
    import ctypes

    from ikf.cosim.fmi import FmuUnit, TYPES

    costs = {}
    with tempfile.TemporaryDirectory(prefix="bench_fmi_") as tmp:
        for spec in system.fmus:
            unit = FmuUnit(spec, Path(tmp))
            unit.instantiate()
            unit.fmu.setupExperiment(startTime=system.start_s)
            for key, value in spec.parameters.items():
                unit.set_value(key, value)
            unit.fmu.enterInitializationMode()
            unit.fmu.exitInitializationMode()
            calls = []
            for kind in TYPES:
                inputs = [c.dst_var for c in system.connections if c.dst_fmu == spec.name
                          and unit.variables[c.dst_var].causality == "input" and unit.variables[c.dst_var].type == kind]
                outputs = [v.name for v in unit.md.modelVariables if v.causality == "output" and v.type == kind]
                for names, call in ((inputs, f"fmi2Set{kind}"), (outputs, f"fmi2Get{kind}")):
                    if names:
                        vrs, values, view = unit.buffers(names, kind)
                        if call.startswith("fmi2Set"):
                            view[:] = [unit.variables[n].start or 0 for n in names]
                        calls.append((unit.raw(call), vrs, ctypes.c_size_t(len(names)), values))
            component, do_step = ctypes.c_void_p(unit.component), unit.raw("fmi2DoStep")
            h, flag = ctypes.c_double(system.step_s), ctypes.c_int(1)
            cpu = time.process_time()
            for k in range(points):
                for function, vrs, count, values in calls:
                    assert function(component, vrs, count, values) <= 1
                assert do_step(component, ctypes.c_double(system.start_s + k * system.step_s), h, flag) <= 1
            costs[spec.name] = (time.process_time() - cpu) / points
            unit.free()
    return costs


def fused_rates(folder: Path, steps: int, repeat: int) -> dict:
    """The native and the Python fused estimator FMUs with six sensors (four IR, two lagging
    ultrasonic rangers) on a run of the multi-sensor course: best steps/s of ``repeat``."""
    from ikf.estimation.fusion import calibrated_channels, simulate_course

    six = (("ir_tiny", "GP2Y0A41SK", 0.0), ("ir_short", "GP2Y0A21YK", 0.0), ("ir_mid", "GP2Y0A02YK0F", 0.0),
           ("ir_far", "GP2Y0A710K0F", 0.0), ("sonar", "ultrasonic", 0.3), ("sonar_slow", "ultrasonic", 0.44))
    channels = calibrated_channels(six, seed=3)
    log = simulate_course(six, seed=5, runs=1)
    inputs = {"v_odo": log.v_odo_mps[:, 0], **{f"{c.name}_voltage": log.readings[c.name][:, 0] for c in channels}}
    outputs = ("x_hat", "err_hat", "P", *(f"{c.name}_K" for c in channels))
    rates = {}
    for kind, n in (("estimator", steps), ("estimator_py", max(200, steps // 20))):
        path = build_fmu(kind, folder / f"fused_{kind}.fmu", sensors=channels)
        rates[kind] = max(estimator_steps_per_second(path, n, inputs, outputs) for _ in range(repeat))
    return rates


def timed(system):
    """``run_with_metrics(system)`` and the CPU seconds this process spent on it."""
    cpu = time.process_time()
    result = run_with_metrics(system)
    return result, time.process_time() - cpu


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="estimator steps to time (default 5000)")
    parser.add_argument("--repeat", type=int, default=3, help="timed co-simulation runs per set-up (default 3)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_cosim_") as tmp:
        folder = Path(tmp)
        kinds = ("rig", "sensor", "odometry", "estimator", "estimator_py", "cart_c", "sensor_c", "odometry_c")
        paths = {kind: build_fmu(kind, folder / f"{kind}.fmu") for kind in kinds if kind in KINDS}
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (wall-clock figures drop under load; "
              "the CPU-time figures much less)")
        steps = {"estimator": args.steps, "estimator_py": max(200, args.steps // 20)}
        rates = {kind: max(estimator_steps_per_second(paths[kind], steps[kind]) for _ in range(args.repeat))
                 for kind in ("estimator", "estimator_py")}
        (wall_c, cpu_c), (wall_py, cpu_py) = rates["estimator"], rates["estimator_py"]
        print(f"estimator FMU under FMPy (set 2 inputs, get 5 outputs, doStep; best of {args.repeat}): native "
              f"{wall_c:,.0f} steps/s ({cpu_c:,.0f} per CPU s), Python {wall_py:,.0f} steps/s ({cpu_py:,.0f} per "
              f"CPU s): native / Python = {wall_c / wall_py:.1f}x ({cpu_c / cpu_py:.1f}x in CPU time)")
        fused = fused_rates(folder, args.steps, args.repeat)
        (wall_c, cpu_c), (wall_py, cpu_py) = fused["estimator"], fused["estimator_py"]
        print(f"fused estimator FMU, 6 sensors (set 7 inputs, get 9 outputs, doStep; best of {args.repeat}): native "
              f"{wall_c:,.0f} steps/s ({cpu_c:,.0f} per CPU s), Python {wall_py:,.0f} steps/s ({cpu_py:,.0f} per "
              f"CPU s): native / Python = {wall_c / wall_py:.1f}x ({cpu_c / cpu_py:.1f}x in CPU time)")
        scenario = PaperScenario()
        python_paths = dict(paths, estimator=paths["estimator_py"])
        native_paths = dict(paths, rig=paths["cart_c"], sensor=paths.get("sensor_c", paths["sensor"]),
                            odometry=paths.get("odometry_c", paths["odometry"]))
        native_only = "sensor_c" in paths and "odometry_c" in paths

        def one_estimator(system):
            return dataclasses.replace(system, fmus=system.fmus[:4], estimates=("proposed",),
                                       connections=tuple(c for c in system.connections if c.dst_fmu != "conventional"))

        def natively(system):
            cart = FmuSpec("rig", paths["cart_c"], {"mode": 1, "x0": scenario.start_m})
            return dataclasses.replace(system, fmus=(cart,) + system.fmus[1:], truth=Signal("rig", "x"))

        two_py = paper_system(python_paths, 0, 0, scenario)
        two_c = natively(paper_system(native_paths, 0, 0, scenario))
        print(f"paper scenario: {1 / scenario.dt_s:.0f} Hz, {two_py.n_steps + 1} communication points, "
              f"{two_py.stop_s:.2f} s simulated; native: the C cart, "
              + ("sensor, odometry" if native_only else "the Python sensor and odometry (no native ones built)")
              + " and estimator")
        factors, cpu_per_point = {}, {}
        for label, system in (("4 FMUs (rig, sensor, odometry, 1 estimator), Python", one_estimator(two_py)),
                              ("4 FMUs (rig, sensor, odometry, 1 estimator), native", one_estimator(two_c)),
                              ("5 FMUs (2 estimators, paper_cosim), Python", two_py),
                              ("5 FMUs (2 estimators, paper_cosim), native", two_c)):
            first, _ = timed(system)
            runs = [timed(system) for _ in range(args.repeat)]
            best = max(r.real_time_factor for r, _ in runs)
            median = float(np.median([r.real_time_factor for r, _ in runs]))
            cpu = float(np.median([system.stop_s / c for _, c in runs]))
            factors[label] = median
            cpu_per_point[label] = float(np.median([c for _, c in runs])) / (system.n_steps + 1)
            print(f"  {label}: {median:.1f}x real time (median of {args.repeat}, best {best:.1f}x; "
                  f"first run {first.real_time_factor:.1f}x; {cpu:.1f}x per CPU s); "
                  f"{(system.n_steps + 1) / float(np.median([r.wall_time_s for r, _ in runs])):,.0f} steps/s")
        for n in ("4 FMUs (rig, sensor, odometry, 1 estimator)", "5 FMUs (2 estimators, paper_cosim)"):
            print(f"  {n}: native / Python = {factors[n + ', native'] / factors[n + ', Python']:.1f}x")
        four = one_estimator(two_c)
        costs = fmi_calls_alone(four, four.n_steps + 1)
        alone = sum(costs.values())
        print(f"where a point of the native 4-FMU run goes: its FMI calls alone (raw, no master) take "
              f"{alone * 1e6:.1f} us of CPU ({four.step_s / alone:.0f}x real time if nothing else ran): "
              + ", ".join(f"{name} {c * 1e6:.1f} us" for name, c in costs.items())
              + f"; the whole run (master, FMI calls, set-up) "
              f"{cpu_per_point['4 FMUs (rig, sensor, odometry, 1 estimator), native'] * 1e6:.1f} us of CPU a point")
    return 0


if __name__ == "__main__":
    sys.exit(main())
