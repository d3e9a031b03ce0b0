"""The FMUs themselves: validation, the estimator against the in-process filter, the FMI
state machinery (get/set/serialize state, reset, two instances) and bad parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from ikf.cosim.build import build_fmu, fmu_identity
from ikf.core.kalman import predicted_bin
from ikf.core.kalman import DEFAULT_GATE, DEFAULT_UPDATE, UPDATES
from ikf.core.noise import BinnedR, ConstantR, branch_readings, observe, pooled_r
from ikf.estimation.study import default_q, estimate, replay, voltage_rule
from ikf.core.errors import CosimError, IkfError
from ikf.models.defaults import default_noise_table, default_sensor
from ikf.models.log import Log
from ikf.core.noise_table import NoiseTable
from ikf.models.rig import RigParams, simulate_batch
from ikf.core.scenarios import PaperScenario
from fmu_helpers import KINDS, Harness, built_fmus

# These tests load Python FMUs: each runs in a forked process (see fmu_helpers).
pytestmark = pytest.mark.forked

OUTPUTS = ("x_hat", "err_hat", "P", "K", "bin", "reading_bin", "innovation", "observed", "R", "status")


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    return built_fmus(tmp_path_factory)


@pytest.fixture(scope="module")
def log():
    """A short simulated run with a few dropped and out-of-span readings (missed steps)."""
    scenario = PaperScenario(rest_s=0.2, dwell_s=0.2, forward_m=0.3, back_m=0.2)
    sim = simulate_batch(scenario, RigParams(default_sensor(), default_noise_table()), seed=11, runs=1).run(0)
    voltage = sim.voltage_v.copy()
    voltage[[5, 40, 41]] = np.nan
    voltage[60] = 3.0  # above the table's span: missed
    return Log(sim.time_s, sim.v_odo_mps, voltage, sim.x_ref_m), scenario


def run_estimator(path, log, steps=None, **parameters):
    unit = Harness(path, "estimator").start(**parameters)
    assert not [m for status, m in unit.messages if status >= 2], unit.messages
    n = log.n_steps if steps is None else steps
    out = {name: np.empty(n) for name in OUTPUTS + ("x_dr",)}
    for k in range(n):
        unit.set("v_odo", float(log.v_odo_mps[k]))
        unit.set("ir_voltage", float(log.voltage_v[k]))
        for name in out:
            out[name][k] = unit.get(name)
        if k + 1 < n:
            unit.fmu.doStep(float(log.time_s[k]), float(log.time_s[k + 1] - log.time_s[k]))
    unit.free()
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_every_fmu_passes_fmpy_validate_with_a_complete_model_description(fmus, kind):
    assert validate_fmu(str(fmus[kind])) == []
    md = read_model_description(str(fmus[kind]))
    assert md.coSimulation is not None and md.fmiVersion == "2.0"
    outputs = [v for v in md.modelVariables if v.causality == "output"]
    assert {u.variable.name for u in md.outputs} == {v.name for v in outputs}
    assert {u.variable.name for u in md.initialUnknowns} == {v.name for v in outputs}
    assert all(u.dependencies is not None for u in md.outputs)  # feedthrough declared, not assumed
    for v in md.modelVariables:
        if v.causality in ("input", "parameter"):
            assert v.start is not None, v.name
    assert fmu_identity(fmus[kind])["guid"] == md.guid


def test_estimator_interface_names_units_and_feedthrough(fmus):
    md = read_model_description(str(fmus["estimator_py"]))
    v = {x.name: x for x in md.modelVariables}
    assert {"v_odo", "ir_voltage"} == {n for n, x in v.items() if x.causality == "input"}
    for name in OUTPUTS:
        assert v[name].causality == "output"
    assert (v["x_hat"].unit, v["P"].unit, v["v_odo"].unit, v["ir_voltage"].unit, v["Q"].unit) == \
        ("m", "m2", "m/s", "V", "m2")
    assert v["bin"].type == "Integer" and v["observed"].type == "Boolean"
    assert v["Q"].variability == "tunable" and v["x0"].variability == "fixed"
    table = default_noise_table()
    assert [float(v[f"edges_v[{i}]"].start) for i in range(table.n_bins + 1)] == table.edges_v.tolist()
    assert [float(v[f"std_v[{i}]"].start) for i in range(table.n_bins)] == table.std_v.tolist()
    deps = {u.variable.name: {d.name for d in u.dependencies} for u in md.outputs}
    assert deps["x_hat"] == {"ir_voltage"} and deps["x_dr"] == set()


def expected_bins(oracle, observations, model, n_bins):
    """The bin whose R the in-process filter used at each step (-1 where missed).

    By the prediction rule (noise_mode 1) the bin of the predicted position
    ``x_dr - err_prior``, in voltage order; otherwise the reading's own bin.
    """
    rule = getattr(model, "prediction_rule", None)
    if rule is None:
        used = observations.bin
    else:
        edges = rule[0]
        used = np.array([n_bins - 1 - predicted_bin(x - e, edges)
                         for x, e in zip(oracle.x_dr_m, oracle.result.err_prior)])
    return np.where(oracle.result.observed, used, -1)


def assert_fmu_equals(out, oracle, observations, model, n_bins):
    result = oracle.result
    np.testing.assert_allclose(out["x_hat"], oracle.x_hat_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["x_dr"], oracle.x_dr_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["err_hat"], result.err_post, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["P"], result.p_post, rtol=1e-12, atol=0)
    np.testing.assert_allclose(out["K"], result.gain, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out["observed"].astype(bool), result.observed)
    np.testing.assert_allclose(out["innovation"], result.innovation, rtol=0, atol=1e-12)  # NaN where missed
    # To the bit (in volts the pass's result derives the innovation as (prior + nu / H) - prior, which rounds).
    for name, expected in (("x_hat", oracle.x_hat_m), ("x_dr", oracle.x_dr_m), ("P", result.p_post),
                           ("K", result.gain)):
        np.testing.assert_array_equal(out[name], expected, err_msg=name)
    np.testing.assert_allclose(out["innovation"], result.innovation, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out["R"], np.where(result.observed, result.r, np.nan), rtol=1e-12, atol=0)
    np.testing.assert_array_equal(out["reading_bin"], observations.bin)
    np.testing.assert_array_equal(out["bin"], expected_bins(oracle, observations, model, n_bins))


@pytest.mark.parametrize("update", UPDATES)
@pytest.mark.parametrize("mode", [0, 1, 2])
def test_estimator_fmu_equals_the_in_process_filter(fmus, log, mode, update):
    log, scenario = log
    sensor, table = default_sensor(), default_noise_table()
    q = default_q(RigParams(sensor, table), PaperScenario())
    models = {0: ConstantR(pooled_r(sensor, table)), 1: BinnedR.from_table(sensor, table),
              2: BinnedR.from_table(sensor, table, by="reading")}
    observations = observe(log.voltage_v, sensor, table)
    # The FMU's defaults (accept 1, gate 9) are the in-process defaults of run and simulate.
    # (The update in volts is the proposed filter's, noise mode 1, as ikf run --update.)
    oracle = estimate(log, observations, models[mode], q, scenario.start_m, 0.01 ** 2, gate=DEFAULT_GATE,
                      branch=branch_readings(log.voltage_v, sensor, table),
                      voltage=voltage_rule(sensor, table, update) if mode == 1 else None)
    out = run_estimator(fmus["estimator_py"], log, noise_mode=mode, x0=scenario.start_m, update=UPDATES.index(update))
    np.testing.assert_array_equal(out["status"], oracle.result.status)
    assert not oracle.result.observed.all() and oracle.result.observed.any()
    assert_fmu_equals(out, oracle, observations, models[mode], table.n_bins)
    if mode == 1:  # the predicted bin is not always the reading's: the check above tells them apart
        assert (out["bin"] != out["reading_bin"]).any()


def test_a_bin_with_infinite_r_is_a_missed_reading_as_in_process(fmus, log):
    """A bin whose noise is unbounded (R overflows to inf) is missed, in the FMU as in step_r/step."""
    log, scenario = log
    sensor, table = default_sensor(), default_noise_table()
    observations = observe(log.voltage_v, sensor, table)
    k = int(np.bincount(observations.bin[observations.bin >= 0]).argmax())  # the busiest bin
    std = table.std_v.copy()
    std[k] = 1e200
    wild = NoiseTable(edges_v=table.edges_v, mean_v=table.mean_v, std_v=std, count=table.count)
    with np.errstate(over="ignore"):
        model = BinnedR.from_table(sensor, wild, by="reading")
        assert np.isinf(model.r_bins[k])
        q = default_q(RigParams(sensor, table), PaperScenario())
        oracle = estimate(log, observations, model, q, scenario.start_m, 0.01 ** 2)
        out = run_estimator(fmus["estimator_py"], log, noise_mode=2, x0=scenario.start_m, accept=0, gate=0.0,
                            **{f"std_v[{k}]": 1e200})
    in_bin = observations.bin == k
    assert in_bin.any() and not oracle.result.observed[in_bin].any()
    assert oracle.result.observed[~in_bin & (observations.bin >= 0)].all()
    assert_fmu_equals(out, oracle, observations, model, table.n_bins)
    # The prediction rule needs every bin's R: the in-process filter and the FMU both refuse.
    with np.errstate(over="ignore"), pytest.raises(IkfError, match="R per bin"):
        estimate(log, observations, BinnedR.from_table(sensor, wild), q, scenario.start_m, 0.01 ** 2)
    unit = Harness(fmus["estimator_py"], "est")
    with np.errstate(over="ignore"):
        unit.start(noise_mode=1, **{f"std_v[{k}]": 1e200})
    assert any(f"parameter std_v[{k}]" in m and "not finite" in m for status, m in unit.messages if status == 3)
    with pytest.raises(FMICallException):
        unit.fmu.doStep(0.0, 0.01)
    unit.free()


def test_the_estimator_fmu_with_its_defaults_is_ikf_run_with_its_defaults(fmus, log):
    """Its start values (noise mode 1, the update ``ikf run`` defaults to, accept 1, the gate) are
    ``replay``'s proposed filter given the same Q, start and prior."""
    log, scenario = log
    starts = {v.name: v.start for v in read_model_description(str(fmus["estimator_py"])).modelVariables}
    assert int(starts["update"]) == UPDATES.index(DEFAULT_UPDATE)
    run = replay(log, default_sensor(), default_noise_table(), q_m2=float(starts["Q"]), x0_m=scenario.start_m,
                 p0_m2=float(starts["P0"]))
    out = run_estimator(fmus["estimator_py"], log)
    proposed = run.estimates["proposed"]
    np.testing.assert_array_equal(out["x_hat"], proposed.x_hat_m)
    np.testing.assert_array_equal(out["P"], proposed.result.p_post)
    np.testing.assert_array_equal(out["status"], proposed.result.status)


@pytest.mark.parametrize("update", UPDATES)
def test_q1_is_ikf_runs_speed_dependent_q(fmus, log, update):
    """``Q`` = q0 and ``q1`` = 3: ``replay``'s default process model ``q0 + q1 (v dt)^2`` per step."""
    log, scenario = log
    q0, q1 = 2.5e-7, 3.0
    run = replay(log, default_sensor(), default_noise_table(), q0_m2=q0, q1=q1, x0_m=scenario.start_m,
                 p0_m2=0.01 ** 2, update=update)
    out = run_estimator(fmus["estimator_py"], log, Q=q0, q1=q1, update=UPDATES.index(update), x0=scenario.start_m)
    proposed = run.estimates["proposed"]
    for name, expected in (("x_hat", proposed.x_hat_m), ("x_dr", proposed.x_dr_m), ("P", proposed.result.p_post),
                           ("K", proposed.result.gain), ("status", proposed.result.status)):
        np.testing.assert_array_equal(out[name], expected, err_msg=name)
    constant = run_estimator(fmus["estimator_py"], log, Q=q0, update=UPDATES.index(update), x0=scenario.start_m)
    assert (out["P"][1:] > constant["P"][1:]).mean() > 0.5  # the speed term adds to the error growth


def test_state_get_set_and_serialize_restore_error_covariance_and_dead_reckoning(fmus, log):
    log, scenario = log
    path = fmus["estimator_py"]
    unit = Harness(path, "a").start(x0=scenario.start_m)

    def advance(h, k0, k1):
        rows = []
        for k in range(k0, k1):
            h.set("v_odo", float(log.v_odo_mps[k]))
            h.set("ir_voltage", float(log.voltage_v[k]))
            rows.append([h.get(n) for n in ("x_hat", "err_hat", "P", "x_dr")])
            h.fmu.doStep(float(log.time_s[k]), 0.01)
        return np.array(rows)

    advance(unit, 0, 30)
    state = unit.fmu.getFMUstate()
    blob = unit.fmu.serializeFMUstate(state)
    first = advance(unit, 30, 60)
    unit.fmu.setFMUstate(state)
    again = advance(unit, 30, 60)
    np.testing.assert_array_equal(first, again)
    unit.fmu.freeFMUstate(state)
    other = Harness(path, "b", unzipdir=unit.unzipdir).start()
    restored = other.fmu.deSerializeFMUstate(blob)
    other.fmu.setFMUstate(restored)
    assert other.get("x0") == scenario.start_m  # parameters travel with the state
    np.testing.assert_array_equal(advance(other, 30, 60), first)
    other.fmu.freeFMUstate(restored)
    unit.free()
    other.free()


def test_reset_restores_the_start_state(fmus, log):
    log, scenario = log
    unit = Harness(fmus["estimator_py"], "a").start(x0=0.9, Q=1e-6)
    for k in range(20):
        unit.set("v_odo", 0.1)
        unit.set("ir_voltage", float(log.voltage_v[k]))
        unit.fmu.doStep(k * 0.01, 0.01)
    assert unit.get("x_dr") != pytest.approx(0.9)
    unit.fmu.reset()
    assert unit.get("x0") == pytest.approx(scenario.start_m) and unit.get("Q") != 1e-6  # start values again
    unit.start()
    assert unit.get("x_dr") == scenario.start_m
    # The start inputs after a reset: 0 V is no reading, so the outputs are the start prior.
    assert unit.get("ir_voltage") == 0.0 and not unit.get("observed")
    assert (unit.get("err_hat"), unit.get("P"), unit.get("K")) == (0.0, 0.01 ** 2, 0.0)
    # And with a reading, the same cycle as a fresh instance's.
    fresh = Harness(fmus["estimator_py"], "fresh").start()
    for h in (unit, fresh):
        h.set("v_odo", float(log.v_odo_mps[0]))
        h.set("ir_voltage", float(log.voltage_v[0]))
    assert unit.get("observed")
    for name in OUTPUTS:
        assert unit.get(name) == fresh.get(name), name
    fresh.free()
    unit.free()


def test_two_instances_in_one_process_are_independent(fmus, log):
    log, scenario = log
    alone = run_estimator(fmus["estimator_py"], log, steps=40, x0=scenario.start_m)
    a = Harness(fmus["estimator_py"], "a").start(x0=scenario.start_m)
    b = Harness(fmus["estimator_py"], "b").start(x0=0.5, noise_mode=0, Q=1e-4)
    xs = []
    for k in range(40):
        for unit, shift in ((a, 0.0), (b, 0.3)):
            unit.set("v_odo", float(log.v_odo_mps[k]) + shift)
            unit.set("ir_voltage", float(log.voltage_v[k]) - shift)
        xs.append(a.get("x_hat"))
        b.get("x_hat")
        for unit in (a, b):
            unit.fmu.doStep(k * 0.01, 0.01)
    np.testing.assert_array_equal(np.array(xs), alone["x_hat"])
    a.free()
    b.free()


@pytest.mark.parametrize("name, value, message", [
    ("Q", -1.0, "parameter Q must be finite and > 0"),
    ("q1", -0.5, r"parameter q1 must be finite and >= 0, got -0.5"),
    ("edges_v[3]", 0.5, "edges_v.*strictly increasing"),
    ("noise_mode", 7, "parameter noise_mode must be"),
    ("update", 2, r"parameter update must be 0 \(distance.* or 1 \(voltage.* got 2"),
])
def test_a_bad_parameter_is_logged_by_name_and_refuses_the_step_without_crashing(fmus, name, value, message):
    unit = Harness(fmus["estimator_py"], "est")
    unit.start(**{name: value})
    errors = [m for status, m in unit.messages if status == 3]
    assert any(__import__("re").search(message, m) for m in errors), unit.messages
    with pytest.raises(FMICallException) as failure:
        unit.fmu.doStep(0.0, 0.01)
    assert failure.value.status == 2  # fmi2Discard: pythonfmu cannot return fmi2Error (see ikf.cosim.fmu_support)
    assert math.isnan(unit.get("x_hat"))
    unit.free()  # and the host goes on


def test_native_cart_reports_a_bad_parameter_with_fmi2error(fmus):
    unit = Harness(fmus["cart_c"], "cart")
    unit.fmu.setupExperiment(startTime=0.0)
    unit.set("accel_mps2", -1.0)
    unit.fmu.enterInitializationMode()
    with pytest.raises(FMICallException) as failure:
        unit.fmu.exitInitializationMode()
    assert failure.value.status == 3
    assert any("accel_mps2 must be > 0" in m for _, m in unit.messages)
    unit.free()


def test_native_cart_follows_the_paper_profile_and_restores_state(fmus):
    from ikf.models.rig import trajectory

    path = trajectory(PaperScenario())
    unit = Harness(fmus["cart_c"], "cart").start()
    x = []
    for k in range(path.time_s.size):
        x.append(unit.get("x"))
        if k == 500:
            state = unit.fmu.getFMUstate()
            blob = unit.fmu.serializeFMUstate(state)
        unit.fmu.doStep(float(path.time_s[k]), 0.01)
    np.testing.assert_allclose(x, path.x_m, rtol=0, atol=1e-12)
    unit.fmu.setFMUstate(unit.fmu.deSerializeFMUstate(blob))
    assert unit.get("x") == x[500]  # back at sample 500
    unit.free()


def test_build_rejects_unknown_kinds_and_parameters(tmp_path):
    with pytest.raises(CosimError, match="unknown FMU kind 'plant'"):
        build_fmu("plant", tmp_path / "p.fmu")
    with pytest.raises(CosimError, match="no build parameter 'speed'"):
        build_fmu("estimator", tmp_path / "e.fmu", speed=1.0)
    with pytest.raises(CosimError, match="must end in .fmu"):
        build_fmu("sensor", tmp_path / "s.zip")


def test_a_rebuild_gives_the_same_guid(tmp_path):
    first = fmu_identity(build_fmu("odometry", tmp_path / "a.fmu"))["guid"]
    assert fmu_identity(build_fmu("odometry", tmp_path / "b.fmu"))["guid"] == first
    assert fmu_identity(build_fmu("odometry", tmp_path / "c.fmu", bias_mps=0.0))["guid"] != first
