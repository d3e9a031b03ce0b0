"""Screening readings: acceptance by prediction, fold-back resolution, the innovation gate and
its recovery, the robust start, the wrong-direction warning and the robot scenario."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from ikf.core.kalman import (FOLDBACK, GATED, MISSED, NEAR_MARGIN_SIGMA, NOT_OBSERVABLE, OFF_BRANCH, USED,
                             process_noise, screen)
from ikf.core.noise import BinnedR, branch_readings, foldback_distance, observe
from ikf.core.odometry import OdometryParams, odometry_velocity
from ikf.core.readings import ir_distance_variance, ir_reading, noise_generators
from ikf.core.scenarios import RobotScenario
from ikf.estimation.filtering import Acceptance, filter_pass
from ikf.estimation.study import (StudyConfig, direction_warning, estimate, replay, robust_start, run_study,
                                  simulate_robot)
from ikf.models.log import Log
from ikf.models.rig import RigParams


def test_screen_decides_by_the_prediction_then_the_gate():
    args = dict(x_dr_m=1.0, accepting=True, lo_m=0.2, hi_m=1.2, gate=9.0, run=0, patience=3, z_last=math.nan)
    # prior err 0 -> prediction 1.0 m, inside; R 1e-4, P 1e-4: S = 2e-4, gate at 3 sigma = 0.0424 m
    assert screen(0.0, 1e-4, 0.01, 1e-4, False, z_near=math.nan, **args)[0] == USED
    assert screen(0.0, 1e-4, 0.05, 1e-4, False, z_near=math.nan, **args) == (GATED, 0.0, 1, 0.05)
    assert screen(-0.3, 1e-4, 0.01, 1e-4, False, z_near=math.nan, **args)[0] == NOT_OBSERVABLE  # predicted 1.3 m
    assert screen(0.0, 1e-4, math.nan, 1e-4, False, z_near=math.nan, **args)[0] == OFF_BRANCH
    assert screen(0.0, 1e-4, 0.01, 1e-4, True, z_near=math.nan, **args)[0] == MISSED
    # reading 0.5 m on the valid branch or 0.9 m on the fold-back one: the prediction (1.0 m) says fold-back
    assert screen(0.0, 1e-4, 0.5, 1e-4, False, z_near=0.1, **args)[0] == FOLDBACK
    # the third consecutive rejection re-acquires if it agrees with the last rejected reading: the
    # prior grows to the squared innovation
    status, added, run, _ = screen(0.0, 1e-4, 0.05, 1e-4, False, z_near=math.nan, **dict(args, run=2, z_last=0.052))
    assert (status, run) == (USED, 0) and added == pytest.approx(0.05 ** 2 - 1e-4)
    # ... but not on a reading that disagrees with it (a spike after a lost track): it keeps waiting
    assert screen(0.0, 1e-4, 0.5, 1e-4, False, z_near=math.nan, **dict(args, run=2, z_last=0.052)) == (GATED, 0.0, 2, 0.5)
    # near the near end (fold-back side) the prediction must be inside by NEAR_MARGIN_SIGMA prior sigmas
    near_end = dict(args, x_dr_m=0.2 + 1.5 * NEAR_MARGIN_SIGMA * 0.01)
    assert screen(0.0, 1e-4, 0.0, 1e-4, False, z_near=math.nan, **near_end)[0] == USED
    assert screen(0.0, 4e-4, 0.0, 1e-4, False, z_near=math.nan, **near_end)[0] == NOT_OBSERVABLE
    off = dict(args, gate=0.0, accepting=False)
    assert screen(-0.3, 1e-4, 0.5, 1e-4, False, z_near=0.1, **off)[0] == USED


def test_gate_off_and_an_all_inclusive_acceptance_give_the_plain_pass_exactly():
    rng = np.random.default_rng(3)
    z = rng.normal(0, 0.01, (400, 3))
    r = rng.choice([1e-5, 1e-4, 1e-3], (400, 3))
    plain = filter_pass(z, r, 1e-6, 0.0, 1e-4)
    assert plain.status is None
    wide = Acceptance(np.zeros_like(z), np.full_like(z, np.nan), np.zeros(z.shape, bool), (-1e9, 1e9))
    screened = filter_pass(z, r, 1e-6, 0.0, 1e-4, acceptance=wide)
    np.testing.assert_array_equal(screened.err_post, plain.err_post)
    np.testing.assert_array_equal(screened.p_post, plain.p_post)
    assert (screened.status == USED).all()


def gated_filterpy(z, r, q, p0, gate, patience):
    """An independent gated filter: filterpy's KalmanFilter, the rule written out."""
    kf = KalmanFilter(dim_x=1, dim_z=1)
    kf.x, kf.P, kf.F, kf.H, kf.Q = np.zeros((1, 1)), np.array([[p0]]), np.eye(1), np.eye(1), np.array([[q]])
    run, last, err = 0, math.nan, np.empty(z.size)
    for k in range(z.size):
        nu = z[k] - kf.x[0, 0]
        if nu * nu <= gate * (kf.P[0, 0] + r[k]):
            kf.update(z[k], R=r[k])
            run = 0
        elif run + 1 >= patience and abs(z[k] - last) <= math.sqrt(gate * 2 * r[k]):
            kf.P = np.array([[nu * nu]])  # re-acquire: this reading agrees with the last rejected one
            kf.update(z[k], R=r[k])
            run = 0
        else:
            run = min(run + 1, patience - 1) if patience > 0 else run + 1
            last = z[k]
        err[k] = kf.x[0, 0]
        kf.predict()
    return err


@pytest.mark.parametrize("compiled", [True, False])
def test_the_gate_equals_filterpy_with_the_rule_written_out(compiled):
    rng = np.random.default_rng(5)
    n = 3000
    truth = np.cumsum(rng.normal(0, 1e-3, n))
    r = rng.choice([1e-5, 1e-4], n)
    z = truth + rng.normal(0, np.sqrt(r))
    spikes = rng.random(n) < 0.03
    z[spikes] += rng.choice([-1, 1], spikes.sum()) * rng.uniform(0.05, 0.5, spikes.sum())
    result = filter_pass(z, r, 1e-6, 0.0, 1e-4, gate=9.0, patience=4, compiled=compiled)
    np.testing.assert_allclose(result.err_post, gated_filterpy(z, r, 1e-6, 1e-4, 9.0, 4), rtol=0, atol=1e-12)
    assert (result.status == GATED).sum() >= 0.8 * spikes.sum()
    # the spikes are what the gate removes: the gated error is smaller than the ungated one
    plain = filter_pass(z, r, 1e-6, 0.0, 1e-4, compiled=compiled)
    assert np.sqrt(np.mean((result.err_post - truth) ** 2)) < 0.5 * np.sqrt(np.mean((plain.err_post - truth) ** 2))


def test_a_filter_locked_out_by_its_gate_recovers():
    """Start 0.5 m wrong with a confident prior: every reading is an 'outlier'. Without
    re-acquisition the gate never lets one in; with it the filter recovers in a few steps."""
    rng = np.random.default_rng(8)
    n = 500
    truth = np.full(n, 0.5)
    z = truth + rng.normal(0, 0.01, n)
    locked = filter_pass(z, 1e-4, 1e-8, 0.0, 1e-6, gate=9.0, patience=0)
    recovered = filter_pass(z, 1e-4, 1e-8, 0.0, 1e-6, gate=9.0)
    assert np.all(np.abs(locked.err_post - 0.5) > 0.45)
    late = slice(50, None)
    assert np.sqrt(np.mean((recovered.err_post[late] - 0.5) ** 2)) < 0.01
    nees = (recovered.err_post[late] - 0.5) ** 2 / recovered.p_post[late]
    assert nees.mean() < 3.0  # the recovered filter's sigma covers its error


def test_foldback_distance_inverts_the_near_branch_to_its_farthest_preimage(sensor):
    near_d = np.append(sensor.foldback_distance_m, sensor.distance_span_m[0])
    d = np.linspace(near_d[0], near_d[-1], 200)
    v = sensor.voltage(d)
    found = foldback_distance(v, sensor)
    np.testing.assert_allclose(sensor.voltage(found), v, atol=1e-9)
    assert np.all(found >= d - 1e-9)  # the farthest pre-image below the branch


def test_readings_beyond_the_far_end_are_extrapolated_on_the_forward_model(sensor, table):
    l_max = sensor.distance_span_m[1]
    d = np.array([l_max + 0.01, l_max + 0.1, 1.5 * l_max])
    readings = branch_readings(sensor.voltage(d), sensor, table)
    np.testing.assert_allclose(readings.observations.distance_m, d, rtol=1e-9)
    assert readings.observations.used.all()
    assert not observe(sensor.voltage(d), sensor, table).used.any()


def at_rest_beyond_the_span(sensor, table, beyond_m=0.03, seconds=60.0, seed=0):
    """A target at rest ``beyond_m`` past the far end of the table's span, sampled at 100 Hz."""
    far = branch_readings(np.array([1.0]), sensor, table).span_m[1]
    n = int(seconds / 0.01)
    odo_rng, ir_rng = noise_generators(seed, 0)
    x = np.full(n, far + beyond_m)
    v = odometry_velocity(np.zeros(n), odo_rng.standard_normal(n), OdometryParams())
    voltage = ir_reading(x, ir_rng.standard_normal(n), sensor, table)
    return Log(np.arange(n) * 0.01, v, voltage, x, ir_distance_variance(x, sensor, table))


def test_a_target_at_rest_beyond_the_span_is_no_worse_than_dead_reckoning(sensor, table):
    """The issue's point 4: acceptance by the reading keeps only the readings whose noise
    pulls them inside the span and drifts; acceptance by prediction does not."""
    log = at_rest_beyond_the_span(sensor, table)
    obs = observe(log.voltage_v, sensor, table)
    model = BinnedR.from_table(sensor, table)
    q = 4e-8
    x0 = float(log.x_ref_m[0])
    by_reading = estimate(log, obs, model, q, x0, 1e-4)
    by_prediction = estimate(log, obs, model, q, x0, 1e-4, gate=9.0, branch=branch_readings(log.voltage_v, sensor, table))
    dr_error = np.abs(by_prediction.x_dr_m[-1] - x0)
    err_reading = abs(by_reading.x_hat_m[-1] - x0)
    err_prediction = abs(by_prediction.x_hat_m[-1] - x0)
    assert err_reading > 3 * by_reading.sigma_m[-1]  # the old rule: biased and over-confident
    assert err_prediction <= dr_error + 1e-12
    assert err_prediction < 3 * by_prediction.sigma_m[-1]
    assert (by_prediction.result.status == NOT_OBSERVABLE).mean() > 0.9


def test_the_robust_start_ignores_a_wild_first_reading(sensor, table, rig):
    from ikf.core.scenarios import PaperScenario
    from ikf.models.rig import simulate

    sim = simulate(PaperScenario(), rig, seed=2)
    voltage = sim.voltage_v.copy()
    voltage[0] = float(sensor.voltage(0.4))  # a first reading 65 cm off (a folded or spiked one)
    log = Log(sim.time_s, sim.v_odo_mps, voltage, sim.x_ref_m)
    obs = observe(voltage, sensor, table)
    start = robust_start(log, obs, BinnedR.from_table(sensor, table).r_sequence(obs))
    assert abs(float(start.x0_m) - sim.x_ref_m[0]) < 0.02
    assert abs(obs.distance_m[0] - sim.x_ref_m[0]) > 0.5
    assert start.agreeing > 0.9 and float(start.p0_m2) > 0


def test_a_start_on_disagreeing_readings_warns(sensor, table):
    rng = np.random.default_rng(0)
    n = 400
    distance = rng.choice([0.4, 0.7, 0.9], n)  # three targets in turn: no start agrees with most readings
    log = Log(np.arange(n) * 0.01, np.zeros(n), sensor.voltage(distance) + rng.normal(0, 0.005, n))
    obs = observe(log.voltage_v, sensor, table)
    start = robust_start(log, obs, BinnedR.from_table(sensor, table).r_sequence(obs))
    assert any("only" in w and "agree" in w for w in start.warnings)


def test_a_velocity_that_points_the_wrong_way_is_named(sensor, table, rig):
    from ikf.core.scenarios import PaperScenario
    from ikf.models.rig import simulate

    sim = simulate(PaperScenario(), rig, seed=1)
    obs = observe(sim.voltage_v, sensor, table)
    assert direction_warning(sim, obs) is None
    flipped = Log(sim.time_s, -sim.v_odo_mps, sim.voltage_v, sim.x_ref_m)
    assert "wrong way" in direction_warning(flipped, obs)


def test_speed_dependent_q():
    np.testing.assert_allclose(process_noise(np.array([0.0, 0.002]), 1e-8, 3.0), [1e-8, 1e-8 + 3.0 * 4e-6])


@pytest.fixture(scope="module")
def robot_study(rig):
    return run_study(StudyConfig(rig, scenario=RobotScenario(), runs=12, seed=4))


def test_robot_scenario_visits_the_foldback_region_with_a_commanded_velocity(sensor, table):
    sc = RobotScenario()
    log = simulate_robot(sc, sensor, table, seed=0, runs=3)
    assert (log.x_ref_m < sensor.distance_span_m[0]).mean() > 0.05
    # the robot moves less than it is told: 0.8-0.9 of the commanded travel
    told = np.sum(np.abs(log.v_odo_mps[:, 0])) * sc.dt_s
    moved = np.sum(np.abs(np.diff(log.x_ref_m, axis=0)), axis=0)
    assert np.all((moved > 0.78 * told) & (moved < 0.92 * told))
    assert np.isnan(log.voltage_v).any()
    step = sc.adc_step_v
    finite = log.voltage_v[np.isfinite(log.voltage_v)]
    np.testing.assert_allclose(finite / step, np.round(finite / step), atol=1e-6)


def test_on_the_robot_scenario_every_filter_beats_dead_reckoning(robot_study):
    for name in ("conventional", "proposed", "oracle"):
        assert robot_study.paired_difference("rmse_m", name, "dead_reckoning").high < 0, name
    counts = robot_study.filters["proposed"].counts
    assert counts["rejected_by_gate"] > 0 and counts["not_observable_by_prediction"] > 0
    assert 0.5 < counts["mean_nis"] < 2.0


def test_replay_of_a_robot_log_with_only_columns_is_better_than_dead_reckoning(sensor, table):
    log = simulate_robot(RobotScenario(), sensor, table, seed=9, runs=1).run(0)
    result = replay(Log(log.time_s, log.v_odo_mps, log.voltage_v, log.x_ref_m), sensor, table,
                    x0_m=float(log.x_ref_m[0]))
    dr = result.filters["dead_reckoning"].interval("rmse_m").mean
    for name in ("conventional", "proposed"):
        assert result.filters[name].interval("rmse_m").mean < 0.5 * dr, name


def test_the_inverted_reading_is_debiased_for_the_curves_convexity(sensor, table):
    """Brute force: the mean of many noisy voltages inverted through the curve is biased
    (the curve is convex); the second-order correction removes most of it."""
    from ikf.core.noise import inversion_bias

    from ikf.estimation.tuning import scaled_table

    rng = np.random.default_rng(0)
    noisy = scaled_table(table, 16.0)
    for d in (0.5, 0.7):  # inside the span, where no reading falls off the branch
        clean = float(sensor.voltage(d))
        v = clean + float(noisy.nearest_std(clean)) * rng.standard_normal(400_000)
        raw_bias = np.mean(sensor.distance(v)) - d
        corrected = np.mean(branch_readings(v, sensor, noisy).observations.distance_m) - d
        assert abs(raw_bias) > 0.0015  # millimetres at four times the table's noise
        assert abs(corrected) < 0.25 * abs(raw_bias)
        # second order: the right size (higher orders matter at this noise)
        assert float(inversion_bias(np.array([clean]), sensor, noisy)[0]) == pytest.approx(raw_bias, rel=0.4)


def test_a_bins_r_is_the_mean_local_variance_over_its_distance_span():
    from ikf.core.noise import bin_distance_edges, bin_r
    from ikf.models.defaults import default_noise_table, default_sensor

    sensor, table = default_sensor(), default_noise_table()
    edges = bin_distance_edges(sensor, table)
    brute = []
    for j in range(table.n_bins):  # brute force: the midpoint rule on 200,000 points
        lo, hi = sorted(edges[j:j + 2])
        mid = lo + (hi - lo) * (np.arange(200_000) + 0.5) / 200_000
        brute.append(np.mean((table.std_v[j] / sensor.slope(mid)) ** 2))
    np.testing.assert_allclose(bin_r(sensor, table), brute, rtol=5e-3)  # 8-point Gauss-Legendre


def test_a_bin_holding_a_flat_curve_peak_is_not_trusted_as_steep():
    from ikf.core.noise import bin_r
    from ikf.core.noise_table import NoiseTable
    from ikf.models.sweeps import sweep_models

    curve = sweep_models()["GP2Y0A710K0F"].curve  # datasheet: flat 3.075 V from 0.5 to 0.6 m, then falling
    v_far, v_near = curve.voltage_span_v
    edges = np.linspace(v_far, v_near, 6)
    table = NoiseTable(edges, 0.5 * (edges[:-1] + edges[1:]), np.full(5, 0.12), np.full(5, 100))
    at_mean = (0.12 / np.abs(curve.slope(curve.distance(table.mean_v)))) ** 2
    r = bin_r(curve, table)
    assert r[-1] > 3 * at_mean[-1]  # the nearest bin reaches into the flat top


@pytest.fixture(scope="module")
def tuned_robot_study(rig):
    # As a user would: the scale-error model, tuned on the first runs' own readings (no truth).
    return run_study(StudyConfig(rig, scenario=RobotScenario(), runs=60, seed=0, tune=True, error_model="scale"))


def test_tuned_proposed_beats_every_baseline_on_the_robot_scenario_and_the_gate_earns_it(tuned_robot_study):
    study = tuned_robot_study
    assert study.config.update == "voltage"  # the default, with a drift state too
    for rival in ("best_constant", "conventional", "dead_reckoning"):
        assert study.paired_difference("rmse_m", "proposed", rival).high < 0, rival
    ratio = study.filters["proposed"].interval("rmse_m").mean / study.filters["oracle"].interval("rmse_m").mean
    assert ratio < 1.10, ratio
    # without the gate the proposed filter does not beat the best constant R: the gate's value
    assert study.paired_difference("rmse_m", "proposed_no_gate", "best_constant").low > 0
    assert study.paired_difference("rmse_m", "proposed", "proposed_no_gate").high < 0
