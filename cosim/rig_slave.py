"""The rig FMU: the rail cart of :mod:`ikf.models.rig`, with the paper's motion or a drive input.

``mode = 1`` (default): the cart follows :meth:`ikf.core.scenarios.PaperScenario.drive`,
the scenario's per-sample accelerations, through the exact zero-order-hold cart
(:func:`ikf.core.cart.cart_matrices`, equal to ``ikf.models.rig.cart_system``); a
communication step must then be a whole number of the scenario's samples (the profile is defined on that grid), anything else is refused.
``mode = 0``: the cart is driven by the ``drive`` input (m/s^2, held over the step),
through the same cart for the step ``h``.

Outputs at ``t_k`` are the state at ``t_k`` (no direct feedthrough): ``x`` (distance of
the reflector from the sensor, m), ``v`` (m/s), ``x_ref`` (the encoder's reading, the
ground truth of the paper) and ``a`` (the acceleration applied over the next step).
Needs NumPy only, like the other Python FMUs.
"""

from __future__ import annotations

import math

import numpy as np
from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment

from ikf.cosim import fmu_support as fs
from ikf.core.cart import cart_matrices
from ikf.core.readings import encoder_reading
from ikf.core.scenarios import PaperScenario

DRIVE_INPUT, PAPER_PROFILE = 0, 1
_SCENARIO_FIELDS = (("start_m", "m", "start distance (also the start in drive mode)"),
                    ("forward_m", "m", "first leg, towards the sensor"),
                    ("back_m", "m", "second leg, away from the sensor"),
                    ("speed_mps", "m/s", "cruise speed"),
                    ("accel_mps2", "m/s2", "acceleration and deceleration"),
                    ("dt_s", "s", "sample period of the motion profile"),
                    ("rest_s", "s", "standstill before the first and after the last leg"),
                    ("dwell_s", "s", "standstill between the legs"))


@fs.follows_calling_sequence
class IkfRig(Fmi2Slave):
    author = "ikf developers"
    description = "Rail cart of the paper's rig (double integrator), paper motion profile or drive input"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=16.0, step_size=0.01)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        fs.read_config(self)  # the build's GUID
        scenario = PaperScenario()
        self.mode = PAPER_PROFILE
        for name, _, _ in _SCENARIO_FIELDS:
            setattr(self, name, float(getattr(scenario, name)))
        self.v0 = 0.0
        self.encoder_resolution_m = 1e-4
        self.drive = 0.0
        self._profile = None  # (scenario, accelerations) once started
        self._matrices = {}  # step size -> (A, B) of the ZOH cart
        self._state = None  # [x, v] once started
        self._k = 0  # profile sample index
        self._problems = None  # cached once started (all parameters are fixed)
        P, I, O = fs.PARAMETER, fs.INPUT, fs.OUTPUT
        fs.register_attribute(self, "Integer", "mode", causality=P, variability=fs.FIXED,
                              description="0: driven by the drive input; 1: the paper's motion profile")
        for name, unit, text in _SCENARIO_FIELDS + (("v0", "m/s", "start velocity in drive mode"),
                                                     ("encoder_resolution_m", "m", "encoder quantisation step")):
            fs.register_attribute(self, "Real", name, causality=P, variability=fs.FIXED, unit=unit,
                                  description=text)
        fs.register_attribute(self, "Real", "drive", causality=I, variability=fs.CONTINUOUS, unit="m/s2",
                              description="acceleration command (mode 0), held over the step")
        for name, unit, text in (("x", "m", "distance of the reflector from the sensor"),
                                 ("v", "m/s", "velocity"),
                                 ("x_ref", "m", "encoder position (ground truth)"),
                                 ("a", "m/s2", "acceleration over the next step")):
            fs.register(self, "Real", name, causality=O, variability=fs.CONTINUOUS, unit=unit,
                        getter=lambda name=name: self._output(name), description=text)

    def problems(self) -> list[str]:
        fault = fs.faults(self)
        # All parameters are fixed: once started, their problems cannot change.
        if self._problems is not None:
            return fault + self._problems
        found = []
        if self.mode not in (DRIVE_INPUT, PAPER_PROFILE):
            found.append(f"parameter mode must be {DRIVE_INPUT} (drive input) or {PAPER_PROFILE} "
                         f"(paper profile), got {self.mode}")
        if not (self.encoder_resolution_m > 0 and math.isfinite(self.encoder_resolution_m)):
            found.append(f"parameter encoder_resolution_m must be finite and > 0 m, got {self.encoder_resolution_m!r}")
        try:
            self._scenario()
        except ValueError as exc:  # the scenario's own checks name the field
            found.append(f"scenario parameters: {exc}")
        if self._state is not None:
            self._problems = found
        return fault + found

    def _scenario(self) -> PaperScenario:
        return PaperScenario(**{name: getattr(self, name) for name, _, _ in _SCENARIO_FIELDS})

    def _cart(self, step_s: float):
        if step_s not in self._matrices:
            self._matrices[step_s] = cart_matrices(step_s)
        return self._matrices[step_s]

    def _accel(self) -> float:
        if self.mode == DRIVE_INPUT:
            return self.drive
        accel = self._profile[1] if self._profile is not None else self._scenario().drive()[1]
        return float(accel[self._k]) if self._k < accel.size else 0.0

    def _output(self, name):
        return fs.guarded_value(self, name, lambda: self._value(name))

    def _value(self, name):
        if self._state is None:  # initialisation mode: the start state
            x, v = self.start_m, (self.v0 if self.mode == DRIVE_INPUT else 0.0)
        else:
            x, v = float(self._state[0]), float(self._state[1])
        if name == "x_ref":
            return float(encoder_reading(x, self.encoder_resolution_m))
        return {"x": x, "v": v, "a": self._accel() if not self.problems() else math.nan}[name]

    def exit_initialization_mode(self):
        fs.guarded_exit_init(self, self._start)

    def _start(self):
        self._problems = None
        if self.problems():
            return
        scenario = self._scenario()
        self._profile = (scenario, scenario.drive()[1])
        v0 = self.v0 if self.mode == DRIVE_INPUT else 0.0
        self._state = np.array([float(self.start_m), float(v0)])
        self._k = 0

    def do_step(self, current_time, step_size):
        return fs.guarded_step(self, self._advance, current_time, step_size)

    def _advance(self, current_time, step_size):
        if self.mode == DRIVE_INPUT:
            a, b = self._cart(step_size)
            self._state = a @ self._state + b @ np.array([self.drive])
            return True
        dt = self._profile[0].dt_s
        samples = round(step_size / dt)
        if samples < 1 or abs(samples * dt - step_size) > 1e-9 * dt:
            fs.log_error(self, f"{self.instance_name}: refuses the step size {step_size!r} s at t = "
                               f"{current_time!r} s: in profile mode (mode = 1) a step must be a whole "
                               f"number of the profile's samples, dt_s = {dt!r} s")
            return False
        a, b = self._cart(dt)
        for _ in range(samples):
            # The same arithmetic as the discrete forced response of the cart.
            self._state = a @ self._state + b @ np.array([self._accel()])
            self._k += 1
        return True

    def to_xml(self, model_options=dict()):
        return fs.model_description(self, super().to_xml(model_options), {"a": ["drive"]})

    def _get_fmu_state(self):
        return fs.snapshot(self, {"state": None if self._state is None else self._state.tolist(), "k": self._k})

    def _set_fmu_state(self, state):
        internal = fs.restore(self, state)
        if internal["state"] is not None:
            self._start()  # the profile of the restored parameters
        self._state = None if internal["state"] is None else np.array(internal["state"], dtype=float)
        self._k = int(internal["k"])
