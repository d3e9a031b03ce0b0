"""Shared by the FMU and co-simulation tests: each FMU built once per test session, and a
minimal FMPy harness for driving one FMU instance through the FMI 2.0 calling sequence.

The tests that load an FMU run in forked subprocesses (``@pytest.mark.forked``; see
``conftest.py``), so the FMUs are built into the session's base temporary folder, which
the forked tests share, and a build made by one is used by every later one.
"""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from ikf.cosim.fmi import fmi_callbacks

KINDS = ("estimator", "estimator_py", "sensor", "odometry", "rig", "cart_c", "sensor_c", "odometry_c")
#: The builds the tests share: a kind, or a kind built for FMI 3.0.
BUILDS = {**{kind: (kind, {}) for kind in KINDS}, "estimator_fmi3": ("estimator", {"fmi": 3})}


def session_value(tmp_path_factory, name: str, compute):
    """``compute()``, computed once per test session and shared with the forked tests.

    A forked test sets up its fixtures in its own process, so a session fixture of forked
    tests alone would be recomputed by each; this keeps the value (pickled) in the
    session's base temporary folder instead.
    """
    import pickle

    path = tmp_path_factory.getbasetemp() / f"{name}.pickle"
    if path.exists():
        return pickle.loads(path.read_bytes())
    value = compute()
    partial = path.with_suffix(".partial")
    partial.write_bytes(pickle.dumps(value))
    partial.replace(path)
    return value


def built_fmus(tmp_path_factory) -> dict:
    """``{kind: path}`` of every FMU, built on first use into a folder the whole run shares.

    The folder is the run's (beside the workers' base folders under pytest-xdist), so that
    the test processes of one run (the workers, the forked tests) share it; a file lock
    makes one of them build while the others wait.
    """
    import fcntl
    import os

    from ikf.cosim.build import build_fmu

    base = tmp_path_factory.getbasetemp()
    # Under pytest-xdist each worker's base folder lies in the run's own folder.
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "ikf-fmus"
    folder.mkdir(exist_ok=True)
    built = {}
    with open(folder / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        for kind, (build_kind, options) in BUILDS.items():
            path = folder / f"{kind}.fmu"
            if not path.exists():
                partial = path.with_suffix(".partial.fmu")
                build_fmu(build_kind, partial, **options)
                partial.replace(path)  # atomic: a reader never sees half an FMU
            built[kind] = path
    return built


def run_in_fork(function, *args):
    """``function(*args)`` computed in a forked child process, its (picklable) result returned.

    For session fixtures that load Python FMUs: the child ends without finalising its
    interpreter (multiprocessing's children do), so PythonFMU's embedded-interpreter library
    never finalises in the test process (PythonFMU issue #228 corrupts the heap there).
    """
    with multiprocessing.get_context("fork").Pool(1) as pool:
        return pool.apply(function, args)


class WatchedRun(NamedTuple):
    """What :func:`run_ikf_watching` saw: exit status, stdout, stderr, names seen in the watched folder."""

    code: int
    out: str
    err: str
    seen: frozenset


def run_ikf_watching(args, folder, watched, epoch: str = "1700000000") -> WatchedRun:
    """``python -m ikf ARGS`` in ``folder`` (a fresh interpreter, as a user runs it) with
    ``TMPDIR=watched`` and ``SOURCE_DATE_EPOCH=epoch``, polling ``watched`` every 10 ms for any
    file the command leaves or makes outside its outputs."""
    folder, watched = Path(folder), Path(watched)
    out_path, err_path = watched.parent / f"{watched.name}.stdout", watched.parent / f"{watched.name}.stderr"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        child = subprocess.Popen([sys.executable, "-m", "ikf", *map(str, args)], cwd=folder, stdout=out, stderr=err,
                                 env=dict(os.environ, TMPDIR=str(watched), SOURCE_DATE_EPOCH=epoch))
        seen = set()
        try:
            while child.poll() is None:
                seen.update(p.name for p in watched.iterdir())
                time.sleep(0.01)
            seen.update(p.name for p in watched.iterdir())
        finally:
            child.kill()
            child.wait()
    return WatchedRun(child.returncode, out_path.read_text(), err_path.read_text(), frozenset(seen))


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
