"""Several sensors in one filter: the fused pass against a stacked Kalman filter, the course study, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from ikf.core.errors import InputValueError, LogError, ModelError
from ikf.estimation import fusion
from ikf.estimation.filtering import Acceptance, Channel, filter_pass, fusion_pass


def stacked_kalman(z, r, q, err0, p0):
    """Brute force: all readings of a step stacked into one vector update (matrix inverse), then predict."""
    n_steps, n_sensors = z.shape
    err, p = err0, p0
    post = np.empty((n_steps, 2))
    for k in range(n_steps):
        seen = np.isfinite(z[k])
        if seen.any():
            h = np.ones((seen.sum(), 1))
            s = h @ h.T * p + np.diag(r[k, seen])
            gain = p * h.T @ np.linalg.inv(s)
            err = err + (gain @ (z[k, seen] - err)).item()
            p = (p - gain @ h * p).item()
        post[k] = err, p
        p += q
    return post


def test_sequential_updates_equal_the_stacked_update():
    rng = np.random.default_rng(11)
    n, sensors = 400, 3
    z = rng.normal(0.0, 0.05, (n, sensors))
    z[rng.random((n, sensors)) < 0.3] = np.nan
    r = rng.uniform(1e-4, 5e-3, (n, sensors))
    fused = fusion_pass([Channel(z[:, s], r[:, s]) for s in range(sensors)], 2e-5, 0.01, 1e-3)
    brute = stacked_kalman(z, r, 2e-5, 0.01, 1e-3)
    np.testing.assert_allclose(fused.err_post, brute[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fused.p_post, brute[:, 1], rtol=1e-10)
    assert fused.observed.sum() == np.isfinite(z).sum()


def test_one_sensor_fused_pass_is_the_filter_pass_and_compiled_equals_python():
    rng = np.random.default_rng(5)
    n, runs = 600, 3
    z = rng.normal(0, 0.05, (n, runs))
    z[rng.random((n, runs)) < 0.1] = np.nan
    x_dr = 0.8 + np.cumsum(rng.normal(0, 0.01, (n, runs)), axis=0)
    near = np.where(rng.random((n, runs)) < 0.2, rng.normal(0, 0.3, (n, runs)), np.nan)
    accept = Acceptance(x_dr, near, ~np.isfinite(z), (0.3, 1.2))
    rule = (x_dr, np.array([0.2, 0.5, 0.9, 1.4]), np.array([1e-4, 1e-3, 5e-3]))
    one = filter_pass(z, 3e-3, 1e-5, r_by_prediction=rule, acceptance=accept, gate=4.0)
    fused = fusion_pass([Channel(z, np.full((n, runs), 3e-3), rule, accept, 4.0)], 1e-5)
    np.testing.assert_array_equal(one.err_post, fused.err_post)
    np.testing.assert_array_equal(one.status, fused.status[:, 0])
    # Two sensors with screening: the compiled loop and the plain-Python loop agree exactly.
    other = Channel(z[::-1].copy(), np.full((n, runs), 1e-3), None, accept, 9.0)
    channels = [Channel(z, np.full((n, runs), 3e-3), rule, accept, 4.0), other]
    compiled, plain = fusion_pass(channels, 1e-5), fusion_pass(channels, 1e-5, compiled=False)
    for a, b in zip(compiled, plain):
        np.testing.assert_array_equal(a, b)


def test_fused_pass_names_the_sensor_at_fault():
    good = Channel(np.zeros(5), np.full(5, 1e-3))
    with pytest.raises(ModelError, match="sensor 1: R must be > 0"):
        fusion_pass([good, Channel(np.zeros(5), np.full(5, -1.0))], 1e-5)
    with pytest.raises(ModelError, match="at least one sensor"):
        fusion_pass([], 1e-5)
    with pytest.raises(InputValueError, match="'a' repeats"):
        fusion.check_channels([fusion.SensorChannel("a", None, None), fusion.SensorChannel("a", None, None)])


@pytest.fixture(scope="module")
def course():
    from ikf import api

    return api.simulate_fused(runs=6, seed=3)


def test_fused_proposed_beats_every_sensor_alone_and_dead_reckoning(course):
    for other in ("alone:ir_short", "alone:ir_mid", "alone:ir_far", "alone:sonar", "dead_reckoning"):
        low, high = course.paired_difference("rmse_m", "proposed", other)[1:]
        assert high < 0, (other, low, high)
    # Within 10 % of the oracle (here the oracle knows the true curve's noise, not the calibrated one's).
    assert course.filters["proposed"].interval("rmse_m").mean <= 1.1 * course.filters["oracle"].interval("rmse_m").mean


def test_contributions_add_up_and_follow_each_sensors_range(course):
    spans = course.estimates["proposed"].contributions()["spans"]
    for span in spans:
        shares = [s["information_share"] for s in span["sensors"].values()]
        assert sum(shares) == pytest.approx(1.0) or sum(shares) == 0.0
    far = [s for s in spans if s["from_m"] >= 1.6]
    assert far and all(s["sensors"]["ir_short"]["used"] == 0 for s in far)  # its branch ends at 0.8 m
    json.dumps(course.to_json(), allow_nan=False)


def test_modelling_the_lag_beats_ignoring_it():
    sensor_set = (("sonar", "ultrasonic", 0.4),)
    channels = fusion.calibrated_channels(sensor_set, seed=1)
    log = fusion.simulate_course(sensor_set, seed=1, runs=4)
    from ikf.estimation.study import speed_q

    q = speed_q(log.v_odo_mps, log.time_s)
    rmse = {}
    for lag in (0.0, 0.4):
        est = fusion.fused_estimate(log, [channels[0]._replace(lag_s=lag)], fusion.fused_models(channels, "proposed"),
                                    q, log.x_ref_m[0], 1e-4)
        rmse[lag] = np.sqrt(np.mean((est.x_hat_m - log.x_ref_m) ** 2, axis=0))
    assert (rmse[0.4] < rmse[0.0]).all(), rmse


def _write_course_csv(path, log, run=0):
    names = log.names
    with open(path, "w") as f:
        f.write("t,v,truth," + ",".join(names) + "\n")
        for k in range(log.n_steps):
            cells = [f"{log.readings[n][k, run]:.4f}" if np.isfinite(log.readings[n][k, run]) else "" for n in names]
            f.write(f"{log.time_s[k]:.4f},{log.v_odo_mps[k, run]:.5f},{log.x_ref_m[k, run]:.5f}," + ",".join(cells) + "\n")


def ikf(*args, cwd):
    return subprocess.run([sys.executable, "-m", "ikf", *map(str, args)], capture_output=True, text=True, cwd=cwd)


def test_cli_run_fuses_sensors_from_a_csv(tmp_path):
    from ikf.io import model_to_json

    sensor_set = (("near", "GP2Y0A02YK0F", 0.0), ("sonar", "ultrasonic", 0.3))
    channels = fusion.calibrated_channels(sensor_set, seed=2)
    for c in channels:
        (tmp_path / f"{c.name}.json").write_text(model_to_json(c.sensor, c.table))
    log = fusion.simulate_course(sensor_set, seed=2, runs=1)
    _write_course_csv(tmp_path / "log.csv", log)
    start = float(log.x_ref_m[0, 0])
    done = ikf("run", "log.csv", "--time", "t", "--velocity", "v", "--truth", "truth", "--x0", start,
               "--sensor", "near=near:near.json", "--sensor", "sonar=sonar:sonar.json", "--lag", "sonar=0.3",
               "--json", "-o", "est.csv", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert set(out["sensors"]) == {"near", "sonar"} and out["sensors"]["sonar"]["lag_s"] == 0.3
    filters = out["filters"]
    assert filters["proposed"]["rmse_m"] < filters["dead_reckoning"]["rmse_m"]
    assert filters["proposed"]["rmse_m"] < filters["alone:near"]["rmse_m"]
    # The same through the API, from the same file: the CLI is a thin layer.
    from ikf import api

    again = api.replay_fused(tmp_path / "log.csv", [api.FusedSensor("near", "near", tmp_path / "near.json"),
                                                   api.FusedSensor("sonar", "sonar", tmp_path / "sonar.json", 0.3)],
                             time="t", velocity="v", truth="truth", x0_m=start)
    assert again.filters["proposed"].metrics.rmse_m == pytest.approx(filters["proposed"]["rmse_m"], rel=1e-12)
    header = (tmp_path / "est.csv").read_text().splitlines()[0]
    assert "sonar_status" in header and "x_hat_proposed_m" in header
    # A truth in centimetres is refused, not scored 100 times too large.
    rows = [line.split(",") for line in (tmp_path / "log.csv").read_text().splitlines()]
    for row in rows[1:]:
        row[2] = f"{100 * float(row[2]):.3f}"
    (tmp_path / "cm.csv").write_text("\n".join(",".join(row) for row in rows) + "\n")
    with pytest.raises(LogError, match=r"distance values up to [\d.]+ look like centimetres or millimetres"):
        api.replay_fused(tmp_path / "cm.csv", [api.FusedSensor("near", "near", tmp_path / "near.json")],
                         time="t", velocity="v", truth="truth", x0_m=start)


@pytest.mark.parametrize("extra, message", [
    (["--sensor", "near=near:near.json", "--lag", "sonr=0.3"], "--lag names no sensor: 'sonr'"),
    (["--sensor", "near=nosuch:near.json"], "no column 'nosuch'"),
    (["--sensor", "near=near:near.json", "--voltage", "near"], "--sensor replaces --voltage"),
    (["--sensor", "near"], "expected NAME=..."),
    (["--sensor", "near=near.json:near"], "the column first, then the model: near=near:near.json?"),
    (["--lag", "near=-1", "--sensor", "near=near:near.json"], "lag must be a finite number"),
    ([], "give the sensor's column with --voltage COL"),
])
def test_cli_run_sensor_mistakes_are_one_line_errors(tmp_path, extra, message):
    from ikf.io import model_to_json

    c = fusion.calibrated_channels((("near", "GP2Y0A02YK0F", 0.0),), seed=2)[0]
    (tmp_path / "near.json").write_text(model_to_json(c.sensor, c.table))
    (tmp_path / "log.csv").write_text("t,v,near\n0,0,1.2\n0.1,0,\n0.2,0,1.3\n")
    done = ikf("run", "log.csv", "--time", "t", "--velocity", "v", *extra, cwd=tmp_path)
    assert done.returncode == 2
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr


def test_the_two_state_pass_equals_filterpy_and_finds_the_scale_error():
    from filterpy.kalman import KalmanFilter

    from ikf.estimation.filtering import Drift

    rng = np.random.default_rng(2)
    n, dt = 2000, 0.05
    g = 0.25 * np.sin(np.arange(n) / 50) * dt  # commanded travel per step
    z = np.cumsum(0.15 * g) + rng.normal(0, 0.02, n)  # the robot travels 85 % of the command
    z[rng.random(n) < 0.2] = np.nan
    r = np.full(n, 4e-4)
    kf = KalmanFilter(2, 1)
    kf.x, kf.P, kf.H = np.zeros((2, 1)), np.diag([1e-3, 0.04]), np.array([[1.0, 0.0]])
    brute = np.empty((n, 2))
    for k in range(n):
        if np.isfinite(z[k]):
            kf.update(z[k], R=r[k])
        brute[k] = kf.x[:, 0]
        kf.F, kf.Q = np.array([[1.0, g[k]], [0.0, 1.0]]), np.diag([1e-6, 1e-8])
        kf.predict()
    for compiled in (True, False):
        result = filter_pass(z, r, 1e-6, 0.0, 1e-3, drift=Drift(g, 1e-8, 0.0, 0.04), compiled=compiled)
        np.testing.assert_allclose(result.err_post, brute[:, 0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(result.drift.drift_post, brute[:, 1], rtol=0, atol=1e-12)
    assert result.drift.drift_post[-1] == pytest.approx(0.15, abs=0.02)
    assert np.nanmean(result.nis) == pytest.approx(1.0, abs=0.15)  # the priors' innovations, not the posteriors'


def test_cli_tune_finds_a_lag_and_run_tuned_uses_it(tmp_path):
    from ikf.io import model_to_json

    sensor_set = (("near", "GP2Y0A02YK0F", 0.0), ("sonar", "ultrasonic", 0.4))
    for c in fusion.calibrated_channels(sensor_set, seed=4):
        (tmp_path / f"{c.name}.json").write_text(model_to_json(c.sensor, c.table))
    log = fusion.simulate_course(sensor_set, seed=4, runs=1)
    _write_course_csv(tmp_path / "log.csv", log)
    common = ["log.csv", "--time", "t", "--velocity", "v", "--x0", float(log.x_ref_m[0, 0]),
              "--sensor", "near=near:near.json", "--sensor", "sonar=sonar:sonar.json"]
    done = ikf("tune", *common, "-o", "fit.json", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    fit = json.loads((tmp_path / "fit.json").read_text())
    assert fit["lag_s"]["sonar"] == pytest.approx(0.4, abs=0.12) and fit["lag_s"]["near"] <= 0.12
    assert fit["drive_lag_s"] == pytest.approx(fusion.course_scenario().lag_s, abs=0.1)  # the drive's, 0.3 s
    rmse = {}
    for label, extra in (("default", []), ("tuned", ["--tuned", "fit.json"])):
        done = ikf("run", *common, "--truth", "truth", "--json", *extra, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
        rmse[label] = json.loads(done.stdout)["filters"]["proposed"]["rmse_m"]
    assert rmse["tuned"] < 0.8 * rmse["default"], rmse  # the sonar's lag, found from the log alone
    assert fit["error_model"] == "random-walk"
    # The fit's error model is the run's; another --model is refused, as with one sensor.
    done = ikf("run", *common, "--tuned", "fit.json", "--model", "scale", cwd=tmp_path)
    assert done.returncode == 2 and "fitted for the error model 'random-walk', not 'scale'" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr


def test_span_gains_equal_control_dlqe_with_the_stacked_sensors():
    import control

    channels = fusion.calibrated_channels((("near", "GP2Y0A02YK0F", 0.0), ("sonar", "ultrasonic", 0.0)), seed=2)
    q = 4e-8
    gains = fusion.span_gains(channels, q)
    both = [g for g in gains if len(g.r_m2) == 2]
    assert both and any(len(g.r_m2) == 1 for g in gains)
    for g in both:
        r = np.diag([g.r_m2["near"], g.r_m2["sonar"]])
        gain, p_prior, _ = control.dlqe(np.eye(1), np.eye(1), np.ones((2, 1)), q, r)
        # dlqe's L is the predictor gain A P- C^T (C P- C^T + R)^-1, which with A = 1 is the filter gain
        np.testing.assert_allclose([g.sensor_gain["near"], g.sensor_gain["sonar"]], np.ravel(gain), rtol=1e-9)
        assert g.p_prior_m2 == pytest.approx(float(p_prior[0, 0]), rel=1e-9)


def test_cli_gains_with_several_sensors(tmp_path):
    from ikf.io import model_to_json

    for c in fusion.calibrated_channels((("near", "GP2Y0A02YK0F", 0.0), ("sonar", "ultrasonic", 0.0)), seed=2):
        (tmp_path / f"{c.name}.json").write_text(model_to_json(c.sensor, c.table))
    done = ikf("gains", "--sensor", "near=near.json", "--sensor", "sonar=sonar.json", "--json", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["sensors"] == ["near", "sonar"] and out["spans"]
    for span in out["spans"]:
        assert sum(span["sensor_gain"].values()) == pytest.approx(span["gain"], rel=1e-9)
    bad = ikf("gains", "--sensor", "near=near.json", "--model", "drift", cwd=tmp_path)
    assert bad.returncode == 2 and "--sensor takes each sensor's model" in bad.stderr


def test_the_drive_lag_is_the_exact_first_order_step_response():
    from ikf.core.odometry import lagged_velocity

    t = np.arange(0, 3, 0.05)
    v = np.where(t >= 0.5, 0.2, 0.0)
    y = lagged_velocity(t, v, 0.3)
    after = t >= 0.55  # the drive answers the command of the step before
    expected = 0.2 * (1 - np.exp(-(t[after] - 0.5) / 0.3))
    np.testing.assert_allclose(y[after], expected, rtol=1e-12, atol=1e-15)
    assert (y[t < 0.55] == 0).all()
    np.testing.assert_array_equal(lagged_velocity(t, v, 0.0), v)


@pytest.fixture(scope="module")
def tuned_course():
    """The course as a user runs it: `ikf tune` on the runs (no truth), every filter with the fit."""
    return fusion.course_study(seed=0, runs=8, tuned=True)


def test_tuned_fused_proposed_beats_every_baseline_within_ten_percent_of_the_oracle(tuned_course):
    # Issue 11's criterion, as a user would run it: the fused proposed filter beats each sensor
    # alone, the fused conventional filter and the best constant R per sensor (searched on the
    # truth, with the same fitted process model), paired over the same runs.
    result = tuned_course
    others = [name for name in result.filters if name not in ("proposed", "oracle")]
    assert {"conventional", "best_constant", "dead_reckoning"} <= set(others) and len(others) == 7
    for other in others:
        d = result.paired_difference("rmse_m", "proposed", other)
        assert d.high < 0, (other, d)
    rmse = {name: result.filters[name].interval("rmse_m").mean for name in ("proposed", "oracle")}
    assert rmse["proposed"] <= 1.10 * rmse["oracle"], rmse


def test_the_tuned_study_fits_without_the_truth_and_applies_one_fit_to_every_filter(tuned_course):
    from ikf.estimation.study import speed_q
    from ikf.estimation.tuning import tune_fused

    fit = tuned_course.tuned
    # The fit found the simulated lags (every lag started at 0): the drive's first-order lag of
    # 0.3 s (0.33 s as the exact discretisation the filters use) and the sonar's 0.3 s.
    assert fit.drive_lag_s == pytest.approx(0.33, abs=0.03)
    assert fit.lag_s["sonar"] == pytest.approx(0.3, abs=0.06)
    assert max(fit.lag_s[n] for n in ("ir_short", "ir_mid", "ir_far")) < 0.06
    # The same fit from the log with its truth and true noise removed: the tuner never reads them.
    log = fusion.simulate_course(seed=0, runs=2)
    blind = fusion.FusedLog(log.time_s, log.v_odo_mps, log.readings)
    channels = tuple(c._replace(lag_s=0.0) for c in fusion.calibrated_channels(seed=0))
    a = tune_fused(log, channels, log.x_ref_m[0], 1e-4, rounds=1, fit="lag")
    b = tune_fused(blind, channels, log.x_ref_m[0], 1e-4, rounds=1, fit="lag")
    assert a == b
    # Every filter of the study ran on the fitted process model (Q and lags alike).
    fitted = tuned_course.channels
    assert [c.lag_s for c in fitted] == [fit.lag_s[c.name] for c in fitted]
    lagged = tuned_course.log
    np.testing.assert_allclose(tuned_course.q_m2, float(np.median(speed_q(lagged.v_odo_mps, lagged.time_s, fit.q0_m2,
                                                                          fit.q1))))


def test_the_best_constant_search_filters_with_the_fused_filters_error_model():
    from ikf.estimation.study import drift_model, speed_q

    sensor_set = (("near", "GP2Y0A02YK0F", 0.0), ("sonar", "ultrasonic", 0.3))
    channels = fusion.calibrated_channels(sensor_set, seed=5)
    log = fusion.simulate_course(sensor_set, seed=5, runs=2)
    prepared = fusion.prepare(log, channels)
    q = speed_q(log.v_odo_mps, log.time_s, None, 0.1)
    drift = drift_model(log.sensor_log("near"), "scale")
    factors, rmse = fusion.best_constant_factors(log, channels, prepared, q, log.x_ref_m[0], 1e-4, 9.0, rounds=1,
                                                 drift=drift)
    models = fusion.fused_models(channels, "constant", factors=factors)
    with_drift = fusion.fused_estimate(log, channels, models, q, log.x_ref_m[0], 1e-4, prepared=prepared, drift=drift)
    plain = fusion.fused_estimate(log, channels, models, q, log.x_ref_m[0], 1e-4, prepared=prepared)
    score = lambda e: float(np.sqrt(np.mean((e.x_hat_m - log.x_ref_m) ** 2)))  # noqa: E731
    assert rmse == pytest.approx(score(with_drift), rel=1e-12)
    assert abs(score(plain) - rmse) > 1e-5  # the error model matters here: the search did use it


def test_cli_simulate_tune_fits_on_the_runs_and_says_so(tmp_path):
    done = ikf("simulate", "--sensor", "sonar=ultrasonic", "--lag", "sonar=0.3", "--seeds", "2", "--tune", "--json",
               cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    fit = out["tuned"]
    assert fit["kind"] == "fused" and 0 < fit["drive_lag_s"] <= 0.8  # a sonar alone confounds its lag with the drive's
    assert out["sensors"]["sonar"]["lag_s"] == fit["lag_s"]["sonar"]  # the fitted lag, not the given one
    text = ikf("simulate", "--sensor", "sonar=ultrasonic", "--seeds", "2", "--tune", cwd=tmp_path)
    assert text.returncode == 0 and "fitted on the runs" in text.stdout, text.stderr
