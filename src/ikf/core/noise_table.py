"""The voltage-binned noise table: the paper's per-interval sensor noise statistics.

The paper (section 2.2.1) divides the sensor's output span into voltage intervals and
records, per interval, the mean voltage, the standard deviation and the variance of the
readings. :class:`NoiseTable` holds exactly that, plus the sample count and a confidence
interval on each standard deviation, and the span of distances and voltages the table
was measured on. NumPy only (the estimator FMU carries it). Units: volts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ikf.core.checks import check_array, check_scalar
from ikf.core.errors import NoiseTableError, field_problem


def bin_of(edges_v: np.ndarray, voltage_v) -> np.ndarray:
    """Bin of each voltage for increasing ``edges_v``: ``0 .. n-1``, or ``-1`` outside or not finite.

    Bin ``i`` is ``[edges[i], edges[i+1])``; the last bin includes its upper edge.
    """
    voltage = np.asarray(voltage_v, dtype=float)
    n_bins = edges_v.size - 1
    index = np.searchsorted(edges_v, voltage, side="right") - 1
    index = np.where(voltage == edges_v[-1], n_bins - 1, index)
    outside = ~np.isfinite(voltage) | (index < 0) | (index >= n_bins)
    return np.where(outside, -1, index).astype(np.intp)


def _exp(x: float) -> float:
    """:func:`math.exp`, inf where it overflows (as C's ``exp`` and NumPy's)."""
    try:
        return math.exp(x)
    except OverflowError:
        return math.inf


_EXP = np.frompyfunc(_exp, 1, 1)


def _libm_exp(x) -> np.ndarray:
    """``exp`` of every element by the C library (:func:`math.exp`), as float."""
    with np.errstate(over="ignore"):  # an overflow is inf, as intended
        return np.asarray(_EXP(np.asarray(x, dtype=float)), dtype=float)


@dataclass(frozen=True, eq=False)
class NoiseFit:
    """A smooth noise std: ``std(x) = exp(p(t))``, ``p`` a polynomial of ``t`` in [-1, 1].

    ``t = (2 x - lo - hi) / (hi - lo)`` maps the fitted span ``(lo, hi)`` of ``x`` (the
    noise-free reading, or the distance in m for a linear sensor) onto [-1, 1]; beyond the
    span the std stays at its value at the nearer end. Positive by construction.

    Parameters
    ----------
    coefficients : sequence of float
        Of ``p``, highest power first (as :func:`numpy.polyval`), natural log of the std.
    span : tuple of float
        ``(lo, hi)``, the fitted span of ``x``.
    variable : {"reading", "distance"}
        What ``x`` is.
    """

    coefficients: tuple
    span: tuple
    variable: str = "reading"

    def __post_init__(self):
        coefficients = check_array("noise fit coefficients", self.coefficients, ndim=1, min_size=1,
                                   error=NoiseTableError)
        span = check_array("noise fit span", self.span, shape=(2,), increasing=True, error=NoiseTableError)
        if self.variable not in ("reading", "distance"):
            raise NoiseTableError(f"noise fit variable must be 'reading' or 'distance', got {self.variable!r}")
        object.__setattr__(self, "coefficients", tuple(float(c) for c in coefficients))
        object.__setattr__(self, "span", (float(span[0]), float(span[1])))

    def std(self, x) -> np.ndarray:
        """Noise std at ``x`` (same unit as the reading).

        The exponential is the C library's (:func:`math.exp`, element by element), not NumPy's
        vectorised one, whose last bit depends on the processor's SIMD extensions: so the
        continuous R rule is the same on every machine, and the native estimator FMU's C
        (:mod:`ikf.estimation.codegen`, which calls ``exp``) computes the same bits.
        """
        lo, hi = self.span
        t = (2.0 * np.clip(np.asarray(x, dtype=float), lo, hi) - lo - hi) / (hi - lo)
        return _libm_exp(np.polyval(self.coefficients, t))

    def to_dict(self) -> dict:
        return {"form": "exp-polynomial", "coefficients": list(self.coefficients), "span": list(self.span),
                "variable": self.variable}

    @classmethod
    def from_dict(cls, data: dict) -> "NoiseFit":
        try:
            return cls(tuple(data["coefficients"]), tuple(data["span"]), str(data.get("variable", "reading")))
        except (KeyError, TypeError) as exc:
            raise NoiseTableError(field_problem("continuous noise fit", exc)) from exc


@dataclass(frozen=True, eq=False)
class NoiseTable:
    """Per-voltage-bin noise statistics of a sensor.

    Parameters
    ----------
    edges_v : array_like, shape (n + 1,)
        Strictly increasing bin edges, V. Bin ``i`` is ``[edges[i], edges[i+1])``; the last
        bin includes its upper edge.
    mean_v : array_like, shape (n,)
        Mean reading in each bin, V.
    std_v : array_like, shape (n,)
        Standard deviation of the readings about the noise-free curve in each bin, V.
    count : array_like of int, shape (n,)
        Number of samples behind each bin's figures.
    std_ci_v : array_like, shape (n, 2), optional
        Lower and upper bound of a confidence interval on each ``std_v``.
    confidence : float
        The level of ``std_ci_v`` (e.g. 0.95).
    source : str
        Where the figures come from (a calibration file, or a stated assumption).
    distance_span_m : tuple of float, optional
        The distances the table was fitted on.
    continuous : NoiseFit, optional
        A smooth fit of the std across the span, beside the per-bin step function.
    """

    edges_v: np.ndarray
    mean_v: np.ndarray
    std_v: np.ndarray
    count: np.ndarray
    std_ci_v: np.ndarray | None = None
    confidence: float = 0.95
    source: str = "unspecified"
    distance_span_m: tuple[float, float] | None = None
    continuous: NoiseFit | None = None

    def __post_init__(self):
        edges = check_array("bin edges", self.edges_v, ndim=1, min_size=2, increasing=True,
                            error=NoiseTableError)
        n = edges.size - 1
        mean = check_array("bin mean voltage", self.mean_v, shape=(n,), error=NoiseTableError)
        std = check_array("bin standard deviation", self.std_v, shape=(n,), error=NoiseTableError)
        if (std < 0).any():
            k = int(np.argmax(std < 0))
            raise NoiseTableError(f"bin {k} has a negative standard deviation {float(std[k])!r} V")
        if (std == 0).any():
            k = int(np.argmax(std == 0))
            raise NoiseTableError(
                f"bin {k} ({edges[k]:.3f}-{edges[k + 1]:.3f} V) has zero standard deviation; "
                "a sensor with no noise in a bin cannot be weighed by a Kalman filter"
            )
        count = check_array("bin sample count", self.count, shape=(n,), nonnegative=True,
                            error=NoiseTableError)
        if np.any(count != np.round(count)):
            raise NoiseTableError(f"bin sample counts must be whole numbers, got {count.tolist()}")
        ci = None
        if self.std_ci_v is not None:
            ci = check_array("bin std confidence interval", self.std_ci_v, shape=(n, 2),
                             nonnegative=True, error=NoiseTableError)
            if np.any(ci[:, 0] > std) or np.any(ci[:, 1] < std):
                raise NoiseTableError("each bin's std confidence interval must contain its std")
            ci.setflags(write=False)
        confidence = check_scalar("confidence", self.confidence, error=NoiseTableError)
        if not 0 < confidence < 1:
            raise NoiseTableError(f"confidence must lie in (0, 1), got {confidence!r}")
        object.__setattr__(self, "confidence", confidence)
        span = None
        if self.distance_span_m is not None:
            span = tuple(float(x) for x in check_array("distance span", self.distance_span_m,
                                                      shape=(2,), positive=True, error=NoiseTableError))
        count = count.astype(np.int64)
        for attr, value in (("edges_v", edges), ("mean_v", mean), ("std_v", std), ("count", count)):
            value.setflags(write=False)
            object.__setattr__(self, attr, value)
        object.__setattr__(self, "std_ci_v", ci)
        object.__setattr__(self, "distance_span_m", span)
        if self.continuous is not None and not isinstance(self.continuous, NoiseFit):
            raise NoiseTableError(f"continuous must be a NoiseFit, got {type(self.continuous).__name__}")

    @property
    def n_bins(self) -> int:
        """Number of bins."""
        return self.std_v.size

    @property
    def variance_v2(self) -> np.ndarray:
        """Per-bin variance, V^2."""
        return self.std_v ** 2

    @property
    def voltage_span_v(self) -> tuple[float, float]:
        """``(lowest edge, highest edge)``: the calibrated voltage span, V."""
        return float(self.edges_v[0]), float(self.edges_v[-1])

    def bin_index(self, voltage_v) -> np.ndarray:
        """Bin of each reading: ``0 .. n-1``, or ``-1`` outside the span or not finite.

        Parameters
        ----------
        voltage_v : array_like, any shape
            Readings, V.

        Returns
        -------
        ndarray of int, same shape
        """
        return bin_of(self.edges_v, voltage_v)

    def nearest_std(self, voltage_v) -> np.ndarray:
        """Std (V) of the bin each voltage falls in, the nearest bin's outside the span.

        Used by the simulated sensor: a real sensor is noisy beyond its calibrated span too.
        """
        voltage = np.asarray(voltage_v, dtype=float)
        index = np.clip(np.searchsorted(self.edges_v, voltage, side="right") - 1, 0, self.n_bins - 1)
        return self.std_v[index]

    def to_dict(self) -> dict:
        """Plain JSON-ready form; :meth:`from_dict` restores it exactly."""
        return {
            "edges_v": self.edges_v.tolist(),
            "mean_v": self.mean_v.tolist(),
            "std_v": self.std_v.tolist(),
            "variance_v2": self.variance_v2.tolist(),
            "count": self.count.tolist(),
            "std_ci_v": None if self.std_ci_v is None else self.std_ci_v.tolist(),
            "confidence": self.confidence,
            "source": self.source,
            "distance_span_m": None if self.distance_span_m is None else list(self.distance_span_m),
            "voltage_span_v": list(self.voltage_span_v),
            "continuous_std": None if self.continuous is None else self.continuous.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> "NoiseTable":
        """Build from :meth:`to_dict`'s form (``variance_v2`` is checked against ``std_v``)."""
        try:
            table = cls(
                edges_v=data["edges_v"],
                mean_v=data["mean_v"],
                std_v=data["std_v"],
                count=data["count"],
                std_ci_v=data.get("std_ci_v"),
                confidence=data.get("confidence", 0.95),
                source=str(data.get("source", "unspecified")),
                distance_span_m=data.get("distance_span_m"),
                continuous=None if data.get("continuous_std") is None else NoiseFit.from_dict(data["continuous_std"]),
            )
        except (KeyError, TypeError) as exc:
            raise NoiseTableError(field_problem("noise table", exc)) from exc
        if "variance_v2" in data:
            variance = check_array("bin variance", data["variance_v2"], shape=(table.n_bins,),
                                   error=NoiseTableError)
            if (variance < 0).any():
                k = int(np.argmax(variance < 0))
                raise NoiseTableError(f"bin {k} has a negative variance {float(variance[k])!r} V^2")
            if not np.allclose(variance, table.variance_v2, rtol=1e-9, atol=0):
                raise NoiseTableError("the table's variance_v2 does not equal std_v squared")
        return table
