"""The continuous noise fit as a per-prediction R rule (ikf.core.noise.continuous_r).

Oracle: a direct computation of (sigma(V(L)) / |dV/dL|)^2 with the noise fit's formula
written out (exp of a polynomial in the mapped reading) and the slope by central
differences of the curve, at the fine bins' centres and at random distances.
"""

import numpy as np
import pytest

from ikf.core.errors import ModelError
from ikf.core.kalman import step_r
from ikf.core.noise import BinnedR, ContinuousR, Observations, continuous_r, observe
from ikf.core.noise_table import NoiseTable
from ikf.models.calibration import calibrate
from ikf.models.sweeps import sweep


@pytest.fixture(scope="module", params=["GP2Y0A21YK", "ultrasonic"])
def model(request):
    sw = sweep(request.param, np.random.default_rng(31))
    found = calibrate(sw.distance_m, sw.reading)
    return found.sensor, found.table


def direct_r(sensor, table, distance):
    """(sigma / |dV/dL|)^2 written out: NoiseFit's exp-polynomial, slope by central differences."""
    fit = table.continuous
    x = distance if fit.variable == "distance" else sensor.voltage(distance)
    lo, hi = fit.span
    t = (2.0 * np.clip(x, lo, hi) - lo - hi) / (hi - lo)
    log_std = sum(c * t ** k for k, c in enumerate(reversed(fit.coefficients)))
    h = 1e-6
    slope = (sensor.voltage(distance + h) - sensor.voltage(distance - h)) / (2 * h)
    return (np.exp(log_std) / np.abs(slope)) ** 2


def test_fine_bins_carry_the_continuous_fit(model):
    sensor, table = model
    rule = continuous_r(sensor, table, bins=160)
    edges, r = rule.prediction_rule
    assert isinstance(rule, BinnedR) and rule.name == "continuous" and rule.rising == sensor.rising
    assert edges.shape == (161,) and r.shape == (160,) and np.all(np.diff(edges) > 0)
    # The same span as the per-bin rule: the filter observes over the same distances.
    np.testing.assert_allclose(edges[[0, -1]], BinnedR.from_table(sensor, table).prediction_rule[0][[0, -1]])
    centre = 0.5 * (edges[1:] + edges[:-1])
    np.testing.assert_allclose(r, direct_r(sensor, table, centre), rtol=1e-5)
    # Anywhere in the span the step function is within the change of R across one fine bin.
    d = np.random.default_rng(0).uniform(edges[0], edges[-1], 2000)
    truth = direct_r(sensor, table, d)
    picked = np.array([step_r(0.0, 1.0, x, edges, r) for x in d])  # what the filter pass takes
    coarse = continuous_r(sensor, table, bins=20).prediction_rule
    picked_coarse = np.array([step_r(0.0, 1.0, x, *coarse) for x in d])
    fine_error = np.abs(np.log(picked / truth))
    assert np.median(fine_error) < 0.5 * np.median(np.abs(np.log(picked_coarse / truth)))
    assert fine_error.max() < 0.25


def test_each_reading_gets_the_r_of_its_own_distance(model):
    sensor, table = model
    rule = continuous_r(sensor, table)
    edges, r = rule.prediction_rule
    d = np.linspace(edges[0] + 1e-3, edges[-1] - 1e-3, 50)
    observations = observe(sensor.voltage(d), sensor, table)
    got = rule.r_sequence(observations)
    index = np.searchsorted(edges, observations.distance_m, side="right") - 1
    np.testing.assert_allclose(got, r[index])
    missed = Observations(np.full(3, np.nan), np.full(3, -1), np.full(3, 3, dtype=np.int8))
    assert np.isnan(rule.r_sequence(missed)).all()
    assert continuous_r(sensor, table, by="reading").prediction_rule is None


def test_a_table_without_a_continuous_fit_is_refused(model):
    sensor, table = model
    old = NoiseTable(table.edges_v, table.mean_v, table.std_v, table.count)
    with pytest.raises(ModelError, match="no continuous noise fit"):
        continuous_r(sensor, old)
    with pytest.raises(ModelError, match="at least 1 fine bin, got 0"):
        continuous_r(sensor, table, bins=0)
    with pytest.raises(ModelError, match="not 'voltage'"):
        continuous_r(sensor, table, by="voltage")
    assert isinstance(continuous_r(sensor, table), ContinuousR)


def test_a_tuned_r_scale_scales_the_continuous_fit_as_it_scales_the_bins(model):
    # ``ikf run --tuned`` with ``--r-rule continuous``: the fit's R is scaled like each bin's.
    from ikf.estimation.tuning import scaled_table

    sensor, table = model
    scaled = scaled_table(table, 4.0)
    lo, hi = table.continuous.span
    x = np.random.default_rng(3).uniform(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), 200)
    np.testing.assert_allclose(scaled.continuous.std(x), 2.0 * table.continuous.std(x), rtol=1e-13)
    np.testing.assert_allclose(scaled.std_v, 2.0 * table.std_v, rtol=1e-15)
    distance = np.linspace(*sensor.distance_span_m, 50)
    np.testing.assert_allclose(direct_r(sensor, scaled, distance), 4.0 * direct_r(sensor, table, distance), rtol=1e-12)
