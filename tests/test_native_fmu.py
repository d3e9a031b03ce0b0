"""The native estimator FMU (FMI 2.0 and 3.0, CasADi-generated C) against the in-process
filter, bit for bit, and its FMI machinery: validation, calling sequence, reset, state,
two instances, bad parameters, instantiate/free cycles. No Python FMU is loaded here."""

from __future__ import annotations

import ctypes
import re
import shutil
import subprocess

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from ikf.core import kalman
from ikf.core.kalman import DEFAULT_GATE, DEFAULT_UPDATE, UPDATES
from ikf.core.noise import BinnedR, ConstantR, branch_readings, observe, pooled_r, reading_rule
from ikf.core.sensor import branch_reading
from ikf.core.noise_table import NoiseTable
from ikf.cosim.build import build_fmu
from ikf.estimation.study import default_q, estimate, replay, voltage_rule
from ikf.models.defaults import default_noise_table, default_sensor
from ikf.models.log import Log
from ikf.models.rig import RigParams, simulate_batch
from ikf.core.scenarios import PaperScenario
from fmu_helpers import built_fmus
from estimator_helpers import assert_is_estimate, run_estimator
from native_helpers import CFunction as _CFunction, Native, interleaved

VERSIONS = {2: "estimator", 3: "estimator_fmi3"}


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    return built_fmus(tmp_path_factory)


@pytest.fixture(scope="module")
def log():
    """A run with dropped and out-of-span readings, a target closer than the branch, outliers."""
    scenario = PaperScenario(rest_s=0.2, dwell_s=0.2, forward_m=0.9, back_m=0.5)
    sim = simulate_batch(scenario, RigParams(default_sensor(), default_noise_table()), seed=5, runs=1).run(0)
    voltage = sim.voltage_v.copy()
    voltage[[5, 40, 41]] = np.nan
    voltage[60] = 3.0  # above the table's span
    voltage[300:305] = 2.6  # fold-back
    voltage[400:420] += 0.5  # a burst of outliers: the gate rejects, then re-acquires
    return Log(sim.time_s, sim.v_odo_mps, voltage, sim.x_ref_m), scenario


def run_native(path, log, **parameters):
    return run_estimator(Native, path, log, **parameters)


def in_process(log, scenario, mode, accept, gate, update="distance"):
    """``estimate`` (what ``ikf run`` computes) with the FMU's parameters (``update``: the proposed
    filter's, noise mode 1, as ``ikf run --update``; the other modes update in distance)."""
    sensor, table = default_sensor(), default_noise_table()
    q = default_q(RigParams(sensor, table), PaperScenario())
    model = {0: ConstantR(pooled_r(sensor, table)), 1: BinnedR.from_table(sensor, table),
             2: BinnedR.from_table(sensor, table, by="reading")}[mode]
    observations = observe(log.voltage_v, sensor, table)
    branch = branch_readings(log.voltage_v, sensor, table) if accept else None
    in_volts = voltage_rule(sensor, table, update) if mode == 1 else None
    return estimate(log, observations, model, q, scenario.start_m, 0.01 ** 2, gate=gate, branch=branch,
                    voltage=in_volts), observations, model, table.n_bins


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("update", UPDATES)
@pytest.mark.parametrize("mode, accept, gate", [(0, 1, DEFAULT_GATE), (1, 1, DEFAULT_GATE), (2, 1, DEFAULT_GATE),
                                                (0, 0, 0.0), (1, 0, 0.0), (1, 0, DEFAULT_GATE), (2, 0, DEFAULT_GATE)])
def test_the_native_estimator_is_bit_identical_to_the_in_process_filter(fmus, log, fmi, mode, accept, gate, update):
    log, scenario = log
    oracle, observations, model, n_bins = in_process(log, scenario, mode, accept, gate, update)
    out = run_native(fmus[VERSIONS[fmi]], log, noise_mode=mode, accept=accept, gate=gate, x0=scenario.start_m,
                     update=UPDATES.index(update))
    in_volts = update == "voltage" and mode == 1
    assert_is_estimate(out, oracle, innovation_atol=1e-15 if in_volts else 0.0)
    if in_volts:
        assert (out["K"] != 0).any() and not np.array_equal(out["P"], in_process(
            log, scenario, mode, accept, gate)[0].result.p_post)  # the volts' update is not the distance one
    result = oracle.result
    same = np.testing.assert_array_equal
    same(out["reading_bin"], observations.bin)
    if result.status is not None:
        assert {kalman.USED, kalman.MISSED} <= set(result.status.tolist())
    if accept and gate:
        assert {kalman.GATED, kalman.NOT_OBSERVABLE, kalman.OFF_BRANCH} <= set(result.status.tolist())
    rule = getattr(model, "prediction_rule", None)
    if rule is None:
        bins = observations.bin
    else:
        bins = np.array([n_bins - 1 - kalman.predicted_bin(x - e, rule[0])
                         for x, e in zip(oracle.x_dr_m, result.err_prior)])
    same(out["bin"], np.where(result.observed, bins, -1))
    assert result.observed.any() and not result.observed.all()


@pytest.mark.parametrize("fmi", [2, 3])
def test_the_native_estimator_with_its_defaults_is_ikf_run_with_its_defaults(fmus, log, fmi):
    """Built with defaults and run with its start values (noise mode 1, the update ``ikf run``
    defaults to, accept by prediction, the gate), the FMU is ``replay``'s proposed filter (what
    ``ikf run`` prints) given the same Q, start and prior; noise modes 0 and 2 are its
    conventional filter and the paper's literal rule."""
    log, scenario = log
    path = fmus[VERSIONS[fmi]]
    starts = {v.name: v.start for v in read_model_description(str(path)).modelVariables}
    assert int(starts["update"]) == UPDATES.index(DEFAULT_UPDATE) and int(starts["noise_mode"]) == 1
    q, p0 = float(starts["Q"]), float(starts["P0"])
    run = replay(log, default_sensor(), default_noise_table(), q_m2=q, x0_m=scenario.start_m, p0_m2=p0)
    assert run.update == DEFAULT_UPDATE
    for mode, name in ((None, "proposed"), (0, "conventional"), (2, "proposed_by_reading")):
        out = run_native(path, log, **({} if mode is None else {"noise_mode": mode}))
        estimate_ = run.estimates[name]
        np.testing.assert_array_equal(out["x_dr"], estimate_.x_dr_m)
        np.testing.assert_array_equal(out["x_hat"], estimate_.x_hat_m)
        np.testing.assert_array_equal(out["P"], estimate_.result.p_post)
        np.testing.assert_array_equal(out["status"], estimate_.result.status)


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("mode, name, update", [(1, "proposed", "voltage"), (1, "proposed", "distance"),
                                                (0, "conventional", "voltage"), (2, "proposed_by_reading", "voltage")])
def test_q1_is_ikf_runs_speed_dependent_q_to_the_bit(fmus, log, fmi, mode, name, update):
    """With ``Q`` = q0 and ``q1`` = 3 the FMU is ``ikf run``'s default process model, ``q0 + q1 (v dt)^2``
    per step (``replay`` without ``--q``)."""
    log, scenario = log
    q0, q1 = 2.5e-7, 3.0
    run = replay(log, default_sensor(), default_noise_table(), q0_m2=q0, q1=q1, x0_m=scenario.start_m,
                 p0_m2=0.01 ** 2, update=update)
    assert run.q_source.startswith("q0 + q1 (v dt)^2")
    out = run_native(fmus[VERSIONS[fmi]], log, Q=q0, q1=q1, noise_mode=mode, update=UPDATES.index(update),
                     x0=scenario.start_m)
    est = run.estimates[name]
    for output, expected in (("x_hat", est.x_hat_m), ("x_dr", est.x_dr_m), ("P", est.result.p_post),
                             ("K", est.result.gain), ("status", est.result.status)):
        np.testing.assert_array_equal(out[output], expected, err_msg=output)
    constant = run_native(fmus[VERSIONS[fmi]], log, Q=q0, noise_mode=mode, update=UPDATES.index(update),
                          x0=scenario.start_m)
    assert (out["P"][1:] > constant["P"][1:]).mean() > 0.5  # the speed term adds to the error growth


@pytest.mark.parametrize("fmi", [2, 3])
def test_the_native_fmus_pass_fmpy_validate_with_their_sources(fmus, fmi):
    path = fmus[VERSIONS[fmi]]
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert md.fmiVersion == f"{fmi}.0" and md.coSimulation is not None
    import zipfile

    names = zipfile.ZipFile(path).namelist()
    assert {"sources/estimator.c", "sources/ikf_generated.c", "sources/ikf_generated.h", "sources/ikf_model.h"} <= \
        set(names)
    assert f"binaries/{'linux64' if fmi == 2 else 'x86_64-linux'}/IkfEstimator.so" in names
    assert not [n for n in names if n.endswith(".py")]  # no Python inside
    if fmi == 3:
        assert "sources/buildDescription.xml" in names and "sources/estimator_fmi3.inc" in names


def test_the_native_fmu_has_the_python_fmus_variables_units_and_starts(fmus):
    native = {v.name: v for v in read_model_description(str(fmus["estimator"])).modelVariables}
    python = {v.name: v for v in read_model_description(str(fmus["estimator_py"])).modelVariables}
    assert set(native) == set(python)
    for name, v in python.items():
        w = native[name]
        assert (w.type, w.causality, w.variability, w.unit) == (v.type, v.causality, v.variability, v.unit), name
        if v.start is not None:
            assert float(w.start) == float(v.start), name


@pytest.mark.parametrize("fmi", [2, 3])
def test_calling_sequence_errors_are_refused_with_a_message(fmus, fmi):
    f = f"fmi{fmi}"
    unit = Native(fmus[VERSIONS[fmi]], "seq")

    def refused(time, pattern):
        before = len(unit.messages)
        with pytest.raises(FMICallException) as failure:
            unit.step(time, 0.01)
        assert failure.value.status == 3  # fmi2Error / fmi3Error
        assert any(re.search(pattern, m) for m in unit.errors()[before:] if m), unit.messages

    refused(0.0, rf"seq: {f}DoStep before {f}EnterInitializationMode is not allowed")
    unit.enter()
    refused(0.0, rf"{f}DoStep in initialisation mode")
    unit.fmu.exitInitializationMode()
    unit.set("ir_voltage", 1.0)
    unit.set("v_odo", 0.5)
    unit.step(0.0, 0.01)
    x_dr = unit.get("x_dr")
    refused(0.5, r"currentCommunicationPoint 0.5 s, but the FMU is at t = 0.01 s")
    assert unit.get("x_dr") == x_dr  # a refused step does not move the state
    with pytest.raises(FMICallException):
        unit.step(0.01, -0.01)
    assert "step size -0.01 s" in unit.errors()[-1]
    unit.step(0.01, 0.01)
    with pytest.raises(FMICallException):
        unit.set("x0", 0.3)  # fixed after initialisation
    assert "parameter x0 is fixed" in unit.errors()[-1]
    unit.fmu.terminate()
    refused(0.02, rf"{f}DoStep after {f}Terminate")
    unit.free()


@pytest.mark.parametrize("fmi", [2, 3])
def test_state_get_set_and_serialize_restore_estimate_covariance_and_dead_reckoning(fmus, log, fmi):
    log, scenario = log
    path = fmus[VERSIONS[fmi]]
    unit = Native(path, "a").start(x0=scenario.start_m)

    def advance(h, k0, k1):
        rows = []
        for k in range(k0, k1):
            h.set("v_odo", float(log.v_odo_mps[k]))
            h.set("ir_voltage", float(log.voltage_v[k]))
            rows.append([h.get(n) for n in ("x_hat", "err_hat", "P", "K", "x_dr", "status")])
            h.step(float(log.time_s[k]), float(log.time_s[k + 1] - log.time_s[k]))
        return np.array(rows)

    advance(unit, 0, 400)
    state = unit.get_state()
    blob = unit.serialize(state)
    first = advance(unit, 400, 460)  # through the outlier burst: the gate's run count is state too
    unit.set_state(state)
    np.testing.assert_array_equal(advance(unit, 400, 460), first)
    unit.free_state(state)
    other = Native(path, "b", unzipdir=unit.unzipdir).start(x0=0.3, Q=1e-3)
    restored = other.deserialize(blob)
    other.set_state(restored)
    assert other.get("x0") == scenario.start_m and other.get("Q") != 1e-3  # parameters travel with the state
    np.testing.assert_array_equal(advance(other, 400, 460), first)
    other.free_state(restored)
    with pytest.raises(FMICallException):
        other.deserialize(blob[:-8])
    assert "serialized state" in other.errors()[-1]
    unit.free()
    other.free()


@pytest.mark.parametrize("fmi", [2, 3])
def test_reset_restores_the_start_and_two_instances_are_independent(fmus, log, fmi):
    log, scenario = log
    path = fmus[VERSIONS[fmi]]
    unit = Native(path, "a").start(x0=0.9, Q=1e-6)
    for k in range(20):
        unit.set("v_odo", 0.1)
        unit.set("ir_voltage", float(log.voltage_v[k]))
        unit.step(k * 0.01, 0.01)
    unit.fmu.reset()
    assert unit.get("x0") == scenario.start_m and unit.get("Q") != 1e-6
    unit.start()
    assert unit.get("x_dr") == scenario.start_m
    assert unit.get("ir_voltage") == 0.0 and not unit.get("observed")
    assert (unit.get("err_hat"), unit.get("P"), unit.get("K")) == (0.0, 0.01 ** 2, 0.0)
    unit.free()
    alone = run_native(path, log, x0=scenario.start_m)
    a = Native(path, "a").start(x0=scenario.start_m)
    b = Native(path, "b").start(x0=0.5, noise_mode=0, Q=1e-4)
    xs = interleaved(a, b, log.time_s, {"v_odo": log.v_odo_mps, "ir_voltage": log.voltage_v}, 200)
    np.testing.assert_array_equal(np.array(xs), alone["x_hat"][:200])
    a.free()
    b.free()


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("name, value, message", [
    ("Q", -1.0, r"parameter Q must be finite and > 0 m\^2, got -1"),
    ("q1", -0.5, r"parameter q1 must be finite and >= 0, got -0.5"),
    ("q1", float("inf"), r"parameter q1 must be finite and >= 0, got inf"),
    ("edges_v[3]", 0.5, r"parameter edges_v\[3\] = 0.5 V must be above edges_v\[2\]"),
    ("noise_mode", 7, r"parameter noise_mode must be 0 .* got 7"),
    ("accept", 3, r"parameter accept must be 0 .* got 3"),
    ("update", 2, r"parameter update must be 0 \(distance.* or 1 \(voltage.* got 2"),
    ("update", -1, r"parameter update must be 0 .* got -1"),
    ("gate", -2.0, r"parameter gate must be finite and >= 0"),
    ("std_v[4]", 0.0, r"parameter std_v\[4\] must be finite and > 0 V"),
    ("mean_v[2]", 3.5, r"parameter mean_v\[2\] = 3.5 V lies off the sensor curve's valid branch"),
    ("edges_v[0]", 0.1, r"parameter edges_v\[0\] = 0.1 V lies off the sensor curve's valid branch"),
    ("std_v[6]", 1e200, r"parameter std_v\[6\] = 1e\+200 V gives bin 6 an R that is not finite"),
])
def test_a_bad_parameter_is_an_error_naming_it(fmus, fmi, name, value, message):
    unit = Native(fmus[VERSIONS[fmi]], "est")
    unit.refused_start(name, value, message)
    unit.free()


def test_a_bin_mean_beyond_the_branch_by_less_than_its_std_starts_and_by_more_is_refused(fmus, sensor, table):
    # ikf.core.noise.bin_r's rule, in C: a calibrated top bin's mean reading may lie beyond the
    # curve's highest value by its noise (the rig stood at the sweep's start), not by more.
    k = int(np.argmax(table.mean_v))
    top, std = sensor.voltage_span_v[1], float(table.std_v[k])
    unit = Native(fmus["estimator"], "est").start(**{f"mean_v[{k}]": top + 0.5 * std})
    unit.set("ir_voltage", 1.0)
    unit.step(0.0, 0.01)
    assert np.isfinite(unit.get("x_hat"))
    unit.free()
    unit = Native(fmus["estimator"], "est")
    unit.refused_start(f"mean_v[{k}]", top + 1.5 * std, rf"parameter mean_v\[{k}\] = .* V lies off the sensor "
                                                        r"curve's valid branch .* by more than its std")
    unit.free()


def test_a_bad_tunable_parameter_set_while_stepping_refuses_the_step(fmus):
    unit = Native(fmus["estimator"], "est").start()
    unit.set("ir_voltage", 1.0)
    unit.step(0.0, 0.01)
    unit.set("R_const", float("nan"))
    assert np.isnan(unit.get("x_hat"))
    with pytest.raises(FMICallException) as failure:
        unit.step(0.01, 0.01)
    assert failure.value.status == 3 and "parameter R_const must be finite and > 0" in unit.errors()[-1]
    unit.set("R_const", 1e-4)
    unit.step(0.01, 0.01)  # mended, it goes on
    assert np.isfinite(unit.get("x_hat"))
    unit.free()


@pytest.mark.parametrize("fmi", [2, 3])
def test_200_instantiate_free_cycles_do_not_grow_the_memory(fmus, fmi):
    grown = Native(fmus[VERSIONS[fmi]], "cycled").memory_growth({"ir_voltage": 1.0})
    # One instance holds the generated code's work memory (about 9 KB): 200 leaked ones would be
    # 1.8 MB, a leak of 80 bytes a cycle 16 KB.
    assert grown < 16384, f"the heap in use grew by {grown} bytes over 200 cycles"


# -- the generated functions alone, against the NumPy statement -----------------------------

CC = shutil.which("cc") or shutil.which("gcc")


def _other_models():
    """A Sharp-form curve with fold-back knots, and a rising linear ranger, with tables."""
    from ikf.core.sensor import SensorCurve

    sharp = SensorCurve.sharp(0.6, 0.01, 0.2, (0.2, 1.5), foldback_distance_m=[0.0, 0.1],
                              foldback_voltage_v=[0.3, 2.0])
    linear = SensorCurve.linear(1.0, 0.02, (0.05, 4.0), unit="m")
    out = {}
    for name, curve, edges in (("sharp", sharp, np.linspace(0.7, 2.9, 6)), ("linear", linear, np.linspace(0.1, 3.9, 8))):
        n = edges.size - 1
        out[name] = (curve, NoiseTable(edges_v=edges, mean_v=0.5 * (edges[1:] + edges[:-1]),
                                       std_v=np.linspace(0.01, 0.03, n), count=np.full(n, 100)))
    return out


@pytest.fixture(scope="module", params=["default", "sharp", "linear"])
def generated(request, tmp_path_factory):
    from ikf.estimation.codegen import generate_estimator_c

    if CC is None:
        pytest.skip("no C compiler")
    folder = tmp_path_factory.mktemp("generated")
    sensor, table = (default_sensor(), default_noise_table()) if request.param == "default" else \
        _other_models()[request.param]
    gen = generate_estimator_c(folder, sensor, table.n_bins)
    lib = folder / "libikf.so"
    subprocess.run([CC, "-shared", "-fPIC", "-O2", "-std=c99", "-ffp-contract=off", str(gen.source), "-o", str(lib),
                    "-lm"], check=True, capture_output=True)
    so = ctypes.CDLL(str(lib))
    return {role: _CFunction(so, fn) for role, fn in gen.functions.items()}, sensor, table


def test_the_generated_inverse_and_bins_equal_the_sensor_model_to_the_bit(generated, rng):
    functions, sensor, table = generated
    voltage = np.concatenate([rng.uniform(0.0, 4.5, 4000), np.linspace(0.3, 2.8, 2001), table.edges_v,
                              sensor.knot_voltage_v, [np.nan, np.inf, -np.inf, 0.0]])
    plain = observe(voltage, sensor, table)
    branch = branch_readings(voltage, sensor, table, plain=plain)
    got = np.array([functions["observe"](v, table.edges_v, table.std_v) for v in voltage])
    for column, expected in enumerate((plain.distance_m, plain.bin, branch.observations.distance_m,
                                       branch.observations.bin, branch.near_distance_m)):
        np.testing.assert_array_equal(got[:, column], expected)
    edges_m, mean_m, r_bins, rule_edges, rule_r, lo, hi, rule_var = functions["configure"](
        table.edges_v, table.mean_v, table.std_v)
    model = BinnedR.from_table(sensor, table)
    np.testing.assert_array_equal(edges_m, sensor.distance(table.edges_v))
    np.testing.assert_array_equal(mean_m, sensor.distance(table.mean_v))
    np.testing.assert_array_equal(r_bins, model.r_bins)
    np.testing.assert_array_equal(rule_edges, model.prediction_rule[0])
    np.testing.assert_array_equal(rule_r, model.prediction_rule[1])
    assert (lo, hi) == branch.span_m
    in_volts = reading_rule(sensor, table)  # the update in volts: the reading's own noise per bin
    np.testing.assert_array_equal(rule_edges, in_volts.distance_edges_m)
    np.testing.assert_array_equal(np.atleast_1d(rule_var), in_volts.var_by_bin)


def test_the_generated_update_is_screen_and_step_of_the_kalman_module(generated, rng):
    """Random priors, readings and parameters (every status, NaN and inf R included)."""
    functions, sensor, table = generated
    model = BinnedR.from_table(sensor, table)
    edges = model.prediction_rule[0]
    lo, hi = float(edges.min()), float(edges.max())
    n_bins = table.n_bins
    seen, seen_volts = set(), set()
    arrays = sensor.branch_arrays()
    for _ in range(3000):
        err, p = rng.normal(0, 0.05), 10 ** rng.uniform(-6, -2)
        x_dr = rng.uniform(0.1, 1.6)
        voltage = rng.choice([rng.uniform(0.3, 2.7), np.nan])
        plain_d, plain_bin, branch_d, branch_bin, near = (
            rng.choice([rng.uniform(0.2, 1.5), np.nan]), float(rng.integers(-1, n_bins)),
            rng.choice([x_dr - err + rng.normal(0, 0.05), rng.uniform(0.2, 1.5), np.nan]),
            float(rng.integers(-1, n_bins)), rng.choice([rng.uniform(0.05, 0.2), np.nan]))
        mode, accept = int(rng.integers(0, 3)), int(rng.integers(0, 2))
        r_const, gate, run = 10 ** rng.uniform(-5, -3), rng.choice([0.0, 9.0, 1.0]), float(rng.integers(0, 12))
        # the last rejected reading: none, one that agrees with this one, or another
        z_last = rng.choice([np.nan, x_dr - (branch_d if accept else plain_d) + rng.normal(0, 1e-3),
                             rng.uniform(-0.5, 0.5)])
        r_bins = np.where(rng.random(n_bins) < 0.05, np.inf, model.r_bins)
        rule_r = r_bins if sensor.rising else r_bins[::-1]
        update = int(rng.integers(0, 2))
        rule_var = reading_rule(sensor, table).var_by_bin * 10 ** rng.uniform(-1, 1)
        got = functions["update"](err, p, x_dr, voltage, plain_d, plain_bin, branch_d, branch_bin, near, mode,
                                  accept, r_const, gate, run, r_bins, edges, rule_r, lo, hi, z_last, update, rule_var)
        if update == 1 and mode == 1:  # the update in volts, as the pass runs it (no acceptance: no span)
            distance, reading_bin = (branch_d, branch_bin) if accept else (plain_d, plain_bin)
            r = r_bins[max(int(reading_bin), 0)] if np.isfinite(distance) else np.nan
            h, slope = branch_reading(x_dr - err, arrays.form, *arrays.params, arrays.u, arrays.v, arrays.d,
                                      arrays.sign, arrays.l_min, arrays.l_max)
            nan = np.nan
            (err_post, p_post, gain, innovation, s, r_lin, status, added, run_next,
             z_last_next) = kalman.sensor_update_voltage(
                err, p, x_dr - distance, r, bool(accept) and not np.isfinite(voltage), x_dr,
                x_dr - near if accept else nan, lo if accept else nan, hi if accept else nan, gate, int(run),
                kalman.DEFAULT_PATIENCE, z_last, edges, rule_var, voltage, h, slope)
            expected = [status, added, run_next, r_lin if gain > 0 else nan, err_post, p_post, gain, innovation, s,
                        float(gain > 0)]
            np.testing.assert_array_equal(np.array(got[:10], dtype=float), np.array(expected, dtype=float))
            assert got[12] == z_last_next or (np.isnan(got[12]) and np.isnan(z_last_next))
            seen_volts.add(status)
            continue
        # The NumPy statement, as the estimator FMU composes it.
        distance, reading_bin = (branch_d, branch_bin) if accept else (plain_d, plain_bin)
        used = np.isfinite(distance)
        r = (r_const if mode == 0 else r_bins[max(int(reading_bin), 0)]) if used else np.nan
        if mode == 1:
            r = kalman.step_r(err, r, x_dr, edges, rule_r)
        status, added, run_next, z_last_next = kalman.screen(err, p, x_dr - distance, r, not np.isfinite(voltage),
                                                             x_dr, x_dr - near, bool(accept), lo, hi, gate, int(run),
                                                             kalman.DEFAULT_PATIENCE, z_last)
        z = x_dr - distance if status == kalman.USED else np.nan
        err_post, p_post, gain, innovation, s, observed, _, _ = kalman.step(err, p + added, z, r, 0.0)
        expected = [status, added, run_next, r if observed else np.nan, err_post, p_post, gain, innovation, s,
                    float(observed)]
        np.testing.assert_array_equal(np.array(got[:10], dtype=float), np.array(expected, dtype=float))
        assert got[11] == distance or (np.isnan(got[11]) and np.isnan(distance))
        assert got[12] == z_last_next or (np.isnan(got[12]) and np.isnan(z_last_next))
        seen.add(status)
    if not sensor.rising:  # the ranges above are the IR curve's
        assert seen == set(kalman.SCREEN_NAMES) and seen_volts == set(kalman.SCREEN_NAMES)
    assert functions["predict"](0.25, 1e-4, 3e-7) == list(kalman.predict(0.25, 1e-4, 3e-7))


def test_fmi3_only_for_the_native_estimator(tmp_path):
    from ikf.core.errors import CosimError

    with pytest.raises(CosimError, match="the sensor FMU is built for FMI 2, not 3"):
        build_fmu("sensor", tmp_path / "s.fmu", fmi=3)


def test_a_table_of_another_size_builds_and_runs_and_a_rebuild_keeps_the_guid(fmus, tmp_path):
    table = default_noise_table()
    five = NoiseTable(edges_v=table.edges_v[::2], mean_v=0.5 * (table.edges_v[:-2:2] + table.edges_v[2::2]),
                      std_v=table.std_v[::2], count=table.count[::2])
    path = build_fmu("estimator", tmp_path / "five.fmu", table=five, update="distance")
    from ikf.cosim.build import fmu_identity

    starts = {v.name: v.start for v in read_model_description(str(path)).modelVariables}
    assert int(starts["update"]) == UPDATES.index("distance")  # the build's start value

    identity = fmu_identity(path)
    assert identity["native"] and identity["guid"] != fmu_identity(fmus["estimator"])["guid"]
    assert fmu_identity(build_fmu("estimator", tmp_path / "again.fmu", table=five, update="distance"))["guid"] == \
        identity["guid"]
    unit = Native(path, "five").start(noise_mode=2, accept=0, gate=0.0)
    unit.set("ir_voltage", 1.3)
    assert unit.get("observed") and unit.get("reading_bin") == int(five.bin_index(1.3))
    unit.free()


def test_fmu_build_estimator_fmi3_on_the_command_line(tmp_path, capsys):
    from ikf.cli.main import main

    assert main(["fmu", "build", "estimator", "--fmi", "3", "--update", "distance", "-o", str(tmp_path / "e3.fmu")]) == 0
    out = capsys.readouterr().out
    assert "FMI 3.0 co-simulation" in out and "fmpy validate: ok" in out
    starts = {v.name: v.start for v in read_model_description(str(tmp_path / "e3.fmu")).modelVariables}
    assert int(starts["update"]) == UPDATES.index("distance")
    assert main(["fmu", "build", "sensor", "--fmi", "3", "-o", str(tmp_path / "s.fmu")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ikf fmu build: error: --fmi 3: only the native estimator, sensor_c and odometry_c") and "Traceback" not in err
    assert not (tmp_path / "s.fmu").exists()
