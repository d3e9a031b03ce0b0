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
