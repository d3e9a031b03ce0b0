"""Does the filter's covariance tell the truth? P(k) against the Monte Carlo error variance.

Along the paper's scenario (a :func:`ikf.estimation.study.run_study` result, runs on the
trailing axis), for each filter:

- the mean over runs of the filter's own posterior variance :math:`\\bar P(k)`;
- the empirical mean-square error :math:`\\hat\\sigma^2(k) = \\frac1N \\sum_i
  \\tilde x_i(k)^2` of the estimate :math:`\\tilde x = \\hat x - x_{ref}` (which is
  :math:`-(e - \\hat e)`, the filter's state error with its sign flipped);
- the average normalised estimation error squared,
  :math:`\\overline{\\mathrm{NEES}}(k) = \\frac1N \\sum_i \\tilde x_i(k)^2 / P_i(k)`.
  For a consistent filter :math:`N\\,\\overline{\\mathrm{NEES}}(k) \\sim \\chi^2_N`, so
  it lies in :math:`[\\chi^2_{N}(\\alpha/2) / N,\\ \\chi^2_{N}(1-\\alpha/2) / N]` at
  about :math:`1-\\alpha` of the steps; above it the filter is over-confident (its P is
  too small), below it under-confident;
- the NEES averaged per voltage bin, with the same band for the number of samples in
  the bin. Samples of one run are correlated in time, so the per-bin band is narrower
  than the truth and only a guide; the per-step band is exact.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import stats

from ikf.core.checks import check_scalar
from ikf.core.errors import ModelError


class FilterTruth(NamedTuple):
    """Covariance truthfulness of one filter over a Monte Carlo batch.

    Attributes
    ----------
    name : str
    mean_p_m2 : ndarray, shape (T,)
        Mean over runs of the filter's posterior variance, m^2.
    empirical_mse_m2 : ndarray, shape (T,)
        Mean over runs of the squared estimate error, m^2 (what P should equal).
    mean_error_m : ndarray, shape (T,)
        Mean over runs of the estimate error, m (a bias P does not account for).
    nees : ndarray, shape (T,)
        Average NEES over runs at each step.
    inside_band : float
        Fraction of steps whose average NEES lies in the band.
    above_band : float
        Fraction above it (over-confident).
    per_bin_nees : ndarray, shape (n_bins,)
        Mean NEES over the samples whose bin (see ``bin_source``) is each bin; NaN if none.
    per_bin_mse_m2, per_bin_mean_p_m2 : ndarray, shape (n_bins,)
        Mean-square error and mean P over the same samples, m^2.
    per_bin_count : ndarray of int, shape (n_bins,)
    per_bin_band : ndarray, shape (n_bins, 2)
        Chi-square band for each bin's sample count (see the module note).
    mean_nees : float
        NEES averaged over all steps and runs.
    """

    name: str
    mean_p_m2: np.ndarray
    empirical_mse_m2: np.ndarray
    mean_error_m: np.ndarray
    nees: np.ndarray
    inside_band: float
    above_band: float
    per_bin_nees: np.ndarray
    per_bin_mse_m2: np.ndarray
    per_bin_mean_p_m2: np.ndarray
    per_bin_count: np.ndarray
    per_bin_band: np.ndarray
    mean_nees: float

    def to_json(self) -> dict:
        """Per-bin and summary figures (the per-step arrays are left to the caller)."""
        clean = lambda a: [None if not np.isfinite(x) else float(x) for x in a]  # noqa: E731
        return {"mean_nees": self.mean_nees, "inside_band": self.inside_band, "above_band": self.above_band,
                "per_bin_nees": clean(self.per_bin_nees), "per_bin_mse_m2": clean(self.per_bin_mse_m2),
                "per_bin_mean_p_m2": clean(self.per_bin_mean_p_m2),
                "per_bin_count": [int(c) for c in self.per_bin_count],
                "per_bin_band": [clean(b) for b in self.per_bin_band]}


class Truthfulness(NamedTuple):
    """Covariance truthfulness of several filters on one study.

    Attributes
    ----------
    time_s : ndarray, shape (T,)
    runs : int
    confidence : float
    band : tuple of float
        ``(low, high)`` band of the per-step average NEES for ``runs`` runs.
    bin_source : str
        ``"truth"``: samples are binned by the noise-free voltage at the true position;
        ``"reading"``: by the bin of the reading itself.
    bin_edges_v : ndarray, shape (n_bins + 1,)
    bin_of_step : ndarray of int, shape (T, runs)
        The bin of each sample (-1 outside the table or missed).
    filters : tuple of FilterTruth
    """

    time_s: np.ndarray
    runs: int
    confidence: float
    band: tuple
    bin_source: str
    bin_edges_v: np.ndarray
    bin_of_step: np.ndarray
    filters: tuple

    def filter(self, name: str) -> FilterTruth:
        """The figures of the filter ``name``."""
        for f in self.filters:
            if f.name == name:
                return f
        raise ModelError(f"no filter {name!r} in this analysis; have {', '.join(f.name for f in self.filters)}")

    def to_json(self) -> dict:
        return {"runs": self.runs, "confidence": self.confidence, "band": list(self.band),
                "bin_source": self.bin_source, "bin_edges_v": self.bin_edges_v.tolist(),
                "filters": {f.name: f.to_json() for f in self.filters}}


def chi2_band(samples: int, confidence: float = 0.95) -> tuple[float, float]:
    """Band of the average of ``samples`` independent chi-square(1) variables.

    .. math:: \\left[\\chi^2_{n}\\!\\left(\\tfrac{1-c}{2}\\right) / n,\\
              \\chi^2_{n}\\!\\left(\\tfrac{1+c}{2}\\right) / n\\right]
    """
    n = int(samples)
    if n < 1:
        return (float("nan"), float("nan"))
    alpha = 1.0 - confidence
    return (float(stats.chi2.ppf(alpha / 2, n) / n), float(stats.chi2.ppf(1 - alpha / 2, n) / n))


def covariance_truthfulness(study_result, filters=("conventional", "proposed"), *, confidence: float = 0.95,
                            bin_source: str = "truth") -> Truthfulness:
    """P(k) against the empirical error variance, and NEES, for filters of a study.

    Parameters
    ----------
    study_result : ikf.estimation.study.StudyResult
        A Monte Carlo study (batch arrays of shape (T, runs)).
    filters : sequence of str
        Names in ``study_result.estimates``.
    confidence : float
        Level of the chi-square bands (default 0.95).
    bin_source : {"truth", "reading"}
        How samples are assigned to voltage bins: by the noise-free voltage at the true
        position (default: free of the selection effect of binning by the noisy reading
        itself), or by the reading's own bin.

    Returns
    -------
    Truthfulness

    Raises
    ------
    ModelError
        An unknown filter name, a study without a truth or with a single run.
    """
    confidence = check_scalar("confidence", confidence, positive=True, error=ModelError)
    if not confidence < 1:
        raise ModelError(f"confidence must lie in (0, 1), got {confidence!r}")
    if bin_source not in ("truth", "reading"):
        raise ModelError(f"bin_source must be 'truth' or 'reading', got {bin_source!r}")
    log = study_result.log
    if log.x_ref_m is None:
        raise ModelError("covariance truthfulness needs the reference (truth) position")
    if log.n_runs is None or log.n_runs < 2:
        raise ModelError("covariance truthfulness needs a Monte Carlo batch of at least 2 runs")
    unknown = [name for name in filters if name not in study_result.estimates]
    if unknown:
        raise ModelError(f"no filter {unknown[0]!r} in the study; have {', '.join(study_result.estimates)}")
    config = study_result.config
    table = config.table if config.table is not None else config.rig.table
    runs = log.n_runs
    x_ref = log.x_ref_m
    if bin_source == "truth":
        bins = table.bin_index(config.rig.sensor.voltage(x_ref))
    else:
        bins = study_result.estimates[filters[0]].observations.bin
    band = chi2_band(runs, confidence)
    out = []
    for name in filters:
        est = study_result.estimates[name]
        err = est.x_hat_m - x_ref
        p = est.result.p_post
        nees_samples = err ** 2 / p
        nees = nees_samples.mean(axis=1)
        per_bin = np.full(table.n_bins, np.nan)
        mse_bin = np.full(table.n_bins, np.nan)
        p_bin = np.full(table.n_bins, np.nan)
        count = np.zeros(table.n_bins, dtype=np.int64)
        bands = np.full((table.n_bins, 2), np.nan)
        for b in range(table.n_bins):
            mask = bins == b
            count[b] = int(mask.sum())
            if count[b]:
                per_bin[b] = nees_samples[mask].mean()
                mse_bin[b] = (err[mask] ** 2).mean()
                p_bin[b] = p[mask].mean()
                bands[b] = chi2_band(count[b], confidence)
        for a in (per_bin, mse_bin, p_bin, count, bands):
            a.setflags(write=False)
        arrays = [p.mean(axis=1), (err ** 2).mean(axis=1), err.mean(axis=1), nees]
        for a in arrays:
            a.setflags(write=False)
        out.append(FilterTruth(
            name=name, mean_p_m2=arrays[0], empirical_mse_m2=arrays[1], mean_error_m=arrays[2], nees=nees,
            inside_band=float(np.mean((nees >= band[0]) & (nees <= band[1]))),
            above_band=float(np.mean(nees > band[1])),
            per_bin_nees=per_bin, per_bin_mse_m2=mse_bin, per_bin_mean_p_m2=p_bin, per_bin_count=count,
            per_bin_band=bands, mean_nees=float(nees_samples.mean())))
    bins = np.asarray(bins)
    bins.setflags(write=False)
    return Truthfulness(time_s=log.time_s, runs=runs, confidence=confidence, band=band, bin_source=bin_source,
                        bin_edges_v=table.edges_v, bin_of_step=bins, filters=tuple(out))
