"""Shared by the FMU and co-simulation tests: each FMU built once per session, and a
minimal FMPy harness for driving one FMU instance through the FMI 2.0 calling sequence.
(No tests here.)"""

from __future__ import annotations

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from cosim.master import fmi_callbacks

KINDS = ("estimator", "sensor", "odometry", "rig", "cart_c")
_BUILT: dict = {}


def built_fmus(tmp_path_factory) -> dict:
    """``{kind: path}`` of every FMU, built into a session temporary folder on first use."""
    if not _BUILT:
        from cosim.build import build_fmu

        folder = tmp_path_factory.mktemp("fmus")
        for kind in KINDS:
            _BUILT[kind] = build_fmu(kind, folder / f"{kind}.fmu")
    return dict(_BUILT)


class Harness:
    """One FMU instance under FMPy, with its log messages captured."""

    def __init__(self, path, name="unit", unzipdir=None):
        self.md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.types = {v.name: v.type for v in self.md.modelVariables}
        self.unzipdir = unzipdir or extract(str(path))
        self.messages = []
        self.callbacks = fmi_callbacks(self.messages)
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self.unzipdir,
                             modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=name)
        self.fmu.instantiate(callbacks=self.callbacks, loggingOn=True)

    def start(self, **parameters):
        self.fmu.setupExperiment(startTime=0.0)
        for name, value in parameters.items():
            self.set(name, value)
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()
        return self

    def set(self, name, value):
        kind = self.types[name]
        setter = {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger, "Boolean": self.fmu.setBoolean}[kind]
        setter([self.vr[name]], [value])

    def get(self, name):
        kind = self.types[name]
        getter = {"Real": self.fmu.getReal, "Integer": self.fmu.getInteger, "Boolean": self.fmu.getBoolean}[kind]
        return getter([self.vr[name]])[0]

    def free(self):
        self.fmu.freeInstance()
