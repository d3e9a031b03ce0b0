"""The IR sensor FMU: the sensor curve plus its voltage-binned noise, from :mod:`models.rig`.

Input ``distance`` (m, reflector from the sensor), output ``voltage`` (V), computed when
read from the current input (direct feedthrough): ``models.readings.ir_reading(distance, n_k,
sensor, table)`` with ``n_k`` the k-th standard normal of the IR stream of
``models.readings.noise_generators(seed, run)``, one draw per sample, so sample ``k`` of a
co-simulation sees the noise of row ``k`` of ``models.rig.simulate_batch`` for the same
seed and run. The curve and the table are the build's (``--table``); ``seed`` and ``run``
are parameters.
"""

from __future__ import annotations

import math

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment

from cosim import fmu_support as fs
from models.noise_table import NoiseTable
from models.readings import ir_reading, noise_generators
from models.sensor import SensorCurve


class IkfSensor(Fmi2Slave):
    author = "ikf developers"
    description = "IR range sensor (voltage-distance curve) with voltage-binned noise, seeded"
    default_experiment = DefaultExperiment(start_time=0.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        config = fs.read_config(self)
        self._sensor = SensorCurve.from_dict(config["sensor"])
        self._table = NoiseTable.from_dict(config["noise_table"])
        self.seed = 0
        self.run = 0
        self.distance = 1.0
        self._rng = None  # built from (seed, run) when the first draw is needed
        self._draw = None  # the standard normal of the current sample, drawn once
        self._steps = 0
        P, I, O = fs.PARAMETER, fs.INPUT, fs.OUTPUT
        fs.register(self, "Integer", "seed", causality=P, variability=fs.FIXED, getter=lambda: self.seed,
                    setter=self._parameter("seed"), description="root seed of the noise (>= 0)")
        fs.register(self, "Integer", "run", causality=P, variability=fs.FIXED, getter=lambda: self.run,
                    setter=self._parameter("run"), description="run number within the seed (>= 0)")
        fs.register(self, "Real", "distance", causality=I, variability=fs.CONTINUOUS, unit="m",
                    getter=lambda: self.distance, setter=self._distance,
                    description="distance of the reflector from the sensor")
        fs.register(self, "Real", "voltage", causality=O, variability=fs.DISCRETE, unit="V",
                    getter=self._voltage, description="sensor output voltage (sampled)")

    def _parameter(self, name):
        def setter(value):
            setattr(self, name, int(value))
            self._rng = self._draw = None
        return setter

    def _distance(self, value):
        self.distance = float(value)

    def problems(self) -> list[str]:
        found = [self.__dict__["_fault"]] if "_fault" in self.__dict__ else []
        for name in ("seed", "run"):
            if getattr(self, name) < 0:
                found.append(f"parameter {name} must be >= 0, got {getattr(self, name)}")
        return found

    def _normal(self) -> float:
        if self._draw is None:
            if self._rng is None:
                self._rng = noise_generators(self.seed, self.run)[1]
            self._draw = float(self._rng.standard_normal())
        return self._draw

    def _voltage(self) -> float:
        if self.problems():
            return math.nan
        try:
            return float(ir_reading(self.distance, self._normal(), self._sensor, self._table))
        except Exception as exc:  # noqa: BLE001 - an exception in fmi2GetReal would be fmi2Fatal
            self.__dict__["_fault"] = f"computing the voltage failed: {exc}"
            return math.nan

    def exit_initialization_mode(self):
        fs.guarded_exit_init(self, self._start)

    def _start(self):
        # Draws made while previewing outputs in initialisation mode do not count.
        self._rng = self._draw = None
        self._steps = 0

    def do_step(self, current_time, step_size):
        return fs.guarded_step(self, self._advance, current_time, step_size)

    def _advance(self, current_time, step_size):
        self._normal()  # the sample's draw is consumed even if nobody read the voltage
        self._draw = None
        self._steps += 1
        return True

    def to_xml(self, model_options=dict()):
        return fs.model_description(self, super().to_xml(model_options), {"voltage": ["distance"]})

    def _get_fmu_state(self):
        return fs.snapshot(self, {"rng": fs.rng_state(self._rng), "draw": self._draw, "steps": self._steps})

    def _set_fmu_state(self, state):
        internal = fs.restore(self, state)
        self._rng = fs.rng_from_state(internal["rng"])
        self._draw, self._steps = internal["draw"], int(internal["steps"])
