"""The odometry FMU: true velocity in, low-cost velocity out, from :mod:`models.odometry`.

Output ``v_odo = models.odometry.odometry_velocity(v_true, n_k, params)`` computed when
read from the current input (direct feedthrough), ``n_k`` the k-th standard normal of
the odometry stream of ``models.readings.noise_generators(seed, run)``, one draw per sample
(as ``models.rig.simulate_batch`` draws them). The error model's noise std, bias and
scale error are tunable parameters.
"""

from __future__ import annotations

import math

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment

from cosim import fmu_support as fs
from models.odometry import OdometryParams, odometry_velocity
from models.readings import noise_generators


class IkfOdometry(Fmi2Slave):
    author = "ikf developers"
    description = "Low-cost odometry: (1 + scale_error) v + bias + white noise, seeded"
    default_experiment = DefaultExperiment(start_time=0.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        config = fs.read_config(self)
        defaults = OdometryParams(**config.get("odometry", {}))
        self.seed = 0
        self.run = 0
        self.noise_std_mps = float(defaults.noise_std_mps)
        self.bias_mps = float(defaults.bias_mps)
        self.scale_error = float(defaults.scale_error)
        self.v_true = 0.0
        self._rng = None
        self._draw = None
        self._steps = 0
        P, I, O = fs.PARAMETER, fs.INPUT, fs.OUTPUT
        fs.register(self, "Integer", "seed", causality=P, variability=fs.FIXED, getter=lambda: self.seed,
                    setter=self._seed("seed"), description="root seed of the noise (>= 0)")
        fs.register(self, "Integer", "run", causality=P, variability=fs.FIXED, getter=lambda: self.run,
                    setter=self._seed("run"), description="run number within the seed (>= 0)")
        for name, unit, text in (("noise_std_mps", "m/s", "white velocity noise std (>= 0)"),
                                 ("bias_mps", "m/s", "constant velocity bias"),
                                 ("scale_error", None, "relative scale-factor error")):
            fs.register(self, "Real", name, causality=P, variability=fs.TUNABLE, unit=unit,
                        getter=lambda name=name: getattr(self, name),
                        setter=lambda v, name=name: setattr(self, name, float(v)), description=text)
        fs.register(self, "Real", "v_true", causality=I, variability=fs.CONTINUOUS, unit="m/s",
                    getter=lambda: self.v_true, setter=lambda v: setattr(self, "v_true", float(v)),
                    description="true velocity")
        fs.register(self, "Real", "v_odo", causality=O, variability=fs.DISCRETE, unit="m/s",
                    getter=self._v_odo, description="odometry velocity (sampled)")

    def _seed(self, name):
        def setter(value):
            setattr(self, name, int(value))
            self._rng = self._draw = None
        return setter

    def _params(self) -> OdometryParams:
        return OdometryParams(self.noise_std_mps, self.bias_mps, self.scale_error)

    def problems(self) -> list[str]:
        found = [self.__dict__["_fault"]] if "_fault" in self.__dict__ else []
        for name in ("seed", "run"):
            if getattr(self, name) < 0:
                found.append(f"parameter {name} must be >= 0, got {getattr(self, name)}")
        for name in ("noise_std_mps", "bias_mps", "scale_error"):
            value = getattr(self, name)
            if not math.isfinite(value) or (name == "noise_std_mps" and value < 0):
                found.append(f"parameter {name} must be finite{' and >= 0' if name == 'noise_std_mps' else ''}, "
                             f"got {value!r}")
        return found

    def _normal(self) -> float:
        if self._draw is None:
            if self._rng is None:
                self._rng = noise_generators(self.seed, self.run)[0]
            self._draw = float(self._rng.standard_normal())
        return self._draw

    def _v_odo(self) -> float:
        if self.problems():
            return math.nan
        try:
            return float(odometry_velocity(self.v_true, self._normal(), self._params()))
        except Exception as exc:  # noqa: BLE001 - an exception in fmi2GetReal would be fmi2Fatal
            self.__dict__["_fault"] = f"computing v_odo failed: {exc}"
            return math.nan

    def exit_initialization_mode(self):
        fs.guarded_exit_init(self, self._start)

    def _start(self):
        self._rng = self._draw = None
        self._steps = 0

    def do_step(self, current_time, step_size):
        return fs.guarded_step(self, self._advance, current_time, step_size)

    def _advance(self, current_time, step_size):
        self._normal()
        self._draw = None
        self._steps += 1
        return True

    def to_xml(self, model_options=dict()):
        return fs.model_description(self, super().to_xml(model_options), {"v_odo": ["v_true"]})

    def _get_fmu_state(self):
        return fs.snapshot(self, {"rng": fs.rng_state(self._rng), "draw": self._draw, "steps": self._steps})

    def _set_fmu_state(self, state):
        internal = fs.restore(self, state)
        self._rng = fs.rng_from_state(internal["rng"])
        self._draw, self._steps = internal["draw"], int(internal["steps"])
