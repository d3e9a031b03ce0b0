"""The estimator FMU: a thin FMI 2.0 co-simulation shell around :func:`ikf.core.kalman.step`.

Inputs ``v_odo`` (m/s) and ``ir_voltage`` (V). Outputs ``x_hat``, ``err_hat``, ``P``,
``K``, ``bin`` (the active bin, whose R was used), ``innovation``, ``observed`` (plus
``reading_bin``, ``x_dr``, ``ir_distance``, ``R``). ``noise_mode``: 0 constant ``R_const``
(the conventional filter), 1 R of the bin the predicted position falls in (the proposed
filter of ``ikf simulate``: :func:`ikf.core.kalman.step_r` on
``BinnedR.prediction_rule``, as :func:`ikf.estimation.filtering.filter_pass` does), 2 R of the
reading's own bin (the paper's literal rule), 3 R of the continuous noise fit at the predicted
position (``ikf run --r-rule continuous``: :func:`ikf.core.noise.continuous_r`'s fine distance
bins, from the parameters ``fit_coefficients[i]`` and ``fit_span[0..1]``, which a build from a
model with a continuous fit has; ``bin`` is then the fine bin, 0 the nearest). A reading is missed (``observed`` false,
``bin`` -1, ``R`` NaN, the prior carried over) when its voltage is unusable or its R is
not finite (NaN or inf), as :func:`ikf.core.kalman.step_r` and :func:`ikf.core.kalman.step`
decide; ``reading_bin`` still names the bin of a usable voltage. Readings are screened by
:func:`ikf.core.kalman.screen` as :func:`ikf.estimation.filtering.filter_pass` does:
``update`` (the proposed filter's, noise modes 1 and 3, as ``ikf run --update``; start value from the
build, default :data:`ikf.core.kalman.DEFAULT_UPDATE`): 0 in distance (the paper's), 1 in the
sensor's own units (:func:`ikf.core.kalman.sensor_update_voltage` on the curve linearised at
the prediction by :func:`ikf.core.sensor.branch_reading`, R = sigma_V^2 of the predicted bin, or
the continuous fit's sigma^2 there (:func:`ikf.core.noise.reading_rule`);
``K``, ``innovation`` and ``R`` then in the distance form's terms). ``accept`` 1 (default) decides whether the sensor observes from the predicted position
(fold-back resolved by it; ``ir_distance`` then extrapolates beyond the curve's far end),
0 by the reading (the paper's rule); ``gate`` > 0 (default 9) rejects a reading whose
normalised innovation squared exceeds it, and after a run of rejections the next
re-acquires. ``status`` says which (:data:`ikf.core.kalman.SCREEN_NAMES`).

A bad parameter (Q <= 0, decreasing edges, an unknown noise mode, ...) is logged with
status error at ``fmi2ExitInitializationMode`` (naming it), and every ``fmi2DoStep``
then returns ``fmi2Discard`` with the same message and the outputs are NaN. (pythonfmu
0.7.0 can return ``fmi2Error`` only by raising, which it reports as ``fmi2Fatal`` and
which leaves its wrapper pointing at a released instance: see :mod:`ikf.cosim.fmu_support`.)

Timing (a sampled unit with direct feedthrough from the voltage): at communication point
``t_k`` the state holds the dead-reckoned position ``x_dr(k)`` and the prior ``(e, P)``
of sample ``k``. The outputs at ``t_k`` are one filter cycle on the *current* inputs,
computed when they are read: ``z(k) = x_dr(k) - x_ir(k)`` with ``x_ir`` the inverse
sensor curve of ``ir_voltage(k)``, R from the noise model, then
:func:`ikf.core.kalman.step`; ``x_hat(k) = x_dr(k) - e_post(k)``. ``do_step(t_k, h)``
commits that cycle: ``x_dr(k+1) = x_dr(k) + h v_odo(k)`` (the paper's eq. (1), summed as
``x0 + sum(h v)``, the sum :func:`ikf.core.odometry.dead_reckoning` takes) and the
prior of ``k+1`` is the prediction with ``Q + q1 (v_odo h)^2`` (``q1`` 0 by default: a constant Q per
step; ``ikf run`` takes q1 = 3). With ``drive_lag`` > 0 (s; ``ikf run --drive-lag``) both take the
drive's velocity instead of ``v_odo``: a first-order lag behind it (:func:`ikf.core.odometry.lag_step`,
the recurrence of :func:`~ikf.core.odometry.lagged_velocity`), starting at the first command. With
``error_model`` 1 (scale) or 2 (bias), ``ikf run --model``, the error has a drift state: the same
screening, then :func:`ikf.core.kalman.update_drift`, and :func:`ikf.core.kalman.predict_drift` with
``g = v h`` (scale) or ``h`` (bias) and the drift's Q ``drift_q h`` (outputs ``drift``, ``P_drift``). With ``x_dr(0) = x0``, this is
row by row what :func:`ikf.estimation.study.estimate` computes on a log.

The code that runs here needs NumPy only: the filter (:mod:`ikf.estimation.filtering`), the noise
models (:mod:`ikf.core.noise`), the sensor curve and table (:mod:`ikf.core.sensor`,
:mod:`ikf.core.noise_table`) travel in the FMU's resources. The sensor curve and the number
of bins are fixed at build time (and the continuous fit's degree and variable); Q, the noise
mode, the constant R, each bin's edges, mean and std, and the continuous fit's coefficients
and span are parameters (tunable).
"""

from __future__ import annotations

import json
import math

import numpy as np
from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment

from ikf.cosim import fmu_support as fs
from ikf.core.kalman import (DEFAULT_GATE, DEFAULT_PATIENCE, DEFAULT_UPDATE, ERROR_MODELS, UPDATES, USED, predict,
                             predict_drift, predicted_bin, process_noise, screen, sensor_screen_voltage,
                             sensor_update_voltage, step, step_r, update_drift)
from ikf.core.noise import BinnedR, ConstantR, branch_readings, continuous_r, observe, reading_rule
from ikf.core.errors import IkfError
from ikf.core.noise_table import NoiseFit, NoiseTable
from ikf.core.odometry import lag_step
from ikf.core.sensor import SensorCurve, branch_reading

#: Values of the ``noise_mode`` parameter: constant R (the conventional filter), R of the
#: bin the filter predicts (the proposed filter, as ``ikf simulate``), R of the reading's bin
#: (the paper's literal rule), R of the continuous noise fit at the prediction (``--r-rule continuous``).
CONSTANT_R, PER_BIN_R, PER_BIN_BY_READING, CONTINUOUS_R = (fs.CONSTANT_R, fs.PER_BIN_R, fs.PER_BIN_BY_READING,
                                                           fs.CONTINUOUS_R)
#: Values of the ``accept`` parameter: a reading is used when it lies on the branch inside
#: the table's span (the paper's rule), or when the predicted position does.
BY_READING, BY_PREDICTION = 0, 1
#: Values of the ``update`` parameter: the proposed filter's update in distance (the paper's)
#: or in volts (:func:`ikf.core.kalman.sensor_update_voltage`), as ``ikf run --update``.
UPDATE_DISTANCE, UPDATE_VOLTAGE = (UPDATES.index(u) for u in ("distance", "voltage"))
#: Values of the ``error_model`` parameter (:data:`ikf.core.kalman.ERROR_MODELS`, ``ikf run --model``).
RANDOM_WALK, SCALE, BIAS = (ERROR_MODELS.index(m) for m in ("random-walk", "scale", "bias"))


def _drift_update(err, drift, p, p01, p11, z, r, status, added):
    """The two-state update of :func:`ikf.estimation.filtering.fusion_pass`'s drift loop: the prior
    ``P00`` raised by the re-acquisition's ``added``, then, for a used reading (``status``
    :data:`~ikf.core.kalman.USED`, ``z`` and ``r`` finite), :func:`ikf.core.kalman.update_drift`.

    Returns ``(err, p00, gain, innovation, innovation_variance, observed, drift, p01, p11)``.
    """
    p += added
    if status == USED and math.isfinite(z) and math.isfinite(r):
        err, drift, p, p01, p11, gain, innovation, s = update_drift(err, drift, p, p01, p11, z, r)
        return err, p, gain, innovation, s, True, drift, p01, p11
    return err, p, 0.0, math.nan, math.nan, False, drift, p01, p11

#: The last reading each sensor model inverted: several estimators on one sensor (the
#: conventional and the proposed filter side by side) then solve the inverse curve once.
#: A memo of a pure function, so instances stay independent.
_LAST_OBSERVED: dict = {}


def _observe(key, voltage: float, sensor, table):
    """``observe`` and ``branch_readings`` (:mod:`ikf.core.noise`) of one reading, memoised
    on the last reading per model."""
    last = _LAST_OBSERVED.get(key)
    if last is not None and last[0] == voltage:  # NaN never matches: recomputed, as it should
        return last[1]
    reading = np.array([voltage])
    plain = observe(reading, sensor, table)
    # The span depends on the model only: the last reading's, once there was one.
    branch = branch_readings(reading, sensor, table, plain=plain, span_m=last[1][1].span_m if last else None)
    if len(_LAST_OBSERVED) > 16:
        _LAST_OBSERVED.clear()
    _LAST_OBSERVED[key] = (voltage, (plain, branch))
    return plain, branch


#: What the setters of parameters make the slave recompute (inputs: the cycle only).
_PARAMETER_CACHES = ("_config", "_cycle")
#: Outputs with direct feedthrough from ``ir_voltage`` (all of them but x_dr).
_FEEDTHROUGH = ("x_hat", "err_hat", "P", "K", "bin", "reading_bin", "innovation", "observed", "ir_distance", "R",
                "status", "drift", "P_drift")


@fs.follows_calling_sequence
class IkfEstimator(Fmi2Slave):
    author = "ikf developers"
    description = ("Indirect (error-state) Kalman filter for an IR range sensor plus odometry, "
                   "with constant or voltage-binned measurement noise")
    default_experiment = DefaultExperiment(start_time=0.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        config = fs.read_config(self)
        self._sensor = SensorCurve.from_dict(config["sensor"])
        self._sensor_key = json.dumps(config["sensor"], sort_keys=True)
        table = config["noise_table"]
        self._count = list(table["count"])
        # Parameters (start values from the build).
        self.Q = float(config["q_m2"])
        self.q1 = float(config.get("q1", 0.0))
        self.drive_lag = float(config.get("drive_lag_s", 0.0))
        self.error_model = ERROR_MODELS.index(config.get("error_model", "random-walk"))
        self.drift_q = fs.drift_q_start(config)
        self.P_drift0 = 0.0
        self.R_const = float(config["r_m2"])
        self.noise_mode = PER_BIN_R
        self.x0 = float(config["x0_m"])
        self.P0 = float(config["p0_m2"])
        self.err0 = 0.0
        self.gate = DEFAULT_GATE
        self.accept = BY_PREDICTION
        self.update = UPDATES.index(config.get("update", DEFAULT_UPDATE))
        self.edges_v = [float(x) for x in table["edges_v"]]
        self.mean_v = [float(x) for x in table["mean_v"]]
        self.std_v = [float(x) for x in table["std_v"]]
        # The continuous noise fit (noise mode 3), if the build's model has one: its degree and
        # variable are the build's, its coefficients and span parameters.
        fit = table.get("continuous_std")
        self._fit_variable = None if fit is None else str(fit.get("variable", "reading"))
        self.fit_coefficients = [] if fit is None else [float(c) for c in fit["coefficients"]]
        self.fit_span = [] if fit is None else [float(x) for x in fit["span"]]
        # Inputs: 0 V is below the sensor's range, i.e. no observation until one arrives.
        self.v_odo = 0.0
        self.ir_voltage = 0.0
        # Internal state.
        self._started = False
        self._x_dr = self._err = self._p = math.nan
        self._x_start, self._travelled = math.nan, 0.0  # x_dr = x_start + travelled (dead_reckoning's sum)
        self._steps = 0
        self._run = 0  # consecutive gate rejections
        self._z_last = math.nan  # z of the last rejected reading
        self._v_drive = math.nan  # the drive's velocity at the current sample (drive_lag > 0, after the first step)
        self._drift = self._p01 = self._p11 = math.nan  # the two-state model's prior (error_model 1 or 2)
        self._config = None  # (table, model) or a list of problems; None: to rebuild
        self._cycle = None  # the cycle of the current inputs; None: to compute

        reg = fs.register
        P, I, O = fs.PARAMETER, fs.INPUT, fs.OUTPUT
        T, F, D, C = fs.TUNABLE, fs.FIXED, fs.DISCRETE, fs.CONTINUOUS
        reg(self, "Real", "v_odo", causality=I, variability=C, unit="m/s", getter=lambda: self.v_odo,
            setter=fs.attribute_setter(self, "v_odo", ("_cycle",), float), description="odometry velocity")
        reg(self, "Real", "ir_voltage", causality=I, variability=C, unit="V", getter=lambda: self.ir_voltage,
            setter=fs.attribute_setter(self, "ir_voltage", ("_cycle",), float), description="IR sensor output voltage")
        reg(self, "Real", "Q", causality=P, variability=T, unit="m2", getter=lambda: self.Q,
            setter=fs.attribute_setter(self, "Q", _PARAMETER_CACHES), description="process noise variance per step (> 0)")
        reg(self, "Real", "q1", causality=P, variability=T, getter=lambda: self.q1,
            setter=fs.attribute_setter(self, "q1", _PARAMETER_CACHES), description=fs.Q1_TEXT)
        reg(self, "Integer", "noise_mode", causality=P, variability=T, getter=lambda: self.noise_mode,
            setter=fs.attribute_setter(self, "noise_mode", _PARAMETER_CACHES),
            description=fs.NOISE_MODE_TEXT)
        reg(self, "Real", "R_const", causality=P, variability=T, unit="m2", getter=lambda: self.R_const,
            setter=fs.attribute_setter(self, "R_const", _PARAMETER_CACHES), description="constant measurement noise variance (> 0)")
        reg(self, "Real", "gate", causality=P, variability=T, getter=lambda: self.gate,
            setter=fs.attribute_setter(self, "gate", _PARAMETER_CACHES),
            description="innovation gate: chi-square threshold on the normalised innovation squared (0 = off)")
        reg(self, "Integer", "accept", causality=P, variability=T, getter=lambda: self.accept,
            setter=fs.attribute_setter(self, "accept", _PARAMETER_CACHES),
            description="0: use a reading that lies in the table's span (the paper's rule); 1: use the sensor when the predicted position lies in the span, fold-back resolved by the prediction")
        reg(self, "Integer", "update", causality=P, variability=T, getter=lambda: self.update,
            setter=fs.attribute_setter(self, "update", _PARAMETER_CACHES), description=fs.UPDATE_TEXT)
        reg(self, "Real", "x0", causality=P, variability=F, unit="m", getter=lambda: self.x0,
            setter=fs.attribute_setter(self, "x0", _PARAMETER_CACHES), description="start of dead reckoning (distance from the sensor)")
        reg(self, "Real", "P0", causality=P, variability=F, unit="m2", getter=lambda: self.P0,
            setter=fs.attribute_setter(self, "P0", _PARAMETER_CACHES), description="prior variance of the error at the start (> 0)")
        reg(self, "Real", "err0", causality=P, variability=F, unit="m", getter=lambda: self.err0,
            setter=fs.attribute_setter(self, "err0", _PARAMETER_CACHES), description="prior error estimate at the start")
        reg(self, "Real", "drive_lag", causality=P, variability=F, unit="s", getter=lambda: self.drive_lag,
            setter=fs.attribute_setter(self, "drive_lag", _PARAMETER_CACHES), description=fs.DRIVE_LAG_TEXT)
        reg(self, "Real", "drift_q", causality=P, variability=T, getter=lambda: self.drift_q,
            setter=fs.attribute_setter(self, "drift_q", _PARAMETER_CACHES), description=fs.DRIFT_Q_TEXT)
        reg(self, "Real", "P_drift0", causality=P, variability=F, getter=lambda: self.P_drift0,
            setter=fs.attribute_setter(self, "P_drift0", _PARAMETER_CACHES), description=fs.P_DRIFT0_TEXT)
        reg(self, "Integer", "error_model", causality=P, variability=F, getter=lambda: self.error_model,
            setter=fs.attribute_setter(self, "error_model", _PARAMETER_CACHES), description=fs.ERROR_MODEL_TEXT)
        for name, values, what in (("edges_v", self.edges_v, "bin edge (strictly increasing)"),
                                   ("mean_v", self.mean_v, "bin mean voltage"),
                                   ("std_v", self.std_v, "bin voltage noise std (> 0)")):
            for i in range(len(values)):
                reg(self, "Real", f"{name}[{i}]", causality=P, variability=T, unit="V",
                    getter=lambda values=values, i=i: values[i], setter=fs.element_setter(self, values, i, _PARAMETER_CACHES),
                    description=f"{what} {i}")
        for name, unit, _, text in fs.fit_parameters(table):
            values = self.fit_span if name.startswith("fit_span") else self.fit_coefficients
            i = int(name[name.index("[") + 1:-1])
            reg(self, "Real", name, causality=P, variability=T, unit=unit, getter=lambda values=values, i=i: values[i],
                setter=fs.element_setter(self, values, i, _PARAMETER_CACHES), description=text)
        outputs = (("x_hat", "Real", "m", "corrected position x_dr - err_hat"),
                   ("err_hat", "Real", "m", "error estimate after the update"),
                   ("P", "Real", "m2", "error variance after the update"),
                   ("K", "Real", None, "Kalman gain (0 on a missed observation)"),
                   ("bin", "Integer", None, "active voltage bin (whose R was used), -1 if missed"),
                   ("reading_bin", "Integer", None, "voltage bin of the reading, -1 if missed"),
                   ("innovation", "Real", "m", "z - prior error (NaN if missed)"),
                   ("observed", "Boolean", None, "whether the reading was used"),
                   ("x_dr", "Real", "m", "dead-reckoned position"),
                   ("ir_distance", "Real", "m", "IR distance from the inverse curve (NaN if missed)"),
                   ("R", "Real", "m2", "measurement noise variance used (NaN if missed)"),
                   ("status", "Integer", None, "0 used, 1 missed, 2 not observable by prediction, 3 off the "
                    "branch while predicted inside, 4 fold-back resolved, 5 rejected by the gate"),
                   ("drift", "Real", None, fs.DRIFT_OUTPUT_TEXT),
                   ("P_drift", "Real", None, "the drift's variance after the update (NaN: error_model 0)"))
        for name, kind, unit, text in outputs:
            reg(self, kind, name, causality=O, variability=D, unit=unit,
                getter=lambda name=name: self._output(name), description=text)

    # -- setters: parameters invalidate the configuration, inputs only the cycle ----------
    # -- configuration from the parameters, checked by the estimation code itself ----------
    def _configuration(self):
        if self._config is None:
            problems, table, binned = [], None, None
            if self.accept not in (BY_READING, BY_PREDICTION):
                problems.append(f"parameter accept must be {BY_READING} (by the reading) or {BY_PREDICTION} "
                                f"(by the prediction), got {self.accept!r}")
            if self.update not in (UPDATE_DISTANCE, UPDATE_VOLTAGE):
                problems.append(f"parameter update must be {UPDATE_DISTANCE} (distance: the paper's, on the inverted "
                                f"reading) or {UPDATE_VOLTAGE} (voltage: in the sensor's own units, linearised at "
                                f"the prediction), got {self.update!r}")
            if not (math.isfinite(self.gate) and self.gate >= 0):
                problems.append(f"parameter gate must be finite and >= 0 (0 = off), got {self.gate!r}")
            if not (math.isfinite(self.q1) and self.q1 >= 0):
                problems.append(f"parameter q1 must be finite and >= 0, got {self.q1!r}")
            if not (math.isfinite(self.drive_lag) and self.drive_lag >= 0):
                problems.append(f"parameter drive_lag must be finite and >= 0 s (0 = none), got {self.drive_lag!r}")
            if self.error_model not in (RANDOM_WALK, SCALE, BIAS):
                problems.append(f"parameter error_model must be {RANDOM_WALK} (random walk), {SCALE} (scale: a drift "
                                f"of the velocity's scale) or {BIAS} (bias: a velocity bias), got {self.error_model!r}")
            if not (math.isfinite(self.drift_q) and self.drift_q > 0):
                problems.append(f"parameter drift_q must be finite and > 0 (the drift's variance per second), got "
                                f"{self.drift_q!r}")
            if not (math.isfinite(self.P_drift0) and self.P_drift0 >= 0):
                problems.append(f"parameter P_drift0 must be finite and >= 0 (0: the error model's default), got "
                                f"{self.P_drift0!r}")
            for name, positive in (("Q", True), ("R_const", True), ("P0", True), ("x0", False), ("err0", False)):
                value = getattr(self, name)
                if not math.isfinite(value) or (positive and value <= 0):
                    unit = "m" if name in ("x0", "err0") else "m^2"
                    need = "finite and > 0" if positive else "finite"
                    problems.append(f"parameter {name} must be {need} {unit}, got {value!r}")
            if self.noise_mode not in (CONSTANT_R, PER_BIN_R, PER_BIN_BY_READING, CONTINUOUS_R):
                problems.append(f"parameter noise_mode must be {CONSTANT_R} (constant R), {PER_BIN_R} (R of the "
                                f"predicted bin), {PER_BIN_BY_READING} (R of the reading's bin) or {CONTINUOUS_R} (R of "
                                f"the continuous noise fit), got {self.noise_mode!r}")
            fit = self._fit(problems)
            try:
                table = NoiseTable(edges_v=self.edges_v, mean_v=self.mean_v, std_v=self.std_v,
                                   count=self._count, source="estimator FMU parameters", continuous=fit)
                binned = BinnedR.from_table(self._sensor, table,
                                            by="reading" if self.noise_mode == PER_BIN_BY_READING else "prediction")
            except IkfError as exc:
                problems.append(f"parameters edges_v/mean_v/std_v: {exc}")
            if binned is not None and self.noise_mode == PER_BIN_R and not np.isfinite(binned.r_bins).all():
                # The prediction rule needs every bin's R (as ikf.estimation.filtering.filter_pass checks).
                k = int(np.argmin(np.isfinite(binned.r_bins)))
                problems.append(f"parameter std_v[{k}] = {self.std_v[k]!r} V gives bin {k} an R that is not "
                                "finite; noise_mode 1 needs a finite R in every bin")
            if binned is not None and fit is not None and self.noise_mode == CONTINUOUS_R:
                binned = continuous_r(self._sensor, table, name="proposed")
                volts = reading_rule(self._sensor, table, "continuous")
                good = np.isfinite(binned.r_bins) & (binned.r_bins > 0) & np.isfinite(volts.var_by_bin) & \
                    (volts.var_by_bin > 0)
                if not good.all():
                    k = int(np.argmin(good))
                    centre = 0.5 * (binned.distance_edges_m[k] + binned.distance_edges_m[k + 1])
                    problems.append(f"parameters fit_coefficients and fit_span give the continuous noise fit's fine "
                                    f"bin {k} (at {centre:.6g} m) an R that is not finite and > 0; noise_mode 3 "
                                    "needs a finite R in every fine bin")
            if problems:
                self._config = problems
                return problems
            # What the inverse and the bins depend on: the curve and the edges.
            self._model_key = (self._sensor_key, tuple(self.edges_v))
            model = ConstantR(self.R_const) if self.noise_mode == CONSTANT_R else binned
            rule = getattr(model, "prediction_rule", None)
            # The update in volts: the proposed filter's only (as ikf run), on the reading's own noise.
            in_volts = None
            if self.update == UPDATE_VOLTAGE and self.noise_mode in (PER_BIN_R, CONTINUOUS_R):
                volts = reading_rule(self._sensor, table, "continuous" if self.noise_mode == CONTINUOUS_R else "per-bin")
                in_volts = (volts.distance_edges_m, volts.var_by_bin, self._sensor.branch_arrays())
            self._config = (table, model, rule if rule is not None else (np.zeros(1), np.zeros(0)), in_volts)
        return self._config

    def _fit(self, problems: list) -> NoiseFit | None:
        """The continuous noise fit of the parameters (None: the build has none, or it is bad:
        its problems, naming the parameters, added to ``problems``)."""
        if self._fit_variable is None:
            if self.noise_mode == CONTINUOUS_R:
                problems.append(f"parameter noise_mode {CONTINUOUS_R} (R of the continuous noise fit) needs a model "
                                "with a continuous noise fit; this FMU was built from a noise table without one "
                                "(recalibrate with ikf calibrate)")
            return None
        bad = len(problems)
        for k, c in enumerate(self.fit_coefficients):
            if not math.isfinite(c):
                problems.append(f"parameter fit_coefficients[{k}] must be finite, got {c!r}")
        for k, x in enumerate(self.fit_span):
            if not math.isfinite(x):
                problems.append(f"parameter fit_span[{k}] must be finite, got {x!r}")
        lo, hi = self.fit_span
        if math.isfinite(lo) and math.isfinite(hi) and not hi > lo:
            problems.append(f"parameter fit_span[1] = {hi!r} must be above fit_span[0] = {lo!r} (the continuous "
                            "noise fit's span)")
        if len(problems) > bad:
            return None
        return NoiseFit(tuple(self.fit_coefficients), tuple(self.fit_span), self._fit_variable)

    def problems(self) -> list[str]:
        config = self._configuration()
        return fs.faults(self) + (config if isinstance(config, list) else [])

    # -- the filter cycle of the current inputs ---------------------------------------------
    def _current_cycle(self):
        if self._cycle is None:
            config = self._configuration()
            if isinstance(config, list):
                return None
            table, model, rule, in_volts = config
            two = self.error_model != RANDOM_WALK
            if self._started:
                x_dr, err, p = self._x_dr, self._err, self._p
                drift = (self._drift, self._p01, self._p11)
            else:  # initialisation mode: the start state from the current parameters
                x_dr, err, p = self.x0, self.err0, self.P0
                drift = (0.0, 0.0, fs.drift_prior_variance(self.error_model, self.P_drift0)) if two else None
            observations, branch = _observe(self._model_key, self.ir_voltage, self._sensor, table)
            accepting = self.accept == BY_PREDICTION
            readings = branch.observations if accepting else observations
            edges, r_by_bin = rule
            # A non-finite R (NaN: no usable reading; inf: a bin with unbounded noise) is a
            # missed observation, in step_r and step alike.
            r_seq = float(model.r_sequence(readings)[0])
            distance = float(readings.distance_m[0])
            lo, hi = branch.span_m
            if in_volts is not None:
                result, status, (run, z_last), r = self._voltage_cycle(in_volts, err, p, x_dr, distance, r_seq,
                                                                       float(branch.near_distance_m[0]), accepting,
                                                                       lo, hi, drift if two else None)
            else:
                r = float(step_r(err, r_seq, x_dr, edges, r_by_bin))
                # The screening of filter_pass: by prediction and fold-back (accept 1), the gate.
                status, added, run, z_last = screen(err, p, x_dr - distance, r, not math.isfinite(self.ir_voltage),
                                                    x_dr, x_dr - float(branch.near_distance_m[0]), accepting, lo, hi,
                                                    float(self.gate), self._run, DEFAULT_PATIENCE, self._z_last)
                if two:  # the two-state model (ikf run --model): kalman.update_drift of a used reading
                    result = _drift_update(err, *drift[:1], p, *drift[1:], x_dr - distance, r, status, added)
                else:
                    z = x_dr - distance if status == USED else math.nan
                    result = step(err, p + added, z, r, self.Q)
            reading_bin = int(observations.bin[0])
            if not result[5]:  # missed: no R was used
                active, r = -1, math.nan
            elif self.noise_mode == CONTINUOUS_R:  # the continuous rule's fine bin of the predicted position
                active = predicted_bin(x_dr - err, edges)
            elif r_by_bin.size:  # the bin whose R was used: the predicted position's
                active = table.n_bins - 1 - predicted_bin(x_dr - err, edges)
            else:
                active = reading_bin
            self._cycle = (x_dr, active, reading_bin, distance, r, result, (run, z_last), status)
        return self._cycle

    def _voltage_cycle(self, in_volts, err, p, x_dr, distance, r_seq, near, accepting, lo, hi, drift=None):
        """The cycle of the update in volts: :func:`ikf.core.kalman.sensor_update_voltage` on the curve
        linearised at the prediction, then :func:`ikf.core.kalman.predict`, as
        :func:`ikf.estimation.filtering.fusion_pass` runs it (without acceptance: no span, nothing dropped).

        Returns ``(result, status, (run, z_last), r)`` with ``result`` shaped as :func:`ikf.core.kalman.step`'s.
        With ``drift`` (the two-state prior ``(drift, P01, P11)``): :func:`ikf.core.kalman.sensor_screen_voltage`
        and the two-state update of the linearised reading (``result`` as :func:`_drift_update`'s), as the
        pass's drift loop.
        """
        edges, var, arrays = in_volts
        v = float(self.ir_voltage)
        h, slope = branch_reading(x_dr - err, arrays.form, *arrays.params, arrays.u, arrays.v, arrays.d, arrays.sign,
                                  arrays.l_min, arrays.l_max)
        nan = math.nan
        if drift is not None:
            z_lin, r_lin, _, status, added, run, z_last = sensor_screen_voltage(
                err, p, x_dr - distance, r_seq, accepting and not math.isfinite(v), x_dr,
                x_dr - near if accepting else nan, lo if accepting else nan, hi if accepting else nan,
                float(self.gate), self._run, DEFAULT_PATIENCE, self._z_last, edges, var, v, h, slope)
            result = _drift_update(err, drift[0], p, drift[1], drift[2], z_lin, r_lin, status, added)
            return result, status, (run, z_last), r_lin
        (err_post, p_post, gain, innovation, s, r_lin, status, _, run, z_last) = sensor_update_voltage(
            err, p, x_dr - distance, r_seq, accepting and not math.isfinite(v), x_dr,
            x_dr - near if accepting else nan, lo if accepting else nan, hi if accepting else nan,
            float(self.gate), self._run, DEFAULT_PATIENCE, self._z_last, edges, var, v, h, slope)
        err_next, p_next = predict(err_post, p_post, self.Q)
        observed = gain > 0.0  # as the pass counts a used reading (P > 0)
        return (err_post, p_post, gain, innovation, s, observed, err_next, p_next), status, (run, z_last), r_lin

    def _output(self, name):
        try:
            cycle = self._current_cycle()
        except Exception as exc:  # noqa: BLE001 - an exception in fmi2GetReal would be fmi2Fatal
            self.__dict__["_fault"] = f"computing the outputs failed: {fs.one_line(exc)}"
            cycle = None
        if cycle is None:
            return {"bin": -1, "reading_bin": -1, "observed": False, "status": 1}.get(name, math.nan)
        x_dr, bin_, reading_bin, distance, r, result, _, status = cycle
        err_post, p_post, gain, innovation, _, observed = result[:6]
        two = self.error_model != RANDOM_WALK  # result: _drift_update's, with the drift's posterior
        return {"x_hat": x_dr - err_post, "err_hat": err_post, "P": p_post, "K": gain, "bin": bin_,
                "reading_bin": reading_bin,
                "innovation": innovation, "observed": observed, "x_dr": x_dr,
                "ir_distance": distance, "R": r, "status": status,
                "drift": result[6] if two else math.nan, "P_drift": result[8] if two else math.nan}[name]

    # -- FMI calling sequence (checked: fs.follows_calling_sequence) ------------------------
    def exit_initialization_mode(self):
        fs.guarded_exit_init(self, self._start)

    def _start(self):
        self._x_dr, self._err, self._p = float(self.x0), float(self.err0), float(self.P0)
        self._x_start, self._travelled = self._x_dr, 0.0
        self._steps, self._started, self._cycle, self._run, self._z_last = 0, True, None, 0, math.nan
        self._v_drive = math.nan
        if self.error_model != RANDOM_WALK:
            self._drift, self._p01 = 0.0, 0.0
            self._p11 = fs.drift_prior_variance(self.error_model, self.P_drift0)

    def do_step(self, current_time, step_size):
        return fs.guarded_step(self, self._advance, current_time, step_size)

    def _advance(self, current_time, step_size):
        *_, result, (run, z_last), _ = self._current_cycle()
        # The velocity dead reckoning takes: the odometry's, or with a drive lag the drive's, which
        # starts at the first command (ikf.core.odometry.lagged_velocity, ikf run --drive-lag).
        lag, v = float(self.drive_lag), float(self.v_odo)
        v_drive = self._v_drive if lag > 0 and self._steps > 0 else v
        # The prediction with this step's process noise, Q + q1 (v h)^2 (ikf run's per-step Q).
        q = process_noise(v_drive * step_size, self.Q, self.q1)
        if self.error_model != RANDOM_WALK:  # the two-state prediction (ikf.estimation.study.drift_model's g, Q)
            g = v_drive * step_size if self.error_model == SCALE else float(step_size)
            self._err, self._drift, self._p, self._p01, self._p11 = predict_drift(
                result[0], result[6], result[1], result[7], result[8], g, q, self.drift_q * step_size)
        else:
            self._err, self._p = predict(result[0], result[1], q)
        # The paper's eq. (1), forward Euler, summed as ikf.core.odometry.dead_reckoning sums it.
        self._travelled += step_size * v_drive
        if lag > 0:  # the drive a step later, answering this command
            self._v_drive = lag_step(v_drive, v, float(step_size), lag)
        self._x_dr = self._x_start + self._travelled
        self._run, self._z_last = run, z_last
        self._steps += 1
        self._cycle = None
        return True

    def to_xml(self, model_options=dict()):
        return fs.model_description(self, super().to_xml(model_options),
                                    {name: ["ir_voltage"] for name in _FEEDTHROUGH})

    def _get_fmu_state(self):
        return fs.snapshot(self, {"started": self._started, "x_dr": self._x_dr, "err": self._err,
                                  "p": self._p, "steps": self._steps, "run": self._run, "z_last": self._z_last,
                                  "x_start": self._x_start, "travelled": self._travelled,
                                  "v_drive": self._v_drive, "drift": self._drift, "p01": self._p01,
                                  "p11": self._p11})

    def _set_fmu_state(self, state):
        internal = fs.restore(self, state)
        self._started, self._steps = bool(internal["started"]), int(internal["steps"])
        self._run = int(internal.get("run", 0))
        self._z_last = float(internal.get("z_last", math.nan))
        self._x_dr, self._err, self._p = (float(internal[k]) for k in ("x_dr", "err", "p"))
        self._x_start = float(internal.get("x_start", self._x_dr))
        self._travelled = float(internal.get("travelled", 0.0))
        self._v_drive = float(internal.get("v_drive", math.nan))
        self._drift, self._p01, self._p11 = (float(internal.get(k, math.nan)) for k in ("drift", "p01", "p11"))
        self._cycle = None
