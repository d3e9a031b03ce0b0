"""The thin FMI 2.0 layer: one FMU instance behind FMPy, every status checked.

:class:`FmuUnit` wraps an :class:`fmpy.fmi2.FMU2Slave` (co-simulation) or, for an FMU that
offers model exchange only, an :class:`fmpy.fmi2.FMU2Model` (``kind == "me"``; integrated by
:mod:`ikf.cosim.model_exchange`): it reads and extracts the FMU,
instantiates it with callbacks whose log messages it keeps, and makes the raw calls with
preallocated value-reference and value buffers. FMPy raises on any status worse than a
warning; :meth:`FmuUnit.call` turns that into a :class:`~ikf.core.errors.CosimError` naming
the FMU, the call, the variable and what the FMU logged. Nothing here knows about
systems, connections or estimates (:mod:`ikf.cosim.master` does).
"""

from __future__ import annotations

import ctypes
from pathlib import Path
from typing import NoReturn

import numpy as np

from ikf.core.errors import CosimError
from ikf.cosim.system import FmuSpec

STATUS = ["ok", "warning", "discard", "error", "fatal", "pending"]
#: The variable types the master connects and records.
TYPES = ("Real", "Integer", "Boolean")
#: Their C types in FMI 2.0 (fmi2Real, fmi2Integer, fmi2Boolean).
CTYPES = {"Real": ctypes.c_double, "Integer": ctypes.c_int, "Boolean": ctypes.c_int}

_ROUTES: dict = {}
_LOGGER = []


def fmi_callbacks(messages: list):
    """FMI 2.0 callbacks whose logger appends ``(status, message)`` to ``messages``.

    FMPy's native logger proxy (which formats the printf-style messages) forwards to one
    process-wide Python logger, the last one registered; so all instances share one
    logger that routes each message by its ``componentEnvironment`` to its own list.
    """
    from fmpy.fmi1 import calloc, free
    from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                           fmi2CallbackLoggerTYPE)
    from fmpy.logging import addLoggerProxy

    if not _LOGGER:
        def route(env, instance_name, status, category, message):
            target = _ROUTES.get(env or 0)
            if target is not None:
                target.append((status, message.decode("utf-8", "replace") if message else ""))

        _LOGGER.append(fmi2CallbackLoggerTYPE(route))  # kept alive for the process
    key = id(messages)
    _ROUTES[key] = messages
    callbacks = fmi2CallbackFunctions()
    callbacks.logger = _LOGGER[0]
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    callbacks.componentEnvironment = key
    addLoggerProxy(ctypes.byref(callbacks))
    return callbacks


class FmuUnit:
    """One FMU instance behind FMPy's FMU2Slave or FMU2Model: the raw FMI calls, each status checked."""

    def __init__(self, spec: FmuSpec, workdir: Path):
        from fmpy import extract, read_model_description

        self.name = spec.name
        self.spec = spec
        try:
            self.md = read_model_description(str(spec.path), validate=False)
        except Exception as exc:  # noqa: BLE001 - FMPy raises plain exceptions for unreadable files
            raise CosimError(f"{self.name}: {spec.path} is not a readable FMU ({exc})") from None
        if self.md.fmiVersion != "2.0":
            raise CosimError(f"{self.name}: {spec.path} is an FMI {self.md.fmiVersion} FMU; this master runs FMI 2.0")
        if self.md.coSimulation is None and self.md.modelExchange is None:
            raise CosimError(f"{self.name}: {spec.path} offers neither co-simulation nor model exchange")
        #: "cs" (co-simulation, also when the FMU offers both) or "me" (model exchange only).
        self.kind = "cs" if self.md.coSimulation is not None else "me"
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.unzipdir = workdir / self.name
        extract(str(spec.path), str(self.unzipdir))
        self.messages: list[tuple[int, str]] = []
        self.fmu = None
        self.component = None
        self.failed = False

    # -- the raw layer --------------------------------------------------------------------
    def instantiate(self) -> None:
        from fmpy.fmi2 import FMU2Model, FMU2Slave

        callbacks = fmi_callbacks(self.messages)
        self._callbacks = callbacks  # the FMU keeps a pointer: keep it alive
        kind, interface = (FMU2Slave, self.md.coSimulation) if self.kind == "cs" else (FMU2Model, self.md.modelExchange)
        try:
            self.fmu = kind(guid=self.md.guid, unzipDirectory=str(self.unzipdir),
                            modelIdentifier=interface.modelIdentifier, instanceName=self.name)
        except (OSError, AttributeError) as exc:  # no binary for this platform, or a function missing from it
            what = "model-exchange" if self.kind == "me" else "co-simulation"
            raise CosimError(f"{self.name}: {self.spec.path}'s binary cannot be loaded as the {what} FMU its "
                             f"modelDescription.xml declares ({str(exc).splitlines()[0]})") from None
        try:
            self.fmu.instantiate(callbacks=callbacks, loggingOn=True)
        except Exception:  # noqa: BLE001 - FMPy raises a plain Exception when fmi2Instantiate returns NULL
            self.fmu = None
            raise CosimError(f"{self.name}: fmi2Instantiate failed{self._log_tail()}") from None
        self.component = self.fmu.component

    def call(self, what: str, function, *args, variable: str | None = None):
        """Call an FMPy method; any failing status becomes a CosimError naming FMU and variable."""
        from fmpy.fmi1 import FMICallException

        try:
            return function(*args)
        except FMICallException as exc:
            self.fail(what, exc.status, variable)

    def fail(self, what: str, status: int, variable: str | None = None) -> NoReturn:
        """Raise the CosimError of a call ``what`` that returned ``status`` (worse than warning)."""
        self.failed = status >= 3
        where = f" ({variable})" if variable else ""
        label = STATUS[status] if 0 <= status < len(STATUS) else str(status)
        raise CosimError(f"{self.name}: {what}{where} returned {label}{self._log_tail()}") from None

    def raw(self, function: str, argtypes=None):
        """The FMU's C function ``function`` returning its status as an int, for a caller that
        checks it (``> 1``: :meth:`fail`).

        A function object of its own (FMPy's keeps FMPy's argument types). Without
        ``argtypes`` the caller passes ctypes objects of the C parameter types (pointers as
        ctypes arrays or ``c_void_p``, sizes as ``c_size_t``): no conversion per call, which
        is what the master's stepping loop does with its precomputed arguments.
        """
        handle = self.fmu.dll[function]
        handle.argtypes, handle.restype = argtypes, ctypes.c_int
        return handle

    def _log_tail(self) -> str:
        # The first line of each: an FMU may log a traceback (the CLI prints one line).
        worst = [m.strip().splitlines()[0] for s, m in self.messages if s >= 1 and m.strip()][-3:]
        return (": " + " | ".join(line.strip() for line in worst)) if worst else ""

    def buffers(self, names: list[str], kind: str, memory=None, offset: int = 0):
        """Value references and a value buffer (with a NumPy view) for ``names`` of ``kind``;
        the buffer at byte ``offset`` of the ctypes object ``memory`` if given."""
        from fmpy.fmi2 import fmi2ValueReference

        ctype = CTYPES[kind]
        vrs = (fmi2ValueReference * len(names))(*[self.variables[n].valueReference for n in names])
        values = (ctype * len(names))() if memory is None else (ctype * len(names)).from_buffer(memory, offset)
        return vrs, values, (np.ctypeslib.as_array(values) if names else np.empty(0))

    def get(self, kind: str, vrs, values) -> None:
        if len(vrs):
            function = {"Real": self.fmu.fmi2GetReal, "Integer": self.fmu.fmi2GetInteger,
                        "Boolean": self.fmu.fmi2GetBoolean}[kind]
            self.call(f"fmi2Get{kind}", function, self.component, vrs, len(vrs), values)

    def set(self, kind: str, vrs, values, names=None) -> None:
        if len(vrs):
            function = {"Real": self.fmu.fmi2SetReal, "Integer": self.fmu.fmi2SetInteger,
                        "Boolean": self.fmu.fmi2SetBoolean}[kind]
            self.call(f"fmi2Set{kind}", function, self.component, vrs, len(vrs), values,
                      variable=", ".join(names) if names else None)

    def set_value(self, name: str, value) -> None:
        var = self.variables[name]
        vrs, values, _ = self.buffers([name], var.type)
        values[0] = value
        self.set(var.type, vrs, values, [name])

    def get_value(self, name: str) -> float | int:
        """The value of variable ``name`` (a float for a Real, an int for an Integer or Boolean)."""
        var = self.variables[name]
        vrs, values, _ = self.buffers([name], var.type)
        self.get(var.type, vrs, values)
        return values[0]

    def free(self) -> None:
        """Terminate (unless failed) and free; errors here are only logged, never raised."""
        if self.fmu is None:
            return
        from fmpy.fmi1 import FMICallException

        try:
            if not self.failed:
                self.fmu.terminate()
        except FMICallException:
            pass  # a failure to terminate leaves nothing to clean up beyond freeing
        self.fmu.freeInstance()
        self.fmu = None
        _ROUTES.pop(id(self.messages), None)
