"""A harness for the native FMUs under FMPy that speaks FMI 2.0 and FMI 3.0 alike, with the
FMU's log captured (no Python FMU is loaded, so these tests need no fork)."""

from __future__ import annotations

import ctypes
import gc

import numpy as np

from fmpy import extract, read_model_description
from ikf.cosim.fmi import fmi_callbacks


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                      "fsmblks", "uordblks", "fordblks", "keepcost")]


def heap_in_use() -> int:
    """Bytes the C heap has handed out and not had back (glibc's ``mallinfo2``: allocated
    chunks plus mmapped blocks), so a leak of one small allocation per cycle shows."""
    libc = ctypes.CDLL(None)
    if not hasattr(libc, "mallinfo2"):
        import pytest

        pytest.skip("the C library has no mallinfo2 (glibc 2.33 or newer)")
    libc.mallinfo2.restype = _MallInfo2
    info = libc.mallinfo2()
    return int(info.uordblks + info.hblkhd)


def interleaved(a, b, time_s, inputs: dict, steps: int, shift: float = 0.3) -> list:
    """Two instances stepped in turn, ``b`` on other inputs (``v_odo`` raised by ``shift``, the
    sensors' readings lowered by it): ``a``'s ``x_hat`` per step (``inputs``: arrays by name)."""
    xs = []
    for k in range(steps):
        for unit, delta in ((a, 0.0), (b, shift)):
            for name, values in inputs.items():
                unit.set(name, float(values[k]) + (delta if name == "v_odo" else -delta))
        xs.append(a.get("x_hat"))
        b.get("x_hat")
        for unit in (a, b):
            unit.step(float(time_s[k]), float(time_s[k + 1] - time_s[k]))
    return xs


class Native:
    """One instance of a native FMU: ``start``, ``set``/``get`` by name, ``step``, state calls."""

    def __init__(self, path, name="unit", unzipdir=None, start_time=0.0):
        self.md = read_model_description(str(path))
        self.version = int(self.md.fmiVersion[0])
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.types = {v.name: v.type for v in self.md.modelVariables}
        self.unzipdir = unzipdir or extract(str(path))
        self.messages: list[tuple[int, str]] = []
        self.start_time = start_time
        identifier = self.md.coSimulation.modelIdentifier
        if self.version == 2:
            from fmpy.fmi2 import FMU2Slave

            self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self.unzipdir, modelIdentifier=identifier,
                                 instanceName=name)
            self._callbacks = fmi_callbacks(self.messages)
        else:
            from fmpy.fmi3 import FMU3Slave

            messages = self.messages

            def log(env, status, category, message):
                messages.append((int(status), message.decode("utf-8", "replace") if message else ""))

            self._log = log
            self.fmu = FMU3Slave(guid=self.md.guid, unzipDirectory=self.unzipdir, modelIdentifier=identifier,
                                 instanceName=name)
        self.instantiate()

    def instantiate(self):
        """A new instance in the same loaded library (after :meth:`free`)."""
        if self.version == 2:
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
        else:
            self.fmu.instantiate(loggingOn=True, logMessage=self._log)

    def enter(self):
        if self.version == 2:
            self.fmu.setupExperiment(startTime=self.start_time)
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=self.start_time)

    def start(self, **parameters):
        if self.version == 2:
            self.fmu.setupExperiment(startTime=self.start_time)
        for name, value in parameters.items():
            self.set(name, value)
        if self.version == 2:
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=self.start_time)
        self.fmu.exitInitializationMode()
        return self

    def refused_start(self, name, value, message):
        """Set parameter ``name`` to ``value`` before initialisation: ExitInitializationMode
        must return Error (FMPy raises) with a logged message matching the regex ``message``."""
        import re

        import pytest
        from fmpy.fmi1 import FMICallException

        if self.version == 2:
            self.fmu.setupExperiment(startTime=self.start_time)
        self.set(name, value)
        self.enter()
        with pytest.raises(FMICallException) as failure:
            self.fmu.exitInitializationMode()
        assert failure.value.status == 3  # fmi2Error / fmi3Error
        assert any(re.search(message, m) for m in self.errors()), self.messages

    def memory_growth(self, inputs: dict, cycles: int = 200) -> int:
        """Heap memory in use grown (bytes) over ``cycles`` of instantiate, start, set ``inputs``,
        step, get/serialize/free a state and free the instance (after 20 to warm up); the
        instance is freed at the end. Counted by :func:`heap_in_use`, to the byte: resident
        memory moves in pages and is blind to a leaked instance of a few kilobytes."""
        def cycle():
            self.instantiate()
            self.start()
            for name, value in inputs.items():
                self.set(name, value)
            self.step(0.0, 0.01)
            state = self.get_state()
            self.serialize(state)
            self.free_state(state)
            self.free_instance()
            # FMPy's FMI 3.0 serialize buffer sits in a reference cycle: collect it now, or
            # 200 of them (64 KiB each) pile up until a collection and the heap keeps the pages.
            # The young generations hold it: a full collection of the test process's heap per
            # cycle would cost a hundred times more.
            gc.collect(1)

        self.free_instance()
        for _ in range(20):
            cycle()
        gc.collect()  # FMPy's FMI 3.0 serialize leaves its buffer in a ctypes reference cycle
        before = heap_in_use()
        for _ in range(cycles):
            cycle()
        gc.collect()
        grown = heap_in_use() - before
        self.instantiate()
        self.free()
        return grown

    def _calls(self, kind):
        names = {2: {"Real": "Real", "Integer": "Integer", "Boolean": "Boolean"},
                 3: {"Float64": "Float64", "Int32": "Int32", "Boolean": "Boolean"}}[self.version]
        return names[kind]

    def set(self, name, value):
        kind = self._calls(self.types[name])
        getattr(self.fmu, f"set{kind}")([self.vr[name]], [value])

    def get(self, name):
        kind = self._calls(self.types[name])
        return getattr(self.fmu, f"get{kind}")([self.vr[name]])[0]

    def step(self, t, h):
        return self.fmu.doStep(t, h)

    def get_state(self):
        return self.fmu.getFMUstate() if self.version == 2 else self.fmu.getFMUState()

    def set_state(self, state):
        return self.fmu.setFMUstate(state) if self.version == 2 else self.fmu.setFMUState(state)

    def free_state(self, state):
        return self.fmu.freeFMUstate(state) if self.version == 2 else self.fmu.freeFMUState(state)

    def serialize(self, state):
        return self.fmu.serializeFMUstate(state) if self.version == 2 else self.fmu.serializeFMUState(state)

    def deserialize(self, blob):
        return self.fmu.deSerializeFMUstate(blob) if self.version == 2 else self.fmu.deserializeFMUState(blob)

    def errors(self):
        return [m for status, m in self.messages if status >= 3]

    def free_instance(self):
        """fmi2FreeInstance / fmi3FreeInstance alone, the library staying loaded."""
        if self.version == 2:
            self.fmu.fmi2FreeInstance(self.fmu.component)
        else:
            self.fmu.fmi3FreeInstance(self.fmu.component)

    def free(self):
        """Free the instance (FMPy also unloads the library; :meth:`instantiate` loads it again)."""
        self.fmu.freeInstance()


class CFunction:
    """A CasADi-generated C function called through ctypes."""

    def __init__(self, lib, fn):
        LL, D = ctypes.c_longlong, ctypes.POINTER(ctypes.c_double)
        self.fn, self.c = fn, getattr(lib, fn.name())
        self.arg, self.res = (D * fn.sz_arg())(), (D * fn.sz_res())()
        self.iw, self.w = (LL * max(1, fn.sz_iw()))(), (ctypes.c_double * max(1, fn.sz_w()))()
        self.D = D

    def __call__(self, *args):
        ins = [np.ascontiguousarray(np.atleast_1d(np.asarray(a, dtype=float))) for a in args]
        for k, a in enumerate(ins):
            self.arg[k] = a.ctypes.data_as(self.D)
        outs = [np.empty(self.fn.nnz_out(k)) for k in range(self.fn.n_out())]
        for k, o in enumerate(outs):
            self.res[k] = o.ctypes.data_as(self.D)
        assert self.c(self.arg, self.res, self.iw, self.w, 0) == 0
        return [o[0] if o.size == 1 else o for o in outs]
