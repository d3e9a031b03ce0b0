"""The odometry FMU: true velocity in, low-cost velocity out, from :mod:`ikf.core.odometry`.

Output ``v_odo = ikf.core.odometry.odometry_velocity(v_true, n_k, params)`` computed when
read from the current input (direct feedthrough), ``n_k`` the k-th standard normal of
the odometry stream of ``ikf.core.readings.noise_generators(seed, run)``, one draw per sample
(as ``ikf.models.rig.simulate_batch`` draws them). The error model's noise std, bias and
scale error are tunable parameters.
"""

from __future__ import annotations

import math

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment

from ikf.cosim import fmu_support as fs
from ikf.core.odometry import OdometryParams, odometry_velocity
from ikf.core.readings import noise_generators


@fs.follows_calling_sequence
class IkfOdometry(Fmi2Slave):
    author = "ikf developers"
    description = "Low-cost odometry: (1 + scale_error) v + bias + white noise, seeded"
    default_experiment = DefaultExperiment(start_time=0.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        config = fs.read_config(self)
        defaults = OdometryParams(**config.get("odometry", {}))
        self.noise_std_mps = float(defaults.noise_std_mps)
        self.bias_mps = float(defaults.bias_mps)
        self.scale_error = float(defaults.scale_error)
        self.v_true = 0.0
        self._noise = fs.NoiseStream(noise_generators, 0)  # the odometry stream; parameters seed, run
        self._noise.register(self)
        P, I, O = fs.PARAMETER, fs.INPUT, fs.OUTPUT
        for name, unit, text in (("noise_std_mps", "m/s", "white velocity noise std (>= 0)"),
                                 ("bias_mps", "m/s", "constant velocity bias"),
                                 ("scale_error", None, "relative scale-factor error")):
            fs.register_attribute(self, "Real", name, causality=P, variability=fs.TUNABLE, unit=unit,
                                  description=text)
        fs.register_attribute(self, "Real", "v_true", causality=I, variability=fs.CONTINUOUS, unit="m/s",
                              description="true velocity")
        fs.register(self, "Real", "v_odo", causality=O, variability=fs.DISCRETE, unit="m/s",
                    getter=self._v_odo, description="odometry velocity (sampled)")

    def _params(self) -> OdometryParams:
        return OdometryParams(self.noise_std_mps, self.bias_mps, self.scale_error)

    def problems(self) -> list[str]:
        found = fs.faults(self) + self._noise.problems()
        for name in ("noise_std_mps", "bias_mps", "scale_error"):
            value = getattr(self, name)
            if not math.isfinite(value) or (name == "noise_std_mps" and value < 0):
                found.append(f"parameter {name} must be finite{' and >= 0' if name == 'noise_std_mps' else ''}, "
                             f"got {value!r}")
        return found

    def _v_odo(self) -> float:
        if self.problems():
            return math.nan
        return fs.guarded_value(self, "v_odo", lambda: float(
            odometry_velocity(self.v_true, self._noise.normal(), self._params())))

    def exit_initialization_mode(self):
        fs.guarded_exit_init(self, self._noise.restart)

    def do_step(self, current_time, step_size):
        return fs.guarded_step(self, lambda t, h: self._noise.advance(), current_time, step_size)

    def to_xml(self, model_options=dict()):
        return fs.model_description(self, super().to_xml(model_options), {"v_odo": ["v_true"]})

    def _get_fmu_state(self):
        return fs.snapshot(self, self._noise.state())

    def _set_fmu_state(self, state):
        self._noise.restore(fs.restore(self, state))
