"""A fixed-step co-simulation master on FMPy's FMU classes.

Two layers, kept apart:

- :class:`_Unit`, the thin FMI layer: one FMI 2.0 co-simulation instance (an
  :class:`fmpy.fmi2.FMU2Slave`), preallocated value-reference and value buffers, every
  call's status checked (FMPy raises on anything worse than a warning) and turned into a
  :class:`~ikf.core.errors.CosimError` that names the FMU, the call and what the FMU logged.
- :func:`run_system`, the Pythonic layer: checks a :class:`~ikf.cosim.system.System` against
  the FMUs' model descriptions (every problem collected first), orders the FMUs, runs
  them, and returns an immutable :class:`CosimResult`.

The calling sequence is FMI 2.0's: instantiate, setup experiment, set parameters, enter
initialisation mode, initial values of parameter connections and inputs, exit
initialisation mode; then per communication point ``t_k = start + k h``: for each FMU in
dependency order, set its inputs from the current outputs upstream and read its
outputs; record the row; ``doStep(t_k, h)`` on every FMU; finally terminate and free.

Sampled units (sensor, odometry, estimator) compute their outputs from the inputs at
``t_k`` (direct feedthrough, declared in their ModelStructure), so row ``k`` holds one
consistent sample: the plant at ``t_k``, the readings of the plant at ``t_k``, and the
estimate from them. FMUs are ordered by the feedthrough their ModelStructure declares;
an output without a ``dependencies`` attribute is taken to depend on every input.
"""

from __future__ import annotations

import ctypes
import math
import shutil
import signal
import tempfile
import threading
import time as _time
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np

from ikf.cosim.system import Connection, FmuSpec, Signal, System, connection_label, whole_steps_problem
from ikf.core.errors import CosimError

_STATUS = ["ok", "warning", "discard", "error", "fatal", "pending"]
_TYPES = ("Real", "Integer", "Boolean")


@dataclass(frozen=True, eq=False)
class CosimResult:
    """What a co-simulation produced.

    Attributes
    ----------
    time_s : ndarray, shape (T,)
        Communication points, s (``T = n_steps + 1``, start and stop included).
    values : Mapping[str, ndarray]
        ``"fmu.var"`` -> values at each communication point, shape (T,); read-only.
    metrics : Mapping[str, Metrics] or None
        Per estimate (and ``dead_reckoning``), against the truth, when one is mapped.
    truth : ndarray or None
        The truth signal (``offset + scale * var``), m.
    system : System
    wall_time_s : float
        Wall-clock time of the run (initialisation to termination), s.
    """

    time_s: np.ndarray
    values: Mapping[str, np.ndarray]
    metrics: Mapping | None
    truth: np.ndarray | None
    system: System
    wall_time_s: float

    def __reduce__(self):  # picklable (e.g. back from a worker process), values stay read-only
        return (_result, (self.time_s, dict(self.values), None if self.metrics is None else dict(self.metrics),
                          self.truth, self.system, self.wall_time_s))

    @property
    def real_time_factor(self) -> float:
        """Simulated time over wall-clock time."""
        return (self.time_s[-1] - self.time_s[0]) / self.wall_time_s if self.wall_time_s > 0 else math.inf

    def columns(self) -> dict[str, np.ndarray]:
        """``time_s``, the truth (if mapped) and every recorded variable, for a CSV."""
        out = {"time_s": self.time_s}
        if self.truth is not None:
            out["truth_m"] = self.truth
        out.update(self.values)
        return out

    def to_json(self) -> dict:
        """The figures, in the names of ``ikf run --json`` (``filters`` -> name -> metric)."""
        from ikf.estimation.metrics import METRIC_NAMES

        out = {"system": self.system.name, "steps": int(self.time_s.size), "step_s": self.system.step_s,
               "stop_s": self.system.stop_s,
               "truth": None if self.system.truth is None else str(self.system.truth)}
        if self.metrics is not None:
            out["filters"] = {name: {m: float(getattr(metrics, m)) for m in METRIC_NAMES}
                              for name, metrics in self.metrics.items()}
        return out


def _result(time_s, values, metrics, truth, system, wall_time_s) -> CosimResult:
    for array in (time_s, truth, *values.values()):
        if array is not None:
            array.setflags(write=False)
    return CosimResult(time_s, MappingProxyType(values), None if metrics is None else MappingProxyType(metrics),
                       truth, system, wall_time_s)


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


class _Unit:
    """One FMU instance behind FMPy's FMU2Slave: the raw FMI calls, each status checked."""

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
        if self.md.coSimulation is None:
            raise CosimError(f"{self.name}: {spec.path} is not a co-simulation FMU (it offers model exchange "
                             "only); export it for co-simulation")
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.unzipdir = workdir / self.name
        extract(str(spec.path), str(self.unzipdir))
        self.messages: list[tuple[int, str]] = []
        self.fmu = None
        self.component = None
        self.failed = False

    # -- the raw layer --------------------------------------------------------------------
    def instantiate(self) -> None:
        from fmpy.fmi2 import FMU2Slave

        callbacks = fmi_callbacks(self.messages)
        self._callbacks = callbacks  # the FMU keeps a pointer: keep it alive
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=str(self.unzipdir),
                             modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=self.name)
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
            self.failed = exc.status >= 3
            where = f" ({variable})" if variable else ""
            label = _STATUS[exc.status] if 0 <= exc.status < len(_STATUS) else str(exc.status)
            raise CosimError(f"{self.name}: {what}{where} returned {label}{self._log_tail()}") from None

    def _log_tail(self) -> str:
        # The first line of each: an FMU may log a traceback (the CLI prints one line).
        worst = [m.strip().splitlines()[0] for s, m in self.messages if s >= 1 and m.strip()][-3:]
        return (": " + " | ".join(line.strip() for line in worst)) if worst else ""

    def buffers(self, names: list[str], kind: str):
        """Value references and a value buffer (with a NumPy view) for ``names`` of ``kind``."""
        from fmpy.fmi2 import fmi2Boolean, fmi2Integer, fmi2Real, fmi2ValueReference

        ctype = {"Real": fmi2Real, "Integer": fmi2Integer, "Boolean": fmi2Boolean}[kind]
        vrs = (fmi2ValueReference * len(names))(*[self.variables[n].valueReference for n in names])
        values = (ctype * len(names))()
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

    def get_value(self, name: str) -> float:
        var = self.variables[name]
        vrs, values, _ = self.buffers([name], var.type)
        self.get(var.type, vrs, values)
        return float(values[0])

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


def _check(system: System, units: dict[str, _Unit]) -> None:
    """Every mismatch between the system and the FMUs, collected into one CosimError."""
    problems = []
    for spec in system.fmus:
        unit = units[spec.name]
        for key, value in spec.parameters.items():
            var = unit.variables.get(key)
            if var is None:
                problems.append(f"{spec.name}: no variable {key!r} (parameters: "
                                f"{', '.join(_names(unit, ('parameter',))) or 'none'})")
            elif var.causality not in ("parameter", "input"):
                problems.append(f"{spec.name}.{key} is an {var.causality}, not a parameter")
            elif not _fits(var.type, value):
                problems.append(f"{spec.name}.{key} is {var.type}; cannot set it to {value!r}"
                                + (" (an FMI Integer has 32 bits)" if var.type == "Integer" and type(value) is int
                                   else ""))
    for number, c in enumerate(system.connections, start=1):
        label = connection_label(number, c)
        src, dst = units[c.src_fmu], units[c.dst_fmu]
        src_name = c.difference_of or c.src_var
        s, d = src.variables.get(src_name), dst.variables.get(c.dst_var)
        if s is None:
            problems.append(f"{label}: {c.src_fmu} has no variable {src_name!r} (outputs: "
                            f"{', '.join(_names(src, ('output',))) or 'none'})")
        elif s.causality not in ("output", "calculatedParameter", "parameter"):
            problems.append(f"{label}: {c.src_fmu}.{src_name} is an {s.causality}, not an output")
        if d is None:
            problems.append(f"{label}: {c.dst_fmu} has no variable {c.dst_var!r} (inputs: "
                            f"{', '.join(_names(dst, ('input',))) or 'none'})")
        elif d.causality not in ("input", "parameter"):
            problems.append(f"{label}: {c.dst_fmu}.{c.dst_var} is an {d.causality}, not an input")
        if s is not None and d is not None:
            if s.type not in _TYPES or d.type not in _TYPES:
                problems.append(f"{label}: {s.type} and {d.type} variables are not supported")
            elif s.type != d.type:
                problems.append(f"{label}: mismatched types, {c.src_fmu}.{src_name} is {s.type} "
                                f"but {c.dst_fmu}.{c.dst_var} is {d.type}")
            elif s.type != "Real" and (c.offset != 0.0 or c.scale != 1.0 or c.difference_of):
                problems.append(f"{label}: offset, scale and der() apply to Real variables only, "
                                f"{c.src_fmu}.{src_name} is {s.type}")
            elif d.causality == "parameter" and c.difference_of:
                problems.append(f"{label}: a parameter cannot take a finite difference")
    # An estimate whose inputs are not fed runs on their start values: garbage, not an error
    # an FMU can see. (Other FMUs may leave inputs at their start, e.g. the rig's drive.)
    if system.estimates is not None:
        for name in system.estimates:
            if "x_hat" not in units[name].variables:
                problems.append(f"estimates: {name} has no output 'x_hat'")
    connected = {(c.dst_fmu, c.dst_var) for c in system.connections}
    for name in _estimate_names(system, units):
        missing = [v.name for v in units[name].md.modelVariables
                   if v.causality == "input" and (name, v.name) not in connected]
        if missing:
            problems.append(f"estimate {name}: input{'s' if len(missing) > 1 else ''} "
                            f"{', '.join(missing)} {'are' if len(missing) > 1 else 'is'} not connected "
                            f"(add e.g. [[connections]] from = \"FMU.OUTPUT\", to = \"{name}.{missing[0]}\")")
    for label, signal in (("truth", system.truth),):
        if signal is not None:
            var = units[signal.fmu].variables.get(signal.var)
            if var is None or var.type != "Real":
                problems.append(f"{label} {signal}: {signal.fmu} has no Real variable {signal.var!r}")
    for item in system.record:
        fmu, var = item.split(".", 1)
        if fmu not in units or var not in units[fmu].variables:
            problems.append(f"record {item!r}: no such FMU variable")
    if problems:
        raise CosimError("the system does not fit its FMUs: " + "; ".join(problems))


#: What a parameter value of each FMI type may be (bool is an int in Python: kept apart).
_INTEGER_RANGE = (-2 ** 31, 2 ** 31 - 1)


def _fits(kind: str, value) -> bool:
    """Whether ``value`` from a system file can be set to an FMI variable of ``kind`` unchanged."""
    if kind == "Real":
        return type(value) in (int, float)
    if kind == "Integer":
        return type(value) is int and _INTEGER_RANGE[0] <= value <= _INTEGER_RANGE[1]
    return kind == "Boolean" and type(value) is bool


def _estimate_names(system: System, units: dict[str, _Unit]) -> tuple[str, ...]:
    """The FMUs whose ``x_hat`` is an estimate: ``system.estimates``, else every FMU with that output."""
    if system.estimates is not None:
        return tuple(system.estimates)
    return tuple(n for n, u in units.items() if "x_hat" in u.variables and u.variables["x_hat"].causality == "output")


def _names(unit: _Unit, causalities) -> list[str]:
    return [v.name for v in unit.md.modelVariables if v.causality in causalities]


def _order(system: System, units: dict[str, _Unit]) -> list[str]:
    """FMU names so that an FMU comes after those feeding its direct-feedthrough inputs."""
    feeds = {name: set() for name in units}
    for number, c in enumerate(system.connections, start=1):
        dst = units[c.dst_fmu]
        if dst.variables[c.dst_var].causality != "input":
            continue
        target = dst.variables[c.dst_var]
        if c.src_fmu == c.dst_fmu:  # a loop inside one FMU: only through its own feedthrough
            source = dst.variables[c.difference_of or c.src_var]
            output = next((o for o in dst.md.outputs if o.variable is source), None)
            if output is not None and (output.dependencies is None or target in output.dependencies):
                raise CosimError(f"algebraic loop: {connection_label(number, c)} feeds {c.src_fmu}'s output "
                                 f"{source.name} back into its input {target.name}, on which it depends directly")
            continue
        for output in dst.md.outputs:
            if output.dependencies is None or target in output.dependencies:
                feeds[c.dst_fmu].add(c.src_fmu)
                break
    order, done = [], set()
    pending = [spec.name for spec in system.fmus]
    while pending:
        ready = [n for n in pending if feeds[n] <= done]
        if not ready:
            raise CosimError(f"algebraic loop: {', '.join(pending)} feed each other through direct feedthrough; "
                             "break the loop with an FMU without feedthrough (e.g. the plant)")
        for n in ready:
            order.append(n)
            done.add(n)
            pending.remove(n)
    return order


class _Plan:
    """Per FMU: buffers for its connected inputs and all its outputs, and where inputs come from."""

    def __init__(self, unit: _Unit, system: System):
        self.unit = unit
        self.inputs = {kind: [] for kind in _TYPES}  # kind -> [(connection, source name)]
        for c in system.connections:
            if c.dst_fmu == unit.name and unit.variables[c.dst_var].causality == "input":
                self.inputs[unit.variables[c.dst_var].type].append(c)
        self.in_buffers = {k: unit.buffers([c.dst_var for c in cs], k) for k, cs in self.inputs.items()}
        self.outputs = {k: [v.name for v in unit.md.modelVariables if v.causality == "output" and v.type == k]
                        for k in _TYPES}
        self.out_buffers = {k: unit.buffers(names, k) for k, names in self.outputs.items()}


def run_system(system: System) -> CosimResult:
    """Run a co-simulation (fixed step) and return what it recorded.

    Raises
    ------
    CosimError
        For a system that does not fit its FMUs (all problems listed), an FMU that is not
        FMI 2.0 co-simulation, an algebraic loop, or any FMI call that fails (naming the
        FMU, the call, the variable where there is one, and what the FMU logged).
    """
    workdir = Path(tempfile.mkdtemp(prefix="ikf_cosim_"))
    units: dict[str, _Unit] = {}
    try:
        for spec in system.fmus:
            units[spec.name] = _Unit(spec, workdir)
        _check(system, units)
        order = _order(system, units)
        _check_size(system, units)
        started = _time.perf_counter()
        with _Interrupts() as interrupts:
            for spec in system.fmus:
                units[spec.name].instantiate()
            result = _simulate(system, units, order, interrupts.check)
        wall = _time.perf_counter() - started
    finally:
        for unit in units.values():
            unit.free()
        shutil.rmtree(workdir, ignore_errors=True)
    time_s, values = result
    truth, metrics = _metrics(system, units, values)
    frozen = {}
    for key, array in values.items():
        array.setflags(write=False)
        frozen[key] = array
    time_s.setflags(write=False)
    return CosimResult(time_s, MappingProxyType(frozen), metrics, truth, system, wall)


#: The most values a run records in memory (float64): 2 GiB.
MAX_RECORDED_VALUES = 2 ** 28


def _check_size(system: System, units: dict[str, _Unit]) -> None:
    """Refuse, before any FMU runs, a run whose recording would not fit :data:`MAX_RECORDED_VALUES`."""
    per_point = sum(1 for u in units.values() for v in u.md.modelVariables if v.causality == "output")
    per_point += sum(1 for c in system.connections if units[c.dst_fmu].variables[c.dst_var].causality == "input")
    points = system.n_steps + 1
    if points * max(per_point, 1) > MAX_RECORDED_VALUES:
        raise CosimError(f"{system.n_steps:.4g} steps of {system.step_s:g} s from {system.start_s:g} s to "
                         f"{system.stop_s:g} s would record {points * per_point:.3g} values "
                         f"({points * per_point * 8 / 2 ** 30:.3g} GiB), more than the "
                         f"{MAX_RECORDED_VALUES * 8 / 2 ** 30:g} GiB a run may hold: use a larger step or an "
                         "earlier stop")


class _Interrupts:
    """Ctrl-C during a run, noted by a signal handler and acted on by the master between steps.

    Python's default handler raises KeyboardInterrupt wherever the interpreter is, which in
    a co-simulation is mostly inside a Python FMU's code: its guards catch it and the run
    goes on (or pythonfmu releases the instance under the C wrapper). The master raises it
    itself, from its own loop, so the FMUs are terminated and freed in order.
    """

    def __enter__(self):
        self.pending, self.previous = False, None
        if threading.current_thread() is threading.main_thread() \
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self.previous = signal.signal(signal.SIGINT, self._note)
        return self

    def _note(self, signum, frame) -> None:
        self.pending = True

    def check(self) -> None:
        if self.pending:
            raise KeyboardInterrupt

    def __exit__(self, *exc) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)


def _simulate(system: System, units: dict[str, _Unit], order: list[str], interrupted=lambda: None):
    h, t0, n = system.step_s, system.start_s, system.n_steps
    if n < 1:
        raise CosimError(f"the system runs {system.stop_s - system.start_s} s with step {h} s: no whole step")
    for spec in system.fmus:
        unit = units[spec.name]
        unit.call("fmi2SetupExperiment", unit.fmu.setupExperiment, None, t0, system.stop_s)
        for key, value in spec.parameters.items():
            unit.set_value(key, value)
        unit.call("fmi2EnterInitializationMode", unit.fmu.enterInitializationMode)
    plans = {name: _Plan(units[name], system) for name in order}
    # Parameter connections: set once, in initialisation mode, in dependency order.
    for name in order:
        for c in system.connections:
            if c.dst_fmu == name and units[name].variables[c.dst_var].causality == "parameter":
                value = units[c.src_fmu].get_value(c.src_var)
                units[name].set_value(c.dst_var, c.offset + c.scale * value if units[name].variables[
                    c.dst_var].type == "Real" else value)
    previous: dict[tuple[str, str], float] = {}

    def propagate(k: int, rows: dict | None):
        for name in order:
            plan = plans[name]
            unit = plan.unit
            for kind, connections in plan.inputs.items():
                if not connections:
                    continue
                vrs, buffer, view = plan.in_buffers[kind]
                for i, c in enumerate(connections):
                    source = plans[c.src_fmu]
                    diff = c.difference_of
                    value = source.value(diff or c.src_var)
                    if diff is not None:  # backward difference: causal, 0 at the first point
                        key = (c.src_fmu, diff)
                        value = 0.0 if k == 0 else (value - previous[key]) / h
                    buffer[i] = c.offset + c.scale * value if kind == "Real" else value
                unit.set(kind, vrs, buffer, [c.dst_var for c in connections])
            for kind in _TYPES:
                vrs, buffer, _ = plan.out_buffers[kind]
                unit.get(kind, vrs, buffer)
        if rows is not None:
            for name in order:
                plan = plans[name]
                for kind in _TYPES:
                    if plan.outputs[kind]:
                        rows[name, kind][k] = plan.out_buffers[kind][2]
                    if plan.inputs[kind]:
                        rows[name, "in" + kind][k] = plan.in_buffers[kind][2]
        for c in system.connections:
            if c.difference_of is not None:
                previous[c.src_fmu, c.difference_of] = plans[c.src_fmu].value(c.difference_of)

    for plan in plans.values():
        plan.value = _reader(plan)
    propagate(0, None)  # initial values of the inputs, in initialisation mode
    for name in order:
        unit = units[name]
        unit.call("fmi2ExitInitializationMode", unit.fmu.exitInitializationMode)
    rows = {}
    for name, plan in plans.items():
        for kind in _TYPES:
            if plan.outputs[kind]:
                rows[name, kind] = np.empty((n + 1, len(plan.outputs[kind])))
            if plan.inputs[kind]:
                rows[name, "in" + kind] = np.empty((n + 1, len(plan.inputs[kind])))
    previous.clear()
    step_order = [units[name] for name in order]
    for k in range(n + 1):
        t = t0 + k * h
        interrupted()
        propagate(k, rows)
        if k == n:
            break
        for unit in step_order:
            unit.call(f"fmi2DoStep at t = {t:.6g} s with step size {h:g} s", unit.fmu.fmi2DoStep,
                      unit.component, t, h, 1)
    time_s = t0 + np.arange(n + 1) * h
    values = {}
    for name in order:
        plan = plans[name]
        for kind in _TYPES:
            for j, var in enumerate(plan.outputs[kind]):
                values[f"{name}.{var}"] = rows[name, kind][:, j].copy()
            for j, c in enumerate(plan.inputs[kind]):
                values[f"{name}.{c.dst_var}"] = rows[name, "in" + kind][:, j].copy()
    return time_s, values


def _reader(plan: _Plan):
    """A function reading the last fetched value of one of the plan's outputs by name."""
    index = {}
    for kind in _TYPES:
        for j, var in enumerate(plan.outputs[kind]):
            index[var] = (plan.out_buffers[kind][2], j)
    unit = plan.unit

    def value(name):
        if name in index:
            array, j = index[name]
            return float(array[j])
        return unit.get_value(name)  # a parameter used as a source

    return value


def _metrics(system: System, units: dict[str, _Unit], values: dict):
    """Metrics of every estimate against the truth, as ``ikf run`` computes them."""
    if system.truth is None:
        return None, None
    from ikf.estimation.metrics import compute_metrics

    signal: Signal = system.truth
    key = f"{signal.fmu}.{signal.var}"
    if key not in values:
        raise CosimError(f"truth {signal}: is not an output of {signal.fmu}")
    truth = signal.offset + signal.scale * values[key]
    metrics = {}
    for name in _estimate_names(system, units):
        unit = units[name]
        steps = truth.size
        # Per-bin figures by the bin of the *reading*, as ikf.estimation.study's metrics: ``bin``
        # is the bin whose R was used, which for noise_mode 1 is the predicted position's.
        bins = values.get(f"{name}.reading_bin", values.get(f"{name}.bin", np.full(steps, -1.0))).astype(np.intp)
        observed = values.get(f"{name}.observed", np.ones(steps)).astype(bool)
        n_bins = sum(1 for v in unit.variables if v.startswith("std_v["))
        metrics[name] = compute_metrics(values[f"{name}.x_hat"], truth, bins, n_bins, observed)
        if "dead_reckoning" not in metrics and f"{name}.x_dr" in values:
            metrics["dead_reckoning"] = compute_metrics(values[f"{name}.x_dr"], truth, bins, n_bins,
                                                        np.zeros(steps, dtype=bool))
    return truth, MappingProxyType(metrics)


def paper_cosim(seed: int, workdir, *, run: int = 0, table=None, sensor=None) -> CosimResult:
    """The paper's scenario as a co-simulation: the rig, sensor, odometry and two estimators.

    Builds the rig (paper motion), sensor and odometry FMUs (``seed``, ``run``) and the
    estimator FMU into ``workdir``, runs the estimator twice, as ``proposed`` (R per
    bin) and ``conventional`` (constant pooled R), from the scenario's start with
    ``P0 = (0.01 m)^2`` and the odometry model's Q, and writes the set-up as
    ``paper.toml`` there. Run ``run`` of seed ``seed`` equals run ``run`` of
    ``ikf.estimation.study.run_study(StudyConfig(rig, runs > run, seed=seed))``.
    """
    from ikf.cosim.build import build_fmu
    from ikf.cosim.system import to_toml
    from ikf.core.scenarios import PaperScenario

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    paths = {kind: build_fmu(kind, workdir / f"{kind}.fmu", sensor=sensor, table=table)
             for kind in ("rig", "sensor", "odometry", "estimator")}
    system = paper_system(paths, seed, run, PaperScenario())
    (workdir / "paper.toml").write_text(to_toml(system.to_dict(relative_to=workdir)), encoding="utf-8")
    return run_system(system)


def paper_system(paths: dict, seed: int, run: int, scenario) -> System:
    """The paper's set-up as a :class:`System` over already built FMUs (``paths[kind]``)."""
    time_s, _ = scenario.drive()
    fmus = (FmuSpec("rig", Path(paths["rig"]), {"mode": 1}),
            FmuSpec("sensor", Path(paths["sensor"]), {"seed": int(seed), "run": int(run)}),
            FmuSpec("odometry", Path(paths["odometry"]), {"seed": int(seed), "run": int(run)}),
            FmuSpec("proposed", Path(paths["estimator"]), {"noise_mode": 1, "x0": scenario.start_m}),
            FmuSpec("conventional", Path(paths["estimator"]), {"noise_mode": 0, "x0": scenario.start_m}))
    connections = [Connection("rig", "x", "sensor", "distance"), Connection("rig", "v", "odometry", "v_true")]
    for est in ("proposed", "conventional"):
        connections += [Connection("odometry", "v_odo", est, "v_odo"),
                        Connection("sensor", "voltage", est, "ir_voltage")]
    return System("paper", fmus, tuple(connections), scenario.dt_s, float(time_s[-1]), 0.0,
                  Signal("rig", "x_ref"), ("proposed", "conventional"))


def quick_system(plant, position: str, workdir, *, velocity: str | None = None, offset: float = 0.0,
                 scale: float = 1.0, stop: float | None = None, step: float | None = None, seed: int = 0,
                 table=None, sensor=None) -> System:
    """Wire the sensor, odometry and estimator around any plant FMU with a position output.

    ``distance = offset + scale * position`` feeds the sensor; the velocity output (or,
    without one, the position's backward finite difference), times ``scale``, feeds the
    odometry; the estimator starts at the plant's initial distance and is measured
    against that same distance. Stop time and step default to the plant's
    DefaultExperiment (else 10 s and 0.01 s).
    """
    from fmpy import read_model_description

    from ikf.cosim.build import build_fmu

    plant = Path(plant)
    if not plant.is_file():
        raise CosimError(f"{plant}: no such plant FMU")
    try:
        md = read_model_description(str(plant), validate=False)
    except Exception as exc:  # noqa: BLE001 - FMPy raises plain exceptions for unreadable files
        raise CosimError(f"plant: {plant} is not a readable FMU ({exc})") from None
    experiment = md.defaultExperiment
    if stop is None:
        stop = float(experiment.stopTime) if experiment is not None and experiment.stopTime else 10.0
    if step is None:
        step = float(experiment.stepSize) if experiment is not None and experiment.stepSize else 0.01
    problem = whole_steps_problem(0.0, float(stop), float(step))
    if problem:
        raise CosimError(f"--stop/--step: {problem}")
    workdir = Path(workdir)
    paths = {kind: build_fmu(kind, workdir / f"{kind}.fmu", sensor=sensor, table=table)
             for kind in ("sensor", "odometry", "estimator")}
    fmus = (FmuSpec("plant", plant, {}),
            FmuSpec("sensor", paths["sensor"], {"seed": int(seed)}),
            FmuSpec("odometry", paths["odometry"], {"seed": int(seed)}),
            FmuSpec("estimator", paths["estimator"], {}))
    speed = velocity if velocity is not None else f"der({position})"
    connections = (Connection("plant", position, "sensor", "distance", offset, scale),
                   Connection("plant", speed, "odometry", "v_true", 0.0, scale),
                   Connection("plant", position, "estimator", "x0", offset, scale),
                   Connection("odometry", "v_odo", "estimator", "v_odo"),
                   Connection("sensor", "voltage", "estimator", "ir_voltage"))
    return System("quick", fmus, connections, float(step), float(stop), 0.0,
                  Signal("plant", position, offset, scale), ("estimator",))
