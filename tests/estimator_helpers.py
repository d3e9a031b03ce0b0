"""Driving the one-sensor estimator FMUs (native and Python) through a log, and the comparison
of their outputs with the in-process filter's, shared by the estimator FMU tests."""

from __future__ import annotations

import numpy as np

from fmu_helpers import Harness

#: The one-sensor estimator FMU's outputs the tests record each step.
OUTPUTS = ("x_hat", "err_hat", "P", "K", "bin", "reading_bin", "innovation", "observed", "x_dr", "ir_distance", "R",
           "status")


def drive(unit, log, k0=0, k1=None, outputs=OUTPUTS):
    """Steps ``k0 .. k1`` of ``log`` through ``unit``: ``{output: values}`` read before each step."""
    k1 = log.n_steps if k1 is None else k1
    out = {name: np.empty(k1 - k0) for name in outputs}
    for k in range(k0, k1):
        unit.set("v_odo", float(log.v_odo_mps[k]))
        unit.set("ir_voltage", float(log.voltage_v[k]))
        for name in outputs:
            out[name][k - k0] = unit.get(name)
        if k + 1 < log.n_steps:
            unit.step(float(log.time_s[k]), float(log.time_s[k + 1] - log.time_s[k]))
    return out


class Stepper(Harness):
    """The Python FMU under FMPy's FMI 2.0 (FMPy raises on an error status), with
    :class:`native_helpers.Native`'s state calls."""

    def step(self, t, h):
        return self.fmu.doStep(t, h)

    def get_state(self):
        return self.fmu.getFMUstate()

    def set_state(self, state):
        return self.fmu.setFMUstate(state)

    def free_state(self, state):
        return self.fmu.freeFMUstate(state)

    def serialize(self, state):
        return self.fmu.serializeFMUstate(state)

    def deserialize(self, blob):
        return self.fmu.deSerializeFMUstate(blob)


def run_estimator(unit_class, path, log, outputs=OUTPUTS, **parameters):
    """The whole ``log`` through a fresh instance (``unit_class``: ``Native`` or :class:`Stepper`)
    started with ``parameters``; no error may be logged."""
    unit = unit_class(path, "estimator").start(**parameters)
    assert not [m for status, m in unit.messages if status >= 2], unit.messages
    out = drive(unit, log, outputs=outputs)
    unit.free()
    return out


def assert_is_estimate(out, est, innovation_atol=1e-15):
    """The FMU's outputs are ``est`` (an in-process estimate: ``x_dr_m``, ``x_hat_m``, ``result``),
    every value to the bit, NaN where NaN. The innovation within ``innovation_atol`` m: the update
    in volts returns nu / H, the pass derives it as (prior + nu / H) - prior, which rounds."""
    same = np.testing.assert_array_equal
    result = est.result
    same(out["x_dr"], est.x_dr_m)
    same(out["x_hat"], est.x_hat_m)
    same(out["err_hat"], result.err_post)
    same(out["P"], result.p_post)
    same(out["K"], result.gain)
    if result.status is not None:  # a pass without the gate's screening has none
        same(out["status"], result.status)
    same(out["observed"].astype(bool), result.observed)
    same(out["R"], np.where(result.observed, result.r, np.nan))
    np.testing.assert_allclose(out["innovation"], result.innovation, rtol=0, atol=innovation_atol)


def assert_state_restores(unit, other, run) -> None:
    """FMU state: ``unit``, at a checkpoint, run again from its saved state, and ``other`` (another
    instance, somewhere else in its own run) from the serialized state, give what ``unit`` gave
    first. ``run(instance) -> {output: values}`` drives an instance over the stretch checked."""
    state = unit.get_state()
    blob = unit.serialize(state)
    first = run(unit)
    unit.set_state(state)
    again = run(unit)
    unit.free_state(state)
    restored = other.deserialize(blob)
    other.set_state(restored)
    later = run(other)
    other.free_state(restored)
    for name, values in first.items():
        np.testing.assert_array_equal(again[name], values, err_msg=name)
        np.testing.assert_array_equal(later[name], values, err_msg=name)


def validated_variables(paths: dict) -> dict:
    """``{build: {variable name: ModelVariable}}`` of the FMUs ``paths`` (by build), each one clean
    under ``fmpy validate``."""
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    described = {}
    for name, path in paths.items():
        assert validate_fmu(str(path)) == [], name
        described[name] = {v.name: v for v in read_model_description(str(path)).modelVariables}
    return described


def assert_python_fmu_refuses(path, message: str, **parameters) -> Stepper:
    """The Python FMU started with ``parameters`` logs an error matching ``message`` and refuses to
    step (FMPy raises); returns the instance (still to be freed)."""
    import re

    import pytest
    from fmpy.fmi1 import FMICallException

    unit = Stepper(path, "est").start(**parameters)
    assert any(re.search(message, m) for status, m in unit.messages if status == 3), unit.messages
    with pytest.raises(FMICallException):
        unit.step(0.0, 0.01)
    return unit
