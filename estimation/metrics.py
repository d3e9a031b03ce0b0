"""Accuracy figures of an estimate against the reference position.

The paper reports a single "error value" per filter without saying how it is computed;
given its sign, the mean signed error is the likely reading, so :class:`Metrics` gives
that (``estimate - reference``) together with the figures a user needs beside it.
Everything is in metres; centimetres appear only at the display edge.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import stats

#: The names scripts rely on (``--json``); add fields freely, never rename these.
METRIC_NAMES = ("mean_error_m", "mean_abs_error_m", "rmse_m", "max_abs_error_m", "missed_fraction")


class Metrics(NamedTuple):
    """Per run (scalars, or arrays of shape (B,) for a batch).

    Attributes
    ----------
    mean_error_m, mean_abs_error_m, rmse_m, max_abs_error_m : float or ndarray
        Of ``estimate - reference`` over the run, m.
    missed_fraction : float or ndarray
        Share of readings the filter could not use.
    bin_sq_error_sum_m2, bin_count : ndarray, shape (n_bins,) or (n_bins, B)
        Sum of squared errors and number of steps whose reading fell in each voltage
        bin (for per-bin RMSE, pooled over runs).
    """

    mean_error_m: np.ndarray
    mean_abs_error_m: np.ndarray
    rmse_m: np.ndarray
    max_abs_error_m: np.ndarray
    missed_fraction: np.ndarray
    bin_sq_error_sum_m2: np.ndarray
    bin_count: np.ndarray

    @property
    def per_bin_rmse_m(self) -> np.ndarray:
        """RMSE of the steps in each bin, pooled over runs, m (NaN for an empty bin)."""
        total = self.bin_sq_error_sum_m2 if self.bin_sq_error_sum_m2.ndim == 1 else self.bin_sq_error_sum_m2.sum(1)
        count = self.bin_count if self.bin_count.ndim == 1 else self.bin_count.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.sqrt(total / count)


def compute_metrics(x_hat_m, x_ref_m, bins, n_bins: int, observed) -> Metrics:
    """Metrics of an estimate, shape (T,) or (T, B), against the reference position.

    Parameters
    ----------
    x_hat_m, x_ref_m : ndarray
        Estimate and reference, m.
    bins : ndarray of int
        Voltage bin of each step's reading (-1: none).
    n_bins : int
    observed : ndarray of bool
        Steps whose reading was used.
    """
    error = np.asarray(x_hat_m, dtype=float) - np.asarray(x_ref_m, dtype=float)
    in_bin = bins[None] == np.arange(n_bins).reshape((n_bins,) + (1,) * error.ndim)
    return _frozen(Metrics(
        mean_error_m=error.mean(axis=0),
        mean_abs_error_m=np.abs(error).mean(axis=0),
        rmse_m=np.sqrt((error ** 2).mean(axis=0)),
        max_abs_error_m=np.abs(error).max(axis=0),
        missed_fraction=1.0 - np.asarray(observed, dtype=float).mean(axis=0),
        bin_sq_error_sum_m2=(in_bin * error[None] ** 2).sum(axis=1),
        bin_count=in_bin.sum(axis=1),
    ))


def _frozen(metrics: Metrics) -> Metrics:
    """The same metrics with read-only arrays (results are values)."""
    return Metrics(*(_read_only(np.asarray(a)) for a in metrics))


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


class Interval(NamedTuple):
    """A Monte Carlo mean with its confidence interval."""

    mean: float
    low: float
    high: float


def mean_interval(values, confidence: float = 0.95) -> Interval:
    """Mean of per-run values with a Student-t confidence interval (a point for one run)."""
    values = np.asarray(values, dtype=float)
    mean = float(values.mean())
    if values.size < 2:
        return Interval(mean, mean, mean)
    half = float(stats.t.ppf(0.5 + confidence / 2, values.size - 1) * values.std(ddof=1) / np.sqrt(values.size))
    return Interval(mean, mean - half, mean + half)
