import numpy as np
import pytest

from ikf.core.errors import NoiseTableError
from ikf.core.noise_table import NoiseFit, NoiseTable


def small_table(**changes):
    fields = dict(edges_v=[0.5, 1.0, 1.5, 2.0], mean_v=[0.75, 1.25, 1.75], std_v=[0.03, 0.02, 0.01],
                  count=[100, 100, 100])
    fields.update(changes)
    return NoiseTable(**fields)


def test_bin_index_follows_the_edges():
    t = small_table()
    voltage = np.array([0.49, 0.5, 0.99, 1.0, 1.99, 2.0, 2.01, np.nan])
    np.testing.assert_array_equal(t.bin_index(voltage), [-1, 0, 0, 1, 2, 2, -1, -1])
    np.testing.assert_array_equal(t.nearest_std([0.1, 1.2, 9.0]), [0.03, 0.02, 0.01])


def test_default_table_is_the_papers_binning(table):
    np.testing.assert_allclose(table.edges_v, np.linspace(0.56, 2.44, 11))
    assert table.n_bins == 10 and np.all(table.count == 30000)
    assert "assumption" in table.source
    np.testing.assert_allclose(table.variance_v2, table.std_v ** 2)
    assert np.all(table.std_ci_v[:, 0] < table.std_v) and np.all(table.std_v < table.std_ci_v[:, 1])


@pytest.mark.parametrize("changes, message", [
    (dict(edges_v=[0.5, 1.5, 1.0, 2.0]), r"bin edges must be strictly increasing, but value 1\.0 at index 2"),
    (dict(std_v=[0.03, -0.02, 0.01]), r"bin 1 has a negative standard deviation -0\.02"),
    (dict(std_v=[0.03, 0.0, 0.01]), r"bin 1 .* zero standard deviation"),
    (dict(mean_v=[0.75, 1.25]), r"bin mean voltage must have shape \(3,\)"),
    (dict(count=[100, 1.5, 100]), "whole numbers"),
    (dict(std_v=[0.03, np.nan, 0.01]), r"bin standard deviation must be finite, got nan at index 1"),
])
def test_inconsistent_tables_are_refused(changes, message):
    with pytest.raises(NoiseTableError, match=message):
        small_table(**changes)


def test_round_trip_and_variance_checks_on_load(table):
    data = table.to_dict()
    copy = NoiseTable.from_dict(data)
    np.testing.assert_array_equal(copy.std_v, table.std_v)
    assert copy.source == table.source and copy.distance_span_m == table.distance_span_m
    bad = dict(data, variance_v2=[-1.0] + data["variance_v2"][1:])
    with pytest.raises(NoiseTableError, match="bin 0 has a negative variance"):
        NoiseTable.from_dict(bad)
    with pytest.raises(NoiseTableError, match="lacks or mistypes 'std_v'"):
        NoiseTable.from_dict({k: v for k, v in data.items() if k != "std_v"})


def test_continuous_noise_fit_is_positive_clipped_and_round_trips(table):
    from ikf.core.noise_table import NoiseFit

    fit = NoiseFit((0.1, -0.2, np.log(0.02)), (0.5, 2.5))
    t = (2 * np.array([0.5, 1.5, 2.5]) - 3.0) / 2.0
    np.testing.assert_allclose(fit.std([0.5, 1.5, 2.5]), np.exp(np.polyval(fit.coefficients, t)))
    assert fit.std(0.1) == fit.std(0.5) and fit.std(9.0) == fit.std(2.5)
    with_fit = NoiseTable(table.edges_v, table.mean_v, table.std_v, table.count, continuous=fit)
    copy = NoiseTable.from_dict(with_fit.to_dict())
    assert copy.continuous.coefficients == fit.coefficients and copy.continuous.span == fit.span
    assert NoiseTable.from_dict(table.to_dict()).continuous is None
    with pytest.raises(NoiseTableError, match="'reading' or 'distance'"):
        NoiseFit((0.0,), (0.5, 2.5), "time")


def test_the_continuous_fit_takes_the_c_librarys_exp_to_the_bit(rng):
    """NoiseFit.std is exp(polyval) with math.exp element by element (what the native FMU's C
    calls), whatever NumPy's vectorised exp gives on this processor; an overflow is inf."""
    import math

    fit = NoiseFit((0.3, -0.2, -3.5), (0.5, 2.5))
    x = rng.uniform(0.0, 3.0, 5000)
    lo, hi = fit.span
    t = (2.0 * np.clip(x, lo, hi) - lo - hi) / (hi - lo)
    expected = np.array([math.exp(p) for p in np.polyval(fit.coefficients, t)])
    np.testing.assert_array_equal(fit.std(x), expected)
    assert fit.std(np.array(1.0)).shape == () and fit.std(np.ones((2, 3))).shape == (2, 3)
    assert np.isinf(NoiseFit((800.0,), (0.5, 2.5)).std([1.0])).all()
