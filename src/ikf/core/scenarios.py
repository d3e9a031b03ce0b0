"""The paper's scenario (section 2.4): the cart runs 60 cm towards the sensor, then 35 cm back.

It starts far from the sensor, where the voltage is low and the readings are noisiest,
so the early steps cross the low-voltage bins, as in the paper's experiment. The whole
path stays inside the default sensor's calibrated span (1.05 m -> 0.45 m -> 0.80 m),
far enough inside its low edge (0.56 V at about 1.18 m) that readings are seldom cut off
there: a reading below the span is a missed observation, and a start at the very edge would
keep only the readings whose noise happened to be positive, biasing every filter.

The paper does not give the sampling time, speeds or accelerations; the defaults below
are stated assumptions. The motion is a pair of trapezoidal velocity profiles made of
whole sampling steps, so the discrete cart lands exactly on each target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ikf.core.checks import check_scalar
from ikf.core.errors import InputValueError


@dataclass(frozen=True)
class PaperScenario:
    """Motion of the cart along the rail; distances from the sensor in m, times in s.

    Attributes
    ----------
    start_m : float
        Initial distance between the sensor and the reflector (default 1.05 m).
    forward_m : float
        First leg, towards the sensor (default 0.60 m, the paper's 60 cm).
    back_m : float
        Second leg, away from the sensor (default 0.35 m, the paper's 35 cm).
    speed_mps : float
        Cruise speed (default 0.10 m/s; assumption).
    accel_mps2 : float
        Acceleration and deceleration (default 0.25 m/s^2; assumption).
    dt_s : float
        Sampling time of sensors and filter (default 0.01 s, 100 Hz; assumption).
    rest_s, dwell_s : float
        Standstill before the first and after the last leg, and between the legs.
    """

    start_m: float = 1.05
    forward_m: float = 0.60
    back_m: float = 0.35
    speed_mps: float = 0.10
    accel_mps2: float = 0.25
    dt_s: float = 0.01
    rest_s: float = 0.5
    dwell_s: float = 1.0

    def __post_init__(self):
        for name in ("start_m", "forward_m", "back_m", "speed_mps", "accel_mps2", "dt_s"):
            check_scalar(name, getattr(self, name), positive=True)
        for name in ("rest_s", "dwell_s"):
            check_scalar(name, getattr(self, name), nonnegative=True)

    @property
    def waypoints_m(self) -> tuple[float, float, float]:
        """Start, turning point and end of the path, m."""
        turn = self.start_m - self.forward_m
        return self.start_m, turn, turn + self.back_m

    def _leg(self, distance_m: float, sign: float) -> np.ndarray:
        """Per-step accelerations of one trapezoidal leg covering ``distance_m`` exactly."""
        dt = self.dt_s
        ramp = max(1, round(self.speed_mps / self.accel_mps2 / dt))
        # With ZOH acceleration, a leg of `ramp` up, `cruise` flat and `ramp` down steps at
        # peak speed v covers v * dt * (ramp + cruise): choose the steps, then v exactly.
        cruise = max(0, round(distance_m / (self.speed_mps * dt)) - ramp)
        speed = distance_m / (dt * (ramp + cruise))
        accel = speed / (ramp * dt)
        return sign * np.concatenate([np.full(ramp, accel), np.zeros(cruise), np.full(ramp, -accel)])

    def drive(self) -> tuple[np.ndarray, np.ndarray]:
        """Time (s) and the cart's drive input, an acceleration (m/s^2) per step.

        Returns
        -------
        time_s : ndarray, shape (T,)
        accel_mps2 : ndarray, shape (T,)
        """
        rest = np.zeros(round(self.rest_s / self.dt_s))
        dwell = np.zeros(round(self.dwell_s / self.dt_s))
        accel = np.concatenate([rest, self._leg(self.forward_m, -1.0), dwell,
                                self._leg(self.back_m, +1.0), rest, [0.0]])
        return np.arange(accel.size) * self.dt_s, accel


@dataclass(frozen=True)
class RobotScenario:
    """A robot driven along a line towards a wall and back, as on a real log.

    The robot follows a *commanded* velocity (what the log records as odometry): it
    answers with a first-order lag and runs at a scale of the command drawn per run from
    ``scale_range`` (real drives reach 0.8-0.9 of their commanded speed). The legs visit
    the sensor's fold-back region (closer than its peak). The IR reading carries the
    table's noise, heavy-tailed spikes, dropouts (NaN) and ADC quantisation.

    Attributes
    ----------
    waypoints_m : tuple of float
        Distances the robot stops at (the first is the start), m; nominal: a robot at
        the middle of ``scale_range`` reaches them.
    speed_mps, accel_mps2 : float
        Commanded cruise speed and acceleration.
    dt_s : float
        Sampling time (default 0.02 s, 50 Hz).
    rest_s : float
        Standstill at each waypoint.
    lag_s : float
        Time constant of the drive's response to the command.
    scale_range : tuple of float
        Range of the true-to-commanded speed ratio, drawn uniformly per run.
    spike_probability, spike_scale_v : float
        Chance of a spike per reading and the scale of its Cauchy-distributed size, V.
    dropout_probability : float
        Chance that a reading is missing.
    adc_step_v : float
        Quantisation step of the voltage (default 5 V / 1024).
    """

    waypoints_m: tuple = (1.00, 0.35, 1.30, 0.10, 0.70, 1.45, 0.25, 0.12, 0.90, 0.50, 1.20)
    speed_mps: float = 0.20
    accel_mps2: float = 0.40
    dt_s: float = 0.02
    rest_s: float = 8.0
    lag_s: float = 0.3
    scale_range: tuple = (0.8, 0.9)
    spike_probability: float = 0.01
    spike_scale_v: float = 0.3
    dropout_probability: float = 0.02
    adc_step_v: float = 5.0 / 1024

    def __post_init__(self):
        for name in ("speed_mps", "accel_mps2", "dt_s", "adc_step_v", "spike_scale_v"):
            check_scalar(name, getattr(self, name), positive=True)
        for name in ("rest_s", "lag_s", "spike_probability", "dropout_probability"):
            check_scalar(name, getattr(self, name), nonnegative=True)
        low, high = (check_scalar("scale_range", s, positive=True) for s in self.scale_range)
        if low > high or len(self.waypoints_m) < 2:
            raise InputValueError(f"scale_range must be (low, high) with low <= high and at least two "
                                  f"waypoints, got {self.scale_range} and {self.waypoints_m}")

    @property
    def start_m(self) -> float:
        """Where the robot starts, m."""
        return float(self.waypoints_m[0])

    @property
    def nominal_scale(self) -> float:
        return 0.5 * (self.scale_range[0] + self.scale_range[1])

    def command(self) -> tuple[np.ndarray, np.ndarray]:
        """Time (s) and commanded velocity (m/s), shape (T,): trapezoidal legs between waypoints."""
        dt = self.dt_s
        parts = [np.zeros(round(self.rest_s / dt))]
        for a, b in zip(self.waypoints_m[:-1], self.waypoints_m[1:]):
            distance = abs(b - a) / self.nominal_scale
            ramp = max(1, round(self.speed_mps / self.accel_mps2 / dt))
            cruise = max(0, round(distance / (self.speed_mps * dt)) - ramp)
            speed = distance / (dt * (ramp + cruise))
            profile = np.concatenate([np.linspace(speed / ramp, speed, ramp), np.full(cruise, speed),
                                      np.linspace(speed, 0.0, ramp + 1)[1:]])
            profile *= distance / (dt * profile.sum())
            parts += [np.sign(b - a) * profile, np.zeros(round(self.rest_s / dt))]
        command = np.concatenate(parts)
        return np.arange(command.size) * dt, command

    def response(self, command) -> np.ndarray:
        """The drive's velocity (m/s) for the command, shape (T,): a first-order lag of ``lag_s``
        (backward Euler), the robot at rest before the first step."""
        alpha = self.dt_s / (self.lag_s + self.dt_s)
        lagged = np.empty(len(command))
        state = 0.0
        for k in range(lagged.size):
            lagged[k] = state
            state += alpha * (command[k] - state)
        return lagged
