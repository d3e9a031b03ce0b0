"""The thin FMI layer: one FMU instance behind FMPy, every status checked.

:class:`FmuUnit` wraps an :class:`fmpy.fmi2.FMU2Slave` (co-simulation) or, for an FMI 2.0 FMU
that offers model exchange only, an :class:`fmpy.fmi2.FMU2Model` (``kind == "me"``; integrated
by :mod:`ikf.cosim.model_exchange`); :class:`Fmu3Unit` an FMI 3.0 :class:`fmpy.fmi3.FMU3Slave`
behind the same calls (:func:`open_unit` picks): it reads and extracts the FMU,
instantiates it with callbacks whose log messages it keeps, and makes the raw calls with
preallocated value-reference and value buffers. FMPy raises on any status worse than a
warning; :meth:`FmuUnit.call` turns that into a :class:`~ikf.core.errors.CosimError` naming
the FMU, the call, the variable and what the FMU logged. Nothing here knows about
systems, connections or estimates (:mod:`ikf.cosim.master` does).
"""

from __future__ import annotations

import collections
import ctypes
import math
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
#: Log messages an instance keeps (the latest; an FMU that logs at every step would
#: otherwise grow the master's memory with the run).
MAX_MESSAGES = 200


class MessageLog(collections.deque):
    """An FMU instance's latest :data:`MAX_MESSAGES` log messages, ``(status, text)``, and
    :attr:`errors`, how many of status error or worse it logged in all (counted by the
    logger callbacks, which :meth:`note` each message)."""

    def __init__(self):
        super().__init__((), MAX_MESSAGES)
        self.errors = 0

    def note(self, status: int, text: str) -> None:
        if status >= 3:
            self.errors += 1
        self.append((status, text))


def log_text(message: bytes | None) -> str:
    """A log message as text: UTF-8, else (a tool writing the Windows code page, e.g. a
    degree sign from Dymola or Simulink) Windows-1252, undecodable bytes replaced."""
    if not message:
        return ""
    try:
        return message.decode("utf-8")
    except UnicodeDecodeError:
        return message.decode("cp1252", "replace")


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
            if isinstance(target, MessageLog):
                target.note(status, log_text(message))
            elif target is not None:  # a plain list (the tests' harness)
                target.append((status, log_text(message)))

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


#: Units that say nothing of the quantity (a tool that marks every variable so): undeclared.
NO_UNIT = ("", "1", "-", "dimensionless", "none")


def declared_unit(variable) -> str | None:
    """The unit a model variable declares: its own ``unit``, else its declared type's.

    Dymola and OpenModelica declare most units through a type (``<Real
    declaredType="Modelica.Units.SI.Position"/>`` on a ``<SimpleType>`` with ``unit="m"``),
    which FMPy does not copy into the variable's ``unit``. None for no unit or one of
    :data:`NO_UNIT`.
    """
    unit = getattr(variable, "unit", None)
    if unit is None:
        unit = getattr(getattr(variable, "declaredType", None), "unit", None)
    return None if unit is None or unit.strip().lower() in NO_UNIT else unit


#: The exponents of a BaseUnit (FMI 2.0 and 3.0 UnitDefinitions), in the standard's order.
BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


def unit_definition(md, unit: str | None):
    """``(exponents, factor, offset)`` of ``unit`` from the model description's
    UnitDefinitions (``value in SI = factor * value + offset``, exponents of
    :data:`BASE_UNITS`), or None when it gives no BaseUnit for it."""
    for definition in getattr(md, "unitDefinitions", None) or ():
        base = getattr(definition, "baseUnit", None)
        if definition.name == unit and base is not None:
            return (tuple(int(getattr(base, k, 0) or 0) for k in BASE_UNITS), float(base.factor or 1.0),
                    float(base.offset or 0.0))
    return None


def same_unit(unit: str, md, other: str, other_md) -> bool:
    """Whether two declared units are one: the same name, or both defined by their FMUs
    with the same BaseUnit (exponents, factor and offset)."""
    if unit == other:
        return True
    a, b = unit_definition(md, unit), unit_definition(other_md, other)
    return a is not None and a == b


def experiment_value(md, key: str) -> float | None:
    """The DefaultExperiment's ``key`` (``startTime``, ``stopTime``, ``stepSize``,
    ``tolerance``) as a finite number, None if the FMU gives none (or an unreadable one)."""
    text = getattr(md.defaultExperiment, key, None) if md.defaultExperiment is not None else None
    try:
        value = float(text) if text is not None else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) else None


def compiled_clock(md) -> bool:
    """Whether the co-simulation FMU's step and start time are compiled in, whatever it declares:
    Simulink's FMI Kit (``generationTool="Simulink ... with FMI Kit ..."``) declares
    ``canHandleVariableCommunicationStepSize="true"``, but its ``fmi2DoStep`` takes whole steps
    of the model's fixed step (its DefaultExperiment ``stepSize``) from the model's own start time
    (its ``startTime``): a shorter step stands still, a step no multiple of it drifts, another
    start time is ignored, and none of it is reported."""
    return md.coSimulation is not None and "fmi kit" in (getattr(md, "generationTool", None) or "").lower()


def fixed_step(md) -> float | None:
    """The one step a co-simulation FMU takes, s: its DefaultExperiment ``stepSize`` when it
    declares ``canHandleVariableCommunicationStepSize="false"`` (a fixed-step export: 20-sim;
    FMI's default when the attribute is absent) or is a Simulink FMI Kit export
    (:func:`compiled_clock`); None for any other FMU."""
    cs = md.coSimulation
    if cs is None or (getattr(cs, "canHandleVariableCommunicationStepSize", True) and not compiled_clock(md)):
        return None
    step = experiment_value(md, "stepSize")
    return step if step is not None and step > 0 else None


def start_problem(name: str, md, start_s: float) -> str | None:
    """Why the FMU ``name`` cannot start at ``start_s``, or None: a Simulink FMI Kit export
    (:func:`compiled_clock`) runs its clock from its DefaultExperiment ``startTime``."""
    start = experiment_value(md, "startTime") or 0.0
    if not compiled_clock(md) or math.isclose(start, start_s, rel_tol=1e-12, abs_tol=1e-12):
        return None
    return (f"{name} is a Simulink FMI Kit export, whose clock starts at its DefaultExperiment startTime "
            f"{start:g} s whatever it is told: start the run there")


def sub_steps(step_s: float, fixed_s: float) -> int | None:
    """How many steps of ``fixed_s`` make one of ``step_s`` (None: not a whole number)."""
    ratio = step_s / fixed_s
    n = round(ratio)
    return n if n >= 1 and abs(ratio - n) <= 1e-9 * n else None


def fixed_step_problem(name: str, md, step_s: float) -> str | None:
    """Why the FMU ``name`` cannot run at the communication step ``step_s``, or None: a
    Simulink FMI Kit export (:func:`compiled_clock`) runs at its own step or a whole multiple
    of it, which the master takes in as many steps of the FMU's own size. (Another fixed-step
    FMU, ``canHandleVariableCommunicationStepSize="false"``, is taken at its own step where
    ``step_s`` is a whole multiple of it, else at ``step_s``: FMI asks only for a constant step,
    and an FMU that refuses it fails its first step with a hint naming its own.)"""
    fixed = fixed_step(md)
    if fixed is None or not compiled_clock(md) or sub_steps(step_s, fixed) is not None:
        return None
    return (f"{name} steps only at its own {fixed:g} s (a Simulink FMI Kit export, DefaultExperiment stepSize "
            f"{fixed:g} s), and {step_s:g} s is not a whole multiple of it: use a step of {fixed:g} s (or a whole "
            "multiple)")


def read_description(spec: FmuSpec):
    """The FMU's model description (FMPy's), or a CosimError naming the FMU."""
    from fmpy import read_model_description

    try:
        return read_model_description(str(spec.path), validate=False)
    except Exception as exc:  # noqa: BLE001 - FMPy raises plain exceptions for unreadable files
        raise CosimError(f"{spec.name}: {spec.path} is not a readable FMU ({exc})") from None


def open_unit(spec: FmuSpec, workdir: Path) -> FmuUnit:
    """The unit of an FMI 2.0 or FMI 3.0 co-simulation FMU (extracted into ``workdir``)."""
    md = read_description(spec)
    if md.fmiVersion == "2.0":
        return FmuUnit(spec, workdir, md)
    if md.fmiVersion.startswith("3."):
        return Fmu3Unit(spec, workdir, md)
    raise CosimError(f"{spec.name}: {spec.path} is an FMI {md.fmiVersion} FMU; this master runs FMI 2.0 and 3.0")


class FmuUnit:
    """One FMU instance behind FMPy's FMU2Slave or FMU2Model: the raw FMI calls, each status checked."""

    #: The prefix of the FMI functions' names.
    PREFIX = "fmi2"

    def __init__(self, spec: FmuSpec, workdir: Path, md=None):
        from fmpy import extract

        self.name = spec.name
        self.spec = spec
        self.md = read_description(spec) if md is None else md
        if self.md.fmiVersion != "2.0" and type(self) is FmuUnit:
            raise CosimError(f"{self.name}: {spec.path} is an FMI {self.md.fmiVersion} FMU; open it with open_unit")
        if self.md.coSimulation is None and self.md.modelExchange is None:
            raise CosimError(f"{self.name}: {spec.path} offers neither co-simulation nor model exchange")
        if self.md.coSimulation is None and self.PREFIX != "fmi2":
            raise CosimError(f"{self.name}: {spec.path} is an FMI {self.md.fmiVersion} FMU that offers model "
                             "exchange only; this master runs FMI 3.0 co-simulation and FMI 2.0 model exchange: "
                             "export it for co-simulation, or as FMI 2.0")
        #: "cs" (co-simulation, also when the FMU offers both) or "me" (model exchange only).
        self.kind = "cs" if self.md.coSimulation is not None else "me"
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.unzipdir = workdir / self.name
        extract(str(spec.path), str(self.unzipdir))
        #: ``(status, message)`` the FMU logged, the latest :data:`MAX_MESSAGES`.
        self.messages = MessageLog()
        self.fmu = None
        self.component = None
        self.failed = False

    # -- the raw layer --------------------------------------------------------------------
    def instantiate(self) -> None:
        from fmpy.fmi2 import FMU2Model, FMU2Slave

        callbacks = fmi_callbacks(self.messages)
        self._callbacks = callbacks  # the FMU keeps a pointer: keep it alive
        kind, interface = (FMU2Slave, self.md.coSimulation) if self.kind == "cs" else (FMU2Model, self.md.modelExchange)
        what = "model-exchange" if self.kind == "me" else "co-simulation"
        self._load(kind, interface.modelIdentifier, what, "fmi2Instantiate", callbacks=callbacks, loggingOn=True)

    def _load(self, kind, identifier: str, what: str, instantiate: str, **options) -> None:
        """FMPy's ``kind`` (FMU2Slave, FMU2Model, FMU3Slave) on the extracted FMU, instantiated with
        ``options``; a CosimError for no binary for this platform (a Windows-only export), a
        function missing from it, or the C call ``instantiate`` returning NULL."""
        try:
            self.fmu = kind(guid=self.md.guid, unzipDirectory=str(self.unzipdir), modelIdentifier=identifier,
                            instanceName=self.name)
        except Exception as exc:  # noqa: BLE001 - FMPy raises plain Exception, OSError or AttributeError here
            first = (str(exc).splitlines() or [type(exc).__name__])[0]
            platform = self._platform_note()
            raise CosimError(f"{self.name}: {self.spec.path}'s binary cannot be loaded as the {what} FMU its "
                             f"modelDescription.xml declares ({first.rstrip('.')})"
                             f"{': ' + platform if platform else ''}{self._tool_note()}") from None
        try:
            self.fmu.instantiate(**options)
        except Exception:  # noqa: BLE001 - FMPy raises a plain Exception when the instantiate call returns NULL
            self.fmu = None
            raise CosimError(f"{self.name}: {instantiate} failed{self.log_tail()}{self._tool_note()}") from None
        self.component = self.fmu.component

    def _platform_note(self) -> str:
        """Why the FMU has no binary for this platform (binaries for others only, or sources
        only: a source-code FMU), or "" when it has one."""
        import fmpy

        wanted = fmpy.platform if self.PREFIX == "fmi2" else fmpy.platform_tuple
        folder = self.unzipdir / "binaries"
        have = sorted(p.name for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
        if wanted in have:
            return ""
        what = f"it has binaries for {', '.join(have)} only, none for {wanted}" if have else "it carries no binary"
        if (self.unzipdir / "sources").is_dir():
            return f"{what}, but its C sources: build its {wanted} binary with `fmpy compile {self.spec.path}`"
        return f"{what}; export it for {wanted} (or with its sources)"

    def _tool_note(self) -> str:
        """What to say of an FMU that needs its exporting tool (``needsExecutionTool``)."""
        interface = self.md.coSimulation if self.kind == "cs" else self.md.modelExchange
        if not getattr(interface, "needsExecutionTool", False):
            return ""
        tool = f" ({self.md.generationTool})" if getattr(self.md, "generationTool", None) else ""
        return (f"; {self.spec.path} declares needsExecutionTool=\"true\": it runs only where the tool that "
                f"exported it{tool} is installed and licensed, so export it without tool coupling")

    def call(self, what: str, function, *args, variable: str | None = None):
        """Call an FMPy method; any failing status becomes a CosimError naming FMU and variable."""
        from fmpy.fmi1 import FMICallException

        try:
            return function(*args)
        except FMICallException as exc:
            self.fail(what, exc.status, variable)

    def fail(self, what: str, status: int, variable: str | None = None, hint: str = "") -> NoReturn:
        """Raise the CosimError of a call ``what`` that returned ``status`` (worse than warning),
        ``hint`` (what may be the cause) after what the FMU logged."""
        self.failed = status >= 3
        where = f" ({variable})" if variable else ""
        label = STATUS[status] if 0 <= status < len(STATUS) else str(status)
        raise CosimError(f"{self.name}: {what}{where} returned {label}{self.log_tail()}{hint}") from None

    # -- the calls the master makes, the same for FMI 2.0 and 3.0 ---------------------------
    def function_name(self, role: str, kind: str = "") -> str:
        """The C name of the call ``role`` (``"Get"``, ``"Set"``, ``"DoStep"``) for ``kind``."""
        return f"{self.PREFIX}{role}{kind}"

    def raw_get(self, kind: str):
        """``get(component, vrs, count, values) -> status`` for the values of ``kind``."""
        return self.raw(f"fmi2Get{kind}")

    def raw_set(self, kind: str):
        """``set(component, vrs, count, values) -> status`` for the values of ``kind``."""
        return self.raw(f"fmi2Set{kind}")

    def raw_step(self):
        """``step(component, t, h, no_set_state_prior) -> status`` (ctypes arguments)."""
        return self.raw("fmi2DoStep")

    def setup(self, start_s: float, stop_s: float, tolerance: float | None = None) -> None:
        """The experiment: fmi2SetupExperiment (before the parameters are set)."""
        self.call("fmi2SetupExperiment", self.fmu.setupExperiment, tolerance, start_s, stop_s)

    def enter_initialization(self) -> None:
        self.call("fmi2EnterInitializationMode", self.fmu.enterInitializationMode)

    def exit_initialization(self) -> None:
        self.call("fmi2ExitInitializationMode", self.fmu.exitInitializationMode)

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

    def log_tail(self) -> str:
        """The last three warnings or errors the FMU logged, first lines only, as ': a | b | c' (or empty)."""
        # The first line of each: an FMU may log a traceback (the CLI prints one line).
        worst = [m.strip().splitlines()[0].strip() for s, m in self.messages if s >= 1 and m.strip()][-3:]
        worst = [line if len(line) <= 300 else line[:297] + "..." for line in worst]
        return (": " + " | ".join(worst)) if worst else ""

    def terminated(self) -> bool:
        """After a doStep that returned fmi2Discard: whether the FMU asks to end the simulation
        (``fmi2GetBooleanStatus(fmi2Terminated)`` true; an FMU that cannot say: no)."""
        value = ctypes.c_int(0)
        try:
            function = self.raw("fmi2GetBooleanStatus", [ctypes.c_void_p, ctypes.c_int, ctypes.POINTER(ctypes.c_int)])
        except AttributeError:  # an FMU without the function
            return False
        status = function(self.component, 3, ctypes.byref(value))  # fmi2Terminated = 3
        return status <= 1 and bool(value.value)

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
            status = self.raw_get(kind)(ctypes.c_void_p(self.component), vrs, ctypes.c_size_t(len(vrs)), values)
            if status > 1:
                self.fail(self.function_name("Get", kind), status)

    def set(self, kind: str, vrs, values, names=None) -> None:
        if len(vrs):
            status = self.raw_set(kind)(ctypes.c_void_p(self.component), vrs, ctypes.c_size_t(len(vrs)), values)
            if status > 1:
                self.fail(self.function_name("Set", kind), status, ", ".join(names) if names else None)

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


#: FMI 3.0's name for each of the master's kinds (an FMI 3.0 Boolean is one byte, not an int).
FMI3_TYPES = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}


class Fmu3Unit(FmuUnit):
    """One FMI 3.0 co-simulation instance behind FMPy's FMU3Slave, making the calls of
    :class:`FmuUnit`: its Float64, Int32 and Boolean scalars are the master's Real, Integer and
    Boolean (the model description's types are renamed so; arrays and other types stay
    themselves, which the master refuses to connect), values move through the same buffers
    (Booleans converted to and from FMI 3.0's one-byte ``fmi3Boolean``), and fmi3DoStep's
    request to end the simulation (``terminateSimulation``, an ``earlyReturn``) is an error."""

    PREFIX = "fmi3"

    def __init__(self, spec: FmuSpec, workdir: Path, md=None):
        super().__init__(spec, workdir, md)
        kinds = {fmi3: kind for kind, fmi3 in FMI3_TYPES.items()}
        for v in self.md.modelVariables:
            if getattr(v, "dimensions", None):
                v.type = f"{v.type} array"
            elif v.type in kinds:
                v.type = kinds[v.type]
        self._start = (None, 0.0, None)

    def function_name(self, role: str, kind: str = "") -> str:
        return f"fmi3{role}{FMI3_TYPES.get(kind, kind)}"

    def terminated(self) -> bool:
        return False  # FMI 3.0 asks through fmi3DoStep's terminateSimulation (raw_step: an error)

    def instantiate(self) -> None:
        from fmpy.fmi3 import FMU3Slave

        def log(environment, status, category, message):
            self.messages.note(status, log_text(message))

        self._load(FMU3Slave, self.md.coSimulation.modelIdentifier, "FMI 3.0 co-simulation",
                   "fmi3InstantiateCoSimulation", loggingOn=True, logMessage=log)

    def raw_get(self, kind: str):
        function = self.raw(self.function_name("Get", kind))
        if kind != "Boolean":  # fmi3Get...(instance, vrs, nvr, values, nValues): scalars, nValues = nvr
            return lambda component, vrs, count, values: function(component, vrs, count, values, count)

        def get(component, vrs, count, values):
            one_byte = (ctypes.c_bool * len(values))()
            status = function(component, vrs, count, one_byte, count)
            values[:] = [int(b) for b in one_byte]
            return status

        return get

    def raw_set(self, kind: str):
        function = self.raw(self.function_name("Set", kind))
        if kind != "Boolean":
            return lambda component, vrs, count, values: function(component, vrs, count, values, count)
        return lambda component, vrs, count, values: function(
            component, vrs, count, (ctypes.c_bool * len(values))(*(bool(b) for b in values)), count)

    def raw_step(self):
        function = self.raw("fmi3DoStep")
        event, terminate, early, last = ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double()
        outputs = (ctypes.byref(event), ctypes.byref(terminate), ctypes.byref(early), ctypes.byref(last))
        no_prior = ctypes.c_bool(True)

        def step(component, now, h, _no_set_state_prior):
            status = function(component, now, h, no_prior, *outputs)
            if status <= 1 and (terminate.value or early.value):
                what = "asked to end the simulation" if terminate.value else "returned early"
                self.messages.note(3, f"fmi3DoStep {what} at t = {last.value:.6g} s")
                return 3
            return status

        return step

    def setup(self, start_s: float, stop_s: float, tolerance: float | None = None) -> None:
        self._start = (tolerance, start_s, stop_s)  # FMI 3.0 takes them on entering initialisation

    def enter_initialization(self) -> None:
        self.call("fmi3EnterInitializationMode", self.fmu.enterInitializationMode, *self._start)

    def exit_initialization(self) -> None:
        self.call("fmi3ExitInitializationMode", self.fmu.exitInitializationMode)
