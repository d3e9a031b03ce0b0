import control
import numpy as np
import pytest

from ikf.core.odometry import OdometryParams, dead_reckoning, odometry_step_variance
from ikf.models.rig import (RigParams, cart_system, ir_distance_variance, noise_generators, rig_system, simulate,
                        simulate_batch, trajectory)
from ikf.core.scenarios import PaperScenario


def test_interconnected_rig_equals_the_batch_path(rig):
    scenario = PaperScenario()
    single = simulate(scenario, rig, seed=11, run=4)
    batch = simulate_batch(scenario, rig, seed=11, runs=6).run(4)
    for column in ("time_s", "v_odo_mps", "voltage_v", "x_ref_m", "r_true_m2"):
        np.testing.assert_allclose(getattr(batch, column), getattr(single, column), rtol=0, atol=1e-12)


def test_rig_is_one_python_control_system_with_named_signals(rig):
    system = rig_system(rig, 0.01)
    assert isinstance(system, control.InterconnectedSystem)
    assert system.input_labels == ["drive", "odo_noise", "ir_noise"]
    assert system.output_labels == ["x", "v", "x_ref", "v_odo", "ir_voltage"]
    assert system.dt == 0.01


def test_cart_follows_the_exact_kinematics_and_lands_on_the_waypoints():
    scenario = PaperScenario()
    time, accel = scenario.drive()
    path = trajectory(scenario)
    # Brute force: constant acceleration over each step.
    x, v = scenario.start_m, 0.0
    xs, vs = [], []
    for a in accel:
        xs.append(x)
        vs.append(v)
        x, v = x + v * scenario.dt_s + 0.5 * a * scenario.dt_s ** 2, v + a * scenario.dt_s
    np.testing.assert_allclose(path.x_m, xs, atol=1e-12)
    np.testing.assert_allclose(path.v_mps, vs, atol=1e-12)
    start, turn, end = scenario.waypoints_m
    assert (start, turn, end) == pytest.approx((1.05, 0.45, 0.80))
    assert path.x_m.min() == pytest.approx(turn, abs=1e-12) and path.x_m[-1] == pytest.approx(end, abs=1e-12)
    assert np.abs(path.v_mps).max() == pytest.approx(scenario.speed_mps, rel=0.05)
    assert cart_system(0.01).dt == 0.01


def test_odometry_noise_bias_and_scale(rig):
    scenario = PaperScenario()
    log = simulate_batch(scenario, rig, seed=3, runs=50)
    v = trajectory(scenario).v_mps[:, None]
    odo = rig.odometry
    residual = log.v_odo_mps - (1 + odo.scale_error) * v - odo.bias_mps
    assert residual.std() == pytest.approx(odo.noise_std_mps, rel=0.01)
    assert abs(residual.mean()) < 4 * odo.noise_std_mps / np.sqrt(residual.size)


def test_default_q_is_the_mean_square_error_growth():
    params = OdometryParams()
    scenario = PaperScenario()
    v = trajectory(scenario).v_mps
    growth = scenario.dt_s * ((params.scale_error * v + params.bias_mps)[None, :]
                              + params.noise_std_mps * np.random.default_rng(0).standard_normal((400, v.size)))
    assert odometry_step_variance(params, v, scenario.dt_s) == pytest.approx(np.mean(growth ** 2), rel=0.01)


def test_dead_reckoning_integrates_forward_euler_from_its_anchor():
    time = np.array([0.0, 0.1, 0.3, 0.4])
    v = np.array([1.0, 2.0, -1.0, 5.0])
    np.testing.assert_allclose(dead_reckoning(time, v, 1.0), [1.0, 1.1, 1.5, 1.4])
    np.testing.assert_allclose(dead_reckoning(time, v, 1.5, anchor_index=2), [1.0, 1.1, 1.5, 1.4])
    batch = dead_reckoning(time, np.column_stack([v, 2 * v]), np.array([1.0, 0.0]), np.array([0, 1]))
    np.testing.assert_allclose(batch[:, 1], [-0.2, 0.0, 0.8, 0.6])


def test_oracle_variance_matches_monte_carlo_inversion(sensor, table):
    # sigma_L^2 = sigma_V^2 / (dV/dL)^2, checked against inverting many noisy readings.
    # It is a linearisation: within 5 % on most of the span, worse at the far end where
    # the noise spans a visibly curved stretch of the curve (+14 % at 1.05 m).
    rng = np.random.default_rng(5)
    for distance in (0.3, 0.5, 0.8, 1.0):
        clean = sensor.voltage(distance)
        readings = clean + table.nearest_std(clean) * rng.standard_normal(200_000)
        inverted = sensor.distance(readings)
        assert np.nanvar(inverted) == pytest.approx(float(ir_distance_variance(distance, sensor, table)), rel=0.05)
    assert np.isnan(ir_distance_variance(0.1, sensor, table))  # fold-back: no distance variance


def test_noise_streams_are_reproducible_and_independent():
    a_odo, a_ir = noise_generators(7, 3)
    b_odo, b_ir = noise_generators(7, 3)
    first = a_ir.standard_normal(100)
    np.testing.assert_array_equal(first, [b_ir.standard_normal() for _ in range(100)])
    c_odo, _ = noise_generators(7, 4)
    assert abs(np.corrcoef(a_odo.standard_normal(5000), c_odo.standard_normal(5000))[0, 1]) < 0.05


def test_bad_scenario_values_are_named():
    with pytest.raises(ValueError, match="speed_mps must be > 0, got -0.1"):
        PaperScenario(speed_mps=-0.1)
    with pytest.raises(ValueError, match="runs must be at least 1, got 0"):
        simulate_batch(PaperScenario(), RigParams(None, None), 0, 0)
