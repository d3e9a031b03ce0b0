"""The Python fused estimator FMU: several range sensors in one filter, a thin FMI 2.0 co-simulation shell.

Built by ``ikf fmu build estimator_py --sensor NAME=MODEL.json ...`` (``estimator``
builds the native one, :func:`ikf.cosim.native_build.build_native_fused`, with the same
variables; this one needs no C compiler): one input
``NAME_voltage`` per sensor (V, or the sensor's own unit), named at build time, plus
``v_odo`` (m/s). Outputs ``x_hat``, ``err_hat``, ``P`` (after all of a step's updates) and
``x_dr``, and per sensor ``NAME_status`` (:data:`ikf.core.kalman.SCREEN_NAMES`),
``NAME_R`` (the R used; NaN when the reading was not used), ``NAME_K`` (its gain, 0 when
not used) and ``NAME_innovation`` (NaN when not used).

Each communication point is the cycle of :func:`ikf.estimation.fusion.fused_estimate`
(:func:`ikf.estimation.filtering.fusion_pass`): every sensor's reading in build order,
inverted by :func:`ikf.core.noise.observe` / :func:`ikf.core.noise.branch_readings`,
screened and used by :func:`ikf.core.kalman.sensor_update` with its own R rule, gate run
and last rejected reading; then one :func:`ikf.core.kalman.predict`. A sensor that lags
by ``NAME.lag`` seconds is compared with the dead-reckoned position at ``t - lag``, taken
from a bounded history of ``(t, x_dr)`` by :func:`ikf.core.delay.value_at`, the rule of
:func:`ikf.core.delay.delayed`.

Parameters: ``Q`` (process noise per step, m^2), ``q1`` (a step of ``h`` s at ``v_odo``
adds ``q1 (v_odo h)^2`` to Q, as ``ikf run``'s per-step Q; its start is the build's, 0 by default),
``noise_mode``
(0 conventional: each sensor's pooled R; 1 proposed: each sensor's R of the bin its
prediction falls in; 2 the continuous noise fit at the prediction, the ``--r-rule
continuous`` of ``ikf run``),
``gate`` (chi-square threshold, 0 = off), ``accept`` (0 by the reading, 1 by the
prediction), ``x0``, ``P0``, ``err0``, per sensor ``NAME.lag`` (s, fixed) and ``drive_lag`` (s, fixed;
0 by default: none; ``ikf run --sensor ... --drive-lag``: dead reckoning and Q's speed term take the
drive's velocity, a first-order lag behind ``v_odo`` by :func:`ikf.core.odometry.lag_step`, as the
one-sensor estimator FMU; its state part of the FMU state). The sensor
curves and noise tables are fixed at build time (``ikf_fmu.json`` in the resources).

Timing as the one-sensor estimator (:mod:`ikf.cosim.estimator_slave`): at ``t_k`` the
outputs are one filter cycle on the current inputs (direct feedthrough from the sensor
inputs), and ``do_step(t_k, h)`` commits it: ``x_dr(k+1) = x_dr(k) + h v_odo(k)`` (summed as
``x0 + sum(h v)``, the sum :func:`ikf.core.odometry.dead_reckoning` takes).
A bad parameter is logged with status error at ``fmi2ExitInitializationMode``, naming it,
and every ``fmi2DoStep`` then returns ``fmi2Discard`` (see :mod:`ikf.cosim.fmu_support`).
The whole filter state (estimate, covariance, each sensor's gate run and last rejected
reading, the lag history, the drive's velocity) travels in ``fmi2GetFMUstate`` / ``fmi2SetFMUstate``.
"""

from __future__ import annotations

import math
from collections import deque
from xml.etree.ElementTree import SubElement

import numpy as np
from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment

from ikf.cosim import fmu_support as fs
from ikf.core.delay import value_at
from ikf.core.kalman import DEFAULT_GATE, DEFAULT_PATIENCE, predict, process_noise, sensor_update
from ikf.core.noise import branch_readings, observe
from ikf.core.noise_table import NoiseTable
from ikf.core.odometry import lag_step
from ikf.core.sensor import SensorCurve

#: Values of ``noise_mode`` (see :data:`ikf.cosim.fmu_support.FUSED_NOISE_MODE_TEXT`).
CONSTANT_R, PER_BIN_R, CONTINUOUS_R = fs.FUSED_CONSTANT_R, fs.FUSED_PER_BIN_R, fs.FUSED_CONTINUOUS_R
#: Values of ``accept``: a reading is used when it lies on the branch inside the table's
#: span (the paper's rule), or when the predicted position does.
BY_READING, BY_PREDICTION = 0, 1
_NO_RULE = (np.zeros(1), np.zeros(0))
#: What the setters of parameters make the slave recompute, and of inputs.
_PARAMETER_CACHES, _INPUT_CACHES = ("_problems", "_cycle"), ("_cycle",)


class _Sensor:
    """One sensor's build-time model: curve, table, each noise mode's R rule and the branch span."""

    def __init__(self, spec: dict):
        self.name = str(spec["name"])
        self.curve = SensorCurve.from_dict(spec["sensor"])
        self.table = NoiseTable.from_dict(spec["noise_table"])
        self.unit = self.curve.unit
        self.models, self.problems = fs.fused_noise_models(self.curve, self.table)
        self.rules = {mode: getattr(model, "prediction_rule", None) or _NO_RULE for mode, model in self.models.items()}
        self.span_m = branch_readings(np.array([np.nan]), self.curve, self.table).span_m

    def read(self, voltage: float, by_prediction: bool):
        """``(readings, z_near_distance, dropped, lo, hi)`` of one reading for :func:`sensor_update`."""
        reading = np.array([voltage])
        plain = observe(reading, self.curve, self.table)
        if not by_prediction:
            distance = float(plain.distance_m[0])
            return plain, math.nan, not math.isfinite(distance), math.nan, math.nan
        branch = branch_readings(reading, self.curve, self.table, plain=plain, span_m=self.span_m)
        lo, hi = branch.span_m
        return branch.observations, float(branch.near_distance_m[0]), bool(branch.dropped[0]), lo, hi


@fs.follows_calling_sequence
class IkfFusedEstimator(Fmi2Slave):
    author = "ikf developers"
    description = ("Indirect (error-state) Kalman filter fusing several range sensors with odometry, "
                   "each sensor with its own calibrated noise, gate and lag")
    default_experiment = DefaultExperiment(start_time=0.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        config = fs.read_config(self)
        self._sensors = tuple(_Sensor(spec) for spec in config["sensors"])
        n = len(self._sensors)
        # Parameters (start values from the build).
        self.Q = float(config["q_m2"])
        self.q1 = float(config.get("q1", 0.0))
        self.drive_lag = float(config.get("drive_lag_s", 0.0))
        self.noise_mode = PER_BIN_R
        self.gate = DEFAULT_GATE
        self.accept = BY_PREDICTION
        self.x0 = float(config["x0_m"])
        self.P0 = float(config["p0_m2"])
        self.err0 = 0.0
        self._lag = [float(spec["lag_s"]) for spec in config["sensors"]]
        # Inputs: 0 is below an IR sensor's range: no observation until one arrives.
        self.v_odo = 0.0
        self._voltage = [0.0] * n
        # Internal state (set by _start).
        self._started = False
        self._t = self._x_dr = self._err = self._p = math.nan
        self._x_start, self._travelled = math.nan, 0.0  # x_dr = x_start + travelled
        self._v_drive = math.nan  # the drive's velocity at the current sample (drive_lag > 0, after the first step)
        self._steps = 0
        self._runs = [0] * n  # consecutive gate rejections per sensor
        self._z_last = [math.nan] * n  # each sensor's last rejected z
        self._history = deque()  # (t, x_dr) back to the longest lag
        self._lag_started = None  # the lags the history was kept for
        self._problems = None  # None: to recheck
        self._cycle = None  # the cycle of the current inputs; None: to compute

        reg = fs.register
        P, I, O = fs.PARAMETER, fs.INPUT, fs.OUTPUT
        T, F, D, C = fs.TUNABLE, fs.FIXED, fs.DISCRETE, fs.CONTINUOUS
        reg(self, "Real", "v_odo", causality=I, variability=C, unit="m/s", getter=lambda: self.v_odo,
            setter=fs.attribute_setter(self, "v_odo", (), float), description="odometry velocity")
        for s, sensor in enumerate(self._sensors):
            unit = sensor.unit
            reg(self, "Real", f"{sensor.name}_voltage", causality=I, variability=C,
                unit=unit if unit in fs.UNITS else None, getter=lambda s=s: self._voltage[s],
                setter=fs.element_setter(self, self._voltage, s, _INPUT_CACHES),
                description=fs.fused_input_text(sensor.name, sensor.curve))
            if unit not in fs.UNITS:
                self.__dict__.setdefault("_own_units", {})[f"{sensor.name}_voltage"] = unit
        reg(self, "Real", "Q", causality=P, variability=T, unit="m2", getter=lambda: self.Q,
            setter=fs.attribute_setter(self, "Q", _PARAMETER_CACHES), description="process noise variance per step (> 0)")
        reg(self, "Real", "q1", causality=P, variability=T, getter=lambda: self.q1,
            setter=fs.attribute_setter(self, "q1", _PARAMETER_CACHES), description=fs.Q1_TEXT)
        reg(self, "Integer", "noise_mode", causality=P, variability=T, getter=lambda: self.noise_mode,
            setter=fs.attribute_setter(self, "noise_mode", _PARAMETER_CACHES),
            description=fs.FUSED_NOISE_MODE_TEXT)
        reg(self, "Real", "gate", causality=P, variability=T, getter=lambda: self.gate,
            setter=fs.attribute_setter(self, "gate", _PARAMETER_CACHES),
            description="innovation gate of every sensor: chi-square threshold on the normalised innovation "
                        "squared (0 = off)")
        reg(self, "Integer", "accept", causality=P, variability=T, getter=lambda: self.accept,
            setter=fs.attribute_setter(self, "accept", _PARAMETER_CACHES),
            description="0: use a reading that lies in its table's span (the paper's rule); 1: use a sensor when "
                        "the predicted position lies in its span, fold-back resolved by the prediction")
        reg(self, "Real", "x0", causality=P, variability=F, unit="m", getter=lambda: self.x0,
            setter=fs.attribute_setter(self, "x0", _PARAMETER_CACHES), description="start of dead reckoning (distance from the sensors)")
        reg(self, "Real", "P0", causality=P, variability=F, unit="m2", getter=lambda: self.P0,
            setter=fs.attribute_setter(self, "P0", _PARAMETER_CACHES), description="prior variance of the error at the start (> 0)")
        reg(self, "Real", "err0", causality=P, variability=F, unit="m", getter=lambda: self.err0,
            setter=fs.attribute_setter(self, "err0", _PARAMETER_CACHES), description="prior error estimate at the start")
        for s, sensor in enumerate(self._sensors):
            reg(self, "Real", f"{sensor.name}.lag", causality=P, variability=F, unit="s",
                getter=lambda s=s: self._lag[s], setter=fs.element_setter(self, self._lag, s, _PARAMETER_CACHES),
                description=f"sensor {sensor.name} reads the position this long ago, s (>= 0)")
        reg(self, "Real", "drive_lag", causality=P, variability=F, unit="s", getter=lambda: self.drive_lag,
            setter=fs.attribute_setter(self, "drive_lag", _PARAMETER_CACHES), description=fs.DRIVE_LAG_TEXT)
        for name, kind, unit, text in (("x_hat", "Real", "m", "corrected position x_dr - err_hat"),
                                       ("err_hat", "Real", "m", "error estimate after the step's updates"),
                                       ("P", "Real", "m2", "error variance after the step's updates"),
                                       ("x_dr", "Real", "m", "dead-reckoned position")):
            reg(self, kind, name, causality=O, variability=D, unit=unit,
                getter=lambda name=name: self._output(name), description=text)
        for s, sensor in enumerate(self._sensors):
            for suffix, kind, unit, text in fs.FUSED_SENSOR_OUTPUTS:
                reg(self, kind, f"{sensor.name}_{suffix}", causality=O, variability=D, unit=unit,
                    getter=lambda s=s, suffix=suffix: self._sensor_output(s, suffix),
                    description=f"sensor {sensor.name}: {text}")

    # -- parameter checks ------------------------------------------------------------------
    def problems(self) -> list[str]:
        if self._problems is None:
            problems = []
            if self.accept not in (BY_READING, BY_PREDICTION):
                problems.append(f"parameter accept must be {BY_READING} (by the reading) or {BY_PREDICTION} "
                                f"(by the prediction), got {self.accept!r}")
            if self.noise_mode not in (CONSTANT_R, PER_BIN_R, CONTINUOUS_R):
                problems.append(f"parameter noise_mode must be {CONSTANT_R} (each sensor's pooled R), {PER_BIN_R} "
                                f"(each sensor's R of the predicted bin) or {CONTINUOUS_R} (each sensor's continuous "
                                f"noise fit), got {self.noise_mode!r}")
            if not (math.isfinite(self.gate) and self.gate >= 0):
                problems.append(f"parameter gate must be finite and >= 0 (0 = off), got {self.gate!r}")
            if not (math.isfinite(self.q1) and self.q1 >= 0):
                problems.append(f"parameter q1 must be finite and >= 0, got {self.q1!r}")
            if not (math.isfinite(self.drive_lag) and self.drive_lag >= 0):
                problems.append(f"parameter drive_lag must be finite and >= 0 s (0 = none), got {self.drive_lag!r}")
            for name, positive, unit in (("Q", True, "m^2"), ("P0", True, "m^2"), ("x0", False, "m"),
                                         ("err0", False, "m")):
                value = getattr(self, name)
                if not math.isfinite(value) or (positive and value <= 0):
                    need = "finite and > 0" if positive else "finite"
                    problems.append(f"parameter {name} must be {need} {unit}, got {value!r}")
            for s, sensor in enumerate(self._sensors):
                lag = self._lag[s]
                if not (math.isfinite(lag) and lag >= 0):
                    problems.append(f"parameter {sensor.name}.lag must be finite and >= 0 s, got {lag!r}")
                elif self._lag_started is not None and lag != self._lag_started[s]:
                    problems.append(f"parameter {sensor.name}.lag is fixed: it was {self._lag_started[s]!r} s at "
                                    f"initialisation, got {lag!r} s")
                if self.noise_mode in sensor.problems:
                    problems.append(f"sensor {sensor.name}: noise_mode {self.noise_mode} cannot run with its model: "
                                    f"{sensor.problems[self.noise_mode]}")
            self._problems = problems
        return fs.faults(self) + self._problems

    # -- the filter cycle of the current inputs ---------------------------------------------
    def _state(self):
        """``(t, x_dr, err, p, runs, z_last, history)`` of the current communication point."""
        if self._started:
            return self._t, self._x_dr, self._err, self._p, self._runs, self._z_last, self._history
        t = self.__dict__.get("_fmi_time", 0.0)  # initialisation mode: the start from the current parameters
        n = len(self._sensors)
        return t, self.x0, self.err0, self.P0, [0] * n, [math.nan] * n, ((t, self.x0),)

    def _current_cycle(self):
        if self._cycle is None:
            if self.problems():
                return None
            t, x_dr, err, p, runs, z_last, history = self._state()
            times = np.array([h[0] for h in history])
            positions = np.array([h[1] for h in history])
            mode, by_prediction, gate = int(self.noise_mode), self.accept == BY_PREDICTION, float(self.gate)
            per_sensor = []
            for s, sensor in enumerate(self._sensors):
                lag = self._lag[s]
                x_dr_s = x_dr if lag == 0.0 else float(value_at(times, positions, t - lag))
                readings, near_m, dropped, lo, hi = sensor.read(self._voltage[s], by_prediction)
                r = float(sensor.models[mode].r_sequence(readings)[0])
                edges, r_by_bin = sensor.rules[mode]
                (err, p, gain, innovation, _s, r_used, status, _added, run, z) = sensor_update(
                    err, p, x_dr_s - float(readings.distance_m[0]), r, dropped, x_dr_s, x_dr_s - near_m, lo, hi,
                    gate, runs[s], DEFAULT_PATIENCE, z_last[s], edges, r_by_bin)
                used = gain > 0.0  # as fusion_pass counts a used reading
                per_sensor.append((int(status), r_used if used else math.nan, gain, innovation, run, z))
            self._cycle = (x_dr, err, p, per_sensor)
        return self._cycle

    def _output(self, name):
        cycle = fs.guarded_value(self, "the outputs", self._current_cycle)
        if not isinstance(cycle, tuple):
            return math.nan
        x_dr, err, p, _ = cycle
        return {"x_hat": x_dr - err, "err_hat": err, "P": p, "x_dr": x_dr}[name]

    def _sensor_output(self, s, suffix):
        cycle = fs.guarded_value(self, "the outputs", self._current_cycle)
        if not isinstance(cycle, tuple):
            return {"status": 1, "K": math.nan}.get(suffix, math.nan)
        status, r, gain, innovation, _, _ = cycle[3][s]
        return {"status": status, "R": r, "K": gain, "innovation": innovation}[suffix]

    # -- FMI calling sequence (checked: fs.follows_calling_sequence) ------------------------
    def exit_initialization_mode(self):
        fs.guarded_exit_init(self, self._start)

    def _start(self):
        n = len(self._sensors)
        self._t = float(self.__dict__.get("_fmi_time", 0.0))
        self._x_dr, self._err, self._p = float(self.x0), float(self.err0), float(self.P0)
        self._x_start, self._travelled, self._v_drive = self._x_dr, 0.0, math.nan
        self._runs, self._z_last = [0] * n, [math.nan] * n
        self._history = deque([(self._t, self._x_dr)])
        self._lag_started = list(self._lag)
        self._steps, self._started, self._cycle, self._problems = 0, True, None, None

    def do_step(self, current_time, step_size):
        return fs.guarded_step(self, self._advance, current_time, step_size)

    def _advance(self, current_time, step_size):
        _, err, p, per_sensor = self._current_cycle()
        # The velocity dead reckoning takes: the odometry's, or with a drive lag the drive's, which
        # starts at the first command (ikf.core.odometry.lagged_velocity, ikf run --drive-lag).
        lag, v = float(self.drive_lag), float(self.v_odo)
        v_drive = self._v_drive if lag > 0 and self._steps > 0 else v
        # The paper's eq. (1), forward Euler, summed as ikf.core.odometry.dead_reckoning sums it.
        self._travelled += step_size * v_drive
        self._x_dr = self._x_start + self._travelled
        self._err, self._p = predict(err, p, process_noise(v_drive * step_size, self.Q, self.q1))
        if lag > 0:  # the drive a step later, answering this command
            self._v_drive = lag_step(v_drive, v, float(step_size), lag)
        self._runs = [entry[4] for entry in per_sensor]
        self._z_last = [entry[5] for entry in per_sensor]
        self._t = current_time + step_size
        self._history.append((self._t, self._x_dr))
        # Later steps look back to t - lag or later: a sample whose successor is that old
        # is never needed again (the interpolation takes the successor's interval).
        horizon = self._t - max(self._lag_started, default=0.0)
        while len(self._history) >= 2 and self._history[1][0] <= horizon:
            self._history.popleft()
        self._steps += 1
        self._cycle = None
        return True

    def to_xml(self, model_options=dict()):
        inputs = [f"{sensor.name}_voltage" for sensor in self._sensors]
        dependencies = {name: inputs for name in ("x_hat", "err_hat", "P")}
        for s, sensor in enumerate(self._sensors):  # a sensor's update sees the sensors before it
            for suffix, *_ in fs.FUSED_SENSOR_OUTPUTS:
                dependencies[f"{sensor.name}_{suffix}"] = inputs[:s + 1]
        root = fs.model_description(self, super().to_xml(model_options), dependencies)
        own = self.__dict__.get("_own_units", {})
        if own:  # a linear ranger's own unit (cm, us, ...): declared, without SI base units
            definitions = root.find("UnitDefinitions")  # there is one: x_hat is in m
            for unit in sorted(set(own.values())):
                SubElement(definitions, "Unit", name=unit)
            for element in root.find("ModelVariables"):
                if element.get("name") in own:
                    element[0].set("unit", own[element.get("name")])
        return root

    def _get_fmu_state(self):
        return fs.snapshot(self, {"started": self._started, "t": self._t, "x_dr": self._x_dr, "err": self._err,
                                  "p": self._p, "steps": self._steps, "runs": list(self._runs),
                                  "z_last": list(self._z_last), "history": [list(h) for h in self._history],
                                  "lag_started": self._lag_started, "x_start": self._x_start,
                                  "travelled": self._travelled, "v_drive": self._v_drive})

    def _set_fmu_state(self, state):
        internal = fs.restore(self, state)
        self._started, self._steps = bool(internal["started"]), int(internal["steps"])
        self._t, self._x_dr, self._err, self._p = (float(internal[k]) for k in ("t", "x_dr", "err", "p"))
        self._runs = [int(r) for r in internal["runs"]]
        self._z_last = [float(z) for z in internal["z_last"]]
        self._history = deque((float(t), float(x)) for t, x in internal["history"])
        self._x_start = float(internal.get("x_start", self._x_dr))
        self._travelled = float(internal.get("travelled", 0.0))
        self._v_drive = float(internal.get("v_drive", math.nan))
        lags = internal["lag_started"]
        self._lag_started = None if lags is None else [float(x) for x in lags]
        self._problems = self._cycle = None
