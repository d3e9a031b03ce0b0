"""The update in the sensor's own units (``--update voltage``, issue 10) against independent oracles."""

import json

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from ikf.core.kalman import DEFAULT_UPDATE, GATED, USED, linearised_reading, update, update_voltage
from ikf.core.noise import BinnedR, ConstantR, inversion_bias, observe, reading_rule
from ikf.core.noise_table import NoiseTable
from ikf.core.scenarios import PaperScenario
from ikf.core.sensor import SensorCurve, branch_reading
from ikf.estimation.filtering import VoltageUpdate, filter_pass
from ikf.estimation.metrics import mean_interval
from ikf.estimation.study import StudyConfig, drift_model, estimate, replay, run_study
from ikf.estimation.tuning import scaled_table
from ikf.core.errors import ModelError
from ikf.models.log import Log
from ikf.models.rig import RigParams, simulate


def _predicted_bin(x_pred, edges):
    """Bin of a distance among increasing edges (nearest bin beyond the ends), by NumPy."""
    return int(np.clip(np.searchsorted(edges, x_pred, side="right") - 1, 0, edges.size - 2))


def test_branch_reading_is_the_curve_and_its_slope(sensor):
    curves = [sensor, SensorCurve.sharp(0.6, 0.01, 0.3, (0.2, 1.5)), SensorCurve.linear(1.01, 0.006, (0.12, 3.0))]
    for curve in curves:
        a = curve.branch_arrays()
        lo, hi = curve.distance_span_m
        for x in np.linspace(lo, hi, 157):
            h, slope = branch_reading(x, a.form, *a.params, a.u, a.v, a.d, a.sign, a.l_min, a.l_max)
            assert h == pytest.approx(float(curve.voltage(x)), rel=1e-14)
            assert slope == pytest.approx(float(curve.slope(x)), rel=1e-12)
        # beyond the branch: the end's tangent
        h_end, s_end = branch_reading(hi, a.form, *a.params, a.u, a.v, a.d, a.sign, a.l_min, a.l_max)
        h, slope = branch_reading(hi + 0.1, a.form, *a.params, a.u, a.v, a.d, a.sign, a.l_min, a.l_max)
        assert slope == s_end and h == pytest.approx(h_end + 0.1 * s_end, rel=1e-14)


def test_one_voltage_update_is_the_ekf_step_and_the_linearised_distance_update():
    err, p, v, h, slope, r_v = 0.004, 2e-5, 1.01, 1.0, -1.7, 4e-4
    post = update_voltage(err, p, v, h, slope, r_v)
    # filterpy's EKF on the error state, x = x_dr - e: dh/de = -h'
    ekf = ExtendedKalmanFilter(dim_x=1, dim_z=1)
    ekf.x, ekf.P, ekf.R = np.array([[err]]), np.array([[p]]), np.array([[r_v]])
    ekf.update(np.array([[v]]), lambda x: np.array([[-slope]]), lambda x: np.array([[h]]))
    assert post[0] == pytest.approx(ekf.x[0, 0], abs=1e-15)
    assert post[1] == pytest.approx(ekf.P[0, 0], rel=1e-12)
    # the same as the distance update with the linearised reading (what the screening sees)
    z_lin, r_lin = linearised_reading(err, v, h, slope, r_v)
    np.testing.assert_allclose(post, update(err, p, z_lin, r_lin), rtol=1e-12)
    nis_volts = (v - h) ** 2 / (slope ** 2 * p + r_v)
    assert post[3] ** 2 / post[4] == pytest.approx(nis_volts, rel=1e-12)
    assert np.isnan(linearised_reading(err, v, h, 0.0, r_v)[0])  # a flat curve says nothing


def _paper_log(rig, seed):
    log = simulate(PaperScenario(), rig, seed=seed)
    obs = observe(log.voltage_v, rig.sensor, rig.table)
    return log, obs


def test_voltage_pass_equals_a_brute_force_ekf(rig, sensor, table):
    log, obs = _paper_log(rig, 3)
    rule = reading_rule(sensor, table)
    est = estimate(log, obs, BinnedR.from_table(sensor, table), 4e-8, 1.05, 1e-4, voltage=rule)
    assert est.result.observed.sum() > 0.9 * log.n_steps
    ekf = ExtendedKalmanFilter(dim_x=1, dim_z=1)
    ekf.x, ekf.P, ekf.Q = np.array([[0.0]]), np.array([[1e-4]]), np.array([[4e-8]])
    x_dr = est.x_dr_m
    err_post = np.empty(log.n_steps)
    for k in range(log.n_steps):
        if obs.used[k]:
            x_pred = x_dr[k] - ekf.x[0, 0]
            ekf.R = np.array([[rule.var_by_bin[_predicted_bin(x_pred, rule.distance_edges_m)]]])
            ekf.update(np.array([[log.voltage_v[k]]]), lambda x: np.array([[-float(sensor.slope(x_pred))]]),
                       lambda x: np.array([[float(sensor.voltage(x_pred))]]))
        err_post[k] = ekf.x[0, 0]
        ekf.predict()
    np.testing.assert_allclose(est.result.err_post, err_post, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(est.result.observed, obs.used)
    # the compiled loop and plain Python agree to the bit
    python = filter_pass(x_dr - obs.distance_m, ConstantR(1.0).r_sequence(obs), 4e-8, 0.0, 1e-4,
                         r_by_prediction=(x_dr, rule.distance_edges_m, rule.var_by_bin),
                         voltage=VoltageUpdate(log.voltage_v, sensor), compiled=False)
    np.testing.assert_array_equal(python.err_post, est.result.err_post)
    np.testing.assert_array_equal(python.p_post, est.result.p_post)
    # what the pass reports is the distance form's: gain in (0, 1), innovation of the linearised reading
    used = est.result.observed
    assert np.all((est.result.gain[used] > 0) & (est.result.gain[used] < 1))
    np.testing.assert_allclose(est.result.innovation[used], (est.result.z - est.result.err_prior)[used])


def test_two_state_voltage_pass_equals_a_brute_force_ekf(rig, sensor, table):
    # The scale-error model in volts: state (e, d), e(k+1) = e(k) + v dt d(k), d a random walk;
    # the reading V = h(x_dr - e) + w, linearised at each prediction (H = [-h', 0]).
    log, obs = _paper_log(rig, 4)
    rule = reading_rule(sensor, table)
    drift = drift_model(log, "scale")
    est = estimate(log, obs, BinnedR.from_table(sensor, table), 4e-8, 1.05, 1e-4, voltage=rule, drift=drift)
    assert est.result.observed.sum() > 0.9 * log.n_steps
    g = np.asarray(drift.g, dtype=float)
    q_d = np.broadcast_to(drift.q_drift, g.shape)
    ekf = ExtendedKalmanFilter(dim_x=2, dim_z=1)
    ekf.x, ekf.P = np.zeros((2, 1)), np.diag([1e-4, drift.p_drift0])
    x_dr = est.x_dr_m
    err_post, drift_post = np.empty(log.n_steps), np.empty(log.n_steps)
    for k in range(log.n_steps):
        if obs.used[k]:
            x_pred = x_dr[k] - ekf.x[0, 0]
            ekf.R = np.array([[rule.var_by_bin[_predicted_bin(x_pred, rule.distance_edges_m)]]])
            ekf.update(np.array([[log.voltage_v[k]]]), lambda x: np.array([[-float(sensor.slope(x_pred)), 0.0]]),
                       lambda x: np.array([[float(sensor.voltage(x_pred))]]))
        err_post[k], drift_post[k] = ekf.x[:, 0]
        ekf.F = np.array([[1.0, g[k]], [0.0, 1.0]])
        ekf.Q = np.diag([4e-8, q_d[k]])
        ekf.predict()
    np.testing.assert_allclose(est.result.err_post, err_post, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.result.drift.drift_post, drift_post, rtol=1e-9, atol=1e-12)
    used = est.result.observed  # what the pass reports: the innovation of the linearised reading
    np.testing.assert_allclose(est.result.innovation[used], (est.result.z - est.result.err_prior)[used], atol=1e-15)
    np.testing.assert_array_equal(est.result.observed, obs.used)
    # the compiled loop and plain Python agree to the bit
    python = filter_pass(x_dr - obs.distance_m, ConstantR(1.0).r_sequence(obs), 4e-8, 0.0, 1e-4,
                         r_by_prediction=(x_dr, rule.distance_edges_m, rule.var_by_bin),
                         voltage=VoltageUpdate(log.voltage_v, sensor), drift=drift, compiled=False)
    np.testing.assert_array_equal(python.err_post, est.result.err_post)
    np.testing.assert_array_equal(python.p_post, est.result.p_post)


def test_the_gate_in_volts_rejects_by_the_nis_in_volts(rig, sensor, table):
    log, obs = _paper_log(rig, 5)
    voltage = log.voltage_v.copy()
    spikes = np.zeros(log.n_steps, dtype=bool)
    spikes[200::97] = True
    voltage[spikes] += 0.4  # far outside 3 sigma
    log = Log(log.time_s, log.v_odo_mps, voltage, log.x_ref_m, log.r_true_m2)
    obs = observe(voltage, sensor, table)
    rule = reading_rule(sensor, table)
    est = estimate(log, obs, BinnedR.from_table(sensor, table), 4e-8, 1.05, 1e-4, gate=9.0, patience=0,
                   voltage=rule)
    err, p = 0.0, 1e-4
    status = np.full(log.n_steps, -1)
    for k in range(log.n_steps):
        if obs.used[k]:
            x_pred = est.x_dr_m[k] - err
            h, slope = float(sensor.voltage(x_pred)), float(sensor.slope(x_pred))
            r_v = rule.var_by_bin[_predicted_bin(x_pred, rule.distance_edges_m)]
            s = slope ** 2 * p + r_v
            if (voltage[k] - h) ** 2 > 9.0 * s:
                status[k] = GATED
            else:
                status[k] = USED
                gain = -p * slope / s
                err, p = err + gain * (voltage[k] - h), p * r_v / s
        assert est.result.err_post[k] == pytest.approx(err, abs=1e-12)
        p += 4e-8
    used = obs.used
    np.testing.assert_array_equal(est.result.status[used], status[used])
    assert (status[spikes & used] == GATED).all() and (status == GATED).sum() < 2 * spikes.sum()


def _linear_ranger():
    curve = SensorCurve.linear(1.012, 0.006, (0.12, 3.0), unit="m")
    edges = curve.voltage(np.linspace(0.12, 3.0, 7))
    std = np.array([0.004, 0.005, 0.007, 0.01, 0.014, 0.02])
    return curve, NoiseTable(edges, 0.5 * (edges[1:] + edges[:-1]), std, np.full(6, 1000))


def test_a_linear_ranger_gives_the_same_estimate_in_both_forms():
    curve, table = _linear_ranger()
    rng = np.random.default_rng(11)
    n = 3000
    time = np.arange(n) * 0.02
    x = 1.5 + 1.2 * np.sin(time / 6.0)
    v = np.gradient(x, time) * 0.9
    reading = curve.voltage(x) + table.nearest_std(curve.voltage(x)) * rng.standard_normal(n)
    reading[rng.random(n) < 0.03] = np.nan
    log = Log(time, v, reading, x)
    a = replay(log, curve, table, x0_m=1.5, update="distance")
    b = replay(log, curve, table, x0_m=1.5, update="voltage")
    np.testing.assert_array_equal(a.estimates["proposed"].result.observed, b.estimates["proposed"].result.observed)
    np.testing.assert_allclose(b.estimates["proposed"].x_hat_m, a.estimates["proposed"].x_hat_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.estimates["proposed"].sigma_m, a.estimates["proposed"].sigma_m, rtol=1e-9)
    assert b.to_json()["update"] == "voltage" and a.to_json()["update"] == "distance"


def test_the_inverted_reading_is_biased_in_mean_not_in_median(sensor, table):
    # Closed form: E[L(V + n)] - L by Gauss-Legendre quadrature of the normal density over
    # +-6 sigma (the mass beyond is 2e-9). The figures: +0.16 cm at 0.9 m, +0.21 cm at 1.05 m.
    nodes, weights = np.polynomial.legendre.leggauss(400)
    n, w = 6.0 * nodes, 6.0 * weights * np.exp(-18.0 * nodes ** 2) / np.sqrt(2.0 * np.pi)
    rng = np.random.default_rng(2)
    for distance, claimed_cm in ((0.9, 0.16), (1.05, 0.21)):
        v = float(sensor.voltage(distance))
        sigma = float(table.nearest_std(v))
        bias = float(np.sum(w * sensor.distance(v + sigma * n)) / np.sum(w)) - distance
        assert round(100 * bias, 2) == claimed_cm
        assert float(inversion_bias(v, sensor, table)) == pytest.approx(bias, rel=0.1)  # its second-order form
        sample = sensor.distance(v + sigma * rng.standard_normal(200_000))
        spread = np.std(sample) / np.sqrt(sample.size)
        assert abs(np.mean(sample) - distance - bias) < 4 * spread
        # the median: L is monotone, so the median of L(V + n) is L(median(V + n)) = L(V)
        assert abs(np.median(sample) - distance) < 4 * 1.2533 * spread
        assert bias > 10 * spread


def _study(scenario, scale, update, runs):
    from ikf.core.scenarios import RobotScenario
    from ikf.models.defaults import default_noise_table, default_sensor

    rig = RigParams(default_sensor(), scaled_table(default_noise_table(), scale ** 2))
    return run_study(StudyConfig(rig, scenario=PaperScenario() if scenario == "paper" else RobotScenario(),
                                 runs=runs, seed=0, update=update))


@pytest.mark.parametrize("scenario, scale, runs", [("paper", 4, 100), ("robot", 2, 30)])
def test_the_default_update_wins_the_paired_monte_carlo_comparison(scenario, scale, runs):
    """What decides DEFAULT_UPDATE (the README states the full table): on the same runs,
    the default form's RMSE is lower than the other's, by a paired 95 % interval."""
    other = "distance" if DEFAULT_UPDATE == "voltage" else "voltage"
    chosen, rival = _study(scenario, scale, DEFAULT_UPDATE, runs), _study(scenario, scale, other, runs)
    difference = mean_interval(chosen.filters["proposed"].metrics.rmse_m - rival.filters["proposed"].metrics.rmse_m)
    assert difference.high < 0, (DEFAULT_UPDATE, difference)
    # the other filters are the same filters on the same runs
    np.testing.assert_array_equal(chosen.filters["conventional"].metrics.rmse_m,
                                  rival.filters["conventional"].metrics.rmse_m)
    assert chosen.to_json()["update"] == DEFAULT_UPDATE


def test_the_voltage_update_refuses_what_it_cannot_do(rig, sensor, table):
    log, obs = _paper_log(rig, 1)
    z = np.zeros(log.n_steps)
    with pytest.raises(ModelError, match="needs the reading's noise per bin by prediction"):
        filter_pass(z, np.full(log.n_steps, 1e-4), 4e-8, voltage=VoltageUpdate(log.voltage_v, sensor))
    with pytest.raises(ModelError, match="the update must be one of distance, voltage, got 'volts'"):
        replay(log, sensor, table, x0_m=1.05, update="volts")
    assert replay(log, sensor, table, x0_m=1.05, error_model="scale").update == DEFAULT_UPDATE  # with a drift state too


def test_cli_run_and_simulate_take_the_update(tmp_path, rig, sensor, table):
    import subprocess
    import sys

    log, _ = _paper_log(rig, 2)
    path = tmp_path / "log.csv"
    np.savetxt(path, np.column_stack([log.time_s, log.v_odo_mps, log.voltage_v, log.x_ref_m]), delimiter=",",
               header="t,v,ir,x", comments="")
    ikf = [sys.executable, "-m", "ikf.cli.main"]
    run = ikf + ["run", str(path), "--time", "t", "--velocity", "v", "--voltage", "ir", "--truth", "x", "--json"]
    out = {u: json.loads(subprocess.run(run + ["--update", u], capture_output=True, text=True, check=True).stdout)
           for u in ("distance", "voltage")}
    default = json.loads(subprocess.run(run, capture_output=True, text=True, check=True).stdout)
    assert default == out[DEFAULT_UPDATE]
    assert out["voltage"]["update"] == "voltage"
    assert out["voltage"]["counts"]["proposed"]["readings_used"] > 0.9 * log.n_steps
    assert out["voltage"]["filters"]["conventional"] == out["distance"]["filters"]["conventional"]
    assert out["voltage"]["filters"]["proposed"]["rmse_m"] != out["distance"]["filters"]["proposed"]["rmse_m"]
    bad = subprocess.run(run + ["--update", "volts"], capture_output=True, text=True)
    assert bad.returncode == 2 and "invalid choice: 'volts'" in bad.stderr and "Traceback" not in bad.stderr
    fused = subprocess.run(ikf + ["run", str(path), "--time", "t", "--velocity", "v", "--sensor", "ir=ir:default",
                                  "--update", "voltage"], capture_output=True, text=True)
    assert fused.returncode == 2 and "--update is for one sensor" in fused.stderr and "Traceback" not in fused.stderr
    sim = subprocess.run(ikf + ["simulate", "--seeds", "3", "--update", "voltage", "--json", "--quiet"],
                         capture_output=True, text=True, check=True)
    assert json.loads(sim.stdout)["update"] == "voltage"
