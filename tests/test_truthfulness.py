"""Covariance truthfulness on the paper's scenario: NEES by hand, chi-square bands by
simulation, and the finding the gain table predicts."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.steady_state import gain_table
from estimation.study import StudyConfig, run_study
from estimation.truthfulness import chi2_band, covariance_truthfulness
from ikf.errors import ModelError

RUNS = 40


@pytest.fixture(scope="module")
def study(rig):
    return run_study(StudyConfig(rig, runs=RUNS, seed=3))


@pytest.fixture(scope="module")
def truth(study):
    return covariance_truthfulness(study)


def test_per_step_figures_by_hand(study, truth):
    assert truth.runs == RUNS and [f.name for f in truth.filters] == ["conventional", "proposed"]
    for f in truth.filters:
        est = study.estimates[f.name]
        err = est.x_hat_m - study.log.x_ref_m
        p = est.result.p_post
        for k in (0, 100, 500, study.log.n_steps - 1):
            assert f.nees[k] == pytest.approx(np.mean([err[k, i] ** 2 / p[k, i] for i in range(RUNS)]), rel=1e-12)
            assert f.empirical_mse_m2[k] == pytest.approx(np.mean(err[k] ** 2), rel=1e-12)
            assert f.mean_p_m2[k] == pytest.approx(np.mean(p[k]), rel=1e-12)
        assert f.inside_band + f.above_band <= 1


def test_per_bin_figures_by_hand(study, truth, sensor, table):
    f = truth.filter("conventional")
    est = study.estimates["conventional"]
    err = est.x_hat_m - study.log.x_ref_m
    bins = table.bin_index(sensor.voltage(study.log.x_ref_m))
    for b in range(table.n_bins):
        mask = bins == b
        assert f.per_bin_count[b] == mask.sum()
        if mask.any():
            assert f.per_bin_nees[b] == pytest.approx(np.mean(err[mask] ** 2 / est.result.p_post[mask]), rel=1e-12)
        else:
            assert np.isnan(f.per_bin_nees[b])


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
