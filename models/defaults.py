"""The built-in default sensor (SHARP GP2Y0A02YK0F) and its default noise table.

The curve is Sharp's own: the "white reflector, 90 %" characteristic read off the vector
drawing of datasheet sheet E4-A00101EN (Fig. 2, Ta = 25 C, Vcc = 5 V), shipped in
``models/data/``. On the far branch (20-150 cm) the curve is a smoothing spline of those
points (:func:`smoothed_branch`), within about 8 mV of each, inside the read-off resolution.

The noise table is an **assumption**, not a measurement. The paper measured one
(10 bins over 0.56-2.44 V, 30,000 samples each) but does not print its Fig. 3 values, and
Sharp's datasheet gives no noise figure. The default standard deviations below are
chosen to agree with public evidence: a repeated-reading study of a GP2Y0A02YK0F-type
unit whose distance standard deviation, carried back to volts through the local slope of
this curve (sigma_V = sigma_L * |dV/dL|), is about 10 mV near 2 V and about 30 mV near
0.6 V; and reports of tens of millivolts of output noise on these rangers. The counts are
the paper's nominal 30,000 per bin. Replace the table with your sensor's own through
``ikf calibrate``.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources

import numpy as np
from scipy import interpolate

from ikf.models.calibration import PAPER_BINS, PAPER_VMAX_V, PAPER_VMIN_V, std_confidence_interval
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve

DATASHEET_FILE = "sharp-gp2y0a02yk0f-datasheet.csv"
#: Near end of the valid branch on the datasheet (the peak lies at about 15 cm).
DATASHEET_BRANCH_START_M = 0.20
#: Smoothing penalty of the datasheet spline (in u = 1/L, u in 1/m) and its knot count.
SMOOTHING = 1e-3
DEFAULT_KNOTS = 80
#: Assumed per-bin standard deviation (V) over the paper's 10 bins, lowest voltage first.
DEFAULT_STD_V = (0.030, 0.024, 0.020, 0.017, 0.015, 0.013, 0.012, 0.011, 0.010, 0.010)
#: The paper's number of samples per bin.
NOMINAL_COUNT = 30_000
DEFAULT_TABLE_SOURCE = (
    "assumption: per-bin std consistent with public evidence on GP2Y0A02YK0F-type sensors "
    "(the paper's Fig. 3 values are unpublished); replace with `ikf calibrate`"
)


def datasheet_points() -> tuple[np.ndarray, np.ndarray]:
    """Distances (m) and white-reflector voltages (V) read off Sharp's datasheet curve."""
    text = resources.files("ikf.models").joinpath("data", DATASHEET_FILE).read_text()
    rows = [line.split(",") for line in text.splitlines() if line and not line.startswith(("#", "distance"))]
    distance_cm = np.array([float(r[0]) for r in rows])
    voltage = np.array([float(r[1]) for r in rows])
    return distance_cm / 100.0, voltage


def smoothed_branch(distance_m: np.ndarray, voltage_v: np.ndarray, knots: int = DEFAULT_KNOTS):
    """Knots (m, V) of a smoothing spline of the datasheet points in ``u = 1/L``.

    Read off a drawing, the points carry about 12 mV of error; interpolated exactly,
    that error becomes wiggles in the slope dV/dL (up to 15 % near 80 cm), and every
    per-bin R in metres inherits them. A cubic smoothing spline (penalty
    :data:`SMOOTHING`) stays within about 8 mV of every point and has a slope whose magnitude
    falls steadily with distance, as the physics says it should.
    """
    u = 1.0 / distance_m[::-1]
    spline = interpolate.make_smoothing_spline(u, voltage_v[::-1], lam=SMOOTHING)
    knot_distance = 1.0 / np.linspace(u[-1], u[0], knots)  # even in u, where PCHIP works
    return knot_distance, spline(1.0 / knot_distance)


@lru_cache(maxsize=1)
def default_sensor() -> SensorCurve:
    """SHARP GP2Y0A02YK0F, white reflector: valid branch 20-150 cm, fold-back below."""
    distance, voltage = datasheet_points()
    branch = distance >= DATASHEET_BRANCH_START_M
    knot_distance, knot_voltage = smoothed_branch(distance[branch], voltage[branch])
    return SensorCurve(
        knot_distance_m=knot_distance,
        knot_voltage_v=knot_voltage,
        name="SHARP GP2Y0A02YK0F, white reflector (datasheet E4-A00101EN Fig. 2)",
        foldback_distance_m=distance[~branch],
        foldback_voltage_v=voltage[~branch],
    )


@lru_cache(maxsize=1)
def default_noise_table() -> NoiseTable:
    """The paper's 10 bins over 0.56-2.44 V with the assumed std of :data:`DEFAULT_STD_V`."""
    edges = np.linspace(PAPER_VMIN_V, PAPER_VMAX_V, PAPER_BINS + 1)
    std = np.array(DEFAULT_STD_V)
    count = np.full(PAPER_BINS, NOMINAL_COUNT)
    sensor = default_sensor()
    return NoiseTable(
        edges_v=edges,
        mean_v=0.5 * (edges[:-1] + edges[1:]),
        std_v=std,
        count=count,
        std_ci_v=std_confidence_interval(std, count),
        source=DEFAULT_TABLE_SOURCE,
        distance_span_m=(float(sensor.distance(edges[-1])), float(sensor.distance(edges[0]))),
    )
