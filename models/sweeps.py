"""Realistic synthetic calibration sweeps of range sensors, for tests and demonstrations.

A calibration sweep is what a rig records while a target (or the sensor) is driven along
a line towards and away from a wall: the reference distance and the sensor's reading at
about 17 Hz. Real sweeps, unlike the uniform-in-voltage samples of
:mod:`ikf.reports.content`, have

- the sweep starting inside the fold-back region (closer than the curve's peak);
- a far end where the output flattens into the noise floor (or keeps falling too slowly
  to tell from the noise);
- noise of 20-150 mV depending on the model, changing along the curve;
- 1-3 % heavy-tailed spikes, one-sided (the IR emitter's current bursts) or two-sided;
- 10-bit ADC quantisation (5 V / 1023 = 4.9 mV steps);
- non-uniform sample density: the rig speeds up, slows down and stops;
- a few dropped readings (NaN cells), rows in time order, not sorted by distance.

The curve shapes are the Sharp datasheets' typical white-reflector curves (white 90 %
Kodak R-27 card, Vcc = 5 V, 25 deg C), far branch and fold-back, as tabulated below; the
GP2Y0A02YK0F is the built-in curve (:func:`ikf.models.defaults.default_sensor`). Noise
levels, spike rates and the floor distances are this module's assumptions, chosen within
what public material reports (noise "< 200 mV", 50-100 mV on knock-offs, spikes one-sided
and coinciding with the LED pulses). NumPy only; every random draw comes from the
:class:`numpy.random.Generator` passed in.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ikf.core.errors import InputValueError
from ikf.core.sensor import SensorCurve

#: 10-bit ADC over 0-5 V: one step, V.
ADC_STEP_V = 5.0 / 1023.0
#: Readings per second of the rig (the public course log the sweeps imitate).
SAMPLE_RATE_HZ = 17.0
#: Fraction of readings dropped (NaN cells in the log).
DROPOUT_FRACTION = 0.003

# Datasheet points (distance m, voltage V), white reflector. Read by pymupdf/raster
# digitising from the datasheets in zoubworldArduino/ZSharpIR @ a4c6554e, extras/:
# GP2Y0A21YK0F sheet E4-A00201EN p. 5 Fig. 2 (peak 3.140 V at 5.73 cm);
# GP2Y0A41SK0F sheet OP13008EN p. 4 (peak 3.033 V at 3.0 cm);
# GP2Y0A710K0F sheet E4-A00301EN p. 5 Fig. 2 (flat 3.075 V from 50 to 60 cm; the 1.25 m
# and 1.75 m rows are interpolated linearly in 1/L between plotted vertices).
GP2Y0A21YK_FAR = ((0.0573, 3.140), (0.06, 3.104), (0.07, 2.937), (0.08, 2.694), (0.09, 2.451),
                  (0.10, 2.307), (0.15, 1.648), (0.20, 1.310), (0.25, 1.083), (0.30, 0.929),
                  (0.40, 0.738), (0.50, 0.609), (0.60, 0.515), (0.70, 0.447), (0.80, 0.418))
GP2Y0A21YK_NEAR = ((0.0009, 0.007), (0.0095, 0.472), (0.0161, 0.941), (0.0237, 1.446),
                   (0.0308, 1.944), (0.0407, 2.592), (0.0459, 3.009), (0.0473, 3.083))
GP2Y0A41SK_FAR = ((0.030, 3.033), (0.035, 2.998), (0.040, 2.721), (0.050, 2.336), (0.060, 2.019),
                  (0.070, 1.763), (0.080, 1.562), (0.090, 1.397), (0.100, 1.268), (0.120, 1.061),
                  (0.140, 0.928), (0.160, 0.813), (0.180, 0.738), (0.200, 0.659), (0.250, 0.524),
                  (0.300, 0.426), (0.350, 0.371), (0.400, 0.311))
GP2Y0A41SK_NEAR = ((0.000, 0.031), (0.005, 1.377), (0.010, 1.852), (0.020, 2.217), (0.025, 2.739))
GP2Y0A710K_FAR = ((0.60, 3.075), (0.70, 3.012), (0.80, 2.825), (0.90, 2.637), (1.00, 2.487),
                  (1.25, 2.225), (1.50, 2.050), (1.75, 1.910), (2.00, 1.805), (2.50, 1.659),
                  (3.00, 1.561), (3.50, 1.500), (4.00, 1.450), (4.50, 1.413), (5.00, 1.401),
                  (5.50, 1.376))
GP2Y0A710K_NEAR = ((0.10, 1.561), (0.20, 1.914), (0.30, 2.487), (0.40, 3.012), (0.50, 3.075))


class SweepModel(NamedTuple):
    """One sensor kind as the sweep generator simulates it.

    Attributes
    ----------
    name : str
    curve : SensorCurve
        The noise-free reading on the valid branch (and the fold-back below it).
    branch_m : tuple of float
        The true valid branch ``(near end, far end)``, m: where the noise-free reading
        starts to fall (the curve's peak, or the end of its flat top: the GP2Y0A710K0F's
        datasheet curve is flat from 0.5 to 0.6 m; the end of a ranger's dead zone) and the
        floor distance beyond which it stays at its value there. The far end is where the
        reading stops falling, whatever the noise: how well a calibration can place it
        depends on the slope there against the noise (the GP2Y0A21YK's datasheet curve
        flattens over its last 10 cm to about 0.2 V/m, in 25 mV of noise; the
        GP2Y0A710K0F's falls 0.15 V/m into its floor at 3 m, in 140 mV).
    sweep_m : tuple of float
        The span the rig drives over, m.
    noise : tuple of float
        Noise std at the near and at the far end of the branch, in the reading's unit;
        linear in the noise-free reading between them.
    spike_fraction : float
    two_sided : bool
        Spikes in both directions (else upwards only).
    step : float
        Quantisation step of the reading (the ADC's 4.9 mV, or the ranger's resolution).
    floor : float
        Lowest reading the converter reports: readings below it read it (0 by default, the
        ADC's lowest code; raised, the far end saturates there, as with a rig whose ADC
        reference or offset puts the sensor's floor below code 0).
    """

    name: str
    curve: SensorCurve
    branch_m: tuple[float, float]
    sweep_m: tuple[float, float]
    noise: tuple[float, float]
    spike_fraction: float
    two_sided: bool
    step: float = ADC_STEP_V
    floor: float = 0.0

    def clean(self, distance_m) -> np.ndarray:
        """Noise-free reading at ``distance_m``: the curve, flat beyond the floor distance."""
        return self.curve.voltage(np.minimum(np.asarray(distance_m, dtype=float), self.branch_m[1]))

    def read(self, clean, rng: np.random.Generator, dropout: float, hold=None, adc_noise: float = 0.0):
        """What the sensor reports for noise-free readings ``clean`` (shape (n,)): its noise,
        heavy-tailed spikes, the rails, quantisation and a share ``dropout`` of missing (NaN)
        readings, drawn from ``rng`` in that order.

        ``hold`` (shape (n,), int, optional) is the sensor update each reading reads (a
        sample-and-hold output read faster than it updates): readings with the same ``hold``
        share one noise draw and one spike; ``adc_noise`` is the converter's own noise std,
        drawn afresh for every reading (before the rails and the quantisation). Without
        them the draws are those of every reading its own update.

        Returns
        -------
        reading, std : ndarray, shape (n,)
            The readings, and the true noise std of each (before quantisation; the sensor's
            and the converter's).
        spike : ndarray of bool, shape (n,)
        """
        n = clean.size
        std = self.noise_std(clean)
        updates = n if hold is None else int(hold.max()) + 1
        at = slice(None) if hold is None else hold
        reading = clean + std * rng.standard_normal(updates)[at]
        spike_u = rng.random(updates) < self.spike_fraction
        # Heavy-tailed spike sizes: 6 noise stds and up, with a Student-t (1.5 dof) tail.
        size_u = np.zeros(updates)
        size_u[spike_u] = 6.0 + 4.0 * np.abs(rng.standard_t(1.5, spike_u.sum()))
        if self.two_sided:
            size_u[spike_u] *= np.where(rng.random(spike_u.sum()) < 0.5, -1.0, 1.0)
        spike = spike_u[at]
        reading[spike] += std[spike] * size_u[at][spike]
        if adc_noise > 0:
            reading += adc_noise * rng.standard_normal(n)
            std = np.sqrt(std ** 2 + adc_noise ** 2)
        # The ADC clips at its rails; the ranger reports 0 to 4 m.
        reading = np.clip(reading, self.floor, 5.0 if self.step == ADC_STEP_V else 4.0)
        reading = np.round(reading / self.step) * self.step
        reading[rng.random(n) < dropout] = np.nan
        return reading, std, spike

    def noise_std(self, clean) -> np.ndarray:
        """True noise std at each noise-free reading (linear between the branch ends)."""
        near, far = self.noise
        v_near, v_far = self.curve.voltage(np.array(self.branch_m))
        t = np.clip((np.asarray(clean, dtype=float) - v_far) / (v_near - v_far), 0.0, 1.0)
        return far + t * (near - far)


def _datasheet_curve(name: str, far, near) -> SensorCurve:
    far, near = np.array(far), np.array(near)
    return SensorCurve(far[:, 0], far[:, 1], name=name, foldback_distance_m=near[:, 0],
                       foldback_voltage_v=near[:, 1])


def sweep_models() -> dict[str, SweepModel]:
    """The sensor kinds the generator knows, by name."""
    from ikf.models.defaults import default_sensor

    return {
        "GP2Y0A02YK0F": SweepModel("GP2Y0A02YK0F", default_sensor(), (0.1522, 1.50), (0.07, 2.0),
                                   (0.025, 0.045), 0.01, False),
        "GP2Y0A21YK": SweepModel("GP2Y0A21YK", _datasheet_curve("GP2Y0A21YK0F datasheet", GP2Y0A21YK_FAR,
                                                                GP2Y0A21YK_NEAR),
                                 (0.0573, 0.80), (0.03, 1.30), (0.040, 0.025), 0.02, False),
        "GP2Y0A41SK": SweepModel("GP2Y0A41SK", _datasheet_curve("GP2Y0A41SK0F datasheet", GP2Y0A41SK_FAR,
                                                                GP2Y0A41SK_NEAR),
                                 (0.030, 0.35), (0.015, 0.55), (0.060, 0.030), 0.03, True),
        # As in the public log the issue describes, the unit's output stops falling well
        # inside the datasheet's 5.5 m (here at 3 m), in 110-140 mV of noise.
        "GP2Y0A710K0F": SweepModel("GP2Y0A710K0F", _datasheet_curve("GP2Y0A710K0F datasheet", GP2Y0A710K_FAR,
                                                                    GP2Y0A710K_NEAR),
                                   (0.60, 3.00), (0.30, 3.60), (0.110, 0.140), 0.015, False),
        # An echo ranger reporting metres (1 mm resolution): 1.2 % speed-of-sound scale
        # error and 6 mm offset; below 12 cm it reads its minimum, beyond 3 m its maximum.
        "ultrasonic": SweepModel("ultrasonic", SensorCurve.linear(1.012, 0.006, (0.12, 3.0), unit="m",
                                                                  foldback_distance_m=[0.0, 0.119],
                                                                  foldback_voltage_v=[0.127, 0.127]),
                                 (0.12, 3.0), (0.05, 3.30), (0.0035, 0.015), 0.02, True, 0.001),
    }


#: One-way passes over the span of a sweep by default (1.5 round trips).
PASSES = 3.0


def rig_track(n: int, span_m: tuple[float, float], rng: np.random.Generator,
              passes: float = PASSES, rate_hz: float = SAMPLE_RATE_HZ) -> np.ndarray:
    """Reference distances (m) of ``n`` readings at 17 Hz of a rig driving back and forth.

    ``passes`` one-way passes over ``span_m`` (3: 1.5 round trips); the speed changes
    every few seconds (0.2-2 times its mean) and the rig stops now and then, so the
    density of samples along the span is far from uniform. At another ``rate_hz`` the
    speed changes after as many seconds (as many more readings).
    """
    lo, hi = span_m
    dt = 1.0 / rate_hz
    speed = np.empty(n)
    k = 0
    while k < n:
        length = int(rng.integers(10, 80))
        if rate_hz != SAMPLE_RATE_HZ:
            length = max(1, int(round(length * rate_hz / SAMPLE_RATE_HZ)))
        speed[k:k + length] = 0.0 if rng.random() < 0.15 else rng.uniform(0.2, 2.0)
        k += length
    if not speed.any():  # a track so short that the rig stood still throughout: one drive
        speed[:] = 1.0
    travel = np.cumsum(speed) * dt
    travel *= passes * (hi - lo) / travel[-1]
    phase = np.mod(travel, 2.0 * (hi - lo))
    return lo + np.where(phase <= hi - lo, phase, 2.0 * (hi - lo) - phase)


class Sweep(NamedTuple):
    """One synthetic calibration sweep, rows in time order.

    Attributes
    ----------
    distance_m : ndarray, shape (n,)
        Reference distances, m.
    reading : ndarray, shape (n,)
        The sensor's readings (V, or m for the ranger), quantised; NaN where dropped.
    clean : ndarray, shape (n,)
        Noise-free readings.
    std : ndarray, shape (n,)
        True noise std of each reading (before quantisation).
    spike : ndarray of bool, shape (n,)
        Which readings carry a spike.
    model : SweepModel
    """

    distance_m: np.ndarray
    reading: np.ndarray
    clean: np.ndarray
    std: np.ndarray
    spike: np.ndarray
    model: SweepModel


#: A Sharp sensor's measurement cycle, s: it updates its output every 38.3 +- 9.6 ms
#: (GP2Y0A21YK0F and GP2Y0A02YK0F datasheets, "timing chart"), holding it in between.
SHARP_UPDATE_S = (0.0383, 0.0096)


def hold_index(n: int, rate_hz: float, update_s: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """Which sensor update each of ``n`` readings logged at ``rate_hz`` reads: the sensor
    updates its output after cycles of ``update_s = (mean, std)`` seconds (normal, at least
    a quarter of the mean), the first at a uniform phase, and holds it in between.

    Returns
    -------
    ndarray of int, shape (n,)
        Consecutive update numbers from 0.
    """
    mean, std = update_s
    if not (mean > 0 and std >= 0):
        raise InputValueError(f"update_s must be (mean > 0, std >= 0) seconds, got {update_s!r}")
    t = np.arange(n) / rate_hz
    cycles = int(np.ceil(t[-1] / (0.25 * mean))) + 2
    period = np.maximum(rng.normal(mean, std, cycles), 0.25 * mean)
    starts = np.cumsum(period) - rng.uniform(0.0, period[0])
    index = np.searchsorted(starts, t, side="right")
    return np.unique(index, return_inverse=True)[1]


def sweep(kind: str, rng: np.random.Generator, n: int = 3000, passes: float = PASSES, *,
          rate_hz: float = SAMPLE_RATE_HZ, update_s: tuple[float, float] | None = None,
          adc_noise: float = 0.0, average: int = 1, reference_noise_m: float = 0.0, lag_s: float = 0.0,
          **changes) -> Sweep:
    """A calibration sweep of sensor ``kind`` (a key of :func:`sweep_models`).

    Parameters
    ----------
    kind : str
    rng : numpy.random.Generator
    n : int
        Number of readings (rows).
    passes : float
        One-way passes of the rig over the span (:func:`rig_track`).
    rate_hz : float
        Rows the logger records per second. The ``n`` rows cover the ``passes`` whatever
        the rate: at a higher rate, pass ``n`` in proportion to keep the sweep's duration
        (and its speed, which changes every few seconds).
    update_s : (float, float), optional
        The sensor's measurement cycle ``(mean, std)``, s (:data:`SHARP_UPDATE_S` for a
        Sharp sensor): each reading reads the last update's output (:func:`hold_index`),
        so a logger faster than the sensor repeats its noise. Default: every reading a
        fresh draw.
    adc_noise : float
        The converter's own noise std per conversion, in the reading's unit.
    average : int
        Conversions the rig averages into each row (each quantised, read at ``average``
        times ``rate_hz``; the row's distance is their mean): finer steps than the
        converter's, less noise where the conversions read different updates.
    reference_noise_m : float
        Std of the reference distance's own noise (a laser's 1-3 mm), m: the distances
        returned carry it; the readings are of the true distance.
    lag_s : float
        The sensor's reading lags the reference by this long, s (positive: the reading on
        a row is of where the target was ``lag_s`` earlier).
    **changes
        Fields of the kind's :class:`SweepModel` to replace (``noise``, ``spike_fraction``,
        ``two_sided``, ``step``, ``sweep_m``, ``floor``), to try a calibration beyond the defaults.

    Returns
    -------
    Sweep
        With ``average`` above 1 the model's ``step`` is the rows' (the converter's divided
        by ``average``) and ``std`` each row's true noise std with the quantisation the
        averaged conversions carry beyond that step's.
    """
    models = sweep_models()
    if kind not in models:
        raise InputValueError(f"unknown sensor kind {kind!r}; known: {', '.join(models)}")
    unknown = set(changes) - {"noise", "spike_fraction", "two_sided", "step", "sweep_m", "floor"}
    if unknown:
        raise InputValueError(f"sweep() cannot change {', '.join(sorted(unknown))}")
    model = models[kind]._replace(**changes)
    if not passes >= 1.0:
        raise InputValueError(f"passes must be at least 1 (one drive over the span), got {passes!r}")
    if not (rate_hz > 0 and int(average) == average >= 1 and adc_noise >= 0 and reference_noise_m >= 0
            and np.isfinite(lag_s)):
        raise InputValueError(f"sweep() needs rate_hz > 0, an integer average >= 1, adc_noise >= 0, "
                              f"reference_noise_m >= 0 and a finite lag_s; got {rate_hz!r}, {average!r}, "
                              f"{adc_noise!r}, {reference_noise_m!r}, {lag_s!r}")
    average = int(average)
    plain = (rate_hz == SAMPLE_RATE_HZ and update_s is None and adc_noise == 0 and average == 1
             and reference_noise_m == 0 and lag_s == 0)
    if plain:  # the generator's defaults, draw for draw
        distance = rig_track(n, model.sweep_m, rng, passes)
        clean = model.clean(distance)
        reading, std, spike = model.read(clean, rng, DROPOUT_FRACTION)
        return Sweep(distance, reading, clean, std, spike, model)
    reads, read_rate = n * average, rate_hz * average
    track = rig_track(reads, model.sweep_m, rng, passes, read_rate)
    seen = track if lag_s == 0 else np.interp(np.arange(reads) - lag_s * read_rate, np.arange(reads), track)
    clean = model.clean(seen)
    hold = None if update_s is None else hold_index(reads, read_rate, update_s, rng)
    reading, std, spike = model.read(clean, rng, 0.0, hold, adc_noise)
    if average > 1:
        rows = np.arange(reads) // average
        count = np.bincount(rows)
        reading = np.bincount(rows, reading) / count
        distance = np.bincount(rows, track) / count
        clean = np.bincount(rows, clean) / count
        spike = np.bincount(rows, spike) > 0
        # The row's noise: the sensor's shared by conversions of one update, the rest not.
        sensor = std if adc_noise == 0 else np.sqrt(np.maximum(std ** 2 - adc_noise ** 2, 0.0))
        group = rows if hold is None else rows * (hold.max() + 1) + hold  # (row, update) pairs
        _, pair = np.unique(group, return_inverse=True) if hold is not None else (None, np.arange(reads))
        shared = np.bincount(pair, sensor)  # sum of the sensor's stds over each pair's conversions
        pair_row = np.zeros(shared.size, dtype=np.int64)
        pair_row[pair] = rows
        variance = (np.bincount(pair_row, shared ** 2) + adc_noise ** 2 * count) / count ** 2
        fine = model.step / average
        # Each conversion's quantisation (dithered by the noise) averages down to step^2 / (12 k);
        # true_bin_std adds the rows' own step^2 / 12 of the finer step.
        variance += model.step ** 2 / (12.0 * average) - fine ** 2 / 12.0
        std = np.sqrt(variance)
        model = model._replace(step=fine)
    else:
        distance = track
    reading = reading.copy()
    reading[rng.random(reading.size) < DROPOUT_FRACTION] = np.nan
    if reference_noise_m > 0:
        distance = distance + reference_noise_m * rng.standard_normal(distance.size)
    return Sweep(distance, reading, clean, std, spike, model)


def true_bin_std(sw: Sweep, branch_m, sensor: SensorCurve, table) -> np.ndarray:
    """The truth a calibration's per-bin std estimates, from the generator's own noise.

    Each bin's RMS of the true noise std of its non-spike samples, with the quantisation's
    ``step^2 / 12``, the samples binned as calibration bins them: on ``branch_m`` by the
    fitted ``sensor``'s noise-free reading into ``table``'s bins.

    Returns
    -------
    ndarray, shape (table.n_bins,)
        In the reading's unit; NaN for a bin without samples.
    """
    ok = np.isfinite(sw.reading) & ~sw.spike
    d = sw.distance_m[ok]
    on = (d >= branch_m[0]) & (d <= branch_m[1])
    index = np.where(on, table.bin_index(sensor.voltage(d)), -1)
    variance = sw.std[ok] ** 2 + sw.model.step ** 2 / 12.0
    return np.array([np.sqrt(variance[index == k].mean()) if np.any(index == k) else np.nan
                     for k in range(table.n_bins)])
