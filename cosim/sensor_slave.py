"""The IR sensor FMU: the sensor curve plus its voltage-binned noise (:mod:`ikf.core.readings`).

Input ``distance`` (m, reflector from the sensor), output ``voltage`` (V), computed when
read from the current input (direct feedthrough): ``ikf.core.readings.ir_reading(distance, n_k,
sensor, table)`` with ``n_k`` the k-th standard normal of the IR stream of
``ikf.core.readings.noise_generators(seed, run)``, one draw per sample, so sample ``k`` of a
co-simulation sees the noise of row ``k`` of ``ikf.models.rig.simulate_batch`` for the same
seed and run. The curve and the table are the build's (``--table``); ``seed`` and ``run``
are parameters.
"""

from __future__ import annotations

import math

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment

from ikf.cosim import fmu_support as fs
from ikf.core.noise_table import NoiseTable
from ikf.core.readings import ir_reading, noise_generators
from ikf.core.sensor import SensorCurve


@fs.follows_calling_sequence
class IkfSensor(Fmi2Slave):
    author = "ikf developers"
    description = "IR range sensor (voltage-distance curve) with voltage-binned noise, seeded"
    default_experiment = DefaultExperiment(start_time=0.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        config = fs.read_config(self)
        self._sensor = SensorCurve.from_dict(config["sensor"])
        self._table = NoiseTable.from_dict(config["noise_table"])
        self.distance = 1.0
        self._noise = fs.NoiseStream(noise_generators, 1)  # the IR stream; parameters seed, run
        self._noise.register(self)
        I, O = fs.INPUT, fs.OUTPUT
        fs.register(self, "Real", "distance", causality=I, variability=fs.CONTINUOUS, unit="m",
                    getter=lambda: self.distance, setter=self._distance,
                    description="distance of the reflector from the sensor")
        fs.register(self, "Real", "voltage", causality=O, variability=fs.DISCRETE, unit="V",
                    getter=self._voltage, description="sensor output voltage (sampled)")

    def _distance(self, value):
        self.distance = float(value)

    def problems(self) -> list[str]:
        return fs.faults(self) + self._noise.problems()

    def _voltage(self) -> float:
        if self.problems():
            return math.nan
        return fs.guarded_value(self, "the voltage", lambda: float(
            ir_reading(self.distance, self._noise.normal(), self._sensor, self._table)))

    def exit_initialization_mode(self):
        fs.guarded_exit_init(self, self._noise.restart)

    def do_step(self, current_time, step_size):
        return fs.guarded_step(self, lambda t, h: self._noise.advance(), current_time, step_size)

    def to_xml(self, model_options=dict()):
        return fs.model_description(self, super().to_xml(model_options), {"voltage": ["distance"]})

    def _get_fmu_state(self):
        return fs.snapshot(self, self._noise.state())

    def _set_fmu_state(self, state):
        self._noise.restore(fs.restore(self, state))
