"""What the rig's sensors read: noise streams, encoder, IR voltage, the IR's true variance.

NumPy only, so that the sensor and odometry FMUs can carry these functions into any host
Python; :mod:`ikf.models.rig` wires them into python-control blocks.
"""

from __future__ import annotations

import numpy as np

from ikf.core.errors import InputValueError
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve


def noise_generators(seed: int, run: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators (odometry, IR sensor) for run ``run`` of a study seeded ``seed``.

    One stream per noise source and run, so that a run can be reproduced alone, and by the
    co-simulation's separate sensor and odometry units, drawing one value per step.
    """
    for name, value in (("seed", seed), ("run", run)):
        if int(value) != value or value < 0:
            raise InputValueError(f"{name} must be a whole number >= 0, got {value!r}")
    sequence = np.random.SeedSequence(int(seed), spawn_key=(int(run),))
    odometry_seq, ir_seq = sequence.spawn(2)
    return np.random.default_rng(odometry_seq), np.random.default_rng(ir_seq)


def encoder_reading(x_m, resolution_m: float) -> np.ndarray:
    """The encoder's position: the true position quantised to ``resolution_m``."""
    return np.round(np.asarray(x_m, dtype=float) / resolution_m) * resolution_m


def ir_reading(distance_m, standard_normal, sensor: SensorCurve, table: NoiseTable) -> np.ndarray:
    """The IR sensor's voltage: the curve plus the bin's voltage noise (V)."""
    clean = sensor.voltage(distance_m)
    return clean + table.nearest_std(clean) * np.asarray(standard_normal)


def ir_distance_variance(distance_m, sensor: SensorCurve, table: NoiseTable) -> np.ndarray:
    """True variance (m^2) of the distance read at ``distance_m``: the oracle's R.

    .. math:: \\sigma_L^2 = \\sigma_V^2 / (dV/dL)^2,

    NaN where the distance is off the sensor's valid branch.
    """
    distance = np.asarray(distance_m, dtype=float)
    l_min, l_max = sensor.distance_span_m
    sigma_v = table.nearest_std(sensor.voltage(distance))
    with np.errstate(divide="ignore"):  # a flat part of the curve (its peak): unbounded noise
        variance = (sigma_v / sensor.slope(distance)) ** 2
    return np.where((distance >= l_min) & (distance <= l_max), variance, np.nan)
