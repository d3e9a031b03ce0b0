"""Sensor characterisation (the paper's section 2.2.1): samples -> curve + noise table.

Input: pairs of reference distance and sensor reading (a voltage for an IR sensor, the
ranger's own unit for a linear one), as recorded while a rig drives along a line. Output:
a :class:`~ikf.core.sensor.SensorCurve` fitted on the valid branch and a
:class:`~ikf.core.noise_table.NoiseTable` with per-bin statistics and a continuous noise
fit. Real logs have NaN cells, rows in any order, repeated distances (the rig stops),
targets closer than the curve's peak (the fold-back branch), a far end where the output
flattens into its noise, and heavy-tailed spikes. With defaults only, the fit

1. drops rows with a non-finite or non-positive cell and sorts by distance;
2. finds the valid branch at both ends: from the peak of the chunk medians (the fold-back
   peak, or the end of a ranger's dead zone) to the distance beyond which the readings no
   longer fall significantly compared with their noise (one-sided Kendall tests at
   :data:`BRANCH_P_VALUE` on windows of bounded length, :data:`FAR_TEST_CHUNKS`, each
   also falling by :data:`FAR_MIN_FALL` noise stds: a long flat stretch beyond a short
   branch, or a slow drift there, neither hides the end nor stretches the branch), each
   end placed by a profile fit of a knee into a flat stretch (:func:`find_branch`);
   ``min_distance``/``max_distance`` restrict this further;
3. fits the curve by robust nonlinear least squares (``soft_l1`` loss, residuals scaled by
   the local noise): the Sharp form ``V = a/(L + b) + c``, a monotone PCHIP spline, or a
   line; ``auto`` picks the simplest form whose 5-fold cross-validated residual is within
   :data:`AUTO_TOLERANCE` of the best;
4. bins the samples by their noise-free reading over the branch's span (equal width, or
   equal count), rejects spikes beyond :data:`OUTLIER_SIGMAS` robust standard deviations
   (iterated, with the truncation's consistency factor), and reports per bin the mean
   reading, standard deviation (the sum of squares divided by the degrees of freedom left
   after the bin's quadratic trend and the curve's own share, :func:`curve_dof`) with
   Bonett's kurtosis-adjusted confidence interval (valid for non-normal samples), variance,
   count and spike fraction; then fits a smooth std against the reading (distance for a
   linear sensor);
5. reads the rig's habits from the rows' time order: rows that share one noise sample (a
   logger faster than the sensor updates) count as fewer samples in the intervals
   (:func:`noise_dependence`); the reference distance's own noise is taken out of the
   bins' stds (:func:`reference_noise`); a reading that lags the reference is shifted back
   (:func:`reference_lag`); a reference's out-of-range code is dropped first
   (:func:`reference_code`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import optimize, stats

from ikf.core.checks import check_array, check_scalar
from ikf.core.errors import CalibrationError, SensorModelError
from ikf.core.noise_table import NoiseFit, NoiseTable, bin_of
from ikf.core.sensor import SensorCurve, linear_reading, sharp_voltage

#: Fewest usable samples a calibration takes: three bins of 30 on the valid branch, and enough
#: beside it to tell where the readings fall (a test of a fall needs 60).
MIN_SAMPLES = 100
#: Rows with a distance <= 0 (a reference that lost the target) are dropped while they are at
#: most this share of the rows; more, and the column is no distance from the sensor.
MAX_NOT_POSITIVE_SHARE = 0.5
#: The paper's binning: 10 equal intervals over 0.56-2.44 V (the built-in sensor's table).
PAPER_BINS = 10
PAPER_VMIN_V = 0.56
PAPER_VMAX_V = 2.44
#: Residuals further than this many robust standard deviations from the bin median are spikes.
OUTLIER_SIGMAS = 4.0
_MAD_TO_STD = 1.4826
#: Parameters of the quadratic in distance taken out of each bin's residuals (what is left
#: of the curve's misfit inside one bin); the std's degrees of freedom are count minus these.
TREND_PARAMETERS = 3
#: The choices of ``curve``; ``auto`` tries the others, simplest first.
CURVES = ("auto", "sharp", "spline", "linear")
_SIMPLEST_FIRST = ("linear", "sharp", "spline")
#: ``auto`` keeps the simplest form whose cross-validated residual is within this fraction of the best.
AUTO_TOLERANCE = 0.01
CV_FOLDS = 5
#: A curve asked for with ``curve`` whose residual RMS exceeds this many local noise stds
#: (each residual clipped at OUTLIER_SIGMAS) does not describe the sensor: an error.
MAX_MISFIT = 2.0
#: One-sided Kendall test level for "the readings still fall" at the branch ends.
BRANCH_P_VALUE = 1e-5
#: The far end's test windows, in chunks: the last chunk from which the readings fall over
#: one of these (significantly, and by at least FAR_MIN_FALL local noise stds from the
#: window's first quarter to its last) bounds the far end's knee from below; the knee fit
#: then sees the flat stretch up to FAR_FLAT_CHUNKS chunks from there, or as many chunks as
#: lie between the near end and there if more (a long flat stretch, or a slow drift beyond
#: the branch, neither hides the fall nor draws the knee outwards).
FAR_TEST_CHUNKS = (5, 10, 20, 40)
FAR_MIN_FALL = 1.0
FAR_FLAT_CHUNKS = 20
#: Number of equal-count chunks of the sorted samples the branch search works on.
CHUNKS = 100
#: Most samples a fit or a test uses (a deterministic stride through the sorted samples beyond).
MAX_FIT_SAMPLES = 20_000
MAX_TEST_SAMPLES = 3000
#: Most evaluations of the Sharp fit that straightens the curve for the far end's knee
#: fit (only its ``b`` is used, roughly; a line runs ``b`` to its bound slowly).
SHAPE_EVALUATIONS = 40
#: Most knee distances the branch ends' profile fit tries.
KINK_CANDIDATES = 100
#: Where the far end's knee fit starts, as fractions of the way from the near end to the
#: last significant fall; the widest window whose fit near the knee (on the narrowest
#: window's samples) is as good as the narrowest's wins.
FAR_WINDOWS = (0.1, 0.3, 0.5, 0.7)
#: A near knee this close to the sweep's first sample, as a share of the sweep's span, is the
#: branch's start there: the samples before it are the rig standing at its start on the branch
#: (a cluster at one distance fits a knee, or a peak, anywhere beside it), not a flat top or a
#: fold-back (a sweep that starts inside the fold-back spans more before its peak).
NEAR_CLUSTER_SHARE = 0.002
BINS_BY = ("auto", "width", "count")
#: With ``bins`` not given, a branch with too few samples for :data:`PAPER_BINS` bins of
#: ``min_count`` each gets fewer bins, down to this many (fewer is an error that names the bins).
MIN_AUTO_BINS = 3
#: The readings' lowest (highest) value is a rail where the converter saturates if at least
#: this share of the rows, and at least 10, read exactly it, :data:`RAIL_RATIO` times as many
#: as read any of the ten values next to it.
RAIL_SHARE = 0.005
RAIL_RATIO = 5.0
#: ... or, whatever its neighbours' counts, if it lies more than this many of the readings'
#: median steps apart from the next reading.
RAIL_GAP = 5.0
#: Stretches of distance (of the :data:`CHUNKS` equal-count chunks) with more than
#: RAIL_CORE_SHARE of their readings at a rail are saturated, and so are the chunks next to
#: them with more than RAIL_CHUNK_SHARE: the readings there that are not at the rail are
#: censored too (their mean biased, their spread too small). A spike clipped at a rail
#: elsewhere cuts nothing.
RAIL_CORE_SHARE = 0.1
RAIL_CHUNK_SHARE = 0.01
#: ... and where rail readings are scattered over most chunks (the median chunk has some),
#: the thresholds are at least this many times that typical share, on shares smoothed over five chunks.
SCATTERED_RAIL_RATIO = 3.0
#: Rail readings rarer than one a chunk (the median chunk has none) count as scattered too
#: when more than this share of the unsaturated chunks that read far from the rail (over half
#: the largest distance of a chunk's median from it) hold one; their mean share is the typical one.
SCATTERED_RAIL_CHUNKS = 0.1


class Branch(NamedTuple):
    """The valid branch :func:`find_branch` found.

    Attributes
    ----------
    near_m, far_m : float
        Its ends, m.
    peak_m : float
        Distance of the chunk-median peak (fold-back peak or end of a dead zone), m; NaN
        when the readings fall from the first sample on.
    dropped_near, dropped_far : int
        Samples closer than ``near_m`` and farther than ``far_m``.
    rising : bool
        Whether the reading rises with distance (a linear ranger) rather than falling.
    """

    near_m: float
    far_m: float
    peak_m: float
    dropped_near: int
    dropped_far: int
    rising: bool


class CurveChoice(NamedTuple):
    """Which curve form was fitted and why.

    Attributes
    ----------
    form : str
    reason : str
        One line: asked for, or the cross-validated residuals ``auto`` compared.
    cv_residual : dict
        ``{form: cross-validated residual RMS in local noise stds}`` (``auto`` only; 1.0
        means the curve is exact within the noise).
    """

    form: str
    reason: str
    cv_residual: dict


class CalibrationSamples(NamedTuple):
    """The usable samples, sorted by distance, and what became of each (for plots).

    Attributes
    ----------
    distance_m, reading : ndarray, shape (n,)
    on_branch : ndarray of bool, shape (n,)
        Inside the valid branch, the distance overrides and the bins' span.
    spike : ndarray of bool, shape (n,)
        Rejected as a spike.
    """

    distance_m: np.ndarray
    reading: np.ndarray
    on_branch: np.ndarray
    spike: np.ndarray


class CalibrationResult(NamedTuple):
    """What :func:`calibrate` found.

    Attributes
    ----------
    sensor : SensorCurve
        The fitted valid branch.
    table : NoiseTable
        Per-bin noise statistics and the continuous fit.
    branch : Branch
    curve : CurveChoice
    spike_fraction : ndarray, shape (n_bins,)
        Fraction of each bin's samples rejected as spikes.
    samples_total, samples_not_finite : int
        Rows given, and rows dropped for a non-finite or non-positive cell.
    samples_used : int
        Samples behind the noise table (on the branch, in the bins, not spikes).
    outliers_rejected : int
        Samples rejected as spikes.
    samples_off_branch : int
        Usable samples dropped because they lay off the branch or outside the overrides
        or the bins' span.
    bins_by : str
        ``"width"`` or ``"count"`` (or ``"given"`` for explicit edges or vmin/vmax).
    samples : CalibrationSamples
    rails : tuple of float
        ``(low, high)`` reading at which the converter saturated, NaN for none (:func:`saturation`).
    samples_at_rail : int
        Samples reading exactly a rail (counted in ``samples_off_branch``).
    bins_note : str
        Why there are fewer bins than :data:`PAPER_BINS` when ``bins`` was not given
        (empty otherwise).
    dependence : Dependence
        How many consecutive rows share one sample of the noise (a logger faster than the
        sensor updates its output): the confidence intervals count that many times fewer
        samples (:func:`noise_dependence`).
    reference_code : float
        The reference's out-of-range code found among the distances, m (NaN for none,
        :func:`reference_code`).
    samples_at_code : int
        Rows dropped for reading it (not counted in ``samples_not_finite``).
    reference : ReferenceNoise
        The reference distance's own noise and each bin's share of it, taken out of the
        bins' stds (:func:`reference_noise`).
    lag : Lag
        The readings' lag behind the reference, taken out of the distances (:func:`reference_lag`).
    notes : tuple of str
        What a user should hear of, one line each: what reading the samples' file did (rows it
        could not read and skipped: :attr:`ikf.io.Columns.notes`), and bins whose std was raised
        to the reading's rounding, step/sqrt(12) (:func:`reading_step`).
    """

    sensor: SensorCurve
    table: NoiseTable
    branch: Branch
    curve: CurveChoice
    spike_fraction: np.ndarray
    samples_total: int
    samples_not_finite: int
    samples_used: int
    outliers_rejected: int
    samples_off_branch: int
    bins_by: str
    samples: CalibrationSamples
    rails: tuple = (float("nan"), float("nan"))
    samples_at_rail: int = 0
    bins_note: str = ""
    dependence: "Dependence | None" = None
    reference_code: float = float("nan")
    samples_at_code: int = 0
    reference: "ReferenceNoise | None" = None
    lag: "Lag | None" = None
    notes: tuple = ()

    @property
    def peak_distance_m(self) -> float:
        """Distance of the fold-back peak, m (NaN if none in the samples)."""
        return self.branch.peak_m

    @property
    def sensor_kind(self) -> str:
        """``"linear"`` for a linear curve, else ``"ir"`` (a Sharp-type analog IR ranger)."""
        return "linear" if self.curve.form == "linear" else "ir"

    def to_json(self) -> dict:
        """The model file's ``"calibration"`` section (JSON-ready; NaN becomes None)."""
        b = self.branch
        return {
            "sensor_kind": self.sensor_kind,
            "reading_unit": self.sensor.unit,
            "curve_form": self.curve.form,
            "curve_parameters": list(self.sensor.parameters),
            "curve_choice": self.curve.reason,
            "cv_residual_noise_stds": self.curve.cv_residual,
            "valid_branch": {"near_m": b.near_m, "far_m": b.far_m,
                             "peak_distance_m": None if np.isnan(b.peak_m) else b.peak_m,
                             "samples_dropped_near": b.dropped_near, "samples_dropped_far": b.dropped_far,
                             "reading_rises_with_distance": b.rising},
            "bins": {"count": self.table.n_bins, "by": self.bins_by, "edges": self.table.edges_v.tolist(),
                     "note": self.bins_note},
            "spike_fraction": self.spike_fraction.tolist(),
            "samples": {"total": self.samples_total, "dropped_not_finite": self.samples_not_finite,
                        "used": self.samples_used, "rejected_as_spikes": self.outliers_rejected,
                        "off_branch": self.samples_off_branch, "at_rail": self.samples_at_rail,
                        "at_reference_code": self.samples_at_code},
            "reference_code_m": None if np.isnan(self.reference_code) else self.reference_code,
            "reference_noise": None if self.reference is None else self.reference.to_json(),
            "reading_lag": None if self.lag is None else self.lag.to_json(),
            "rails": [None if np.isnan(r) else r for r in self.rails],
            "noise_dependence": None if self.dependence is None else self.dependence.to_json(),
            # kept for files of version 1
            "samples_used": self.samples_used, "outliers_rejected": self.outliers_rejected,
            "samples_off_branch": self.samples_off_branch,
            "peak_distance_m": None if np.isnan(b.peak_m) else b.peak_m,
        }

    def to_pandas(self):
        """The noise table, one row per voltage bin (needs pandas)."""
        from ikf.text import pandas_module

        pandas = pandas_module()
        table = self.table
        columns = {"v_low": table.edges_v[:-1], "v_high": table.edges_v[1:], "mean_v": table.mean_v,
                   "std_v": table.std_v, "variance_v2": table.variance_v2, "count": table.count}
        if table.std_ci_v is not None:
            columns["std_ci_low_v"], columns["std_ci_high_v"] = table.std_ci_v[:, 0], table.std_ci_v[:, 1]
        return pandas.DataFrame(columns)


def std_confidence_interval(std, count, confidence: float = 0.95, fitted=1, kurtosis=None,
                            dependence=1.0) -> np.ndarray:
    """Confidence interval on a sample standard deviation, Gaussian or not.

    With ``nu = (count - fitted) / dependence`` degrees of freedom: for Gaussian samples (``kurtosis``
    not given) the exact chi-square interval

    .. math::
        \\left[ s\\sqrt{\\nu / \\chi^2_{1-\\alpha/2,\\,\\nu}},\\;
               s\\sqrt{\\nu / \\chi^2_{\\alpha/2,\\,\\nu}} \\right];

    given each bin's sample ``kurtosis``, Bonett's (2006) interval, valid for non-normal
    samples (a bin's mixture of noise levels, quantisation, what is left of the spikes):
    ``ln(c s^2) +- z se`` with ``se = c sqrt((kurtosis - (n - 3)/n) / (n - 1))``,
    ``c = n / (n - z)``, ``n = nu + 1``, ``z`` the normal quantile (D. G. Bonett,
    Computational Statistics & Data Analysis 50 (2006) 775-782).

    Parameters
    ----------
    std : array_like, shape (n_bins,)
    count : array_like, shape (n_bins,), each > ``fitted``
    confidence : float
    fitted : float or array_like, shape (n_bins,)
        Degrees of freedom taken before the std (1: the mean; 3 plus the curve's share: a
        quadratic trend about a curve fitted to the same samples).
    kurtosis : array_like, shape (n_bins,), optional
        Sample kurtosis (3 for a Gaussian) of each bin's residuals.
    dependence : float or array_like, shape (n_bins,)
        Samples per independent one (1: independent samples; more for samples that share
        their noise, :func:`noise_dependence`): the variance of the sum of squares is that
        many times an independent sample's.

    Returns
    -------
    ndarray, shape (n_bins, 2)
        Always containing ``std``.
    """
    std = np.asarray(std, dtype=float)
    dof = np.maximum((np.asarray(count, dtype=float) - np.asarray(fitted, dtype=float))
                     / np.maximum(np.asarray(dependence, dtype=float), 1.0), 1.0)
    alpha = 1.0 - confidence
    if kurtosis is None:
        low = std * np.sqrt(dof / stats.chi2.ppf(1.0 - alpha / 2.0, dof))
        high = std * np.sqrt(dof / stats.chi2.ppf(alpha / 2.0, dof))
        return np.column_stack([low, high])
    z = stats.norm.ppf(1.0 - alpha / 2.0)
    n = dof + 1.0
    c = n / np.maximum(n - z, 1.0)
    se = c * np.sqrt(np.maximum(np.asarray(kurtosis, dtype=float) - (n - 3.0) / n, 1.0 / n) / (n - 1.0))
    centre = 0.5 * np.log(c)
    low = std * np.exp(np.minimum(centre - 0.5 * z * se, 0.0))
    high = std * np.exp(np.maximum(centre + 0.5 * z * se, 0.0))
    return np.column_stack([low, high])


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


#: A linear reading whose gain per metre lies in one of these spans reports a distance in that unit.
_DISTANCE_UNITS = (("m", 0.5, 2.0), ("cm", 50.0, 200.0), ("mm", 500.0, 2000.0))


def reading_unit(gain: float, ranger: bool, big: bool) -> str:
    """The unit of a sensor's readings, from the mean gain over the branch (reading per metre):
    a ``ranger``'s reading (fitted by a line, or rising with distance whatever curve fits it
    best) that grows about one for one with distance is a distance (m, cm or mm); an IR
    reading above 12 is not volts but the converter's counts or millivolts (``"raw"``)."""
    if ranger:
        for unit, low, high in _DISTANCE_UNITS:
            if low < abs(gain) < high:
                return unit
    return "raw" if big else "V"


# -- noise scale and the branch ----------------------------------------------------------
class Saturation(NamedTuple):
    """Where distance-sorted readings saturate at a rail (:func:`saturation`).

    Attributes
    ----------
    keep : ndarray of bool, shape (n,)
        Samples on the stretch of distance free of the rails.
    rails : tuple of float
        ``(low, high)`` rail value, NaN for none.
    at_rail : int
        Samples reading exactly a rail.
    """

    keep: np.ndarray
    rails: tuple
    at_rail: int


def _rail(reading: np.ndarray, low: bool) -> float:
    """The lowest (``low``) or highest reading if it is a rail (see :data:`RAIL_SHARE`), else NaN
    (also for fewer than three distinct readings: a constant is no rail, it is no signal)."""
    values, counts = np.unique(reading, return_counts=True)
    count, neighbours = (counts[0], counts[1:11]) if low else (counts[-1], counts[-11:-1])
    if values.size < 3 or count < max(10, RAIL_SHARE * reading.size):
        return float("nan")
    # Apart from the other readings (a ranger's 0 for "no echo" below its dead zone's
    # minimum), or far more common than its neighbours (a converter's lowest code).
    steps = np.diff(values)
    gap = steps[0] if low else steps[-1]
    if gap <= RAIL_GAP * np.median(steps) and count < RAIL_RATIO * neighbours.max():
        return float("nan")
    return float(values[0] if low else values[-1])


def saturation(distance: np.ndarray, reading: np.ndarray) -> Saturation:
    """The stretch of distance-sorted readings that no rail censors.

    A real rig's converter saturates: beyond some distance a Sharp ranger's output falls
    below the ADC's lowest code, or a ranger reports its maximum. Readings at a rail say
    only "beyond"; the others near it are censored. The stretch kept is the run of chunks
    with at most :data:`RAIL_CORE_SHARE` of their readings at a rail around the chunk whose
    median lies farthest from the rails, less the chunks at its saturated ends with more
    than :data:`RAIL_CHUNK_SHARE`.
    """
    n = reading.size
    rails = (_rail(reading, True), _rail(reading, False))
    at = np.isin(reading, [r for r in rails if np.isfinite(r)])
    if not at.any():
        return Saturation(np.ones(n, dtype=bool), rails, 0)
    bounds = np.linspace(0, n, max(2, min(CHUNKS, n // 10)) + 1).astype(int)
    share = np.array([at[a:b].mean() for a, b in zip(bounds[:-1], bounds[1:])])
    medians = np.array([np.median(reading[a:b]) for a, b in zip(bounds[:-1], bounds[1:])])
    room = np.min([np.abs(medians - r) for r in rails if np.isfinite(r)], axis=0)
    # Saturated stretches: chunks mostly at a rail; spikes clipped at a rail are scattered.
    # Rail readings scattered over most chunks (a ranger's 0 or maximum for a missed echo,
    # anywhere): a stretch is saturated where the share, over five chunks, stands above
    # SCATTERED_RAIL_RATIO times their typical share, and censored beside it likewise.
    scattered = float(np.median(share))
    # Rarer than one a chunk, yet in many chunks that read far from the rail (a 1-2 % missed
    # echo): the median says 0, and a chunk that happens to hold four or five would end the
    # stretch there. (Noise that clips at a rail near it is no missed echo: only far from it.)
    far = (share < 0.5) & (room > 0.5 * room.max())
    if scattered == 0 and far.any() and np.mean(share[far] > 0) > SCATTERED_RAIL_CHUNKS:
        scattered = float(share[far].mean())
    core, touching = RAIL_CORE_SHARE, RAIL_CHUNK_SHARE
    if scattered > 0:
        share = np.array([np.median(share[max(0, k - 2):k + 3]) for k in range(share.size)])
        core, touching = max(core, SCATTERED_RAIL_RATIO * scattered), max(touching, SCATTERED_RAIL_RATIO * scattered)
    free = share <= core
    centre = int(np.argmax(np.where(free, room, -np.inf)))
    first = last = centre
    while first > 0 and free[first - 1]:
        first -= 1
    while last < free.size - 1 and free[last + 1]:
        last += 1
    # Next to a saturated stretch, the censored readings: chunks still touching the rail.
    while first < centre and first > 0 and share[first] > touching:
        first += 1
    while last > centre and last < free.size - 1 and share[last] > touching:
        last -= 1
    keep = np.zeros(n, dtype=bool)
    keep[bounds[first]:bounds[last + 1]] = True
    return Saturation(keep & ~at, rails, int(at.sum()))


def local_noise(reading: np.ndarray, distance: np.ndarray, chunks: int = CHUNKS) -> np.ndarray:
    """Robust noise std (reading's unit) near each sample of distance-sorted readings.

    Per equal-count chunk, 1.4826 MAD of the residuals about a least-squares line in
    distance (the curve is nearly straight over a chunk; a line, not neighbour
    differences, so that a sensor sampled faster than it updates still shows its noise),
    then interpolated to every sample.
    """
    n = reading.size
    parts = np.array_split(np.arange(n), max(1, min(chunks, n // 20)))
    centre, scale = [], []
    for part in parts:
        slope, intercept = _line(distance[part], reading[part])
        r = reading[part] - intercept - slope * distance[part]
        centre.append(part.mean())
        scale.append(_MAD_TO_STD * np.median(np.abs(r - np.median(r))))
    scale = np.array(scale)
    positive = scale > 0
    if not positive.any():  # a quantised, noiseless signal: one quantisation step
        steps = np.diff(np.unique(reading))
        return np.full(n, steps.min() / np.sqrt(12.0) if steps.size else 1.0)
    return np.interp(np.arange(n), np.array(centre)[positive], scale[positive])


def _still_falls(distance: np.ndarray, y: np.ndarray, scale: np.ndarray | None = None,
                 min_fall: float = 0.0) -> bool:
    """Does ``y`` fall with ``distance``, significantly and (given ``scale``) noticeably?

    A one-sided Kendall test at :data:`BRANCH_P_VALUE`; given the local noise ``scale``
    (shape like ``y``), also the fall from the median of the first quarter of the samples
    to that of the last must reach ``min_fall`` times their median noise (a drift that
    thousands of samples make significant but that is small against the noise is no fall).
    """
    if y.size < 60:  # too few to tell a fall from chance
        return False
    stride = max(1, y.size // MAX_TEST_SAMPLES)
    test = stats.kendalltau(distance[::stride], y[::stride], alternative="less")
    if not (np.isfinite(test.pvalue) and test.pvalue < BRANCH_P_VALUE):
        return False
    if scale is None:
        return True
    quarter = y.size // 4
    return bool(np.median(y[:quarter]) - np.median(y[-quarter:]) >= min_fall * np.median(scale))


def _kink(distance: np.ndarray, y: np.ndarray, scale: np.ndarray, window: tuple[int, int],
          candidates: tuple[float, float], near: bool, phi, degree: int,
          region_m: float | None = None) -> tuple[int, float, int]:
    """Index of the knee between a flat stretch and a falling one: a profile least-squares fit.

    On the samples ``window`` (index range) of distance-sorted readings ``y`` (flipped so
    that they fall), the model is flat beyond the knee ``K`` (before it when ``near``) and a
    polynomial of ``degree`` in ``phi(L) - phi(K)`` on the falling side, residuals weighted
    by the local noise ``scale``. ``K`` runs over the sample distances in ``candidates``;
    the one with the least weighted squared residual wins. Two passes: the second without
    the samples further than :data:`OUTLIER_SIGMAS` local stds from the first fit (spikes).

    Returns
    -------
    (index of the knee, mean squared weighted residual of its fit, samples behind it)
        The last two over the samples beyond ``region_m`` only, if given.
    """
    start, stop = window
    stride = max(1, (stop - start) // MAX_TEST_SAMPLES)
    d, v, w = distance[start:stop:stride], y[start:stop:stride], 1.0 / scale[start:stop:stride]
    lo, hi = candidates
    grid = np.unique(d[(d >= lo) & (d <= hi)])
    if grid.size == 0:
        return int(np.clip(np.searchsorted(distance, lo), start, stop - 1)), np.inf, 0
    if grid.size > KINK_CANDIDATES:
        grid = grid[np.linspace(0, grid.size - 1, KINK_CANDIDATES).astype(int)]
    span = abs(phi(d[-1]) - phi(d[0])) or 1.0
    m = np.maximum(d[None, :], grid[:, None]) if near else np.minimum(d[None, :], grid[:, None])
    t = (phi(m) - phi(grid)[:, None]) / span  # shape (knees, samples)
    powers = [np.ones_like(t)]
    for _ in range(2 * degree):
        powers.append(powers[-1] * t)
    keep = np.ones(d.size, dtype=bool)
    for _ in range(2):  # normal equations, one small system per knee
        ww = np.where(keep, w * w, 0.0)
        moments = np.column_stack([p @ ww for p in powers])
        gram = np.stack([moments[:, i:i + degree + 1] for i in range(degree + 1)], axis=1)
        rhs = np.column_stack([p @ (ww * v) for p in powers[:degree + 1]])
        coef = (np.linalg.pinv(gram) @ rhs[..., None])[..., 0]  # singular where spikes or a rail leave too few samples
        sse = float(ww @ (v * v)) - np.einsum("kt,kt->k", coef, rhs)
        g = int(np.argmin(sse))
        best, best_sse = grid[g], float(sse[g])
        resid = (sum(c * p[g] for c, p in zip(coef[g], powers)) - v) * w
        keep = np.abs(resid) <= OUTLIER_SIGMAS
    index = int(np.clip(np.searchsorted(distance, best), start, stop - 1))
    if region_m is not None:  # the fit judged on the samples beyond region_m only
        inside = keep & (d >= region_m)
        return index, float(np.sum(resid[inside] ** 2)) / max(1, inside.sum()), int(inside.sum())
    return index, best_sse / max(1, keep.sum() - degree - 2), int(keep.sum())


def _shape(distance, y, scale):
    """``phi(L)`` in which the falling readings ``y`` are nearly straight: ``1/(L + b)`` with
    the Sharp form's ``b`` fitted robustly to the samples given (a large ``b`` for a line:
    ``y`` is flipped for a rising sensor, so it always falls)."""
    sub = slice(None, None, max(1, distance.size // MAX_TEST_SAMPLES))
    d, v, s = distance[sub], y[sub], scale[sub]
    try:
        b = float(_sharp_parameters(d, v, s, (d.min(), d.max()), max_nfev=SHAPE_EVALUATIONS)[1])
    except (CalibrationError, ValueError, np.linalg.LinAlgError):
        b = 0.0
    return lambda L: 1.0 / (L + b)


def _vertex(distance: np.ndarray, medians: np.ndarray, bounds: np.ndarray, p: int) -> int:
    """Index of the peak: the vertex of a parabola through the chunk medians around chunk ``p``
    (the median distance of chunk ``p`` if they do not bend down)."""
    chunks = np.arange(max(0, p - 3), min(medians.size, p + 4))
    x = np.array([np.median(distance[bounds[k]:bounds[k + 1]]) for k in chunks])
    peak = float(np.median(distance[bounds[p]:bounds[p + 1]]))
    if np.unique(x).size >= 3:  # a stop of the rig can put several chunks at one distance
        t = (x - x.mean()) / np.ptp(x)
        a, b, _ = np.polyfit(t, medians[chunks], 2)
        if a < 0:
            peak = float(np.clip(x.mean() - b / (2.0 * a) * np.ptp(x), x.min(), x.max()))
    return int(np.searchsorted(distance, peak))


def find_branch(distance_m: np.ndarray, reading: np.ndarray) -> Branch:
    """The valid branch of distance-sorted samples: where the readings fall (or rise) significantly.

    The direction is the one with the larger excursion of the chunk medians (smoothed over
    five chunks) from their extreme to their median beyond it: a falling sensor's peak above
    its floor, a ranger's dead zone below its maximum (not the medians' overall trend, which
    a short branch before a long flat stretch does not set). For a sensor whose reading
    rises with distance, "falls" means "rises" below.

    The near end is the knee (see :func:`_kink`) where the readings start to fall after the
    peak of the smoothed chunk medians (the fold-back peak, a flat top or a ranger's dead
    zone), fitted on the samples up to ten chunks past the first chunk that makes the fall
    from the peak significant, and none past the chunk ``k`` below.

    The far end: ``k`` is the last chunk from which the readings fall over one of the
    windows of :data:`FAR_TEST_CHUNKS` chunks, significantly (one-sided Kendall test at
    :data:`BRANCH_P_VALUE`) and by at least :data:`FAR_MIN_FALL` local noise stds from the
    window's first quarter to its last (:func:`_still_falls`). Bounded windows find a fall
    however many flat samples lie beyond it (a test "to the end" drowns a short branch in a
    long flat stretch); the noise criterion keeps a slow drift beyond the branch, which a
    test over thousands of samples calls significant, from counting as a fall. The knee into
    the flat stretch beyond chunk ``k`` is then fitted on the windows :data:`FAR_WINDOWS`
    (from the near end's side up to ``max(FAR_FLAT_CHUNKS, k - near chunk)`` chunks past
    ``k``) with the curve straightened by the Sharp form's ``1/(L + b)``: the widest window
    whose mean squared residual on the narrowest window's samples is within three standard
    errors of the narrowest's wins (a wide window pins the knee better, unless the form
    stops describing the curve near the knee).

    Parameters
    ----------
    distance_m : ndarray, shape (n,)
        Distances, m, sorted.
    reading : ndarray, shape (n,)
        The readings at them.

    Returns
    -------
    Branch

    Raises
    ------
    CalibrationError
        If the readings do not change significantly with distance at all.
    """
    n = distance_m.size
    bounds = np.linspace(0, n, min(CHUNKS, n // 10) + 1).astype(int)
    medians = np.array([np.median(reading[a:b]) for a, b in zip(bounds[:-1], bounds[1:])])
    smooth = np.array([np.median(medians[max(0, k - 2):k + 3]) for k in range(medians.size)])
    # The direction with the larger excursion from its extreme to the typical level beyond it
    # (not the medians' overall trend: a short branch before a long flat stretch has none).
    top, bottom = int(np.argmax(smooth)), int(np.argmin(smooth))
    rising = bool(np.median(smooth[bottom:]) - smooth[bottom] > smooth[top] - np.median(smooth[top:]))
    y = -reading if rising else reading
    m = -medians if rising else medians
    smooth = -smooth if rising else smooth
    p = int(np.argmax(smooth))
    p = max(0, p - 2) + int(np.argmax(m[max(0, p - 2):p + 3]))  # the peak chunk itself, inside the smoothed peak
    # Past a flat start (a ranger's dead zone, a clipped peak) the first chunk that starts a fall.
    j = p + 1
    while j < m.size and not _still_falls(distance_m[bounds[p]:bounds[j]], y[bounds[p]:bounds[j]]):
        j += 1
    if j >= m.size:
        raise CalibrationError(
            f"the readings do not fall or rise significantly with distance anywhere in "
            f"{distance_m[bounds[p]]:.3f}-{distance_m[-1]:.3f} m (flat, or noise only): check that --distance and "
            "--voltage name the right columns and that the sweep covers the sensor's range")
    peak_index = _vertex(distance_m, m, bounds, p) if p else 0
    scale = local_noise(y, distance_m)
    def falls_from(k):  # a noticeable, significant fall over one of the bounded windows from chunk k
        windows = (slice(bounds[k], bounds[min(k + w, m.size)]) for w in FAR_TEST_CHUNKS)
        return any(_still_falls(distance_m[s], y[s], scale[s], FAR_MIN_FALL) for s in windows)

    k = m.size - 1  # the last chunk that starts a fall
    while k > p and not falls_from(k):
        k -= 1
    # The fall starts at the knee after the peak (a flat top, a ranger's dead zone, a
    # clipped peak), somewhere before the first chunk that makes the fall significant (fitted on
    # at most ten chunks more, none beyond the last chunk that starts a fall).
    near_index = _kink(distance_m, y, scale, (peak_index, bounds[max(j, min(j + 10, k + 1))]),
                       (distance_m[peak_index], distance_m[bounds[j] - 1]), True,
                       (lambda L: L) if rising else (lambda L: 1.0 / L), 2)[0]
    near_index = max(near_index, peak_index)
    if distance_m[near_index] - distance_m[0] <= NEAR_CLUSTER_SHARE * (distance_m[-1] - distance_m[0]):
        near_index = 0  # what lies before the knee is where the rig stood at its start: no flat top, no fold-back
    near_chunk = int(np.searchsorted(bounds, near_index, side="right")) - 1
    stop = bounds[min(k + max(FAR_FLAT_CHUNKS, k - near_chunk), m.size)]  # the flat stretch the knee fit sees
    if k == m.size - 1:
        far_index = n - 1
    else:  # the fall goes on past chunk k: place its end by a knee fit over the far half
        d_k, d_near = distance_m[bounds[k]], distance_m[near_index]
        fits = []
        region = distance_m[min(int(np.searchsorted(distance_m, d_near + FAR_WINDOWS[-1] * (d_k - d_near))),
                                bounds[k] - 1)]
        for fraction in FAR_WINDOWS:
            start = min(int(np.searchsorted(distance_m, d_near + fraction * (d_k - d_near))), bounds[k] - 1)
            phi = _shape(distance_m[start:bounds[k]], y[start:bounds[k]], scale[start:bounds[k]])
            fits.append(_kink(distance_m, y, scale, (start, stop), (d_k, distance_m[stop - 1]), False, phi, 2,
                              region))
        floor = fits[-1][1]  # mean squared residual (local noise stds) near the knee, narrowest window
        far_index = next(index for index, chi2, count in fits if chi2 <= floor + 3.0 * np.sqrt(2.0 / max(count, 1)))
    far_index = max(far_index, near_index + 1)
    peak = float("nan") if p == 0 else float(distance_m[peak_index])
    near_m, far_m = float(distance_m[near_index]), float(distance_m[far_index])
    return Branch(near_m, far_m, peak, int(np.sum(distance_m < near_m)), int(np.sum(distance_m > far_m)),
                  bool(rising))


# -- curve forms -------------------------------------------------------------------------
def _stride(size: int) -> slice:
    return slice(None, None, max(1, size // MAX_FIT_SAMPLES))


class Fitted(NamedTuple):
    """A fitted curve form: ``build(name, unit) -> SensorCurve``, ``predict(distance) -> reading``
    and ``jacobian(distance) -> ndarray (n, p)``, the reading's derivative with respect to the
    form's free parameters at the solution (for the degrees of freedom the fit takes)."""

    build: object
    predict: object
    jacobian: object


def _robust_fit(residual, x0, jac, bounds=(-np.inf, np.inf), max_nfev=None) -> np.ndarray:
    """Robust least squares: ``soft_l1`` loss on residuals already scaled by the local noise."""
    fit = optimize.least_squares(residual, x0, jac=jac, loss="soft_l1", f_scale=1.0, bounds=bounds,
                                 x_scale="jac", max_nfev=max_nfev)
    return fit.x


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares ``(slope, intercept)`` of ``y`` on ``x``; slope 0 where ``x`` does not vary
    (a stretch of one distance: the rig stood still), never numpy's RankWarning."""
    x0 = x - x.mean()
    denominator = float(np.dot(x0, x0))
    slope = float(np.dot(x0, y - y.mean())) / denominator if denominator > 1e-24 * x.size else 0.0
    return slope, float(y.mean()) - slope * float(x.mean())


def _sharp_parameters(distance, reading, scale, span, max_nfev=None) -> np.ndarray:
    """``(a, b, c)`` of the Sharp form ``a/(L+b)+c`` fitted robustly (a > 0, L + b > 0)."""
    l_min, l_max = span
    a0, c0 = _line(1.0 / distance, reading)
    if not a0 > 0:
        raise CalibrationError("the readings do not fall with distance: the sharp curve cannot fit them; "
                               "set --curve linear or spline")

    def jac(p):
        inverse = 1.0 / (distance + p[1])
        return np.column_stack([inverse, -p[0] * inverse ** 2, np.ones(distance.size)]) / scale[:, None]

    return _robust_fit(lambda p: (sharp_voltage(distance, *p) - reading) / scale, [a0, 0.0, c0], jac,
                       bounds=([1e-12, -0.99 * l_min, -np.inf], [np.inf, 10.0 * l_max, np.inf]), max_nfev=max_nfev)


def _fit_sharp(distance, reading, scale, span, rising=False):
    """Sharp form ``a/(L+b)+c``, monotone falling by construction (a > 0, L + b > 0)."""
    if rising:
        raise CalibrationError("the readings rise with distance, which the sharp curve V = a/(L+b)+c "
                               "cannot: set --curve linear (or spline)")
    x = _sharp_parameters(distance, reading, scale, span)

    def jacobian(d):
        inverse = 1.0 / (np.asarray(d, dtype=float) + x[1])
        return np.column_stack([inverse, -x[0] * inverse ** 2, np.ones(inverse.size)])

    return Fitted(lambda name, unit: SensorCurve.sharp(*x, span, name=name, unit=unit),
                  lambda d: sharp_voltage(d, *x), jacobian)


def _fit_linear(distance, reading, scale, span, rising=False):
    """``reading = g L + o`` (either direction)."""
    g0, o0 = _line(distance, reading)
    design = np.column_stack([distance, np.ones(distance.size)]) / scale[:, None]
    x = _robust_fit(lambda p: (linear_reading(distance, *p) - reading) / scale, [g0, o0], lambda p: design)
    if x[0] == 0:
        raise CalibrationError("the readings do not change with distance: a line cannot describe them")
    return Fitted(lambda name, unit: SensorCurve.linear(*x, span, name=name, unit=unit),
                  lambda d: linear_reading(d, *x),
                  lambda d: np.column_stack([np.asarray(d, dtype=float), np.ones(np.size(d))]))


def spline_knots(distance: np.ndarray, span) -> np.ndarray:
    """Knot distances (m) from the data's density and the curve's bend.

    About ``sqrt(n) / 4`` knots (4 to 32: the more samples, the finer the curve they can
    tell from their noise); ends at the branch's ends, and never two knots
    closer than 1/30 of the branch in ``1/L`` (a stop of the rig puts many samples at one
    distance).
    """
    knots = int(np.clip(np.sqrt(distance.size) / 4.0, 4, 32))
    # Two thirds at equal-count quantiles (where the data are), a third evenly in 1/L (where a
    # Sharp curve bends: its near end).
    by_count = np.quantile(distance, np.linspace(0, 1, knots - knots // 3 + 2)[1:-1])
    by_u = 1.0 / np.linspace(1.0 / span[0], 1.0 / span[1], knots // 3 + 2)[1:-1]
    inner = np.sort(np.concatenate([by_count, by_u]))
    candidates = np.unique(np.concatenate([[span[0]], inner, [span[1]]]))
    u = 1.0 / candidates
    keep = [0]
    gap = (u[0] - u[-1]) / 30.0
    for i in range(1, candidates.size - 1):
        if u[keep[-1]] - u[i] >= gap and u[i] - u[-1] >= gap:
            keep.append(i)
    keep.append(candidates.size - 1)
    return candidates[keep]


#: Huber threshold (noise stds) of the spline's iteratively reweighted fit, and its iterations.
_HUBER = 2.0
_IRLS_ITERATIONS = 6
#: PCHIP knots stored per B-spline knot interval.
_PCHIP_PER_INTERVAL = 4


def _bounded_lsq(basis, transform: np.ndarray, target: np.ndarray, weight: np.ndarray,
                 lower: np.ndarray) -> np.ndarray:
    """Weighted least squares ``basis @ transform @ x ~ target`` with lower bounds on ``x``.

    Solved on the Cholesky factor of the normal equations, built from the sparse B-spline
    basis (a small square problem instead of the tall one).
    """
    weighted = basis.multiply(weight[:, None]).tocsr()
    gram = transform.T @ (basis.T @ weighted).toarray() @ transform
    gram[np.diag_indices_from(gram)] += 1e-12 * np.trace(gram)
    factor = np.linalg.cholesky(gram)
    rhs = np.linalg.solve(factor, transform.T @ (weighted.T @ target))
    return optimize.lsq_linear(factor.T, rhs, bounds=(lower, np.inf), method="bvls").x


def _fit_spline(distance, reading, scale, span, rising=False):
    """Monotone cubic B-spline in ``u = 1/L`` fitted robustly, stored as a dense PCHIP.

    The B-spline's coefficients are the first plus non-negative increments, which makes
    the curve monotone by construction (bounded linear least squares), reweighted with a
    Huber weight so spikes do not pull it; the model file keeps a PCHIP through the
    B-spline at :data:`_PCHIP_PER_INTERVAL` points per knot interval.
    """
    from scipy.interpolate import BSpline

    sign = 1.0 if rising else -1.0  # the reading's direction along u = 1/L is -direction along L
    knot_d = spline_knots(distance, span)
    breaks = np.sort(1.0 / knot_d)
    t = np.concatenate([[breaks[0]] * 3, breaks, [breaks[-1]] * 3])
    n_coef = t.size - 4
    u = np.clip(1.0 / distance, breaks[0], breaks[-1])
    basis = BSpline.design_matrix(u, t, 3)
    # coefficient c_k = c_0 - sign * sum of increments (increasing in u for a falling curve)
    cumulative = np.tril(np.ones((n_coef, n_coef)))
    cumulative[:, 1:] *= -sign
    floor = 1e-6 * (np.ptp(reading) + 1e-12)
    lower = np.r_[-np.inf, np.full(n_coef - 1, floor)]
    weight = 1.0 / scale
    for _ in range(_IRLS_ITERATIONS):
        x = _bounded_lsq(basis, cumulative, reading, weight ** 2, lower)
        z = np.abs(basis @ (cumulative @ x) - reading) / scale
        weight = np.minimum(1.0, _HUBER / np.maximum(z, 1e-12)) ** 0.5 / scale
    spline = BSpline(t, cumulative @ x, 3)
    u_knots = np.unique(np.concatenate([np.linspace(a, b, _PCHIP_PER_INTERVAL + 1)
                                        for a, b in zip(breaks[:-1], breaks[1:])]))
    knot_dense = np.sort(1.0 / u_knots)
    knot_v = spline(1.0 / knot_dense)
    # The free directions at the solution: the first coefficient and the increments off their bound.
    free = np.r_[True, x[1:] > lower[1:] + 1e-9 * (np.abs(x[1:]).max() + floor)]

    def jacobian(d):
        u_d = np.clip(1.0 / np.asarray(d, dtype=float), breaks[0], breaks[-1])
        return BSpline.design_matrix(u_d, t, 3) @ cumulative[:, free]

    return Fitted(lambda name, unit: SensorCurve(knot_dense, knot_v, name=name, unit=unit),
                  lambda d: spline(np.clip(1.0 / np.asarray(d, dtype=float), breaks[0], breaks[-1])), jacobian)


_FITTERS = {"sharp": _fit_sharp, "linear": _fit_linear, "spline": _fit_spline}


def _fit(form, distance, reading, scale, span, rising) -> Fitted:
    """Fit curve ``form`` (one of :data:`_FITTERS`) to the branch's samples."""
    return _FITTERS[form](distance, reading, scale, span, rising)


def choose_curve(distance, reading, scale, span, rising) -> CurveChoice:
    """The simplest curve form whose 5-fold cross-validated residual is near the best.

    The folds interleave the distance-sorted samples; the residual is the RMS of held-out
    residuals in local noise stds, each clipped at :data:`OUTLIER_SIGMAS` so spikes do not
    decide.
    """
    forms = [f for f in _SIMPLEST_FIRST if not (f == "sharp" and rising)]
    sub = _stride(distance.size)
    d, r, s = distance[sub], reading[sub], scale[sub]
    fold = np.arange(d.size) % CV_FOLDS
    scores = {}
    for form in forms:
        held_out = []
        try:
            for k in range(CV_FOLDS):
                train = fold != k
                predict = _fit(form, d[train], r[train], s[train], span, rising).predict
                held_out.append((predict(d[~train]) - r[~train]) / s[~train])
        except (CalibrationError, SensorModelError, ValueError, np.linalg.LinAlgError):
            continue
        z = np.clip(np.concatenate(held_out), -OUTLIER_SIGMAS, OUTLIER_SIGMAS)
        scores[form] = float(np.sqrt(np.mean(z ** 2)))
    if not scores:
        raise CalibrationError("no curve form fits the branch; set --curve and check the columns")
    best = min(scores.values())
    form = next(f for f in forms if f in scores and scores[f] <= best * (1.0 + AUTO_TOLERANCE))
    listed = ", ".join(f"{f} {v:.3f}" for f, v in scores.items())
    reason = (f"auto: {form} is the simplest form within {100 * AUTO_TOLERANCE:.0f} % of the best "
              f"cross-validated residual ({listed} noise stds)")
    return CurveChoice(form, reason, scores)


# -- noise ---------------------------------------------------------------------------------
def _truncation_factor(k: float) -> float:
    """Variance of a unit normal truncated to [-k, k]."""
    inside = 1.0 - 2.0 * stats.norm.sf(k)
    return 1.0 - 2.0 * k * stats.norm.pdf(k) / inside


class ClippedStd(NamedTuple):
    """What :func:`clipped_std` found in one bin.

    Attributes
    ----------
    std : float
    inlier : ndarray of bool, shape (n,)
    kurtosis : float
        Of the inliers' detrended residuals.
    detrended : ndarray, shape (n,)
        Each residual less the bin's quadratic trend.
    """

    std: float
    inlier: np.ndarray
    kurtosis: float
    detrended: np.ndarray


def clipped_std(residual: np.ndarray, distance: np.ndarray, k: float = OUTLIER_SIGMAS,
                curve_dof: float = 0.0, floor: float = 0.0) -> ClippedStd:
    """Spike-robust std of a bin's residuals about the curve.

    About a quadratic in distance fitted to the bin's residuals (what is left of the
    curve's misfit inside one bin is taken out, at the cost of :data:`TREND_PARAMETERS`
    degrees of freedom), iterated ``k``-sigma clipping made consistent for a Gaussian (the clipped
    variance divided by the truncated normal's), the clipping's scale never below ``floor`` (a
    quantised reading's rounding, which no spread below it makes a spike). ``curve_dof`` is what the curve, fitted to
    the same samples, took from this bin beyond the quadratic (:func:`curve_dof`): the sum
    of squares is divided by ``count - TREND_PARAMETERS - curve_dof``.

    Returns
    -------
    ClippedStd
    """
    inlier = np.ones(residual.size, dtype=bool)
    if residual.size <= TREND_PARAMETERS + 1:
        return ClippedStd(0.0, inlier, 3.0, residual - residual.mean() if residual.size else residual)
    x = distance - distance.mean()
    x = x / (np.abs(x).max() or 1.0)
    design = np.column_stack([np.ones(x.size), x, x * x])
    centre = np.full(x.size, np.median(residual))
    scale = max(_MAD_TO_STD * np.median(np.abs(residual - centre)), floor)
    if not scale > 0:
        return ClippedStd(float(residual.std(ddof=1)), inlier, 3.0, residual - residual.mean())
    factor = _truncation_factor(k)
    for _ in range(6):
        new = np.abs(residual - centre) <= k * max(scale, floor)
        if new.sum() <= TREND_PARAMETERS + 1:
            break
        inlier = new
        coef, *_ = np.linalg.lstsq(design[inlier], residual[inlier], rcond=None)
        centre = design @ coef
        dof = max(inlier.sum() - TREND_PARAMETERS - curve_dof, 1.0)
        scale = float(np.sqrt(np.sum((residual[inlier] - centre[inlier]) ** 2) / dof / factor))
    z = residual[inlier] - centre[inlier]
    kurtosis = float(np.mean(z ** 4) / np.mean(z ** 2) ** 2) if np.any(z) else 3.0
    return ClippedStd(scale, inlier, kurtosis, residual - centre)


#: Most lags (rows) over which :func:`noise_dependence` looks for rows sharing their noise.
MAX_DEPENDENCE_LAG = 200
#: A lag's correlation counts while it exceeds this many of its standard errors.
DEPENDENCE_SIGMAS = 2.0


class Dependence(NamedTuple):
    """How many rows one independent sample of the noise is worth (:func:`noise_dependence`).

    Attributes
    ----------
    rows_per_sample : float
        ``1 + 2 sum_k c_k`` (at least 1): the variance of a bin's sum of squared residuals
        over that of as many independent ones.
    lags : int
        Lags (rows) summed: those before the first whose correlation is not significant.
    correlation : tuple of float
        ``c_1, ..., c_lags``: the correlation of squared residuals ``k`` rows apart.
    row_order : bool
        Whether the rows came in the log's time order (not sorted by distance or shuffled,
        which hides which rows were read one after the other: :func:`in_time_order`).
    """

    rows_per_sample: float
    lags: int
    correlation: tuple
    row_order: bool = True

    def to_json(self) -> dict:
        return {"rows_per_independent_sample": self.rows_per_sample, "lags": self.lags,
                "squared_residual_correlation": list(self.correlation), "rows_in_time_order": self.row_order}


def noise_dependence(detrended: np.ndarray, group: np.ndarray, std: np.ndarray,
                     max_lag: int = MAX_DEPENDENCE_LAG) -> Dependence:
    """How many consecutive rows share one noise sample, from the residuals in row order.

    A logger that reads a sensor faster than it updates its output (a Sharp sensor every
    38 ms, a 100 Hz logger) repeats one noise sample on several rows: a bin's std is then
    still right, but its samples are fewer than its rows. With ``w_i = r_i^2 / s^2 - 1``
    (``r`` a row's detrended residual, ``s`` its bin's std), the variance of a bin's sum of
    squares is ``var(w) sum_ij corr(w_i, w_j)``; pooled over the bins, ``c_k`` is the mean of
    ``w_i w_(i+k)`` over rows ``k`` apart in the same bin over the mean of ``w^2``, summed
    over ``k = 1, 2, ...`` while ``c_k`` exceeds :data:`DEPENDENCE_SIGMAS` standard errors
    (``1/sqrt(pairs)``). ``1 + 2 sum c_k`` is the number of rows per independent sample
    (each sample repeated on ``h`` rows: ``h``; an AR(1) Gaussian noise of coefficient
    ``phi``: ``(1 + phi^2) / (1 - phi^2)``).

    Parameters
    ----------
    detrended : ndarray, shape (n_rows,)
        Each row's residual, in the log's row order; NaN for a row not in a bin (dropped,
        off the branch, a spike).
    group : ndarray of int, shape (n_rows,)
        Each row's bin (-1 for none).
    std : ndarray, shape (n_rows,)
        Each row's bin std.
    max_lag : int

    Returns
    -------
    Dependence
    """
    ok = np.isfinite(detrended) & (group >= 0) & (std > 0)
    w = np.where(ok, np.square(np.where(ok, detrended, 0.0)) / np.where(ok, std, 1.0) ** 2 - 1.0, 0.0)
    norm = float(np.mean(w[ok] ** 2)) if ok.any() else 0.0
    correlation = []
    if norm > 0:
        for k in range(1, min(max_lag, ok.size - 1) + 1):
            pair = ok[:-k] & ok[k:] & (group[:-k] == group[k:])
            pairs = int(pair.sum())
            if pairs < 30:
                break
            c = float(np.mean(w[:-k][pair] * w[k:][pair])) / norm
            if not c > DEPENDENCE_SIGMAS / np.sqrt(pairs):
                break
            correlation.append(c)
    return Dependence(max(1.0, 1.0 + 2.0 * float(np.sum(correlation))), len(correlation), tuple(correlation))


def bin_kurtosis(kurtosis: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The kurtosis each bin's confidence interval uses: the count-weighted mean over the
    bins (the noise's shape is the sensor's; one bin's own estimate from ~100 samples is
    off by +-0.5), or the bin's own where it is larger (heavier tails there)."""
    pooled = float(np.sum(kurtosis * count) / max(np.sum(count), 1))
    return np.maximum(kurtosis, pooled)


def fit_continuous_std(x: np.ndarray, std: np.ndarray, count: np.ndarray, variable: str) -> NoiseFit:
    """Smooth noise std against ``x`` (bin mean reading or distance): ``log std`` a polynomial
    of degree up to 2 (fewer with fewer bins), weighted by ``count - 1`` (the inverse
    variance of a log sample std)."""
    lo, hi = float(np.min(x)), float(np.max(x))
    if not hi > lo:
        hi = lo + 1e-9
    t = (2.0 * x - lo - hi) / (hi - lo)
    degree = int(min(2, x.size - 1))
    coefficients = np.polyfit(t, np.log(std), degree, w=np.sqrt(np.maximum(count - 1, 1)))
    return NoiseFit(tuple(coefficients), (lo, hi), variable)


# -- the whole calibration -------------------------------------------------------------------
def _usable(distance: np.ndarray, reading: np.ndarray):
    """Rows with finite cells and a positive distance; an error if most distances are not positive."""
    finite = np.isfinite(distance) & np.isfinite(reading)
    bad_sign = finite & (distance <= 0)
    if bad_sign.sum() > MAX_NOT_POSITIVE_SHARE * finite.sum():
        k = int(np.argmax(bad_sign))
        raise CalibrationError(f"distance must be > 0 m, got {float(distance[k])!r} at row {k} "
                               f"(and in {int(bad_sign.sum())} of {distance.size} rows)")
    return finite & ~bad_sign


#: Rows in time order: a reference distance whose row-to-row change (relative to its
#: spread) exceeds the reading's this many times is a sensor reading, not a reference.
SWAPPED_ROUGHNESS = 4.0
#: A reading column that moves one way in all but this share of its row-to-row changes,
#: while the distance goes back and forth, counts the rows (a time or counter column).
ROW_COUNTER_SHARE = 0.005


def _roughness(values: np.ndarray) -> float:
    """Mean row-to-row change over the 10-90 % spread (0 for a constant column)."""
    spread = float(np.subtract(*np.quantile(values, [0.9, 0.1])))
    return float(np.mean(np.abs(np.diff(values)))) / spread if spread > 0 else 0.0


def _share_falling(values: np.ndarray) -> float:
    """Share of the nonzero row-to-row changes that are negative (NaN with fewer than 50)."""
    step = np.diff(values)
    step = step[step != 0]
    return float(np.mean(step < 0)) if step.size >= 50 else float("nan")


def _check_not_a_counter(distance: np.ndarray, reading: np.ndarray) -> None:
    """Refuse readings that only grow (or only fall) from row to row while the rig drives back
    and forth: no curve of distance does that; a time stamp or a sample counter does."""
    turns = _share_falling(distance)
    one_way = _share_falling(reading)
    if ROW_COUNTER_SHARE * 10 < turns < 1 - ROW_COUNTER_SHARE * 10 and (
            one_way < ROW_COUNTER_SHARE or one_way > 1 - ROW_COUNTER_SHARE):
        raise CalibrationError(
            f"the readings {'fall' if one_way > 0.5 else 'grow'} from row to row in "
            f"{100 * max(one_way, 1 - one_way):.1f} % of the rows while the distance goes back and forth: "
            "a time or counter column? check that --voltage names the sensor's column")


def _check_not_swapped(distance: np.ndarray, reading: np.ndarray) -> None:
    """Refuse a distance column that is noisy from row to row while the readings are smooth.

    A rig moves its reference distance smoothly between readings (rows in time order, or
    sorted by distance), while the sensor's reading carries its noise on every row: when
    it is the other way round the two columns were given swapped. Rows sorted by the
    reading, and constant readings, cannot be told apart and pass.
    """
    if distance.size < 100:
        return
    rough_d, rough_v = _roughness(distance), _roughness(reading)
    if rough_v > 0 and rough_d > SWAPPED_ROUGHNESS * rough_v:
        raise CalibrationError(
            f"the distance column changes from row to row {rough_d / rough_v:.0f}x more than the voltage column (a reference "
            "distance moves smoothly, a sensor reading is noisy): --distance and --voltage look swapped")


#: A reference distance that at least this many rows read exactly (and RAIL_SHARE of
#: them, at most half), the largest in the log, is no distance but the reference's
#: out-of-range code (a laser's 8.19 m or 65.535 m for "no echo"; the sensor saw the
#: target wherever it was) if it lies beyond the other distances by more than their span,
#: or its readings spread over more than CODE_SPREAD times those of as many rows just short of it.
CODE_MIN_ROWS = 10
CODE_SPREAD = 3.0


def reference_code(distance: np.ndarray, reading: np.ndarray) -> float:
    """The reference's out-of-range code among the distances (NaN for none).

    The largest distance is a code when at least :data:`CODE_MIN_ROWS` rows (and
    :data:`RAIL_SHARE` of them, at most half) read exactly it and either it lies beyond the
    other distances by more than their span (a rig that drives over 0.1-3.6 m does not
    also stand at 8.19 m) or their readings spread (robustly) over more than
    :data:`CODE_SPREAD` times those of as many rows just short of it: at a true distance,
    even one the rig stood at for long, the sensor reads its noise; on rows where the
    reference lost the target, whatever the target's distance was.
    """
    top = float(np.max(distance))
    at = distance == top
    count = int(at.sum())
    if count < max(CODE_MIN_ROWS, RAIL_SHARE * distance.size) or count > 0.5 * distance.size:
        return float("nan")
    rest = distance[~at]
    if rest.size < CODE_MIN_ROWS:
        return float("nan")
    if top - rest.max() > np.ptp(rest):
        return top
    near = reading[~at][np.argsort(rest, kind="stable")[-count:]]

    def spread(v):
        return float(np.subtract(*np.quantile(v, [0.75, 0.25])))

    return top if spread(reading[at]) > CODE_SPREAD * max(spread(near), 1e-12 * abs(top)) else float("nan")


#: Rows of the local quadratic (in row order) the reference's noise is read against.
REFERENCE_WINDOW = 7


class ReferenceNoise(NamedTuple):
    """The reference distance's own noise (:func:`reference_noise`) and what it did to the bins.

    Attributes
    ----------
    std_m : float
        Its std, m (NaN where the rows' order hides it: rows sorted by distance).
    bin_std : ndarray, shape (n_bins,)
        Each bin's share of it in the reading's unit: ``std_m`` times the curve's RMS slope
        over the bin's samples (taken out of the bin's std in quadrature).
    dominated : tuple of int
        Bins where it made up more than three quarters of the spread (their std is then
        at most the floor :func:`calibrate` keeps, half the measured one).
    """

    std_m: float
    bin_std: np.ndarray
    dominated: tuple

    def to_json(self) -> dict:
        return {"std_m": None if np.isnan(self.std_m) else self.std_m, "bin_std": self.bin_std.tolist(),
                "dominated_bins": list(self.dominated)}


#: Rows come in time order when the distance's lag-1 autocorrelation in row order is at least this.
TIME_ORDER_CORRELATION = 0.9


def in_time_order(distance: np.ndarray) -> bool:
    """Whether rows of reference distances come in the rig's time order: neither sorted by
    distance (monotone) nor shuffled (the distance then does not follow on from row to row:
    lag-1 autocorrelation below :data:`TIME_ORDER_CORRELATION`)."""
    d = np.asarray(distance, dtype=float)
    step = np.diff(d)
    if d.size < 50 or np.all(step >= 0) or np.all(step <= 0):
        return False
    centred = d - d.mean()
    power = float(centred @ centred)
    return power > 0 and float(centred[:-1] @ centred[1:]) / power >= TIME_ORDER_CORRELATION


def reference_noise(distance: np.ndarray) -> float:
    """The std (m) of the reference distance's own noise, from distances in the log's row order.

    A rig's reference moves smoothly from row to row; a laser's noise (1-3 mm) does not.
    Each row's distance less a least-squares quadratic through the :data:`REFERENCE_WINDOW`
    rows around it (a Savitzky-Golay residual: zero for any motion a quadratic follows,
    ``sigma^2 (1 - 3/7)`` ... the centre weight's complement for white noise), 1.4826 MAD
    over the rows (a change of speed touches few rows); for white noise of std ``sigma``
    the residual's variance is ``sigma^2 (1 - w_0)``, ``w_0`` the quadratic's weight on the
    centre row (1/3 over 7 rows). NaN for rows sorted by distance (sorting hides the
    noise), rows in no order (:func:`in_time_order`) or fewer than 50 rows.
    """
    d = np.asarray(distance, dtype=float)
    if not in_time_order(d):
        return float("nan")
    half = REFERENCE_WINDOW // 2
    t = np.arange(-half, half + 1, dtype=float)
    design = np.column_stack([np.ones_like(t), t, t * t])
    weights = np.linalg.pinv(design)[0]  # the quadratic's value at the centre, as weights on the window
    windows = np.lib.stride_tricks.sliding_window_view(d, REFERENCE_WINDOW)
    residual = d[half:-half] - windows @ weights
    return float(_MAD_TO_STD * np.median(np.abs(residual - np.median(residual))) / np.sqrt(1.0 - weights[half]))


#: A lag between the reading and the reference is taken out when its estimate exceeds this
#: many standard errors.
LAG_SIGMAS = 5.0


class Lag(NamedTuple):
    """A time offset between the sensor's reading and the reference (:func:`reference_lag`).

    Attributes
    ----------
    rows : float
        The readings lag the reference by this many rows (negative: the reference lags);
        the distances were shifted by it (0 if not significant).
    std_error : float
        Of the estimate, rows (NaN where not estimated: rows in no time order, or given).
    significant : bool
        The estimate exceeded :data:`LAG_SIGMAS` standard errors (and was taken out).
    given : bool
        Given as ``lag_rows``, not estimated.
    """

    rows: float
    std_error: float
    significant: bool
    given: bool = False

    def to_json(self) -> dict:
        return {"rows": self.rows, "std_error_rows": None if np.isnan(self.std_error) else self.std_error,
                "significant": self.significant, "given": self.given}


def reference_lag(distance: np.ndarray, residual: np.ndarray, slope: np.ndarray, std: np.ndarray,
                  dependence: float = 1.0) -> Lag:
    """The lag (rows) of the readings behind the reference, from residuals in the log's row order.

    A reading taken ``tau`` rows after the reference's (a sensor's own filter or update
    period, a laser read first) is of where the target was: ``r_i ~ -tau s_i v_i``, ``s`` the
    curve's slope and ``v`` the reference's speed in m per row (the derivative of a
    quadratic through the :data:`REFERENCE_WINDOW` rows around ``i``); approach and retreat
    then disagree by ``2 tau s v``. ``tau`` is the weighted least-squares fit (weights the
    bins' inverse variances), its standard error inflated by ``dependence``
    (:func:`noise_dependence`).

    Parameters
    ----------
    distance : ndarray, shape (n_rows,)
        Reference distances in row order; NaN for a row without one.
    residual, slope, std : ndarray, shape (n_rows,)
        Each row's residual about the curve (NaN for a row not in a bin), the curve's
        slope there and its bin's std.
    dependence : float

    Returns
    -------
    Lag
    """
    have = np.flatnonzero(np.isfinite(distance))
    if have.size < 4 * REFERENCE_WINDOW:
        return Lag(0.0, float("nan"), False)
    half = REFERENCE_WINDOW // 2
    t = np.arange(-half, half + 1, dtype=float)
    weights = np.linalg.pinv(np.column_stack([np.ones_like(t), t, t * t]))[1]  # the quadratic's slope
    d = distance[have]
    speed = np.full(d.size, np.nan)
    speed[half:-half] = np.lib.stride_tricks.sliding_window_view(d, REFERENCE_WINDOW) @ weights
    x = slope[have] * speed
    r, w = residual[have], np.where(std[have] > 0, 1.0 / np.where(std[have] > 0, std[have], 1.0) ** 2, 0.0)
    ok = np.isfinite(x) & np.isfinite(r) & (w > 0)
    information = float(np.sum(w[ok] * x[ok] ** 2))
    if not information > 0:
        return Lag(0.0, float("nan"), False)
    tau = -float(np.sum(w[ok] * r[ok] * x[ok])) / information
    error = float(np.sqrt(max(dependence, 1.0) / information))
    significant = abs(tau) > LAG_SIGMAS * error
    return Lag(tau if significant else 0.0, error, bool(significant))


def calibrate(
    distance_m,
    voltage_v,
    *,
    curve: str = "auto",
    bins: int | None = None,
    bins_by: str = "auto",
    vmin: float | None = None,
    vmax: float | None = None,
    edges_v=None,
    min_distance: float | None = None,
    max_distance: float | None = None,
    min_count: int = 30,
    confidence: float = 0.95,
    name: str = "calibrated sensor",
    source: str = "calibration samples",
    unit: str | None = None,
    lag_rows: float | None = None,
) -> CalibrationResult:
    """Fit a sensor curve and a binned noise table to calibration samples.

    Parameters
    ----------
    distance_m : array_like, shape (n,)
        Reference distances, m. Rows with a NaN or non-positive distance are dropped.
    voltage_v : array_like, shape (n,)
        Sensor readings (V; a linear sensor's own unit). NaN rows are dropped.
    curve : {"auto", "sharp", "spline", "linear"}
    bins : int, optional
        Number of bins over the branch's span of noise-free readings. Default
        :data:`PAPER_BINS`, or fewer (down to :data:`MIN_AUTO_BINS`) when the branch's
        samples cannot fill that many with ``min_count`` each: the most that they fill
        (``bins_note`` says so). Given, a bin short of samples is an error.
    bins_by : {"auto", "width", "count"}
        Equal-width bins (the paper's way), equal numbers of samples, or ``auto``: equal
        width if every bin then holds ``min_count`` samples, else equal count.
    vmin, vmax : float, optional
        Lowest and highest bin edge instead of the branch's span (equal width between).
    edges_v : array_like, shape (bins + 1,), optional
        Explicit, strictly increasing bin edges.
    min_distance, max_distance : float, optional
        Restrict the fit to this distance span, m (the branch is found inside it either way).
    min_count : int
        A bin with fewer samples is an error.
    confidence : float
        Level of the confidence interval on each bin's standard deviation.
    name, source : str
        Recorded in the curve and the table.
    unit : str, optional
        Unit of the reading; default "V", or "m" for a linear sensor whose reading grows
        0.5-2 per metre (a ranger that reports its distance) or is larger than a voltage
        can be.
    lag_rows : float, optional
        The sensor's readings lag the reference distance by this many rows (negative: the
        reference lags); the distances are shifted by it before anything else. Default:
        found from rows in time order (:func:`reference_lag`), 0 for rows in no time order.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        On mismatched or too few samples, readings that do not change with distance, or a
        bin with fewer than ``min_count`` samples (the message names the bin).
    """
    if curve not in CURVES:
        raise CalibrationError(f"curve must be one of {', '.join(CURVES)}, got {curve!r}")
    if bins_by not in BINS_BY:
        raise CalibrationError(f"bins_by must be one of {', '.join(BINS_BY)}, got {bins_by!r}")
    distance = check_array("distance", distance_m, ndim=1, finite=False, error=CalibrationError)
    voltage = check_array("voltage", voltage_v, shape=(distance.size,), finite=False, error=CalibrationError)
    distance_in_log, voltage_in_log = distance, voltage
    asked_options = dict(curve=curve, bins=bins, bins_by=bins_by, vmin=vmin, vmax=vmax, edges_v=edges_v,
                 min_distance=min_distance, max_distance=max_distance, min_count=min_count,
                 confidence=confidence, name=name, source=source, unit=unit)
    usable = _usable(distance, voltage)
    not_finite = int(distance.size - usable.sum())
    if usable.sum() < MIN_SAMPLES:
        rows = (f"{distance.size} samples" if usable.all() else
                f"{int(usable.sum())} of {distance.size} rows with a finite reading and a distance > 0 m")
        raise CalibrationError(f"calibration needs at least {MIN_SAMPLES} samples, got {rows}: the noise is "
                               "estimated from the spread of many readings, so log every reading (30 or more at "
                               "each of 10 or more distances, or a slow sweep; one average per distance has no "
                               "spread)")
    # Units from the typical (90th percentile) value: a few sentinel rows must not decide.
    typical_d = np.quantile(distance[usable], [0.9])
    typical_v = np.quantile(np.abs(voltage[usable]), [0.9])
    check_units(typical_d, None, CalibrationError)
    # Readings above 12 are not volts: a ranger's distance (m, cm, mm) or an IR sensor's raw
    # ADC counts or millivolts. The model then works in the readings' own unit.
    big_readings = bool(typical_v[0] > MAX_PLAUSIBLE_VOLTAGE_V)
    # The reference's out-of-range code (a laser's 8.19 or 65.535 m): no distance, drop its rows.
    code = reference_code(distance[usable], voltage[usable])
    at_code = usable & (distance == code) if np.isfinite(code) else np.zeros(distance.size, dtype=bool)
    usable &= ~at_code
    _check_not_swapped(distance[usable], voltage[usable])
    _check_not_a_counter(distance[usable], voltage[usable])
    reference_std = reference_noise(distance[usable])
    time_rows = np.flatnonzero(usable)  # the usable rows in the log's order
    if lag_rows is not None and lag_rows != 0:
        lag_rows = check_scalar("lag_rows", lag_rows, error=CalibrationError)
        distance = distance.copy()
        distance[time_rows] = np.interp(time_rows - lag_rows, time_rows, distance[time_rows])
    order = np.argsort(distance[usable], kind="stable")
    rows = np.flatnonzero(usable)[order]  # each sorted sample's row in the log
    row_order = in_time_order(distance[usable])
    n_rows = distance.size
    distance, voltage = distance[usable][order], voltage[usable][order]

    saturated = saturation(distance, voltage)
    if saturated.keep.sum() < 30:
        rail = ", ".join(f"{r:g}" for r in saturated.rails if np.isfinite(r))
        raise CalibrationError(f"{saturated.at_rail} of {distance.size} readings sit at the converter's rail ({rail}) and "
                               f"only {int(saturated.keep.sum())} lie on a stretch free of it: check that --voltage "
                               "names the sensor's column and that the sensor saw the target")
    keep = saturated.keep.copy()
    if min_distance is not None:
        keep &= distance >= check_scalar("min_distance", min_distance, positive=True, error=CalibrationError)
    if max_distance is not None:
        keep &= distance <= check_scalar("max_distance", max_distance, positive=True, error=CalibrationError)
    if keep.sum() < 30:
        raise CalibrationError(f"only {int(keep.sum())} usable samples lie between --min-distance and "
                               "--max-distance; need at least 30")
    branch = find_branch(distance[keep], voltage[keep])
    on_branch = keep & (distance >= branch.near_m) & (distance <= branch.far_m)
    span = (branch.near_m, branch.far_m)
    scale_all = local_noise(voltage, distance)
    d_b, v_b, s_b = distance[on_branch], voltage[on_branch], scale_all[on_branch]
    if d_b.size < 30:
        raise CalibrationError(f"only {d_b.size} samples lie on the valid branch "
                               f"{span[0]:.3f}-{span[1]:.3f} m; need at least 30")

    if curve == "auto":
        if big_readings and branch.rising:
            choice = CurveChoice("linear", "auto: readings above 12 that grow with distance are a ranger's "
                                 "distance; a linear sensor", {})
        else:
            choice = choose_curve(d_b, v_b, s_b, span, branch.rising)
    else:
        choice = CurveChoice(curve, f"asked for with --curve {curve}", {})
    sub = _stride(d_b.size)
    fitted = _fit(choice.form, d_b[sub], v_b[sub], s_b[sub], span, branch.rising)
    build, predict = fitted.build, fitted.predict
    leverage = curve_leverage(fitted, d_b[sub], s_b[sub], sub.step)
    misfit = float(np.sqrt(np.mean(np.clip((predict(d_b) - v_b) / s_b, -OUTLIER_SIGMAS, OUTLIER_SIGMAS) ** 2)))
    if curve != "auto" and misfit > MAX_MISFIT:
        raise CalibrationError(
            f"the {choice.form} curve does not fit the readings on the branch {span[0]:.3f}-{span[1]:.3f} m "
            f"(residual {misfit:.1f} noise stds, {MAX_MISFIT:g} at most): set another --curve, or --curve auto")
    if unit is None:  # a reading that grows about one for one with distance is a distance
        gain = (predict(span[1]) - predict(span[0])) / (span[1] - span[0])
        unit = reading_unit(gain, choice.form == "linear" or branch.rising, big_readings)
    try:
        sensor = build(name, unit)
    except SensorModelError as exc:
        raise CalibrationError(f"the {choice.form} curve fitted to the branch is unusable ({exc}); "
                               "try another --curve") from None

    # Bins over the noise-free readings of the branch.
    clean = sensor.voltage(distance)
    low, high = sensor.voltage_span_v
    adaptive = bins is None
    bins = PAPER_BINS if adaptive else int(bins)
    if bins < 1:
        raise CalibrationError(f"bins must be at least 1, got {bins}")
    usable = int(np.count_nonzero(on_branch))
    if bins > usable:  # not even one sample a bin (and a million empty bins take long to list)
        raise CalibrationError(f"--bins {bins} is more bins than the {usable} samples on the valid branch: set "
                               "fewer --bins")
    given = edges_v is not None or vmin is not None or vmax is not None
    adaptive = adaptive and not given
    if given:
        bins_by = "given"
    if edges_v is None:
        lo = low if vmin is None else check_scalar("vmin", vmin, error=CalibrationError)
        hi = high if vmax is None else check_scalar("vmax", vmax, error=CalibrationError)
        if not hi > lo:
            raise CalibrationError(f"vmax ({hi} {unit}) must exceed vmin ({lo} {unit})")
        edges_v = np.linspace(lo, hi, bins + 1)
    edges = check_array("bin edges", edges_v, ndim=1, min_size=2, increasing=True, error=CalibrationError)
    x_of = distance if choice.form == "linear" else clean

    # A reading quantised more coarsely than its noise (a ranger's whole centimetres, held at a
    # few distances) can read one value per distance: its error against the distance is still
    # the rounding's, step / sqrt(12), whatever the spread about the curve says.
    floor = reading_step(voltage[on_branch]) / np.sqrt(12.0)

    def statistics(edges_):
        return bin_statistics(edges_, distance, voltage, clean, on_branch, x_of, min_count, scale_all, leverage,
                              floor=floor)

    asked, note = bins, ""
    while True:
        if bins_by in ("auto", "width", "given"):
            stats_ = statistics(edges)
            if not stats_.problems:
                made = "width" if bins_by == "auto" else bins_by
                break
        if bins_by in ("auto", "count"):
            edges = equal_count_edges(clean[on_branch], bins, low, high)
            stats_ = statistics(edges)
            if not stats_.problems:
                made = "count"
                break
        if not adaptive or bins <= MIN_AUTO_BINS:
            _too_few(stats_, edges, min_count, sensor, unit, by_count=bins_by in ("width", "given"))
        # Fewer bins: at most as many as the branch's inliers fill, so that the search is short.
        bins = max(MIN_AUTO_BINS, min(bins - 1, int(np.count_nonzero(on_branch & ~stats_.spike)) // min_count))
        edges = np.linspace(low, high, bins + 1)
    bins_by = made
    if bins < asked:
        note = (f"{bins} bins, not {asked}: the valid branch's {int(stats_.count.sum())} samples fill no more "
                f"with --min-count {min_count} each; --bins sets the number, and then a bin short of samples is an error")
    d_lo, d_hi = sensor.distance_span_m
    count = stats_.count
    # Rows that share one noise sample (a logger faster than the sensor): fewer samples than rows.
    in_row_order = np.full(n_rows, np.nan)
    in_row_order[rows] = stats_.detrended
    bin_of_row = np.full(n_rows, -1)
    bin_of_row[rows] = np.where(np.isfinite(stats_.detrended), stats_.bin_index, -1)
    std_of_row = np.zeros(n_rows)
    std_of_row[rows] = np.where(stats_.bin_index >= 0, stats_.std_v[np.maximum(stats_.bin_index, 0)], 0.0)
    dependence = noise_dependence(in_row_order, bin_of_row, std_of_row)._replace(row_order=row_order)
    if lag_rows is None and row_order:  # approach and retreat disagree: the reading lags the reference
        slope_of_row = np.zeros(n_rows)
        slope_of_row[rows] = sensor.slope(distance)
        lag = reference_lag(np.where(np.isin(np.arange(n_rows), time_rows), distance_in_log, np.nan),
                            in_row_order, slope_of_row, std_of_row, dependence.rows_per_sample)
        if lag.significant:
            found = calibrate(distance_in_log, voltage_in_log, **asked_options, lag_rows=lag.rows)
            return found._replace(lag=lag)
    if lag_rows is None:
        lag = Lag(0.0, float("nan"), False) if not row_order else lag._replace(rows=0.0)
    else:
        lag = Lag(float(lag_rows), float("nan"), False, True)
    if dependence.rows_per_sample > 1.0:  # the trend and the curve follow the shared noise: charge them more
        again = bin_statistics(edges, distance, voltage, clean, on_branch, x_of, min_count, scale_all, leverage,
                               dependence.rows_per_sample, floor)
        if not again.problems:
            stats_ = again
            count = stats_.count
    # The reference's own noise moved each sample along the curve: the bins' spread holds
    # slope^2 sigma_ref^2 that is not the sensor's. Taken out in quadrature (at most down
    # to half the measured std), from the std and its interval alike.
    slope2 = sensor.slope(distance) ** 2
    in_bin = (stats_.bin_index >= 0) & ~stats_.spike
    share = np.array([np.sqrt(np.mean(slope2[in_bin & (stats_.bin_index == b)])) if np.any(
        in_bin & (stats_.bin_index == b)) else 0.0 for b in range(stats_.std_v.size)])
    share = share * (reference_std if np.isfinite(reference_std) else 0.0)
    std_v = np.sqrt(np.maximum(stats_.std_v ** 2 - share ** 2, 0.25 * stats_.std_v ** 2))
    dominated = tuple(int(b) for b in np.flatnonzero(stats_.std_v ** 2 - share ** 2 < 0.25 * stats_.std_v ** 2))
    reference = ReferenceNoise(reference_std, share, dominated)
    ci = std_confidence_interval(stats_.std_v, count, confidence, fitted=TREND_PARAMETERS + stats_.curve_dof,
                                 kurtosis=bin_kurtosis(stats_.kurtosis, count),
                                 dependence=dependence.rows_per_sample)
    ci = np.sqrt(np.maximum(ci ** 2 - share[:, None] ** 2, 0.25 * ci ** 2))
    raised = tuple(int(b) for b in np.flatnonzero(std_v < floor))
    notes = ()
    if raised:
        notes = (f"bin{'s' if len(raised) > 1 else ''} {', '.join(map(str, raised))}: the readings spread less "
                 f"than their step of {floor * np.sqrt(12.0):.4g} {unit} (a quantised reading held at a few "
                 f"distances): std raised to the rounding's step/sqrt(12) = {floor:.4g} {unit}",)
        std_v, ci = np.maximum(std_v, floor), np.maximum(ci, floor)
    continuous = fit_continuous_std(stats_.centre_x, std_v, count,
                                    "distance" if choice.form == "linear" else "reading")
    table = NoiseTable(
        edges_v=edges, mean_v=stats_.mean_v, std_v=std_v, count=count, std_ci_v=ci,
        confidence=confidence,
        source=source, distance_span_m=(d_lo, d_hi), continuous=continuous,
    )
    in_bins = stats_.bin_index >= 0
    used = int(count.sum())
    rejected = int(stats_.spike.sum())
    samples = CalibrationSamples(distance, voltage, in_bins, stats_.spike)
    return CalibrationResult(sensor, table, branch, choice, stats_.spike_fraction, int(np.size(distance_m)),
                             not_finite, used, rejected, int(distance.size - used - rejected), bins_by, samples,
                             saturated.rails, saturated.at_rail, note, dependence, code, int(at_code.sum()),
                             reference, lag, notes)


def reading_step(reading: np.ndarray) -> float:
    """The quantisation step of ``reading``: the smallest gap between two of its distinct finite
    values (0 for fewer than two; a reading without a grid gives a gap too small to matter)."""
    values = np.unique(reading[np.isfinite(reading)])
    return float(np.diff(values).min()) if values.size >= 2 else 0.0


def equal_count_edges(values: np.ndarray, bins: int, low: float, high: float) -> np.ndarray:
    """Edges of ``bins`` bins holding about equal numbers of ``values``, from ``low`` to ``high``.

    Each inner edge lies halfway between two neighbouring distinct values next to its
    quantile, so that a stop of the rig (many samples at one reading) stays in one bin.
    """
    v = np.sort(values)
    edges = [low]
    for k in range(1, bins):
        i = min(int(round(k * v.size / bins)), v.size - 1)
        after = int(np.searchsorted(v, v[i], side="right"))  # first value above the tie at i
        before = int(np.searchsorted(v, v[i], side="left"))  # first of the tie at i
        j = after if (after - i <= i - before or before == 0) and after < v.size else before
        edge = 0.5 * (v[j - 1] + v[j]) if 0 < j < v.size else None
        if edge is not None and edges[-1] < edge < high:
            edges.append(float(edge))
    return np.array(edges + [high])


class BinStatistics(NamedTuple):
    """Per-bin figures of :func:`bin_statistics` (arrays of shape (n_bins,) unless noted).

    ``problems`` lists the bins with too few samples (empty when all are usable);
    ``bin_index`` (shape (n,)) is each sample's bin or -1, ``spike`` (shape (n,)) marks the
    rejected samples; ``centre_x`` is the mean noise-free reading (distance for a linear
    sensor) of each bin's inliers, ``kurtosis`` that of their detrended residuals and
    ``curve_dof`` the degrees of freedom the fitted curve took from each bin (:func:`curve_dof`);
    ``detrended`` (shape (n,)) is each inlier's residual less its bin's trend (NaN for the rest).
    """

    mean_v: np.ndarray
    std_v: np.ndarray
    count: np.ndarray
    spike_fraction: np.ndarray
    centre_x: np.ndarray
    kurtosis: np.ndarray
    curve_dof: np.ndarray
    bin_index: np.ndarray
    spike: np.ndarray
    problems: list
    detrended: np.ndarray | None = None


class CurveLeverage(NamedTuple):
    """What a fitted curve knows of its own degrees of freedom (for :func:`curve_dof`).

    Attributes
    ----------
    jacobian : callable
        ``jacobian(distance) -> ndarray (n, p)`` at the solution.
    covariance : ndarray, shape (p, p)
        ``(J^T W J)^-1`` over the fitted samples, ``W`` the inverse squared local noise.
    stride : int
        The fit used every ``stride``-th sample of the branch.
    """

    jacobian: object
    covariance: np.ndarray
    stride: int


def curve_leverage(fitted: Fitted, distance: np.ndarray, scale: np.ndarray, stride: int) -> CurveLeverage:
    """The :class:`CurveLeverage` of ``fitted`` on its samples ``distance`` (local noise ``scale``)."""
    jac = fitted.jacobian(distance) / scale[:, None]
    return CurveLeverage(fitted.jacobian, np.linalg.pinv(jac.T @ jac), int(stride))


def curve_dof(leverage: CurveLeverage | None, distance: np.ndarray, scale: np.ndarray) -> float:
    """Degrees of freedom a curve fitted to the same samples takes from one bin's residuals,
    beyond the bin's own quadratic trend.

    The residual of a least-squares fit is short of the noise by the fit's leverage: in a
    bin ``B``, ``E sum r^2 = sigma^2 (n_B - 3) - tr(Q G Q^T)``, ``Q`` the curve's Jacobian
    on ``B`` less its projection on the bin's quadratic in distance and ``G`` the fit's
    parameter covariance (:class:`CurveLeverage`); this returns ``tr(Q G Q^T) / sigma^2``
    (a few parameters of a spline whose knots lie inside the bin; about 0 for the Sharp
    form or a line, which a quadratic follows across one bin).
    """
    if leverage is None or distance.size <= TREND_PARAMETERS:
        return 0.0
    x = distance - distance.mean()
    x = x / (np.abs(x).max() or 1.0)
    design = np.column_stack([np.ones(x.size), x, x * x])
    jac = leverage.jacobian(distance)
    q = jac - design @ np.linalg.lstsq(design, jac, rcond=None)[0]
    return float(np.einsum("ij,jk,ik->", q, leverage.covariance, q) / np.mean(scale ** 2) / leverage.stride)


def bin_statistics(edges, distance, reading, clean, on_branch, x_of, min_count, scale=None,
                   leverage: CurveLeverage | None = None, dependence: float = 1.0,
                   floor: float = 0.0) -> BinStatistics:
    """Noise statistics of the branch's samples binned by their noise-free reading.

    ``scale`` (shape (n,)) is the local noise and ``leverage`` the curve's (both optional:
    without them no degrees of freedom are charged to the curve). With ``dependence`` rows
    per independent noise sample (:func:`noise_dependence`) a fitted parameter, which
    follows the noise shared by neighbouring rows, takes that many rows' worth of the sum
    of squares: each bin's trend and curve degrees of freedom are charged that many times
    (``curve_dof`` then holds the curve's share and this excess). ``floor``: the clipping's
    least scale (:func:`clipped_std`).
    """
    n_bins = edges.size - 1
    bin_index = np.where(on_branch, bin_of(edges, clean), -1)
    residual = reading - clean
    mean_v, std_v, centre_x = np.full(n_bins, np.nan), np.full(n_bins, np.nan), np.full(n_bins, np.nan)
    count, spikes, kurtosis = np.zeros(n_bins, dtype=np.int64), np.zeros(n_bins), np.full(n_bins, 3.0)
    lost = np.zeros(n_bins)
    spike = np.zeros(distance.size, dtype=bool)
    detrended = np.full(distance.size, np.nan)
    problems = []
    for b in range(n_bins):
        members = np.flatnonzero(bin_index == b)
        if scale is not None:
            lost[b] = curve_dof(leverage, distance[members], scale[members])
        lost[b] = dependence * (TREND_PARAMETERS + lost[b]) - TREND_PARAMETERS
        std_b, inlier, kurtosis[b], trend_free = clipped_std(residual[members], distance[members], curve_dof=lost[b],
                                                             floor=floor)
        spike[members[~inlier]] = True
        detrended[members[inlier]] = trend_free[inlier]
        count[b] = int(inlier.sum())
        spikes[b] = (members.size - count[b]) / members.size if members.size else 0.0
        if count[b] < max(min_count, 4) or not std_b > 0:
            problems.append(b)
            continue
        used = members[inlier]
        mean_v[b], std_v[b], centre_x[b] = reading[used].mean(), std_b, x_of[used].mean()
    return BinStatistics(mean_v, std_v, count, spikes, centre_x, kurtosis, lost, bin_index, spike, problems,
                         detrended)


def _too_few(found: BinStatistics, edges, min_count, sensor: SensorCurve, unit: str, by_count: bool = True):
    """Raise the error that names the bins short of samples and the options that help
    (``--bins-by count`` only if equal counts were not tried)."""
    d_lo, d_hi = sensor.distance_span_m
    low, high = sensor.voltage_span_v
    named = "; ".join(f"bin {b} ({edges[b]:.3f}-{edges[b + 1]:.3f} {unit}) has {found.count[b]} samples"
                      for b in found.problems[:10])
    if len(found.problems) > 10:
        named += f"; and {len(found.problems) - 10} more bins"
    raise CalibrationError(
        f"too few samples (--min-count {min_count}): {named}. The valid branch spans {d_lo:.3f}-{d_hi:.3f} m, "
        f"{low:.3f}-{high:.3f} {unit}: record more samples there, or set fewer --bins, "
        + ("--bins-by count, " if by_count else "") + "or a lower --min-count")
