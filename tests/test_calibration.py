import numpy as np
import pytest

from ikf.core.errors import CalibrationError
from ikf.models.calibration import CurveLeverage, calibrate, curve_dof, std_confidence_interval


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


def _kurtosis(z):
    z = z - z.mean(axis=1, keepdims=True)
    return np.mean(z ** 4, axis=1) / np.mean(z ** 2, axis=1) ** 2


@pytest.mark.parametrize("shape", ["normal", "laplace", "scale mixture"])
def test_kurtosis_adjusted_interval_covers_non_normal_stds(shape, rng):
    # Brute force: the coverage of the interval given each sample's own kurtosis, over
    # samples as heavy-tailed as a bin's mixture can be. The chi-square interval, which
    # assumes normal samples, covers the Laplace's std in only about 80 % of trials.
    n, trials = 150, 4000
    if shape == "normal":
        samples, sigma = rng.normal(0.0, 0.03, (trials, n)), 0.03
    elif shape == "laplace":
        samples, sigma = rng.laplace(0.0, 0.02, (trials, n)), 0.02 * np.sqrt(2.0)
    else:  # half the samples 1.5x noisier than the other half, shuffled
        scale = np.where(rng.random((trials, n)) < 0.5, 0.02, 0.03)
        samples, sigma = rng.normal(0.0, 1.0, (trials, n)) * scale, np.sqrt(0.5 * (0.02 ** 2 + 0.03 ** 2))
    std = samples.std(axis=1, ddof=1)
    ci = std_confidence_interval(std, np.full(trials, n), 0.95, kurtosis=_kurtosis(samples))
    coverage = np.mean((ci[:, 0] <= sigma) & (sigma <= ci[:, 1]))
    assert 0.93 <= coverage <= 0.97, coverage
    gaussian = std_confidence_interval(std, np.full(trials, n), 0.95)
    gaussian_coverage = np.mean((gaussian[:, 0] <= sigma) & (sigma <= gaussian[:, 1]))
    if shape == "laplace":
        assert gaussian_coverage < 0.88, gaussian_coverage


def test_curve_dof_matches_a_monte_carlo_of_the_residuals(rng):
    # A curve with knots inside the bins (a cubic B-spline, knots every 5 cm) fitted by
    # weighted least squares to all samples leaves each bin's residuals about its own
    # quadratic short of the noise; the mean sum of squares over many noise draws is the oracle.
    from scipy.interpolate import BSpline

    distance = np.sort(rng.uniform(0.2, 1.5, 800))
    scale = 0.02 + 0.02 * distance  # local noise std
    knots = np.r_[[0.2] * 3, np.linspace(0.2, 1.5, 27), [1.5] * 3]

    def basis(d):
        return BSpline.design_matrix(np.asarray(d, dtype=float), knots, 3).toarray()

    weighted = basis(distance) / scale[:, None]
    leverage = CurveLeverage(basis, np.linalg.inv(weighted.T @ weighted), 1)
    noise = rng.standard_normal((2000, distance.size)) * scale
    coef = np.linalg.lstsq(weighted, (noise / scale).T, rcond=None)[0]
    residual = noise - (basis(distance) @ coef).T
    for lo, hi in [(0.2, 0.3), (0.5, 0.8), (1.2, 1.5)]:
        b = (distance >= lo) & (distance < hi)
        x = distance[b] - distance[b].mean()
        x = x / np.abs(x).max()
        quadratic = np.column_stack([np.ones(x.size), x, x * x])
        r = residual[:, b] - (quadratic @ np.linalg.lstsq(quadratic, residual[:, b].T, rcond=None)[0]).T
        # Each residual scaled by its own noise std: the sum then counts degrees of freedom.
        dof = np.mean(np.sum((r / scale[b]) ** 2, axis=1))
        lost = curve_dof(leverage, distance[b], scale[b])
        assert lost > 0.5  # the test has power: the knots inside the bin take their share
        assert dof == pytest.approx(b.sum() - 3 - lost, abs=0.1 * lost + 0.5), (lo, dof, b.sum(), lost)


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
    (np.r_[np.linspace(0.2, 1, 95), np.full(45, np.nan)], np.linspace(2, 1, 140),
     "got 95 of 140 rows with a finite reading and a distance > 0 m"),
    (np.linspace(-1.0, 0.1, 50), np.linspace(2, 1, 50), r"distance must be > 0 m, got -1\.0 at row 0"),
    # One average per distance (a table of 21 stations): no spread to take the noise from.
    (np.linspace(0.2, 1, 21), np.linspace(2, 1, 21), "needs at least 100 samples, got 21 samples: the noise is "
                                                     "estimated from the spread of many readings"),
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
