import numpy as np
import pytest

from ikf.estimation.filtering import filter_pass

from ikf.core.kalman import step_r
from ikf.core.noise import BinnedR, ConstantR, bin_r, observe, pooled_r
from ikf.estimation.study import StudyConfig, estimate, run_study
from ikf.core.errors import LogError, ModelError
from ikf.models.log import Log
from ikf.models.rig import simulate


@pytest.fixture(scope="module")
def study(rig):
    return run_study(StudyConfig(rig, runs=200, seed=1))


def test_proposed_beats_conventional_and_oracle_is_no_worse(study):
    for metric in ("mean_abs_error_m", "rmse_m"):
        assert study.paired_difference(metric, "proposed", "conventional").high < 0
        assert study.paired_difference(metric, "oracle", "conventional").high < 0
        # The oracle knows the true R of every reading. It is not strictly optimal here
        # (the random-walk Q and the linearised R are approximations), but the proposed
        # filter must not beat it by more than a hair.
        assert study.paired_difference(metric, "proposed", "oracle").low > -1e-4
    # ...and the proposed filter also beats the best constant R searched on the same runs.
    assert study.paired_difference("rmse_m", "proposed", "best_constant").high < 0


def test_the_papers_literal_bin_rule_is_biased_towards_the_sensor(study):
    # Choosing R by the reading's own bin trusts readings whose noise raised the voltage.
    literal = study.filters["proposed_by_reading"].metrics.mean_error_m
    predicted = study.filters["proposed"].metrics.mean_error_m
    assert study.paired_difference("mean_error_m", "proposed_by_reading", "proposed").high < 0
    assert np.mean(literal) < np.mean(predicted)


def test_best_constant_is_the_minimum_of_its_search(study):
    grid_r, grid_rmse = study.best_constant_search
    best_rmse = np.sqrt(np.mean((study.estimates["best_constant"].x_hat_m - study.log.x_ref_m) ** 2))
    assert best_rmse <= grid_rmse.min() + 1e-12
    assert grid_r.min() < study.best_constant.r_m2 < grid_r.max()


def test_json_has_the_names_scripts_rely_on(study):
    out = study.to_json()
    for name in ("conventional", "proposed", "oracle"):
        for metric in ("mean_error_m", "mean_abs_error_m", "rmse_m", "max_abs_error_m", "missed_fraction"):
            assert np.isfinite(out["filters"][name][metric])
    assert out["best_constant"]["r_m2"] == study.best_constant.r_m2
    assert out["runs"] == 200 and out["seed"] == 1


def test_pooled_r_matches_brute_force_inversion_of_calibration_samples(sensor, table):
    # The pooled variance of distance errors over equal-count voltage bins, by brute force.
    rng = np.random.default_rng(8)
    errors = []
    for b in range(table.n_bins):
        clean = rng.uniform(table.edges_v[b], table.edges_v[b + 1], 30_000)
        noisy = clean + table.std_v[b] * rng.standard_normal(clean.size)
        errors.append(sensor.distance(noisy) - sensor.distance(clean))
    assert np.nanmean(np.concatenate(errors) ** 2) == pytest.approx(pooled_r(sensor, table), rel=0.06)


def test_prediction_rule_picks_the_bin_of_the_predicted_position(sensor, table):
    model = BinnedR.from_table(sensor, table)
    edges, r_by_distance = model.prediction_rule
    np.testing.assert_allclose(sensor.voltage(edges[::-1]), table.edges_v, atol=1e-12)
    for b in range(table.n_bins):
        inside = sensor.distance(table.mean_v[b])
        assert step_r(0.0, 1.0, inside, edges, r_by_distance) == bin_r(sensor, table)[b]
    assert step_r(0.0, 1.0, 5.0, edges, r_by_distance) == bin_r(sensor, table)[0]  # far beyond: lowest bin
    assert step_r(0.0, 1.0, 0.05, edges, r_by_distance) == bin_r(sensor, table)[-1]
    assert np.isnan(step_r(0.0, np.nan, 0.5, edges, r_by_distance))  # a missed reading stays missed
    assert step_r(0.0, 7.0, 0.5, edges, np.zeros(0)) == 7.0  # no rule: the given R


def test_prediction_rule_pass_equals_a_brute_force_loop(rig, sensor, table):
    from ikf.core.scenarios import PaperScenario

    log = simulate(PaperScenario(), rig, seed=4)
    obs = observe(log.voltage_v, sensor, table)
    model = BinnedR.from_table(sensor, table)
    est = estimate(log, obs, model, 4e-8, 1.05, 1e-4)
    edges, r_by_distance = model.prediction_rule
    err, p = 0.0, 1e-4
    z = est.x_dr_m - obs.distance_m
    for k in range(log.n_steps):
        if obs.used[k]:
            r = step_r(err, 1.0, est.x_dr_m[k], edges, r_by_distance)
            gain = p / (p + r)
            err, p = err + gain * (z[k] - err), (1 - gain) * p
            assert est.result.r[k] == r
        assert est.result.err_post[k] == pytest.approx(err, abs=1e-15)
        p += 4e-8
    python = filter_pass(z, model.r_sequence(obs), 4e-8, 0.0, 1e-4,
                         r_by_prediction=(est.x_dr_m, edges, r_by_distance), compiled=False)
    np.testing.assert_array_equal(python.err_post, est.result.err_post)


def test_starting_from_the_first_reading_does_not_count_it_twice(rig):
    # Dead reckoning anchored on the first usable reading: the prior is that reading's R,
    # so the normalised squared error at the start must average 1 for the oracle (true R).
    # Counting it twice halves P there and doubles this mean (it was 2.0 before the fix).
    study = run_study(StudyConfig(rig, runs=600, seed=2, initial_std_m=None), chunk_runs=600)  # one chunk: no re-simulation
    for name in ("oracle", "proposed"):
        est = study.estimates[name]
        anchor = np.argmax(est.observations.used, axis=0)
        runs = np.arange(anchor.size)
        error = (est.x_hat_m - study.log.x_ref_m)[anchor, runs]
        nees = error ** 2 / est.result.p_post[anchor, runs]
        assert not est.result.observed[anchor, runs].any()  # the start, not also a measurement
        # Sampling spread of the mean over 600 runs is +-0.06 (1 sigma); the linearised R
        # of a reading near the span's edge is itself off by up to ~10 %.
        assert 0.75 < nees.mean() < 1.3, (name, nees.mean())


def test_an_infinite_r_marks_a_missed_step_with_the_prediction_rule_too():
    z = np.array([0.01, 0.02, 0.0])
    edges, r_by_bin = np.array([0.2, 0.6, 1.2]), np.array([1e-5, 1e-3])
    rule = (np.full(3, 0.5), edges, r_by_bin)
    result = filter_pass(z, [1e-4, np.inf, 1e-4], 1e-6, 0.0, 1e-4, r_by_prediction=rule)
    np.testing.assert_array_equal(result.observed, [True, False, True])
    np.testing.assert_array_equal(result.r[[0, 2]], [1e-5, 1e-5])


def test_constant_noise_model_and_missed_readings(sensor, table):
    obs = observe(np.array([0.5, 1.0, np.nan, 2.6, 2.0, 0.3]), sensor, table)
    np.testing.assert_array_equal(obs.status, [4, 0, 3, 2, 0, 1])
    assert obs.missed_counts() == {"too far": 1, "fold-back": 1, "dropped sample": 1, "outside calibrated span": 1}
    r = ConstantR(1e-4).r_sequence(obs)
    np.testing.assert_array_equal(np.isnan(r), [True, False, True, True, False, True])
    with pytest.raises(ModelError, match="constant R must be > 0"):
        ConstantR(-1.0).r_sequence(obs)
    with pytest.raises(ModelError, match="'prediction' or 'reading'"):
        BinnedR.from_table(sensor, table, by="voltage")


def test_a_log_with_no_usable_reading_asks_for_x0(sensor, table):
    log = Log(np.arange(5.0), np.zeros(5), np.full(5, 0.1))
    with pytest.raises(LogError, match="no IR reading is usable.*give the start position x0"):
        estimate(log, observe(log.voltage_v, sensor, table), ConstantR(1e-4), 1e-8)


def test_table_that_does_not_match_the_sensor_is_refused(sensor, table):
    from ikf.core.noise_table import NoiseTable

    off = NoiseTable(edges_v=[2.6, 2.8, 3.0], mean_v=[2.7, 2.9], std_v=[0.01, 0.01], count=[10, 10])
    with pytest.raises(ModelError, match="does not match the sensor"):
        bin_r(sensor, off)
    # Means on the branch but the last edge beyond it: named, not an internal error.
    beyond = NoiseTable(edges_v=[0.6, 1.5, 2.7], mean_v=[1.0, 2.0], std_v=[0.02, 0.01], count=[10, 10])
    with pytest.raises(ModelError, match=r"bin edge 2 at 2\.700 V lies off the sensor curve's valid branch"):
        BinnedR.from_table(sensor, beyond)


def test_a_tuned_study_fits_on_its_first_runs_without_the_truth_and_runs_every_filter_with_the_fit(rig):
    from ikf.core.odometry import lagged_velocity
    from ikf.core.scenarios import RobotScenario
    from ikf.estimation.study import simulate_robot, speed_q
    from ikf.estimation.tuning import tune

    config = StudyConfig(rig, RobotScenario(), runs=2, seed=7, tune=True, error_model="scale")
    study = run_study(config)
    sample = simulate_robot(config.scenario, rig.sensor, rig.table, 7, 2)
    fit = tune(Log(sample.time_s, sample.v_odo_mps, sample.voltage_v), rig.sensor, rig.table,
               x0_m=config.scenario.start_m, error_model="scale")
    assert f"drive lag {fit.drive_lag_s:.3f} s" in study.q_source and "no truth" in study.q_source
    assert 0.1 < fit.drive_lag_s < 0.5  # the simulated drive's 0.3 s, seen through a noisy IR sensor
    # Every filter ran on the lagged command with the fitted Q and the drift state.
    np.testing.assert_allclose(study.log.v_odo_mps, lagged_velocity(sample.time_s, sample.v_odo_mps, fit.drive_lag_s))
    assert study.q_m2 == pytest.approx(float(np.median(speed_q(study.log.v_odo_mps, study.log.time_s, fit.q0_m2,
                                                                fit.q1))), rel=1e-12)
    for name in ("conventional", "proposed", "oracle", "best_constant"):
        assert study.estimates[name].result.drift is not None, name
    with pytest.raises(ModelError, match="error model must be one of"):
        run_study(config._replace(error_model="wobble"))
