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
