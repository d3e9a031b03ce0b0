"""Covariance truthfulness on the paper's scenario: NEES by hand, chi-square bands by
simulation, and the finding the gain table predicts."""

from __future__ import annotations

import numpy as np
import pytest

from ikf.estimation.steady_state import gain_table
from ikf.estimation.study import StudyConfig, run_study
from ikf.estimation.truthfulness import chi2_band, covariance_truthfulness
from ikf.core.errors import ModelError

RUNS = 40


@pytest.fixture(scope="module")
def study(rig):
    return run_study(StudyConfig(rig, runs=RUNS, seed=3))


@pytest.fixture(scope="module")
def truth(study):
    return covariance_truthfulness(study)


def _errors_and_p(study, name):
    """Estimate error and filter variance as nested Python lists, [step][run]."""
    est = study.estimates[name]
    x_hat, x_ref, p = (np.asarray(a).tolist() for a in (est.x_hat_m, study.log.x_ref_m, est.result.p_post))
    err = [[xh - xr for xh, xr in zip(row_hat, row_ref)] for row_hat, row_ref in zip(x_hat, x_ref)]
    return err, p


def test_per_step_figures_by_hand(study, truth):
    """Every step's figures and the summaries, from the raw arrays in plain Python loops."""
    assert truth.runs == RUNS and [f.name for f in truth.filters] == ["conventional", "proposed"]
    low, high = truth.band
    for f in truth.filters:
        err, p = _errors_and_p(study, f.name)
        steps = len(err)
        assert steps == study.log.n_steps and f.nees.shape == (steps,)
        total, inside, above = 0.0, 0, 0
        for k in range(steps):
            nees_k = mse_k = p_k = e_k = 0.0
            for i in range(RUNS):
                nees_k += err[k][i] ** 2 / p[k][i]
                mse_k += err[k][i] ** 2
                p_k += p[k][i]
                e_k += err[k][i]
            total += nees_k
            nees_k /= RUNS
            inside += low <= nees_k <= high
            above += nees_k > high
            assert f.nees[k] == pytest.approx(nees_k, rel=1e-12)
            assert f.empirical_mse_m2[k] == pytest.approx(mse_k / RUNS, rel=1e-12)
            assert f.mean_p_m2[k] == pytest.approx(p_k / RUNS, rel=1e-12)
            assert f.mean_error_m[k] == pytest.approx(e_k / RUNS, rel=1e-12, abs=1e-18)
        assert f.mean_nees == pytest.approx(total / (steps * RUNS), rel=1e-12)
        assert f.inside_band == inside / steps and f.above_band == above / steps
        assert f.inside_band + f.above_band <= 1


def test_per_bin_figures_by_hand(study, truth, sensor, table):
    """Per-bin NEES, MSE and P from a plain loop over runs and steps; the bin of a sample
    is found by scanning the table's edges for its noise-free voltage."""
    np.testing.assert_array_equal(truth.bin_edges_v, table.edges_v)
    edges = table.edges_v.tolist()
    n_bins = len(edges) - 1
    volts = np.asarray(sensor.voltage(study.log.x_ref_m)).tolist()
    for f in truth.filters:
        err, p = _errors_and_p(study, f.name)
        count, nees, mse, mean_p = [0] * n_bins, [0.0] * n_bins, [0.0] * n_bins, [0.0] * n_bins
        for k, row in enumerate(volts):
            for i, v in enumerate(row):
                b = next((j for j in range(n_bins) if edges[j] <= v < edges[j + 1]), -1)
                if v == edges[-1]:
                    b = n_bins - 1
                assert truth.bin_of_step[k, i] == b
                if b < 0:
                    continue
                count[b] += 1
                nees[b] += err[k][i] ** 2 / p[k][i]
                mse[b] += err[k][i] ** 2
                mean_p[b] += p[k][i]
        assert sum(count) > 0
        for b in range(n_bins):
            assert f.per_bin_count[b] == count[b]
            if count[b]:
                assert f.per_bin_nees[b] == pytest.approx(nees[b] / count[b], rel=1e-12)
                assert f.per_bin_mse_m2[b] == pytest.approx(mse[b] / count[b], rel=1e-12)
                assert f.per_bin_mean_p_m2[b] == pytest.approx(mean_p[b] / count[b], rel=1e-12)
            else:
                assert np.isnan(f.per_bin_nees[b]) and np.isnan(f.per_bin_mse_m2[b])


def test_chi2_band_by_simulation():
    rng = np.random.default_rng(11)
    low, high = chi2_band(RUNS, 0.95)
    means = (rng.standard_normal((20000, RUNS)) ** 2).mean(axis=1)
    assert np.mean((means >= low) & (means <= high)) == pytest.approx(0.95, abs=0.01)


def test_conventional_is_over_confident_where_the_gain_table_says(study, truth, sensor, table):
    """The lowest-voltage bin is noisier than the pooled R: the conventional filter's P
    is too small there (NEES far above the band); the proposed filter's is much nearer 1."""
    gt = gain_table(sensor, table, study.q_m2)
    conv, prop = truth.filter("conventional"), truth.filter("proposed")
    noisy = [b.index for b in gt.bins if b.nees_conventional > 2 and conv.per_bin_count[b.index] > 0]
    assert noisy
    for b in noisy:
        assert conv.per_bin_nees[b] > conv.per_bin_band[b][1]
        assert abs(np.log(prop.per_bin_nees[b])) < abs(np.log(conv.per_bin_nees[b]))


def test_immutable(truth):
    with pytest.raises(AttributeError):
        truth.runs = 3
    with pytest.raises(ValueError):
        truth.filters[0].nees[0] = 1.0


def test_bad_requests(study, rig):
    with pytest.raises(ModelError, match="no filter 'kalman'"):
        covariance_truthfulness(study, ("kalman",))
    with pytest.raises(ModelError, match="bin_source"):
        covariance_truthfulness(study, bin_source="voltage")
    single = run_study(StudyConfig(rig, runs=1))
    with pytest.raises(ModelError, match="at least 2 runs"):
        covariance_truthfulness(single)
