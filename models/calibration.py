"""Sensor characterisation (the paper's section 2.2.1): samples -> curve + noise table.

Input: pairs of reference distance (from the encoder on the toothed rail) and sensor
voltage, as recorded while the cart moves slowly along the rail. Output: a
:class:`~ikf.core.sensor.SensorCurve` fitted on the valid far branch and a
:class:`~ikf.core.noise_table.NoiseTable` with per-voltage-bin statistics.

Real logs contain targets closer than the curve's peak (the fold-back branch) and
one-sided spikes from the emitter's current bursts, so the fit

1. finds the peak of the median voltage against distance and keeps the far side only
   (``min_distance``/``max_distance`` restrict the span further);
2. places curve knots at the medians of distance slices (for a monotone curve the median
   of ``V(L)`` is ``V(median L)``, and medians ignore spikes);
3. bins the residuals by the *noise-free* voltage of each sample, rejects outliers
   beyond five robust standard deviations (MAD), and reports the remaining samples'
   mean voltage, standard deviation, variance and count, with a chi-square confidence
   interval on each standard deviation.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import stats

from ikf.core.checks import check_array, check_scalar
from ikf.core.errors import CalibrationError, SensorModelError
from ikf.core.noise_table import NoiseTable, bin_of
from ikf.core.sensor import SensorCurve

#: The paper's binning: 10 equal intervals over 0.56-2.44 V.
PAPER_BINS = 10
PAPER_VMIN_V = 0.56
PAPER_VMAX_V = 2.44
#: Residuals further than this many robust standard deviations from the bin median are spikes.
OUTLIER_SIGMAS = 5.0
_MAD_TO_STD = 1.4826


class CalibrationResult(NamedTuple):
    """What :func:`calibrate` found.

    Attributes
    ----------
    sensor : SensorCurve
        The fitted far branch.
    table : NoiseTable
        Per-voltage-bin noise statistics.
    peak_distance_m : float
        Distance of the curve's peak (start of the fold-back region), m; NaN when the
        samples show no peak.
    samples_used : int
        Samples on the fitted branch inside the voltage span, after outlier rejection.
    outliers_rejected : int
        Samples rejected as spikes.
    samples_off_branch : int
        Samples dropped because they lay on the fold-back branch or outside the distance
        or voltage span.
    """

    sensor: SensorCurve
    table: NoiseTable
    peak_distance_m: float
    samples_used: int
    outliers_rejected: int
    samples_off_branch: int

    def to_json(self) -> dict:
        """What the calibration found, JSON-ready (the model file holds the curve and table)."""
        return {"sensor": self.sensor.to_dict(), "noise_table": self.table.to_dict(),
                "peak_distance_m": None if math.isnan(self.peak_distance_m) else self.peak_distance_m,
                "samples_used": self.samples_used, "outliers_rejected": self.outliers_rejected,
                "samples_off_branch": self.samples_off_branch}

    def to_pandas(self):
        """The noise table, one row per voltage bin (needs pandas)."""
        import pandas

        table = self.table
        columns = {"v_low": table.edges_v[:-1], "v_high": table.edges_v[1:], "mean_v": table.mean_v,
                   "std_v": table.std_v, "variance_v2": table.variance_v2, "count": table.count}
        if table.std_ci_v is not None:
            columns["std_ci_low_v"], columns["std_ci_high_v"] = table.std_ci_v[:, 0], table.std_ci_v[:, 1]
        return pandas.DataFrame(columns)


def std_confidence_interval(std, count, confidence: float = 0.95) -> np.ndarray:
    """Chi-square confidence interval on a Gaussian sample standard deviation.

    .. math::
        \\left[ s\\sqrt{\\frac{n-1}{\\chi^2_{1-\\alpha/2,\\,n-1}}},\\;
               s\\sqrt{\\frac{n-1}{\\chi^2_{\\alpha/2,\\,n-1}}} \\right]

    Parameters
    ----------
    std : array_like, shape (n_bins,)
    count : array_like, shape (n_bins,), each >= 2
    confidence : float

    Returns
    -------
    ndarray, shape (n_bins, 2)
    """
    std = np.asarray(std, dtype=float)
    dof = np.asarray(count, dtype=float) - 1.0
    alpha = 1.0 - confidence
    low = std * np.sqrt(dof / stats.chi2.ppf(1.0 - alpha / 2.0, dof))
    high = std * np.sqrt(dof / stats.chi2.ppf(alpha / 2.0, dof))
    return np.column_stack([low, high])


def _slice_medians(distance: np.ndarray, voltage: np.ndarray, slices: int):
    """Median distance and voltage in ``slices`` equal-count slices of sorted distance."""
    order = np.argsort(distance, kind="stable")
    parts_d = np.array_split(distance[order], slices)
    parts_v = np.array_split(voltage[order], slices)
    return (np.array([np.median(p) for p in parts_d]), np.array([np.median(p) for p in parts_v]),
            np.array([p[-1] for p in parts_d]))


#: Beyond these the numbers are almost surely in cm or mm, and mV: range sensors of this
#: kind reach a few metres and put out a few volts.
MAX_PLAUSIBLE_DISTANCE_M = 20.0
MAX_PLAUSIBLE_VOLTAGE_V = 12.0


def check_units(distance_m, voltage_v, error=CalibrationError) -> None:
    """Refuse distances and voltages whose size says they are not in metres and volts."""
    for name, values, limit, unit, hint in (
            ("distance", distance_m, MAX_PLAUSIBLE_DISTANCE_M, "m", "centimetres or millimetres"),
            ("voltage", voltage_v, MAX_PLAUSIBLE_VOLTAGE_V, "V", "millivolts")):
        if values is None:
            continue
        top = float(np.nanmax(np.abs(values))) if np.size(values) and np.isfinite(values).any() else 0.0
        if top > limit:
            raise error(f"{name} values up to {top:g} look like {hint}: ikf expects {unit}")


def find_peak(distance_m: np.ndarray, voltage_v: np.ndarray, slices: int = 60) -> float:
    """Distance (m) beyond which the median voltage only falls: the start of the far branch.

    Returns NaN if the median voltage falls from the first slice on (no fold-back in the
    samples).
    """
    slices = int(max(3, min(slices, distance_m.size // 50)))
    _, median_v, slice_end = _slice_medians(distance_m, voltage_v, slices)
    peak = int(np.argmax(median_v))
    return float("nan") if peak == 0 else float(slice_end[peak])


def calibrate(
    distance_m,
    voltage_v,
    *,
    bins: int = PAPER_BINS,
    vmin: float = PAPER_VMIN_V,
    vmax: float = PAPER_VMAX_V,
    edges_v=None,
    min_distance: float | None = None,
    max_distance: float | None = None,
    knots: int = 32,
    min_count: int = 30,
    confidence: float = 0.95,
    name: str = "calibrated sensor",
    source: str = "calibration samples",
) -> CalibrationResult:
    """Fit a sensor curve and a voltage-binned noise table to calibration samples.

    Parameters
    ----------
    distance_m : array_like, shape (n,)
        Reference distances, m.
    voltage_v : array_like, shape (n,)
        Sensor readings, V.
    bins, vmin, vmax : int, float, float
        Equal bins over ``[vmin, vmax]`` V (the paper: 10 over 0.56-2.44 V). Ignored when
        ``edges_v`` is given.
    edges_v : array_like, shape (bins + 1,), optional
        Explicit, strictly increasing bin edges, V.
    min_distance, max_distance : float, optional
        Restrict the fit to this distance span, m (the fold-back branch is found and
        dropped automatically either way).
    knots : int
        Number of curve knots on the branch (at least 3; fewer for sparse data).
    min_count : int
        A bin with fewer samples is an error.
    confidence : float
        Level of the confidence interval on each bin's standard deviation.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        On mismatched, non-finite or too few samples, a non-monotone branch, or a bin
        with fewer than ``min_count`` samples (the message names the bin).
    """
    distance = check_array("distance", distance_m, ndim=1, min_size=10, error=CalibrationError)
    voltage = check_array("voltage", voltage_v, shape=(distance.size,), error=CalibrationError)
    if edges_v is None:
        bins = int(bins)
        if bins < 1:
            raise CalibrationError(f"bins must be at least 1, got {bins}")
        vmin = check_scalar("vmin", vmin, error=CalibrationError)
        vmax = check_scalar("vmax", vmax, error=CalibrationError)
        if not vmax > vmin:
            raise CalibrationError(f"vmax ({vmax} V) must exceed vmin ({vmin} V)")
        edges_v = np.linspace(vmin, vmax, bins + 1)
    edges = check_array("bin edges", edges_v, ndim=1, min_size=2, increasing=True, error=CalibrationError)
    if (distance <= 0).any():
        k = int(np.argmax(distance <= 0))
        raise CalibrationError(f"distance must be > 0 m, got {float(distance[k])!r} at row {k}")
    check_units(distance, voltage, CalibrationError)

    keep = np.ones(distance.size, dtype=bool)
    if min_distance is not None:
        keep &= distance >= check_scalar("min_distance", min_distance, positive=True, error=CalibrationError)
    if max_distance is not None:
        keep &= distance <= check_scalar("max_distance", max_distance, positive=True, error=CalibrationError)
    if keep.sum() < 10:
        raise CalibrationError(
            f"only {int(keep.sum())} samples lie between min_distance and max_distance; need at least 10"
        )
    peak = find_peak(distance[keep], voltage[keep])
    if np.isfinite(peak):
        keep &= distance > peak
    branch_d, branch_v = distance[keep], voltage[keep]
    n_knots = int(max(3, min(knots, branch_d.size // 100)))
    if branch_d.size < 3 * n_knots:
        raise CalibrationError(f"only {branch_d.size} samples on the far branch; need at least {3 * n_knots}")
    knot_d, knot_v, _ = _slice_medians(branch_d, branch_v, n_knots)
    try:
        sensor = SensorCurve(knot_d, knot_v, name=name)
    except SensorModelError as exc:  # the slice medians are not monotone
        raise CalibrationError(
            f"the median voltage does not fall steadily with distance ({exc}); the readings are "
            "too noisy for the number of knots, or the span still includes the fold-back "
            "branch: set --min-distance above the peak"
        ) from exc

    # Noise: residuals about the curve, binned by each sample's noise-free voltage.
    d_lo, d_hi = sensor.distance_span_m
    on_curve = (branch_d >= d_lo) & (branch_d <= d_hi)
    branch_d, branch_v = branch_d[on_curve], branch_v[on_curve]
    clean_v = sensor.voltage(branch_d)
    residual = branch_v - clean_v
    n_bins = edges.size - 1
    bins = bin_of(edges, clean_v)
    mean_v, std_v, count = np.empty(n_bins), np.empty(n_bins), np.zeros(n_bins, dtype=np.int64)
    rejected = 0
    problems = []
    for b in range(n_bins):
        r = residual[bins == b]
        v = branch_v[bins == b]
        if r.size >= 2:
            centre = np.median(r)
            scale = _MAD_TO_STD * np.median(np.abs(r - centre))
            inlier = np.abs(r - centre) <= OUTLIER_SIGMAS * scale if scale > 0 else np.ones(r.size, bool)
            rejected += int(r.size - inlier.sum())
            r, v = r[inlier], v[inlier]
        count[b] = r.size
        if r.size < max(min_count, 2):
            problems.append(f"bin {b} ({edges[b]:.3f}-{edges[b + 1]:.3f} V) has {r.size} samples")
            continue
        mean_v[b] = v.mean()
        std_v[b] = r.std(ddof=1)
    if problems:
        raise CalibrationError(
            "too few samples (minimum " + str(min_count) + "): " + "; ".join(problems)
            + f". The fitted branch spans {d_lo:.3f}-{d_hi:.3f} m, "
            f"{float(sensor.voltage(d_hi)):.3f}-{float(sensor.voltage(d_lo)):.3f} V"
        )
    table = NoiseTable(
        edges_v=edges, mean_v=mean_v, std_v=std_v, count=count,
        std_ci_v=std_confidence_interval(std_v, count, confidence), confidence=confidence,
        source=source, distance_span_m=(d_lo, d_hi),
    )
    used = int(count.sum())
    return CalibrationResult(sensor, table, peak, used, rejected, int(distance.size - used - rejected))
