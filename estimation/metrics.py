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
    return metrics_from_sums(metric_sums(x_hat_m, x_ref_m, bins, n_bins, observed))


class MetricSums(NamedTuple):
    """What :class:`Metrics` is made of, summed over time: parts of a run add up (:func:`add_sums`).

    For a run produced piece by piece (a co-simulation streaming to its file), each piece's
    sums are added and :func:`metrics_from_sums` gives the run's metrics in bounded memory.

    Attributes
    ----------
    steps : int
    error_sum_m, abs_error_sum_m, sq_error_sum_m2, max_abs_error_m, observed_count : ndarray, shape () or (B,)
    bin_sq_error_sum_m2, bin_count : ndarray, shape (n_bins,) or (n_bins, B)
    scored_steps : ndarray, shape () or (B,)
        Steps with a reference (a recorded truth that drops out scores fewer than ``steps``).
    """

    steps: int
    error_sum_m: np.ndarray
    abs_error_sum_m: np.ndarray
    sq_error_sum_m2: np.ndarray
    max_abs_error_m: np.ndarray
    observed_count: np.ndarray
    bin_sq_error_sum_m2: np.ndarray
    bin_count: np.ndarray
    scored_steps: np.ndarray


def metric_sums(x_hat_m, x_ref_m, bins, n_bins: int, observed) -> MetricSums:
    """The sums of :class:`MetricSums` over the steps given (same arguments as :func:`compute_metrics`).

    A NaN reference (a recorded log whose truth drops out) leaves its step out of the error
    sums, counted in ``scored``; the missed fraction stays over every step."""
    error = np.asarray(x_hat_m, dtype=float) - np.asarray(x_ref_m, dtype=float)
    if error.shape[0] == 0:
        raise ValueError("no steps to measure")
    scored = ~np.isnan(np.asarray(x_ref_m, dtype=float)) & np.ones(error.shape, dtype=bool)
    error = np.where(scored, error, 0.0)
    in_bin = (bins[None] == np.arange(n_bins).reshape((n_bins,) + (1,) * error.ndim)) & scored[None]
    absolute = np.abs(error)
    return MetricSums(
        steps=int(error.shape[0]),
        error_sum_m=error.sum(axis=0),
        abs_error_sum_m=absolute.sum(axis=0),
        sq_error_sum_m2=(error ** 2).sum(axis=0),
        max_abs_error_m=absolute.max(axis=0),
        observed_count=np.asarray(observed, dtype=float).sum(axis=0),
        bin_sq_error_sum_m2=(in_bin * error[None] ** 2).sum(axis=1),
        bin_count=in_bin.sum(axis=1),
        scored_steps=scored.sum(axis=0),
    )


def add_sums(a: MetricSums | None, b: MetricSums) -> MetricSums:
    """The sums of two consecutive parts of one run (``a`` None: just ``b``)."""
    if a is None:
        return b
    return MetricSums(a.steps + b.steps, a.error_sum_m + b.error_sum_m, a.abs_error_sum_m + b.abs_error_sum_m,
                      a.sq_error_sum_m2 + b.sq_error_sum_m2, np.maximum(a.max_abs_error_m, b.max_abs_error_m),
                      a.observed_count + b.observed_count, a.bin_sq_error_sum_m2 + b.bin_sq_error_sum_m2,
                      a.bin_count + b.bin_count, a.scored_steps + b.scored_steps)


def metrics_from_sums(sums: MetricSums) -> Metrics:
    """The :class:`Metrics` of a run from its :class:`MetricSums`."""
    n, scored = sums.steps, sums.scored_steps
    return _frozen(Metrics(
        mean_error_m=sums.error_sum_m / scored,
        mean_abs_error_m=sums.abs_error_sum_m / scored,
        rmse_m=np.sqrt(sums.sq_error_sum_m2 / scored),
        max_abs_error_m=sums.max_abs_error_m,
        missed_fraction=1.0 - sums.observed_count / n,
        bin_sq_error_sum_m2=sums.bin_sq_error_sum_m2,
        bin_count=sums.bin_count,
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
