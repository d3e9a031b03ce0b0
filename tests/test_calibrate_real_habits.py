"""Calibration on the habits real rigs have that the plain sweeps lack.

A logger reading a Sharp sensor faster than it updates its output (every 38.3 +- 9.6 ms)
repeats one noise sample on several rows; a laser reference carries its own 1-3 mm of
noise and reads an out-of-range code (8.19 m, 65.535 m) where it lost the target; sweeps
start on the branch or end inside it; processed files come sorted by distance; rigs
average several conversions per row; logs hold a few hundred rows or a hundred thousand.
Oracles: closed forms for the dependence of squared residuals, brute-force coverage of the
intervals, and the generator's own truth (:func:`ikf.models.sweeps.true_bin_std`).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from ikf.models.calibration import calibrate, noise_dependence, reference_noise, std_confidence_interval
from ikf.models.sweeps import SHARP_UPDATE_S, hold_index, sweep, sweep_models, true_bin_std

from test_cli import run_cli

KINDS = list(sweep_models())
#: A 100 Hz logger over the plain sweep's 176 s (3000 rows at 17 Hz).
FAST_HZ, FAST_ROWS = 100.0, 17_647


def branch_error(found, near, far):
    """Both ends' error in fractions of the true branch's length."""
    return np.abs(np.array(found.branch[:2]) - [near, far]) / (far - near)


def coverage(found, sw):
    truth = true_bin_std(sw, found.branch[:2], found.sensor, found.table)
    low, high = found.table.std_ci_v.T
    keep = np.isfinite(truth)
    return ((low <= truth) & (truth <= high))[keep]


# -- rows that share one noise sample ----------------------------------------------------------
def _dependence(values):
    return noise_dependence(values, np.zeros(values.size, dtype=int), np.full(values.size, values.std())).rows_per_sample


@pytest.mark.parametrize("h", [2, 4, 8])
def test_rows_per_sample_of_repeated_noise_is_the_repeat_count(h):
    # Each draw repeated on h rows: the sum of squares varies as h times an independent one's.
    rng = np.random.default_rng([1, h])
    values = np.repeat(rng.standard_normal(60_000 // h), h)
    assert _dependence(values) == pytest.approx(h, rel=0.08)


def test_rows_per_sample_of_independent_and_ar1_noise():
    rng = np.random.default_rng(2)
    assert 1.0 <= _dependence(rng.standard_normal(60_000)) < 1.05
    # AR(1) Gaussian, coefficient phi: corr(z_i^2, z_(i+k)^2) = phi^(2k), so 1 + 2 sum = (1 + phi^2)/(1 - phi^2).
    phi, z = 0.6, rng.standard_normal(200_000)
    x = np.empty_like(z)
    x[0] = z[0]
    for i in range(1, z.size):
        x[i] = phi * x[i - 1] + np.sqrt(1 - phi ** 2) * z[i]
    assert _dependence(x) == pytest.approx((1 + phi ** 2) / (1 - phi ** 2), rel=0.08)


def test_the_interval_with_the_dependence_covers_repeated_samples():
    # Brute force: 4000 bins of 400 rows, each draw held on 4 rows (100 independent samples).
    rng = np.random.default_rng(3)
    sigma, h, trials = 1.0, 4, 4000
    draws = np.repeat(rng.standard_normal((trials, 100)), h, axis=1) * sigma
    s = draws.std(axis=1, ddof=1)
    k = np.mean((draws - draws.mean(axis=1, keepdims=True)) ** 4, axis=1) / s ** 4
    for dependence, expected in ((h, (0.93, 0.97)), (1.0, (0.0, 0.75))):
        ci = std_confidence_interval(s, np.full(trials, 400), 0.95, kurtosis=k, dependence=dependence)
        covered = np.mean((ci[:, 0] <= sigma) & (sigma <= ci[:, 1]))
        assert expected[0] <= covered <= expected[1], (dependence, covered)


def test_hold_index_updates_at_the_sensors_cycle():
    hold = hold_index(100_000, FAST_HZ, SHARP_UPDATE_S, np.random.default_rng(4))
    assert np.all(np.diff(hold) >= 0) and np.all(np.diff(hold) <= 1)
    rows = np.bincount(hold)[1:-1]  # whole updates
    assert rows.mean() == pytest.approx(FAST_HZ * SHARP_UPDATE_S[0], rel=0.03)


@pytest.fixture(scope="module")
def oversampled():
    """A 100 Hz logger on a sensor that updates every 38.3 +- 9.6 ms, two sweeps per kind."""
    runs = []
    for i, kind in enumerate(KINDS):
        for r in range(2):
            sw = sweep(kind, np.random.default_rng([40, i, r]), FAST_ROWS, rate_hz=FAST_HZ, update_s=SHARP_UPDATE_S)
            runs.append((sw, calibrate(sw.distance_m, sw.reading)))
    return runs


def test_an_oversampled_sensor_keeps_its_std_and_an_honest_interval(oversampled):
    # The oracle of rows per independent sample: E[h^2] / E[h] of the hold lengths h
    # (a row's expected number of rows sharing its draw), simulated apart from the sweeps.
    lengths = np.bincount(hold_index(400_000, FAST_HZ, SHARP_UPDATE_S, np.random.default_rng(41)))
    oracle = float(np.sum(lengths ** 2) / np.sum(lengths))
    covered, ratios = [], []
    for sw, found in oversampled:
        near, far = sw.model.branch_m
        assert branch_error(found, near, far).max() <= 0.10, (sw.model.name, found.branch)
        assert found.dependence.rows_per_sample == pytest.approx(oracle, rel=0.15), sw.model.name
        assert found.dependence.row_order
        covered.append(coverage(found, sw))
        truth = true_bin_std(sw, found.branch[:2], found.sensor, found.table)
        ratios.append(found.table.std_v / truth)
    # Before the dependence was counted the intervals covered 50-73 % per kind (8 sweeps each).
    assert np.mean(np.concatenate(covered)) >= 0.88, np.mean(np.concatenate(covered))
    # No bias: the std of a bin is as right as at 17 Hz (a bin's own can be off by 30 %: the
    # rows crossing the steep near end in one second hold some 25 independent draws).
    assert abs(np.median(np.log(np.concatenate(ratios)))) < 0.03
    record = oversampled[0][1].to_json()["noise_dependence"]
    assert record["rows_per_independent_sample"] == oversampled[0][1].dependence.rows_per_sample
    json.dumps(record)


def test_a_logger_at_the_sensors_own_rate_counts_every_row():
    for i, kind in enumerate(KINDS):
        sw = sweep(kind, np.random.default_rng([42, i]))
        found = calibrate(sw.distance_m, sw.reading)
        assert found.dependence.rows_per_sample < 1.15, kind
        assert found.lag.rows == 0 and not found.lag.significant, kind  # no lag where there is none


def test_a_reading_that_lags_the_reference_is_shifted_back(capsys, tmp_path):
    # The reading is of where the target was 100 ms (1.7 rows at 17 Hz) before the reference's:
    # approach and retreat disagree by 2 s v tau. Before, the intervals covered 47 % (ultrasonic)
    # and 77 % (GP2Y0A21YK) of the true stds at 60 ms, over 6 sweeps each.
    covered = []
    for i, kind in enumerate(("GP2Y0A21YK", "GP2Y0A41SK", "ultrasonic")):
        for r in range(2):
            sw = sweep(kind, np.random.default_rng([52, i, r]), lag_s=0.1)
            found = calibrate(sw.distance_m, sw.reading)
            assert found.lag.significant and found.lag.rows == pytest.approx(0.1 * 17, rel=0.25), kind
            covered.append(coverage(found, sw))
            given = calibrate(sw.distance_m, sw.reading, lag_rows=found.lag.rows)
            np.testing.assert_allclose(given.table.std_v, found.table.std_v)
    assert np.mean(np.concatenate(covered)) >= 0.85, np.mean(np.concatenate(covered))
    assert found.to_json()["reading_lag"]["rows"] == found.lag.rows
    finite = np.isfinite(sw.reading)
    path = tmp_path / "lagging.csv"
    path.write_text("d,v\n" + "".join(f"{d:.5f},{v:.4f}\n" for d, v in zip(sw.distance_m[finite], sw.reading[finite])))
    code, out, err = run_cli(capsys, "calibrate", str(path), "--distance", "d", "--voltage", "v", "-o",
                             str(tmp_path / "m.json"))
    assert code == 0 and "reading lag: the readings lag the reference by +1." in out, out + err


# -- the reference distance ------------------------------------------------------------------
@pytest.mark.parametrize("code", [8.19, 65.535])
def test_a_reference_out_of_range_code_is_dropped_not_taken_for_swapped_columns(code):
    # Before: "--distance and --voltage look swapped" for 5 % of 65.535 m rows on every kind.
    for i, kind in enumerate(("GP2Y0A21YK", "GP2Y0A710K0F", "ultrasonic")):
        rng = np.random.default_rng([43, i])
        sw = sweep(kind, rng)
        distance = sw.distance_m.copy()
        lost = rng.random(distance.size) < 0.05
        distance[lost] = code
        found = calibrate(distance, sw.reading)
        lost &= np.isfinite(sw.reading)  # a row with no reading is dropped for that
        assert found.reference_code == code and found.samples_at_code == lost.sum()
        near, far = sw.model.branch_m
        assert branch_error(found, near, far).max() <= 0.10, (kind, found.branch)
        assert found.to_json()["samples"]["at_reference_code"] == lost.sum()


def test_a_far_station_of_a_stepwise_layout_is_no_code():
    # Target held at 0.2-1.5 m every 10 cm and once at 2.0 m (beyond the branch): all distances.
    rng = np.random.default_rng(44)
    model = sweep_models()["GP2Y0A02YK0F"]
    stations = np.r_[np.arange(0.2, 1.55, 0.1), 2.0]
    distance = np.repeat(stations, 150)
    reading = model.clean(distance) + model.noise_std(model.clean(distance)) * rng.standard_normal(distance.size)
    found = calibrate(distance, reading)
    assert np.isnan(found.reference_code) and found.samples_at_code == 0


def test_the_reference_noise_is_read_from_the_row_order():
    rng = np.random.default_rng(45)
    sw = sweep("GP2Y0A21YK", rng, reference_noise_m=0.002)
    assert reference_noise(sw.distance_m) == pytest.approx(0.002, rel=0.1)
    assert reference_noise(sweep("GP2Y0A21YK", rng).distance_m) < 1e-4
    assert np.isnan(reference_noise(np.sort(sw.distance_m)))
    assert np.isnan(reference_noise(rng.permutation(sw.distance_m)))


def test_a_noisy_laser_reference_is_taken_out_of_the_sensors_std():
    # 3 mm of laser noise moves each sample along a 25-35 V/m near end by 75-105 mV, more than
    # the sensor's own 40-60 mV: before, the intervals covered 45 % (GP2Y0A41SK), 58 %
    # (ultrasonic), 73 % (GP2Y0A21YK) of the true stds over 8 sweeps each.
    covered = []
    for i, kind in enumerate(("GP2Y0A21YK", "GP2Y0A41SK", "ultrasonic")):
        for r in range(2):
            sw = sweep(kind, np.random.default_rng([46, i, r]), reference_noise_m=0.003)
            found = calibrate(sw.distance_m, sw.reading)
            assert found.reference.std_m == pytest.approx(0.003, rel=0.15)
            near, far = sw.model.branch_m
            assert branch_error(found, near, far).max() <= 0.10
            covered.append(coverage(found, sw))
    assert np.mean(np.concatenate(covered)) >= 0.85, np.mean(np.concatenate(covered))


# -- where the sweep starts and ends; row order ------------------------------------------------
def test_a_sweep_on_the_branch_only_takes_its_limits_from_the_data(capsys, tmp_path):
    model = sweep_models()["GP2Y0A21YK"]
    near, far = model.branch_m
    start = near + 0.15 * (far - near)
    sw = sweep("GP2Y0A21YK", np.random.default_rng(47), sweep_m=(start, 1.3))
    found = calibrate(sw.distance_m, sw.reading)
    assert np.isnan(found.branch.peak_m)  # no fold-back invented
    assert abs(found.branch.near_m - start) <= 0.02 * (far - near)
    path = tmp_path / "on_branch.csv"
    finite = np.isfinite(sw.reading)
    path.write_text("d,v\n" + "".join(f"{d:.5f},{v:.5f}\n" for d, v in zip(sw.distance_m[finite], sw.reading[finite])))
    code, out, err = run_cli(capsys, "calibrate", str(path), "--distance", "d", "--voltage", "v", "-o",
                             str(tmp_path / "m.json"))
    assert code == 0, err
    assert "near end at the sweep's first sample" in out
    # A sweep that ends inside the branch: the far end is the data's (not beyond them).
    sw = sweep("ultrasonic", np.random.default_rng(48), sweep_m=(0.05, 2.0))
    found = calibrate(sw.distance_m, sw.reading)
    assert found.branch.far_m == pytest.approx(sw.distance_m.max(), abs=0.01)
    assert found.branch.dropped_far <= 0.005 * sw.distance_m.size


@pytest.mark.parametrize("descending", [False, True])
def test_rows_sorted_by_distance_calibrate_as_in_time_order(descending):
    for i, kind in enumerate(("GP2Y0A02YK0F", "GP2Y0A41SK", "ultrasonic")):
        sw = sweep(kind, np.random.default_rng([49, i]))
        order = np.argsort(-sw.distance_m if descending else sw.distance_m, kind="stable")
        timed = calibrate(sw.distance_m, sw.reading)
        found = calibrate(sw.distance_m[order], sw.reading[order])
        assert not found.dependence.row_order and np.isnan(found.reference.std_m)
        assert found.branch.near_m == pytest.approx(timed.branch.near_m, rel=0.05)
        assert found.branch.far_m == pytest.approx(timed.branch.far_m, rel=0.05)
        np.testing.assert_allclose(found.table.std_v, timed.table.std_v, rtol=0.1)


# -- averaging, few and many rows --------------------------------------------------------------
@pytest.mark.parametrize("average", [4, 16])
def test_a_rig_that_averages_conversions_per_row(average):
    # Finer steps than the ADC's and a quarter (an eighth... ) of the noise; spikes, diluted in
    # the average, are left out: a diluted spike is noise of the averaged row (the generator's
    # truth drops the rows with one).
    covered = []
    for i, kind in enumerate(("GP2Y0A02YK0F", "GP2Y0A21YK", "GP2Y0A710K0F")):
        sw = sweep(kind, np.random.default_rng([50, i, average]), average=average, spike_fraction=0.0)
        found = calibrate(sw.distance_m, sw.reading)
        near, far = sw.model.branch_m
        assert branch_error(found, near, far).max() <= 0.10
        covered.append(coverage(found, sw))
    assert np.mean(np.concatenate(covered)) >= 0.85


@pytest.mark.parametrize("rows", [500, 800])
def test_a_short_log_calibrates_with_the_defaults(rows):
    for i, kind in enumerate(KINDS):
        sw = sweep(kind, np.random.default_rng([51, i, rows]), rows)
        found = calibrate(sw.distance_m, sw.reading)
        near, far = sw.model.branch_m
        assert branch_error(found, near, far).max() <= 0.30, (kind, found.branch)
        assert found.table.n_bins >= 3


@pytest.mark.parametrize("missed", [0.0, 4.0])
@pytest.mark.parametrize("rate", [0.01, 0.02, 0.03])
def test_a_rangers_missed_echoes_anywhere_are_no_saturated_stretch(missed, rate):
    # An HC-SR04-like ranger reads 0 (or its maximum) for a missed echo, on 1-3 % of the rows
    # wherever the target is: some chunks of 30 rows then hold 10 % and more of them. Before,
    # the first such chunk ended the "stretch free of the rail": at 3 % the branch ended 38-78 %
    # short of the true far end (maximum) or began 41-92 % late (0), over 6 sweeps. At 1-2 %
    # the median chunk holds none, and the same happened (sweeps 6 and 7: 23-98 % off).
    for r in range(8):
        rng = np.random.default_rng([53, r])
        sw = sweep("ultrasonic", rng)
        reading = sw.reading.copy()
        lost = rng.random(reading.size) < rate
        reading[lost] = missed
        found = calibrate(sw.distance_m, reading)
        near, far = sw.model.branch_m
        assert branch_error(found, near, far).max() <= 0.05, found.branch
        assert found.samples_at_rail == np.sum(reading == missed)


def test_a_ranger_in_whole_centimetres_held_at_fixed_distances_keeps_its_rounding_error():
    # An HC-SR04 printing whole cm, its noise (1 mm) far below the step, the target held at 20
    # distances: each distance reads one value, and every bin's spread about the curve was ~0
    # (R = 0: a filter that believes every reading to the bit). The reading's error against the
    # distance is the rounding's: uniform over a step, std 1 cm / sqrt(12).
    rng = np.random.default_rng(3)
    held = np.repeat(np.linspace(0.1, 2.0, 20) + rng.uniform(0.0, 0.01, 20), 100)
    reading = np.round(100.0 * held + 0.1 * rng.standard_normal(held.size))
    found = calibrate(held, reading)
    floor = 1.0 / np.sqrt(12.0)
    assert np.all(found.table.std_v >= floor - 1e-12) and np.all(found.table.std_ci_v >= floor - 1e-12)
    raised = np.isclose(found.table.std_v, floor, rtol=1e-12)
    assert raised.sum() >= found.table.n_bins // 2  # most bins hold distances that read one value each
    (note,) = found.notes
    assert "spread less than their step of 1 cm" in note and "step/sqrt(12) = 0.2887 cm" in note
    assert note.startswith(f"bins {', '.join(str(b) for b in np.flatnonzero(raised))}:")
    assert found.outliers_rejected == 0  # a distance that reads either of two values holds no spike
    # The truth of the reading's error, by brute force: its spread about the true line.
    assert float(np.std(reading - 100.0 * held)) == pytest.approx(floor, rel=0.25)  # 20 distances only
    # Noise well above the step (every kind of the generator): the floor never binds.
    for kind in ("GP2Y0A02YK0F", "ultrasonic"):
        sw = sweep(kind, np.random.default_rng([61, 0]))
        assert calibrate(sw.distance_m, sw.reading).notes == ()


# -- a bin's mean beyond the curve's end -------------------------------------------------------
def test_a_top_bins_mean_above_the_curves_end_by_its_noise_still_makes_a_model_run_uses(tmp_path):
    # As on a real GP2Y0A41SK log: the rig stands at the sweep's start, on the branch, and the
    # noise there is skewed upwards. The robust curve follows the readings' middle, so the top
    # bin's mean reading lies above the curve's highest value (by 2.4 mV in 66 mV of noise):
    # the model was refused by every filter ("lies off the sensor curve's valid branch").
    from ikf.core.errors import ModelError
    from ikf.core.noise import bin_r
    from ikf.core.noise_table import NoiseTable
    from ikf.io import model_to_json, read_model

    rng = np.random.default_rng([90, 1])
    sw = sweep("GP2Y0A41SK", rng, 3000, sweep_m=(0.097, 1.0), noise=(0.07, 0.15))
    start = sw.model.clean(np.full(150, 0.097))
    stood = start + 0.05 * rng.standard_normal(150) + rng.exponential(0.05, 150) - 0.05
    stood = np.round(stood / sw.model.step) * sw.model.step
    found = calibrate(np.r_[np.full(150, 0.097), sw.distance_m], np.r_[stood, sw.reading])
    top = found.sensor.voltage_span_v[1]
    k = int(np.argmax(found.table.mean_v))
    assert 0 < found.table.mean_v[k] - top < found.table.std_v[k]  # the case this test is about
    (tmp_path / "m.json").write_text(model_to_json(found.sensor, found.table))
    sensor, table = read_model(tmp_path / "m.json")
    assert np.all(np.isfinite(bin_r(sensor, table)) & (bin_r(sensor, table) > 0))
    # A mean further off than its bin's noise is still a table of another sensor.
    mean = table.mean_v.copy()
    mean[k] = top + 1.5 * table.std_v[k]
    other = NoiseTable(edges_v=table.edges_v, mean_v=mean, std_v=table.std_v, count=table.count)
    with pytest.raises(ModelError, match=rf"bin {k}'s mean voltage .* lies off the sensor curve's valid branch "
                                         r"\(.*\) by more than its std"):
        bin_r(sensor, other)


def test_a_ranger_in_metres_that_a_spline_fits_best_is_still_a_model_in_metres():
    # A real ranger's small bend (a MaxBotix over 0.3-3.3 m): auto picks the spline, and the
    # readings, growing one for one with distance, are metres (the unit was "V" for any form
    # but the line).
    rng = np.random.default_rng(31)
    d = rng.uniform(0.3, 3.3, 3000)
    reading = np.round(0.97 * d + 0.012 * d ** 2 + 0.003 * rng.standard_normal(d.size), 3)
    found = calibrate(d, reading)
    assert found.curve.form == "spline"  # the case this test is about
    assert found.sensor.unit == "m"
    ir = sweep("GP2Y0A21YK", np.random.default_rng(31))
    assert calibrate(ir.distance_m, ir.reading).sensor.unit == "V"  # a falling reading stays volts


def test_a_stepwise_sweep_starting_on_the_branch_says_so_not_a_peak_with_nothing_dropped(capsys, tmp_path):
    # Target held at 20, 30, ... 150 cm, 50 readings each: the first station reads highest,
    # its peak is no fold-back, and no sample lies before the branch.
    model = sweep_models()["GP2Y0A02YK0F"]
    rng = np.random.default_rng(0)  # a draw whose first station the branch search takes for a peak
    d = np.repeat(np.arange(0.20, 1.501, 0.10), 50)
    clean = model.clean(d)
    v = np.round((clean + model.noise_std(clean) * rng.standard_normal(d.size)) / model.step) * model.step
    (tmp_path / "stations.csv").write_text("d,v\n" + "\n".join(f"{a:.2f},{b:.4f}" for a, b in zip(d, v)) + "\n")
    code, out, err = run_cli(capsys, "calibrate", str(tmp_path / "stations.csv"), "--distance", "d", "--voltage", "v",
                             "-o", str(tmp_path / "m.json"))
    assert code == 0, err
    found = calibrate(d, v)
    assert found.branch.dropped_near == 0 and found.branch.peak_m == pytest.approx(0.20)  # the case
    assert "near end at the sweep's first sample" in out and "0 samples dropped" not in out, out


def test_a_rig_standing_at_a_start_on_the_branch_keeps_those_samples():
    # The real course rig stood 100 rows at 9.7-9.9 cm before driving off. A cluster at one
    # distance fits a knee (or a peak) anywhere beside it, and they were dropped as a flat top.
    model = sweep_models()["GP2Y0A21YK"]
    for seed in range(4):
        rng = np.random.default_rng(seed)
        sw = sweep("GP2Y0A21YK", rng, sweep_m=(0.10, 1.30))
        clean = model.clean(np.full(100, 0.10))
        stood = np.round((clean + model.noise_std(clean) * rng.standard_normal(100)) / model.step) * model.step
        found = calibrate(np.r_[np.full(100, 0.10), sw.distance_m], np.r_[stood, sw.reading])
        assert found.branch.dropped_near == 0 and found.branch.near_m == pytest.approx(0.10), (seed, found.branch)
    # A sweep that starts inside the fold-back still drops it (the generator's: 3 cm, peak 5.7 cm).
    sw = sweep("GP2Y0A21YK", np.random.default_rng(4))
    branch = calibrate(sw.distance_m, sw.reading).branch
    assert branch.dropped_near >= 30 and branch.near_m > 0.055, branch


def test_a_few_reference_distances_of_0_are_dropped_and_named(capsys, tmp_path):
    # A laser that lost the target reads 0 on a few rows: those rows go, the rest calibrate.
    sw = sweep("GP2Y0A21YK", np.random.default_rng(21))
    d = sw.distance_m.copy()
    d[[100, 500, 900]] = 0.0
    rows = "\n".join(f"{a:.4f}," + ("nan" if np.isnan(b) else f"{b:.4f}") for a, b in zip(d, sw.reading))
    (tmp_path / "zeros.csv").write_text("d,v\n" + rows + "\n")
    code, out, err = run_cli(capsys, "calibrate", str(tmp_path / "zeros.csv"), "--distance", "d", "--voltage", "v",
                             "-o", str(tmp_path / "m.json"))
    assert code == 0, err
    assert "dropped 3 rows whose distance is <= 0 (a reference that lost the target?): line 102, 502, 902" in err
