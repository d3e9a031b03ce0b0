"""Measurement noise models: voltages -> bins -> an R sequence (m^2) for one filter pass.

Three models behind one interface, :meth:`NoiseModel.r_sequence`:

- :class:`ConstantR`: one R for every reading (the paper's *conventional* filter);
- :class:`BinnedR`: R switched by the voltage bin of each reading (the paper's
  *proposed* filter), each bin's R carried from volts into metres through the local
  slope of the curve at the bin's mean voltage, :math:`\\sigma_L = \\sigma_V / |dV/dL|`;
- :class:`OracleR`: the true noise variance of each simulated reading (the limit).

A reading outside the table's calibrated voltage span, off the curve's valid branch
(fold-back, too far) or not finite is a *missed observation*: R is NaN there, and the
filter only predicts. :func:`observe` finds those once, for every model alike.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

from ikf.core.checks import check_scalar
from ikf.core.errors import ModelError
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import NOT_FINITE, VALID, SensorCurve

#: Status codes of :class:`Observations` (besides the sensor's region codes 0-3).
OUT_OF_SPAN = 4
STATUS_NAMES = {VALID: "used", 1: "too far", 2: "fold-back", NOT_FINITE: "dropped sample",
                OUT_OF_SPAN: "outside calibrated span"}


class Observations(NamedTuple):
    """What each reading says, shape (T,) or (T, B).

    Attributes
    ----------
    distance_m : ndarray
        IR position on the valid branch, m; NaN where missed.
    bin : ndarray of int
        Voltage bin of each reading, -1 where missed.
    status : ndarray of int8
        0 used; 1 too far; 2 fold-back; 3 dropped (NaN) sample; 4 outside the table's span.
    """

    distance_m: np.ndarray
    bin: np.ndarray
    status: np.ndarray

    @property
    def used(self) -> np.ndarray:
        """Readings the filter may use."""
        return self.status == VALID

    def missed_counts(self) -> dict[str, int]:
        """How many readings were missed, by reason."""
        return {STATUS_NAMES[code]: int((self.status == code).sum())
                for code in sorted(STATUS_NAMES) if code != VALID and (self.status == code).any()}


def observe(voltage_v, sensor: SensorCurve, table: NoiseTable) -> Observations:
    """Classify readings and invert the valid ones to distances."""
    voltage = np.asarray(voltage_v, dtype=float)
    status = sensor.region(voltage)
    bins = table.bin_index(voltage)
    status = np.where((status == VALID) & (bins < 0), OUT_OF_SPAN, status).astype(np.int8)
    used = status == VALID
    distance = np.where(used, sensor.distance(np.where(used, voltage, np.nan)), np.nan)
    return Observations(distance, np.where(used, bins, -1), status)


#: Gauss-Legendre points over each bin's distance span for its mean distance-noise variance.
BIN_QUADRATURE_POINTS = 8
_NODES, _WEIGHTS = (tuple(float(x) for x in a) for a in np.polynomial.legendre.leggauss(BIN_QUADRATURE_POINTS))


def mean_distance_variance(std_v, lo_m, hi_m, slope):
    """Mean of ``(std_v / |slope(L)|)^2`` over ``[lo_m, hi_m]``, m^2 (Gauss-Legendre).

    Summed node by node in a fixed order, on NumPy arrays or on symbols alike: the native
    estimator's generated C (:mod:`ikf.estimation.codegen`) runs this very statement, so
    both add in the same order. ``slope`` is the curve's ``dV/dL`` (a callable).
    """
    total = 0.0
    for node, weight in zip(_NODES, _WEIGHTS):
        ratio = std_v / abs(slope(lo_m + (hi_m - lo_m) * (node + 1.0) / 2.0))
        total = total + weight * (ratio * ratio)
    return total / 2.0


def bin_r(sensor: SensorCurve, table: NoiseTable) -> np.ndarray:
    """Each bin's distance-noise variance, m^2: the mean of :math:`(\\sigma_V / |dV/dL|)^2` over the bin.

    .. math:: R_j = \\frac{1}{L_b - L_a} \\int_{L_a}^{L_b} \\frac{\\sigma_{V,j}^2}{h'(L)^2}\\, dL,

    over the bin's distance span ``[L_a, L_b]`` (its voltage edges through the curve), by
    :data:`BIN_QUADRATURE_POINTS`-point Gauss-Legendre quadrature. Taking the slope at the
    bin's mean voltage alone trusts a bin that holds a flat part of the curve (the
    fold-back peak of a long-range sensor, where the slope goes to zero) as if it were
    steep: its readings then pin the estimate to the peak's distance while the target is
    elsewhere. On a smooth, narrow bin both agree to a fraction of a percent.

    Raises
    ------
    ModelError
        If a bin's mean voltage or an edge lies off the sensor's valid branch (a table that
        does not match the sensor).
    """
    # A bin's mean reading may lie beyond the curve's end by its noise (the readings where the
    # rig stood at the branch's end, their upward spikes clipped only beyond 4 stds).
    v_far, v_near = sensor.voltage_span_v
    off = (table.mean_v < v_far - table.std_v) | (table.mean_v > v_near + table.std_v)
    if off.any():
        k = int(np.argmax(off))
        raise ModelError(
            f"bin {k}'s mean voltage {table.mean_v[k]:.3f} V lies off the sensor curve's valid "
            f"branch ({v_far:.3f}-{v_near:.3f} V) by more than its std: the noise table does not match the sensor"
        )
    edges = bin_distance_edges(sensor, table)
    lo, hi = np.minimum(edges[:-1], edges[1:]), np.maximum(edges[:-1], edges[1:])
    with np.errstate(divide="ignore"):
        return mean_distance_variance(table.std_v, lo, hi, sensor.slope)


def bin_distance_edges(sensor: SensorCurve, table: NoiseTable) -> np.ndarray:
    """The table's voltage bin edges carried to distances through the curve, m (voltage order).

    Raises
    ------
    ModelError
        If an edge lies off the sensor curve's valid branch (the table does not match the
        sensor): the bins would have no distance there.
    """
    v_far, v_near = sensor.voltage_span_v
    off = (table.edges_v < v_far) | (table.edges_v > v_near)
    if off.any():
        k = int(np.argmax(off))
        raise ModelError(
            f"bin edge {k} at {table.edges_v[k]:.3f} V lies off the sensor curve's valid branch "
            f"({v_far:.3f}-{v_near:.3f} V): the noise table does not match the sensor")
    return sensor.distance(table.edges_v)


def pooled_r(sensor: SensorCurve, table: NoiseTable) -> float:
    """The R one characterisation of the whole range gives: the count-weighted mean of
    the per-bin variances in m^2 (the pooled variance of all calibration samples)."""
    weights = table.count.astype(float)
    if weights.sum() <= 0:
        weights = np.ones(table.n_bins)
    return float(np.sum(weights * bin_r(sensor, table)) / weights.sum())


class NoiseModel(Protocol):
    """Anything that turns observations into a per-step R sequence (m^2, NaN = missed).

    A model may also offer ``prediction_rule``, ``(distance edges, R per bin)``: the
    filter then picks each step's R from its predicted position (see
    :func:`ikf.core.kalman.step_r`); ``r_sequence`` still marks the missed steps.
    """

    name: str

    def r_sequence(self, observations: Observations) -> np.ndarray:
        """R for each reading, shape of ``observations.bin``."""


class ConstantR(NamedTuple):
    """The conventional filter: the same R (m^2) for every used reading."""

    r: float
    name: str = "conventional"

    def r_sequence(self, observations: Observations) -> np.ndarray:
        r = check_scalar("constant R", self.r, positive=True, error=ModelError)
        return np.where(observations.used, r, np.nan)


class BinnedR(NamedTuple):
    """The proposed filter: R of a voltage bin (m^2 per bin, shape (n_bins,)).

    Attributes
    ----------
    r_bins : ndarray, shape (n_bins,)
        R of each bin, in voltage order.
    distance_edges_m : ndarray, shape (n_bins + 1,)
        The bin edges carried to distances through the curve, increasing.
    by : {"prediction", "reading"}
        Choose the bin from the predicted position (default) or from the reading.
    rising : bool
        The reading rises with distance (a linear ranger): voltage order is distance order.
        Otherwise (an IR curve) the highest voltage bin is the nearest.
    """

    r_bins: np.ndarray
    distance_edges_m: np.ndarray
    by: str = "prediction"
    name: str = "proposed"
    rising: bool = False

    @classmethod
    def from_table(cls, sensor: SensorCurve, table: NoiseTable, by: str = "prediction",
                   name: str = "proposed") -> "BinnedR":
        if by not in ("prediction", "reading"):
            raise ModelError(f"the bin is chosen by 'prediction' or 'reading', not {by!r}")
        edges = bin_distance_edges(sensor, table)
        rising = bool(sensor.rising)
        return cls(bin_r(sensor, table), edges if rising else edges[::-1], by, name, rising)

    def r_sequence(self, observations: Observations) -> np.ndarray:
        """R of each reading's own bin (NaN where missed)."""
        r_bins = np.asarray(self.r_bins, dtype=float)
        return np.where(observations.used, r_bins[np.maximum(observations.bin, 0)], np.nan)

    @property
    def prediction_rule(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(distance edges, R per bin)`` in distance order for the filter's prediction rule."""
        if self.by == "reading":
            return None
        r_bins = np.asarray(self.r_bins, dtype=float)
        return np.asarray(self.distance_edges_m, dtype=float), r_bins if self.rising else r_bins[::-1]


class OracleR(NamedTuple):
    """The limit: the true variance of each reading (m^2), known in simulation only."""

    r_true: np.ndarray
    name: str = "oracle"

    def r_sequence(self, observations: Observations) -> np.ndarray:
        return np.where(observations.used, self.r_true, np.nan)


class BranchReadings(NamedTuple):
    """Readings as acceptance by prediction sees them, shape (T,) or (T, B).

    Attributes
    ----------
    observations : Observations
        Each reading on the valid branch, the curve's far end *extrapolated* (the linear
        continuation in ``1/L`` the forward model uses) and the noise bin the nearest one
        outside the table's span: near a span edge the noise model is extrapolated, not
        cut. ``used`` marks every reading with a distance; ``status`` keeps why a reading
        is off the table's span (for reporting).
    near_distance_m : ndarray
        The fold-back branch's distance of the same voltage (the largest pre-image below
        the branch), m; NaN where there is none (or the curve has no fold-back knots).
    dropped : ndarray of bool
        Samples that are not finite.
    span_m : tuple of float
        The table's span as distances ``(near, far)``: the range in which the sensor
        observes, decided from the predicted position.
    """

    observations: Observations
    near_distance_m: np.ndarray
    dropped: np.ndarray
    span_m: tuple[float, float]


def branch_readings(voltage_v, sensor: SensorCurve, table: NoiseTable, max_extrapolation: float = 2.0, *,
                    plain: Observations | None = None, span_m: tuple[float, float] | None = None) -> BranchReadings:
    """Invert every reading for acceptance by prediction (see :class:`BranchReadings`).

    A voltage below the curve's far end is inverted on the linear continuation of the
    branch in ``u = 1/L`` up to ``max_extrapolation`` times the far end; a voltage above
    the branch's near end has no valid distance (NaN). A caller that has them already
    (the FMU, one reading per step) passes ``observe(voltage_v, ...)`` as ``plain`` and
    the model's ``span_m``, which depends on the model only.
    """
    voltage = np.asarray(voltage_v, dtype=float)
    if plain is None:
        plain = observe(voltage, sensor, table)
    beyond = far_extrapolation(voltage, sensor, max_extrapolation)
    with np.errstate(invalid="ignore", divide="ignore"):
        on_branch = sensor.distance(voltage)
    distance = np.where(np.isfinite(on_branch), on_branch, beyond) - inversion_bias(voltage, sensor, table)
    has = np.isfinite(distance)
    edges = table.edges_v
    nearest = np.clip(np.searchsorted(edges, voltage, side="right") - 1, 0, table.n_bins - 1)
    extended = Observations(distance, np.where(has, nearest, -1), np.where(has, VALID, plain.status).astype(np.int8))
    if span_m is None:
        edges_m = bin_distance_edges(sensor, table)
        span_m = (float(edges_m.min()), float(edges_m.max()))
    return BranchReadings(extended, foldback_distance(voltage, sensor), ~np.isfinite(voltage), span_m)


def far_continuation(voltage, sensor: SensorCurve):
    """The distance (m) at which the curve's continuation beyond its far end reads ``voltage``.

    The continuation the forward model draws: linear in ``u = 1/L`` for a spline, the form
    itself for ``sharp`` and ``linear``. Arithmetic only, so that it runs on NumPy arrays
    and on the native estimator's symbols alike (:mod:`ikf.estimation.codegen`); where it
    applies is :func:`far_extrapolation`'s.
    """
    if sensor.form == "sharp":
        a, b, c = sensor.parameters
        return a / (voltage - c) - b
    if sensor.form == "linear":
        gain, offset = sensor.parameters
        return (voltage - offset) / gain
    l_max = sensor.distance_span_m[1]
    dv_du = -float(sensor.slope(l_max)) * l_max ** 2  # dV/du at the far end
    return 1.0 / (1.0 / l_max + (voltage - float(sensor.knot_voltage_v[-1])) / dv_du)


def far_extrapolation(voltage_v, sensor: SensorCurve, max_extrapolation: float = 2.0) -> np.ndarray:
    """Distance (m) of a reading beyond the branch's *far* end, on the curve's continuation; NaN elsewhere.

    :func:`far_continuation`, up to ``max_extrapolation`` times the far end. Beyond the far
    end means below its reading for a falling (IR) curve, above it for a rising one (a
    ranger).
    """
    voltage = np.asarray(voltage_v, dtype=float)
    l_max = sensor.distance_span_m[1]
    v_end = float(sensor.knot_voltage_v[-1])
    with np.errstate(invalid="ignore", divide="ignore"):
        past = voltage > v_end if sensor.rising else voltage < v_end
        distance = far_continuation(voltage, sensor)
        keep = past & (distance >= l_max) & (distance <= max_extrapolation * l_max)
    return np.where(keep, distance, np.nan)


def inversion_bias(voltage_v, sensor: SensorCurve, table: NoiseTable, step_v: float = 0.01) -> np.ndarray:
    """Mean error (m) of a distance inverted from a noisy voltage through the convex curve.

    To second order, :math:`E[L(V + n)] - L(V) = \\tfrac12 L''(V) \\sigma_V^2` with the
    bin's ``sigma_V`` (the nearest bin's outside the span); ``L''`` by central differences
    of :meth:`SensorCurve.distance` over ``step_v``. Zero where the difference cannot be
    taken on the branch (its ends, off the branch).
    """
    voltage = np.asarray(voltage_v, dtype=float)
    with np.errstate(invalid="ignore"):
        second = (sensor.distance(voltage + step_v) - 2.0 * sensor.distance(voltage)
                  + sensor.distance(voltage - step_v)) / step_v ** 2
        bias = 0.5 * second * table.nearest_std(np.where(np.isfinite(voltage), voltage, 0.0)) ** 2
    return np.where(np.isfinite(bias), bias, 0.0)


def foldback_distance(voltage_v, sensor: SensorCurve) -> np.ndarray:
    """The largest distance below the valid branch whose fold-back voltage is ``voltage_v``, m.

    The fold-back knots joined to the branch's near end, interpolated linearly (as
    :meth:`SensorCurve.voltage` draws them); NaN where no fold-back segment reaches the
    voltage or the curve has no fold-back knots.
    """
    voltage = np.asarray(voltage_v, dtype=float)
    result = np.full(voltage.shape, np.nan)
    if sensor.foldback_distance_m.size == 0:
        return result
    d = np.append(sensor.foldback_distance_m, sensor.distance_span_m[0])
    v = np.append(sensor.foldback_voltage_v, sensor.knot_voltage_v[0])
    for i in range(d.size - 1):  # later (farther) segments overwrite earlier ones
        lo, hi = min(v[i], v[i + 1]), max(v[i], v[i + 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            inside = (voltage >= lo) & (voltage <= hi)
            t = np.where(v[i + 1] != v[i], (voltage - v[i]) / (v[i + 1] - v[i]), 1.0)
        result = np.where(inside, d[i] + t * (d[i + 1] - d[i]), result)
    return result


#: Fine distance bins of :func:`continuous_r` over the table's span.
CONTINUOUS_BINS = 150


class ContinuousR(BinnedR):
    """The continuous noise fit as a prediction rule: :class:`BinnedR` on fine distance bins.

    ``r_bins`` and ``distance_edges_m`` are in distance order (``rising`` is the sensor's
    direction, kept for the record); the filter pass picks each step's R from its predicted
    position exactly as for the per-bin rule. :meth:`r_sequence` gives each reading the R
    of the fine bin of its own distance.
    """

    def r_sequence(self, observations: Observations) -> np.ndarray:
        edges = np.asarray(self.distance_edges_m, dtype=float)
        r_bins = np.asarray(self.r_bins, dtype=float)
        distance = np.where(observations.used, observations.distance_m, edges[0])
        index = np.clip(np.searchsorted(edges, distance, side="right") - 1, 0, r_bins.size - 1)
        return np.where(observations.used, r_bins[index], np.nan)

    @property
    def prediction_rule(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(distance edges, R per fine bin)`` in distance order."""
        if self.by == "reading":
            return None
        return np.asarray(self.distance_edges_m, dtype=float), np.asarray(self.r_bins, dtype=float)


def continuous_r(sensor: SensorCurve, table: NoiseTable, bins: int = CONTINUOUS_BINS, by: str = "prediction",
                 name: str = "continuous") -> ContinuousR:
    """The table's continuous noise fit as a per-prediction R rule (m^2), for the filter pass.

    The table's span (its outer voltage edges carried to distances, as for
    :meth:`BinnedR.from_table`) is cut into ``bins`` equal distance bins; each bin's R is
    :math:`(\\sigma(x) / |dV/dL|)^2` at the bin's centre ``L``, with ``x`` the noise-free
    reading ``V(L)`` (or ``L`` itself for a fit against distance) and ``sigma`` the
    table's :class:`~ikf.core.noise_table.NoiseFit`.

    Parameters
    ----------
    sensor : SensorCurve
    table : NoiseTable
        With a ``continuous`` fit (model files of version 2).
    bins : int
        Number of fine bins.
    by : {"prediction", "reading"}
    name : str

    Returns
    -------
    ContinuousR
        ``r_bins`` shape (bins,), ``distance_edges_m`` shape (bins + 1,), both in distance order.

    Raises
    ------
    ModelError
        If the table has no continuous fit, ``bins`` is below 1, or the table does not
        match the sensor.
    """
    if by not in ("prediction", "reading"):
        raise ModelError(f"the bin is chosen by 'prediction' or 'reading', not {by!r}")
    edges, centre, std = _continuous_std(sensor, table, bins)
    r_bins = (std / np.abs(sensor.slope(centre))) ** 2
    return ContinuousR(r_bins, edges, by, name, bool(sensor.rising))


def _continuous_std(sensor: SensorCurve, table: NoiseTable, bins: int):
    """The table's span in ``bins`` equal distance bins: ``(edges, centres, the reading's std at each centre)``."""
    fit = table.continuous
    if fit is None:
        raise ModelError("the noise table has no continuous noise fit (the built-in table has none, nor has a model "
                         "file of version 1): give a model of ikf calibrate (--table), or use the per-bin R rule")
    if int(bins) != bins or bins < 1:
        raise ModelError(f"the continuous R rule needs at least 1 fine bin, got {bins!r}")
    outer = bin_distance_edges(sensor, table)
    edges = np.linspace(float(outer.min()), float(outer.max()), int(bins) + 1)
    centre = 0.5 * (edges[1:] + edges[:-1])
    x = centre if fit.variable == "distance" else sensor.voltage(centre)
    return edges, centre, fit.std(x)


class ReadingRule(NamedTuple):
    """The reading's own noise variance by the predicted position, for the update in volts.

    Attributes
    ----------
    curve : SensorCurve
        The sensor's curve (linearised at each prediction by the filter).
    distance_edges_m : ndarray, shape (n + 1,)
        Bin edges as distances, increasing.
    var_by_bin : ndarray, shape (n,)
        The reading's noise variance per bin, V^2 (or the ranger's unit squared), in
        distance order: the table's ``std_v`` squared, no slope involved.
    """

    curve: SensorCurve
    distance_edges_m: np.ndarray
    var_by_bin: np.ndarray


def reading_rule(sensor: SensorCurve, table: NoiseTable, r_rule: str = "per-bin",
                 bins: int = CONTINUOUS_BINS) -> ReadingRule:
    """The proposed filter's noise in the sensor's own units: per voltage bin, or the continuous fit.

    ``per-bin``: each bin's ``sigma_V^2`` on the bins of :meth:`BinnedR.from_table`;
    ``continuous``: the fit's ``sigma^2`` at the centres of :func:`continuous_r`'s fine bins.
    """
    if r_rule == "per-bin":
        edges = bin_distance_edges(sensor, table)
        var = np.asarray(table.std_v, dtype=float) ** 2
        return ReadingRule(sensor, edges if sensor.rising else edges[::-1], var if sensor.rising else var[::-1])
    if r_rule == "continuous":
        edges, _, std = _continuous_std(sensor, table, bins)
        return ReadingRule(sensor, edges, std ** 2)
    raise ModelError(f"the R rule must be 'per-bin' or 'continuous', got {r_rule!r}")
