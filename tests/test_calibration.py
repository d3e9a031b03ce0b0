import numpy as np
import pytest

from ikf.core.errors import CalibrationError
from ikf.models.calibration import calibrate, std_confidence_interval


def synthetic_samples(sensor, table, rng, n=300_000, spikes=0.01, foldback=True):
    """Calibration samples of a known sensor: uniform in voltage over the branch, plus
    targets closer than the peak (fold-back) and one-sided spikes."""
    distance = sensor.distance(rng.uniform(0.50, 2.50, n))
    if foldback:
        distance = np.concatenate([distance, rng.uniform(0.03, 0.19, n // 20)])
    rng.shuffle(distance)
    clean = sensor.voltage(distance)
    voltage = clean + table.nearest_std(clean) * rng.standard_normal(distance.size)
    spike = rng.random(distance.size) < spikes
    voltage[spike] += rng.uniform(0.2, 0.5, spike.sum())
    return distance, voltage


def test_recovers_known_std_within_its_confidence_intervals(sensor, table, rng):
    distance, voltage = synthetic_samples(sensor, table, rng)
    found = calibrate(distance, voltage, edges_v=table.edges_v, confidence=0.999)
    low, high = found.table.std_ci_v.T
    assert np.all((low <= table.std_v) & (table.std_v <= high)), (found.table.std_v, table.std_v)
    # The spikes were rejected, the fold-back samples dropped, the branch found.
    assert found.outliers_rejected >= 0.9 * 0.01 * (found.samples_used + found.outliers_rejected)
    assert 0.15 < found.peak_distance_m < 0.23
    assert found.sensor.distance_span_m[0] >= found.peak_distance_m
    np.testing.assert_array_equal(found.table.count >= 30, True)
    # The fitted curve follows the true one closely on the built-in's own branch (from
    # 0.2 m; below it the built-in joins its fold-back knots with a kink), and within the
    # noise everywhere on its span.
    span = np.linspace(0.2, found.sensor.distance_span_m[1], 2000)
    assert np.abs(found.sensor.voltage(span) - sensor.voltage(span)).max() < 0.005
    span = np.linspace(*found.sensor.distance_span_m, 2000)
    error = np.abs(found.sensor.voltage(span) - sensor.voltage(span))
    assert np.all(error < table.nearest_std(sensor.voltage(span)))


def test_mean_voltage_and_variance_per_bin(sensor, table, rng):
    distance, voltage = synthetic_samples(sensor, table, rng, spikes=0.0, foldback=False)
    found = calibrate(distance, voltage, edges_v=table.edges_v)
    centres = 0.5 * (table.edges_v[1:] + table.edges_v[:-1])
    np.testing.assert_allclose(found.table.mean_v, centres, atol=0.01)  # uniform in voltage
    np.testing.assert_allclose(found.table.variance_v2, found.table.std_v ** 2)
    assert found.table.distance_span_m == found.sensor.distance_span_m


def test_std_interval_matches_a_brute_force_coverage(rng):
    # Independent check of the chi-square interval: its coverage over many samples.
    n, trials, sigma = 50, 4000, 0.02
    samples = rng.normal(0.0, sigma, (trials, n))
    ci = std_confidence_interval(samples.std(axis=1, ddof=1), np.full(trials, n), 0.9)
    coverage = np.mean((ci[:, 0] <= sigma) & (sigma <= ci[:, 1]))
    assert abs(coverage - 0.9) < 0.02


def test_distance_limits_restrict_the_fit(sensor, table, rng):
    distance, voltage = synthetic_samples(sensor, table, rng, n=200_000)
    found = calibrate(distance, voltage, min_distance=0.3, max_distance=1.0, vmin=0.65, vmax=1.95, bins=5)
    lo, hi = found.sensor.distance_span_m
    assert 0.3 <= lo and hi <= 1.0
    assert found.table.n_bins == 5


def test_a_sparse_bin_is_named(sensor, table, rng):
    distance, voltage = synthetic_samples(sensor, table, rng, n=20_000)
    keep = voltage < 2.25  # leaves the top bin (2.252-2.440 V) nearly empty
    with pytest.raises(CalibrationError, match=r"bin 9 \(2\.252-2\.440 V\) has \d+ samples"):
        calibrate(distance[keep], voltage[keep], edges_v=table.edges_v, min_count=100)


@pytest.mark.parametrize("distance, voltage, message", [
    (np.linspace(0.2, 1, 50), np.linspace(2, 1, 49), r"voltage must have shape \(50,\)"),
    (np.r_[np.linspace(0.2, 1, 5), np.full(45, np.nan)], np.linspace(2, 1, 50),
     "only 5 of 50 rows have a finite voltage and a distance > 0 m"),
    (np.linspace(-1.0, 0.1, 50), np.linspace(2, 1, 50), r"distance must be > 0 m, got -1\.0 at row 0"),
    (np.linspace(0.2, 1, 5), np.linspace(2, 1, 5), "needs at least 10 samples, got 5"),
    (np.linspace(0.2, 1, 200), np.full(200, 1.0), "do not fall or rise significantly with distance anywhere"),
])
def test_bad_samples_are_refused(distance, voltage, message):
    with pytest.raises(CalibrationError, match=message):
        calibrate(distance, voltage)


def test_bad_binning_is_refused(sensor, table, rng):
    distance, voltage = synthetic_samples(sensor, table, rng, n=5000)
    with pytest.raises(CalibrationError, match=r"vmax \(0\.5 V\) must exceed vmin \(0\.6 V\)"):
        calibrate(distance, voltage, vmin=0.6, vmax=0.5)
    with pytest.raises(CalibrationError, match="strictly increasing"):
        calibrate(distance, voltage, edges_v=[0.6, 1.0, 0.9])
