"""The generic fixed-step co-simulation master, on the FMI layer of :mod:`ikf.cosim.fmi`.

Three parts, kept apart: :mod:`ikf.cosim.fmi` (one FMU instance, raw calls, statuses),
this module, and the project's own set-ups (:mod:`ikf.cosim.setups`: the paper's
scenario, any plant wired to the sensor, odometry and estimator) and metrics
(:mod:`ikf.cosim.estimates`). :func:`run_system` checks a :class:`~ikf.cosim.system.System` against
  the FMUs' model descriptions (every problem collected first), orders the FMUs, runs
  them, and returns an immutable :class:`CosimResult`.

A run streams: rows are handed on in chunks of :data:`CHUNK_ROWS` communication points,
to the output CSV (written beside its final name and renamed when the run succeeds, so
an interrupted or failed run leaves no file), to the evaluation's running sums, and, only
when asked to (``record=True``, the default of the Python API), to arrays kept in
memory (refused up front beyond :data:`MAX_RECORDED_VALUES`). Without recording, the
memory a run takes does not depend on its number of steps. A run that would take longer
than ``max_wall_s`` (default :data:`ikf.core.pace.MAX_WALL_S`, a day) is refused: before
any FMU runs if even the fastest master step (:data:`MIN_STEP_COST_S` per FMU) would
take that long, else after its first half second of stepping, from the measured pace
(:class:`ikf.core.pace.Pace`).

The calling sequence is FMI 2.0's (an FMI 3.0 FMU's the same, its start and stop time given
on entering initialisation, :class:`ikf.cosim.fmi.Fmu3Unit`): instantiate, setup experiment,
set parameters, enter initialisation mode, initial values of parameter connections and inputs, exit
initialisation mode; then per communication point ``t_k = start + k h``: for each FMU in
dependency order, set its inputs from the current outputs upstream and read its
outputs; record the row; ``doStep(t_k, h)`` on every FMU (one that steps only at its own
fixed size, :func:`~ikf.cosim.fmi.fixed_step`, as many steps of that size as make up ``h``);
finally terminate and free. A step that returns ``fmi2Warning`` is noted
(:attr:`CosimResult.notes`); ``fmi2Discard`` ends the run at ``t_k`` with the rows so far
handed on, as the result (:attr:`CosimResult.stopped`) when the FMU then says it ends the
simulation (``fmi2Terminated``) and logged no error in the step, else as an error; a worse
status is an error.

An FMU that offers FMI 2.0 model exchange only (no co-simulation) runs behind the same
loop: :class:`~ikf.cosim.model_exchange.ModelExchangeStepper` gives it a ``doStep`` of the
same signature, which integrates its states with CVode from ``t_k`` to ``t_k + h`` with its
inputs held (zero-order hold), handling its time, state and step events. After
``fmi2ExitInitializationMode`` it goes through the initial event iteration into
continuous-time mode. An FMU that offers both runs as co-simulation.

Sampled units (sensor, odometry, estimator) compute their outputs from the inputs at
``t_k`` (direct feedthrough, declared in their ModelStructure), so row ``k`` holds one
consistent sample: the plant at ``t_k``, the readings of the plant at ``t_k``, and the
estimate from them. FMUs are ordered by the feedthrough their ModelStructure declares;
an output without a ``dependencies`` attribute is taken to depend on every input.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import graphlib
import math
import signal
import threading
import time as _time
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Callable, Mapping, Protocol

import numpy as np

from ikf.core.errors import CosimError
from ikf.cosim.fmi import (CTYPES, TYPES, FmuUnit, declared_unit, experiment_value, fixed_step, fixed_step_problem,
                           open_unit, same_unit, start_problem, sub_steps)
from ikf.cosim.model_exchange import ModelExchangeStepper, integration_tolerance
from ikf.cosim.system import System, connection_label
from ikf.core.pace import MAX_WALL_S, Pace, check_floor

#: Communication points held in memory at a time before they go on to the file, the
#: evaluation and (when recorded) the result's arrays.
CHUNK_ROWS = 1024
#: The most values a recorded run holds in memory (float64): 2 GiB.
MAX_RECORDED_VALUES = 2 ** 28
#: Below any master step measured here, per FMU (a native FMU's doStep and get/set through
#: FMPy with this master's bookkeeping take several times this): the floor of the
#: estimate made before any FMU runs, s.
MIN_STEP_COST_S = 2e-6
#: What to change when a run is refused as too long.
_TOO_LONG = "use a larger step or an earlier stop, or raise the limit (ikf cosim --max-hours)"


@dataclass(frozen=True, eq=False)
class CosimResult:
    """What a co-simulation produced.

    Attributes
    ----------
    time_s : ndarray, shape (T,), or None
        Communication points, s (``T = n_steps + 1``, start and stop included); None for
        a run that was not recorded in memory (``record=False``).
    values : Mapping[str, ndarray]
        ``"fmu.var"`` -> values at each communication point, shape (T,); read-only; empty
        for a run that was not recorded.
    metrics : Mapping[str, Metrics] or None
        Per estimate (and ``dead_reckoning``), against the truth, when one is mapped.
    truth : ndarray or None
        The truth signal (``offset + scale * var``), m (None if not recorded).
    system : System
    wall_time_s : float
        Wall-clock time of the run (initialisation to termination), s.
    points : int
        Communication points run (``T``).
    end_s : float
        The last communication point, s.
    output : Path or None
        The CSV the rows were streamed to.
    notes : tuple of str
        One line each of what the run did not stop for but a user should know (an FMU whose
        ``fmi2DoStep`` returned ``fmi2Warning``: how often, the first time and its log).
    stopped : str or None
        Why the run ended before the stop time (a co-simulation FMU's ``fmi2DoStep`` returned
        ``fmi2Discard`` and the FMU ends the simulation, ``fmi2Terminated``), None if it ran to
        the stop; the rows up to ``end_s`` are the result.
    """

    time_s: np.ndarray | None
    values: Mapping[str, np.ndarray]
    metrics: Mapping | None
    truth: np.ndarray | None
    system: System
    wall_time_s: float
    points: int
    end_s: float
    output: Path | None = None
    notes: tuple = ()
    stopped: str | None = None

    def __reduce__(self):  # picklable (e.g. back from a worker process), values stay read-only
        return (_result, (self.time_s, dict(self.values), None if self.metrics is None else dict(self.metrics),
                          self.truth, self.system, self.wall_time_s, self.points, self.end_s, self.output,
                          self.notes, self.stopped))

    @property
    def real_time_factor(self) -> float:
        """Simulated time over wall-clock time."""
        return (self.end_s - self.system.start_s) / self.wall_time_s if self.wall_time_s > 0 else math.inf

    def to_columns(self) -> dict[str, np.ndarray]:
        """``time_s``, the truth (if mapped) and every recorded variable, for a CSV."""
        if self.time_s is None:
            raise CosimError("the run was not recorded in memory (record=False)"
                             + (f"; its rows are in {self.output}" if self.output is not None else ""))
        out = {"time_s": self.time_s}
        if self.truth is not None:
            out["truth_m"] = self.truth
        out.update(self.values)
        return out

    def to_pandas(self):
        """:meth:`to_columns` as a :class:`pandas.DataFrame` indexed by ``time_s`` (needs pandas)."""
        from ikf.text import pandas_module

        pandas = pandas_module()
        return pandas.DataFrame(self.to_columns()).set_index("time_s")

    def to_json(self) -> dict:
        """The figures, in the names of ``ikf run --json`` (``filters`` -> name -> metric)."""
        from ikf.estimation.metrics import METRIC_NAMES

        out = {"system": self.system.name, "steps": int(self.points), "step_s": self.system.step_s,
               "stop_s": self.system.stop_s,
               "truth": None if self.system.truth is None else str(self.system.truth)}
        if self.metrics is not None:
            out["filters"] = {name: {m: float(getattr(metrics, m)) for m in METRIC_NAMES}
                              for name, metrics in self.metrics.items()}
        if self.notes:
            out["notes"] = list(self.notes)
        if self.stopped is not None:
            out["stopped"] = self.stopped
        return out


def _result(time_s, values, metrics, truth, system, wall_time_s, points, end_s, output=None, notes=(),
            stopped=None) -> CosimResult:
    for array in (time_s, truth, *values.values()):
        if array is not None:
            array.setflags(write=False)
    if time_s is not None and time_s.size != points:  # a run that stopped early: the rows it has
        time_s, truth = time_s[:points], None if truth is None else truth[:points]
        values = {name: array[:points] for name, array in values.items()}
    return CosimResult(time_s, MappingProxyType(values), None if metrics is None else MappingProxyType(metrics),
                       truth, system, wall_time_s, points, end_s, output, tuple(notes), stopped)


def _check(system: System, units: dict[str, FmuUnit], evaluation: Evaluation | None) -> None:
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
                problems.append(f"{spec.name}.{key} is {_a(var.causality)}, not a parameter")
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
                            f"{_listing(_names(src, ('output',)))}){_close(src_name, _names(src, READABLE))}")
        elif s.causality not in READABLE:
            problems.append(f"{label}: {c.src_fmu}.{src_name} is {_a(s.causality)}, not an output or a local variable")
        if d is None:
            settable = _names(dst, ("input", "parameter"))
            problems.append(f"{label}: {c.dst_fmu} has no variable {c.dst_var!r} (inputs: "
                            f"{_listing(_names(dst, ('input',)))}){_close(c.dst_var, settable)}")
        elif d.causality not in ("input", "parameter"):
            problems.append(f"{label}: {c.dst_fmu}.{c.dst_var} is {_a(d.causality)}, not an input")
        if s is not None and d is not None:
            if s.type not in TYPES or d.type not in TYPES:
                problems.append(f"{label}: {s.type} and {d.type} variables are not supported")
            elif s.type != d.type:
                problems.append(f"{label}: mismatched types, {c.src_fmu}.{src_name} is {s.type} "
                                f"but {c.dst_fmu}.{c.dst_var} is {d.type}")
            elif s.type != "Real" and (c.offset != 0.0 or c.scale != 1.0 or c.difference_of):
                problems.append(f"{label}: offset, scale and der() apply to Real variables only, "
                                f"{c.src_fmu}.{src_name} is {s.type}")
            elif d.causality == "parameter" and c.difference_of:
                problems.append(f"{label}: a parameter cannot take a finite difference")
            elif c.offset == 0.0 and c.scale == 1.0 and s.type == "Real":  # no conversion: the units must agree
                unit = _derivative_unit(declared_unit(s)) if c.difference_of else declared_unit(s)
                takes = declared_unit(d)
                if unit and takes and not same_unit(unit, src.md, takes, dst.md):
                    what = f"der({src_name})" if c.difference_of else src_name
                    problems.append(f"{label}: {c.src_fmu}.{what} is in {unit} but {c.dst_fmu}.{c.dst_var} takes "
                                    f"{takes}; connect a variable of that unit (or convert with offset and scale)")
    for number, c in enumerate(system.connections, start=1):
        d = units[c.dst_fmu].variables.get(c.dst_var)
        # FMPy reads a missing variability as "continuous", an Integer's or Boolean's too: they are discrete.
        discrete = d is not None and (d.variability != "continuous" or d.type != "Real")
        if units[c.dst_fmu].kind == "me" and d is not None and d.causality == "input" and discrete:
            kind = d.variability if d.type == "Real" else f"{d.type} (discrete)"
            problems.append(f"{connection_label(number, c)}: {c.dst_fmu}.{c.dst_var} is {_a(kind)} input of a "
                            "model-exchange FMU; the master sets inputs in continuous-time mode, where FMI 2.0 "
                            "allows continuous inputs only")
    for spec in system.fmus:
        problem = fixed_step_problem(spec.name, units[spec.name].md, system.step_s)
        if problem:
            problems.append(f"[system] step {system.step_s:g} s: {problem}")
        problem = start_problem(spec.name, units[spec.name].md, system.start_s)
        if problem:
            problems.append(f"[system] start {system.start_s:g} s: {problem}")
    truth = system.truth
    if truth is not None:
        var = units[truth.fmu].variables.get(truth.var)
        if var is None or var.type != "Real":
            problems.append(f"truth {truth}: {truth.fmu} has no Real variable {truth.var!r}")
        elif var.causality not in READABLE and not any(c.dst_fmu == truth.fmu and c.dst_var == truth.var
                                                        for c in system.connections):
            problems.append(f"truth {truth}: {truth.fmu}.{truth.var} is {_a(var.causality)}, not an output or "
                            "a local variable")
    for item in system.record:
        fmu, var = item.split(".", 1)
        if fmu not in units or var not in units[fmu].variables:
            problems.append(f"record {item!r}: no such FMU variable")
        elif units[fmu].variables[var].type not in TYPES:
            problems.append(f"record {item!r}: {units[fmu].variables[var].type} variables are not supported")
    if evaluation is not None:
        problems += evaluation.problems(system, _variables(units))
    if problems:
        raise CosimError("the system does not fit its FMUs: " + "; ".join(problems))


#: Causalities whose values a connection, the truth or ``record`` may read: an exporting
#: tool (OpenModelica, Dymola) leaves a model's states and most of its variables ``local``,
#: which FMI lets fmi2GetReal (fmi3GetFloat64) read after every step.
READABLE = ("output", "local", "calculatedParameter", "parameter")


def _with_exported_derivatives(system: System, units: dict[str, FmuUnit]) -> System:
    """``system`` with each ``der(x)`` source that its FMU exports under that name read as
    that variable (:attr:`~ikf.cosim.system.Connection.exported`), not as a finite difference."""
    connections = tuple(c._replace(exported=True) if c.difference_of is not None and c.src_fmu in units
                        and c.src_var in units[c.src_fmu].variables else c for c in system.connections)
    return dataclasses.replace(system, connections=connections) if connections != system.connections else system


def _a(causality: str) -> str:
    return f"{'an' if causality[:1].lower() in 'aeiou' else 'a'} {causality}"


def _read_each_step(system: System, unit: FmuUnit) -> list[str]:
    """The variables of ``unit`` that are not outputs but that the system reads and records
    at every communication point, in the FMU's order: the local variables connections read
    (a parameter source is read once, when needed), and the truth and ``record``'s variables."""
    name = unit.name
    sources = {c.difference_of or c.src_var for c in system.connections if c.src_fmu == name}
    wanted = {var for var in sources if getattr(unit.variables.get(var), "causality", None) == "local"}
    if system.truth is not None and system.truth.fmu == name:
        wanted.add(system.truth.var)
    wanted.update(item.split(".", 1)[1] for item in system.record if item.split(".", 1)[0] == name)
    return [v.name for v in unit.md.modelVariables
            if v.name in wanted and v.causality != "output" and v.causality in READABLE and v.type in TYPES]


def _derivative_unit(unit: str | None) -> str | None:
    """The unit of a variable's time derivative (``m`` -> ``m/s``, ``m/s`` -> ``m/s2``)."""
    if not unit:
        return None
    return unit[:-2] + "/s2" if unit.endswith("/s") else f"{unit}/s"


#: What a parameter value of each FMI type may be (bool is an int in Python: kept apart).
_INTEGER_RANGE = (-2 ** 31, 2 ** 31 - 1)


def _fits(kind: str, value) -> bool:
    """Whether ``value`` from a system file can be set to an FMI variable of ``kind`` unchanged."""
    if kind == "Real":
        return type(value) in (int, float)
    if kind == "Integer":
        return type(value) is int and _INTEGER_RANGE[0] <= value <= _INTEGER_RANGE[1]
    return kind == "Boolean" and type(value) is bool


def _names(unit: FmuUnit, causalities) -> list[str]:
    return [v.name for v in unit.md.modelVariables if v.causality in causalities]


#: The most names a message lists (an export may have thousands of outputs).
_LISTED = 12


def _listing(names: list[str]) -> str:
    """``names`` for a message: all of them, or the first :data:`_LISTED` and how many more."""
    if not names:
        return "none"
    more = len(names) - _LISTED
    return ", ".join(names[:_LISTED]) + (f", ... ({more} more)" if more > 0 else "")


def _close(name: str, names: list[str]) -> str:
    """``; did you mean 'x'?`` for the closest of ``names`` to ``name``, or ""."""
    import difflib

    close = difflib.get_close_matches(name, names, n=1, cutoff=0.75)
    return f"; did you mean {close[0]!r}?" if close else ""


def _order(system: System, units: dict[str, FmuUnit]) -> list[str]:
    """FMU names so that an FMU comes after those feeding its direct-feedthrough inputs.

    A topological order (:mod:`graphlib`); among FMUs that are ready together, the system's
    own order. A connection from an FMU's output into one of its own inputs that the output
    depends on directly is a loop too.
    """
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
    position = {spec.name: i for i, spec in enumerate(system.fmus)}
    sorter = graphlib.TopologicalSorter(feeds)
    try:
        sorter.prepare()
    except graphlib.CycleError as exc:
        cycle = exc.args[1]
        raise CosimError(f"algebraic loop: {' -> '.join(cycle)} feed each other through direct feedthrough; "
                         "break the loop with an FMU without feedthrough (e.g. the plant)") from None
    order = []
    while sorter.is_active():
        ready = sorted(sorter.get_ready(), key=position.__getitem__)
        order.extend(ready)
        sorter.done(*ready)
    return order


class _Plan:
    """Per FMU: its connected inputs and its outputs by type, their value buffers, and (for the
    stepping loop, :meth:`bind`) one raw call per type for all its connected inputs
    (``sets``) and one for all its outputs (``gets``), with precomputed arguments."""

    def __init__(self, unit: FmuUnit, system: System):
        self.unit = unit
        self.inputs = {kind: [] for kind in TYPES}  # kind -> [connection]
        for c in system.connections:
            if c.dst_fmu == unit.name and unit.variables[c.dst_var].causality == "input":
                self.inputs[unit.variables[c.dst_var].type].append(c)
        extra = set(_read_each_step(system, unit))  # read and recorded like outputs
        self.outputs = {k: [v.name for v in unit.md.modelVariables
                            if (v.causality == "output" or v.name in extra) and v.type == k] for k in TYPES}
        self.in_buffers, self.out_buffers = {}, {}  # kind -> (value references, values, NumPy view)
        self.index = {}  # output -> (values, position)

    def place(self, kind: str, frame, offset: int, inputs: bool) -> int:
        """Put the buffer of the inputs (or outputs) of ``kind`` at byte ``offset`` of ``frame``;
        return the bytes it takes."""
        names = [c.dst_var for c in self.inputs[kind]] if inputs else self.outputs[kind]
        buffers = self.unit.buffers(names, kind, frame, offset)
        if inputs:
            self.in_buffers[kind] = buffers
        else:
            self.out_buffers[kind] = buffers
            self.index.update((var, (buffers[1], j)) for j, var in enumerate(names))
        return ctypes.sizeof(buffers[1])

    def value(self, name: str):
        """The last fetched value of output ``name`` (a parameter used as a source: read now)."""
        if name in self.index:
            array, j = self.index[name]
            return array[j]
        return self.unit.get_value(name)

    def bind(self, plans: dict[str, _Plan], stepper: ModelExchangeStepper | None = None) -> None:
        """The raw calls of the stepping loop (the FMU instantiated, every plan placed); a
        model-exchange FMU steps through its ``stepper``."""
        unit = self.unit
        self.component = ctypes.c_void_p(unit.component)
        self.sets, self.gets = [], []
        for kind in TYPES:
            connections = self.inputs[kind]
            if connections:
                vrs, buffer, _ = self.in_buffers[kind]
                plain, special = [], []
                for i, c in enumerate(connections):
                    source = plans[c.src_fmu]
                    if c.difference_of is None and c.src_var in source.index:
                        array, j = source.index[c.src_var]
                        plain.append((i, array, j, c.offset, c.scale))
                    else:  # a finite difference, or a parameter as the source
                        special.append((i, c, source))
                self.sets.append((kind == "Real", plain, special, buffer, unit.raw_set(kind), vrs,
                                  ctypes.c_size_t(len(vrs)), unit.function_name("Set", kind),
                                  ", ".join(c.dst_var for c in connections)))
            vrs, buffer, _ = self.out_buffers[kind]
            if len(vrs):
                self.gets.append((unit.raw_get(kind), vrs, ctypes.c_size_t(len(vrs)), buffer,
                                  unit.function_name("Get", kind)))
        self.do_step = unit.raw_step() if stepper is None else stepper.do_step


def _frame(plans: dict[str, _Plan], order: list[str]):
    """One block of memory for every value buffer of every FMU (Reals first), so that a
    communication point is recorded by copying it whole; ``(frame, columns)``, with
    ``columns`` listing ``(name, byte offset, dtype)`` in the order of the result's values."""
    places = [(name, kind, inputs) for kind in TYPES for name in order for inputs in (False, True)]
    size = sum((len(plans[n].inputs[k]) if i else len(plans[n].outputs[k])) * ctypes.sizeof(CTYPES[k])
               for n, k, i in places)
    frame = (ctypes.c_double * max(1, -(-size // 8)))()
    offsets, at = {}, 0
    for name, kind, inputs in places:
        offsets[name, kind, inputs] = at
        at += plans[name].place(kind, frame, at, inputs)
    columns = []
    for name in order:
        plan = plans[name]
        for kind in TYPES:
            dtype, width = np.dtype(CTYPES[kind]), ctypes.sizeof(CTYPES[kind])
            columns += [(f"{name}.{var}", offsets[name, kind, False] + j * width, dtype)
                        for j, var in enumerate(plan.outputs[kind])]
            columns += [(f"{name}.{c.dst_var}", offsets[name, kind, True] + j * width, dtype)
                        for j, c in enumerate(plan.inputs[kind])]
    return frame, columns


class Tracker(Protocol):
    """An evaluation's running figures over one run, fed chunk by chunk."""

    def add(self, values: Mapping[str, np.ndarray]) -> np.ndarray | None:
        """Take the next rows (``"fmu.var"`` -> values); return their truth, m (or None)."""

    def result(self) -> Mapping | None:
        """The figures of the whole run."""


class Evaluation(Protocol):
    """What a caller measures in a run: the problems it sees in a system, and its figures.

    ``variables`` maps each FMU's name to its model variables by name (FMPy's
    ``ScalarVariable``). The figures are running sums (a :class:`Tracker`), so that a run
    of any length is measured in bounded memory.
    """

    def problems(self, system: System, variables: Mapping[str, Mapping]) -> list[str]: ...

    def tracker(self, system: System, variables: Mapping[str, Mapping]) -> Tracker: ...


def _variables(units: dict[str, FmuUnit]) -> dict[str, Mapping]:
    return {name: MappingProxyType(unit.variables) for name, unit in units.items()}


def run_system(system: System, evaluation: Evaluation | None = None, *, output=None, record: bool = True,
               workdir=None, max_wall_s: float | None = MAX_WALL_S,
               notice: Callable[[str], None] | None = None) -> CosimResult:
    """Run a co-simulation (fixed step), streaming its rows, and return what it produced.

    Parameters
    ----------
    system : System
    evaluation : Evaluation, optional
        Checked with the system before the run (its problems are reported with the
        others) and fed every row; without one the result's ``truth`` and ``metrics``
        are None. :mod:`ikf.cosim.estimates` measures the estimates against the truth.
    output : path-like, optional
        A CSV for every row (``time_s``, ``truth_m`` if there is a truth, then each
        ``fmu.var``), written as the run goes to a temporary file in the output's own
        folder and renamed when the run has succeeded.
    record : bool
        Keep every value in memory too (the result's ``time_s``, ``values``, ``truth``).
        With False the memory the run takes does not grow with its number of steps.
    workdir : path-like, optional
        Where the FMUs are unpacked, in a temporary folder removed at the end; default:
        the output's folder, else :func:`ikf.io.cache_folder` (never the system's
        temporary folder).
    max_wall_s : float or None
        Refuse a run projected to take longer, s (None: no limit).
    notice : callable, optional
        Called once with a one-line message when the run is projected to take more than
        :data:`ikf.core.pace.NOTICE_S`.

    Raises
    ------
    CosimError
        For a system that does not fit its FMUs (all problems listed), an FMU that is not
        For a system that does not fit its FMUs (all problems listed), an FMU that is not
        FMI 2.0 (co-simulation or model exchange) or FMI 3.0 co-simulation, an algebraic loop, a
        run too long (``max_wall_s``) or too
        large to record, or any FMI call that fails (naming the FMU, the call, the
        variable where there is one, and what the FMU logged).
    """
    from ikf.io import atomic_open, scratch_folder

    if system.n_steps < 1:
        raise CosimError(f"the system runs {system.stop_s - system.start_s} s with step {system.step_s} s: "
                         "no whole step")
    if workdir is None and output is not None:
        workdir = Path(output).parent
    units: dict[str, FmuUnit] = {}
    with scratch_folder(workdir, "ikf_cosim_") as unpacked:
        try:
            for spec in system.fmus:
                units[spec.name] = open_unit(spec, unpacked)
            system = _with_exported_derivatives(system, units)
            _check(system, units, evaluation)
            order = _order(system, units)
            n = max(len(units), 1)
            check_floor(_extent(system), system.n_steps * n * MIN_STEP_COST_S, max_wall_s,
                        f"{n} FMU{'s' if n > 1 else ''} at {MIN_STEP_COST_S * 1e6:g} us each a step, faster than "
                        "any run measured", _TOO_LONG, CosimError)
            if record:
                _check_size(system, units)
            tracker = None if evaluation is None else evaluation.tracker(system, _variables(units))
            with atomic_open(output) if output is not None else contextlib.nullcontext() as handle:
                sink = _Sink(system, tracker, handle, record)
                started = _time.perf_counter()
                with _Interrupts() as interrupts:
                    pace = Pace(_extent(system), max_wall_s, _TOO_LONG, notice, CosimError)

                    total = system.n_steps

                    def before_step(k: int) -> None:
                        interrupts.check()
                        pace.update(k, total)  # measured from the first step

                    for spec in system.fmus:
                        units[spec.name].instantiate()
                    notes, stopped, failure = _simulate(system, units, order, sink, before_step)
                wall = _time.perf_counter() - started
                metrics = None if tracker is None else tracker.result()
        finally:
            for unit in units.values():
                unit.free()
    if failure is not None:  # a step discarded: the rows up to it are written, the run failed
        kept = f"; its {sink.points} rows up to t = {sink.end_s:g} s are in {output}" if output is not None else ""
        raise CosimError(failure + kept)
    time_s, values, truth = sink.recorded()
    return _result(time_s, values, metrics, truth, system, wall, sink.points, sink.end_s,
                   None if output is None else Path(output), notes, stopped)


class _Sink:
    """Where the chunks of a run go: the evaluation, the CSV, and (when recording) memory."""

    def __init__(self, system: System, tracker: Tracker | None, handle, record: bool):
        self.system, self.tracker, self.handle, self.record = system, tracker, handle, record
        self.csv = None
        self.points, self.end_s = 0, system.start_s
        self._arrays = None  # name -> full-length array, when recording

    def __call__(self, time_s: np.ndarray, values: dict[str, np.ndarray]) -> None:
        truth = None if self.tracker is None else self.tracker.add(values)
        columns = {"time_s": time_s}
        if truth is not None:
            columns["truth_m"] = truth
        columns.update(values)
        if self.handle is not None:
            if self.csv is None:
                from ikf.io import CsvStream

                self.csv = CsvStream(self.handle, [_csv_name(name) for name in columns])
            self.csv.write(list(columns.values()))
        if self.record:
            if self._arrays is None:
                size = self.system.n_steps + 1
                self._arrays = {name: np.empty(size, dtype=a.dtype) for name, a in columns.items()}
            for name, a in columns.items():
                self._arrays[name][self.points:self.points + a.size] = a
        self.points += time_s.size
        self.end_s = float(time_s[-1])

    def recorded(self):
        """``(time_s, values, truth)`` recorded in memory, or ``(None, {}, None)``."""
        if self._arrays is None:
            return None, {}, None
        arrays = dict(self._arrays)
        time_s, truth = arrays.pop("time_s"), arrays.pop("truth_m", None)
        return time_s, arrays, truth


def _csv_name(name: str) -> str:
    """A column name as a CSV header field: quoted (RFC 4180) when it holds a comma, a quote or
    a line break (a Modelica quoted identifier, ``plant.'a, b'``), else as it is."""
    return '"' + name.replace('"', '""') + '"' if any(ch in name for ch in ',"\r\n') else name


def _extent(system: System) -> str:
    return (f"{system.n_steps:.4g} steps of {system.step_s:g} s from {system.start_s:g} s to "
            f"{system.stop_s:g} s")


def _check_size(system: System, units: dict[str, FmuUnit]) -> None:
    """Refuse, before any FMU runs, a run whose recording would not fit :data:`MAX_RECORDED_VALUES`."""
    per_point = sum(1 for u in units.values() for v in u.md.modelVariables if v.causality == "output")
    per_point += sum(len(_read_each_step(system, u)) for u in units.values())
    per_point += sum(1 for c in system.connections if units[c.dst_fmu].variables[c.dst_var].causality == "input")
    points = system.n_steps + 1
    if points * max(per_point, 1) > MAX_RECORDED_VALUES:
        raise CosimError(f"{_extent(system)} would record {points * per_point:.3g} values "
                         f"({points * per_point * 8 / 2 ** 30:.3g} GiB), more than the "
                         f"{MAX_RECORDED_VALUES * 8 / 2 ** 30:g} GiB a run may hold in memory: stream it to a "
                         "file instead (ikf cosim -o, or record=False), use a larger step or an earlier stop")


class _Interrupts:
    """Ctrl-C during a run, noted by a signal handler and acted on by the master between steps.

    Python's default handler raises KeyboardInterrupt wherever the interpreter is, which in
    a co-simulation is mostly inside a Python FMU's code: its guards catch it and the run
    goes on (or pythonfmu releases the instance under the C wrapper). The master raises it
    itself, from its own loop, so the FMUs are terminated and freed in order.
    """

    def __enter__(self):
        self.pending, self.previous = False, None
        # Any Python-level handler is replaced for the run (and restored after); an ignored
        # SIGINT (a background job's) stays ignored.
        current = signal.getsignal(signal.SIGINT)
        if threading.current_thread() is threading.main_thread() and current is not signal.SIG_IGN:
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


def _simulate(system: System, units: dict[str, FmuUnit], order: list[str], sink, before_step=lambda k: None):
    """Initialise the instantiated FMUs and step them to the stop, handing ``sink(time_s, values)``
    each chunk of at most :data:`CHUNK_ROWS` communication points as it is complete; return
    ``(notes, stopped, failure)``: :class:`CosimResult`'s notes and stopped, and the message of
    a step an FMU discarded without asking to end the simulation (the rows before it handed on)."""
    steppers: dict[str, ModelExchangeStepper] = {}
    try:
        return _run(system, units, order, sink, before_step, steppers)
    finally:
        for stepper in steppers.values():
            stepper.free()


class _SubSteps:
    """The ``fmi2DoStep`` (``fmi3DoStep``) of an FMU that steps only at its own fixed size
    (:func:`~ikf.cosim.fmi.fixed_step`) over one communication step: ``count`` steps of
    ``fixed_s``, the same signature as the raw call; :attr:`at` is where the last one began."""

    def __init__(self, raw_step, count: int, fixed_s: float):
        self.raw, self.count, self.fixed = raw_step, count, fixed_s
        self.size, self.at = ctypes.c_double(fixed_s), 0.0

    def __call__(self, component, now, step, no_set_state_prior) -> int:
        worst, start = 0, now.value
        for i in range(self.count):
            self.at = start + i * self.fixed
            status = self.raw(component, ctypes.c_double(self.at), self.size, no_set_state_prior)
            if status > 1:
                return status
            worst = max(worst, status)
        return worst


def _run(system: System, units: dict[str, FmuUnit], order: list[str], sink, before_step, steppers: dict):
    """:func:`_simulate`'s work; the model-exchange FMUs' steppers it makes go into ``steppers``."""
    h, t0, n = system.step_s, system.start_s, system.n_steps
    for spec in system.fmus:
        unit = units[spec.name]
        tolerance = integration_tolerance(spec.tolerance, unit.md) if unit.kind == "me" else spec.tolerance
        unit.setup(t0, system.stop_s, tolerance)
        for key, value in spec.parameters.items():
            unit.set_value(key, value)
        unit.enter_initialization()
    plans = {name: _Plan(units[name], system) for name in order}
    frame, columns = _frame(plans, order)
    # Parameter connections: set once, in initialisation mode, in dependency order.
    for name in order:
        for c in system.connections:
            if c.dst_fmu == name and units[name].variables[c.dst_var].causality == "parameter":
                value = units[c.src_fmu].get_value(c.src_var)
                units[name].set_value(c.dst_var, c.offset + c.scale * value if units[name].variables[
                    c.dst_var].type == "Real" else value)
    for spec in system.fmus:
        unit = units[spec.name]
        if unit.kind == "me":
            plan = plans[spec.name]
            steppers[spec.name] = ModelExchangeStepper(unit, integration_tolerance(spec.tolerance, unit.md),
                                                       [plan.in_buffers[k][1] for k in TYPES if plan.inputs[k]])
    for name, plan in plans.items():
        plan.bind(plans, steppers.get(name))
    ordered = [plans[name] for name in order]
    previous: dict[tuple[str, str], float] = {}
    differences = {(c.src_fmu, c.difference_of): plans[c.src_fmu] for c in system.connections
                   if c.difference_of is not None}

    def propagate(k: int) -> None:
        for plan in ordered:
            component = plan.component
            for real, plain, special, buffer, function, vrs, count, what, names in plan.sets:
                if real:
                    for i, array, j, offset, scale in plain:
                        buffer[i] = offset + scale * array[j]
                else:  # Integer, Boolean: no conversion (checked)
                    for i, array, j, _, _ in plain:
                        buffer[i] = array[j]
                for i, c, source in special:
                    diff = c.difference_of
                    value = source.value(diff or c.src_var)
                    if diff is not None:  # backward difference: causal, 0 at the first point
                        value = 0.0 if k == 0 else (value - previous[c.src_fmu, diff]) / h
                    buffer[i] = c.offset + c.scale * value if real else int(value)
                status = function(component, vrs, count, buffer)
                if status > 1:
                    plan.unit.fail(what, status, names)
            for function, vrs, count, buffer, what in plan.gets:
                status = function(component, vrs, count, buffer)
                if status > 1:
                    plan.unit.fail(what, status)
        for key, source in differences.items():
            previous[key] = source.value(key[1])

    propagate(0)  # initial values of the inputs, in initialisation mode
    for name in order:
        unit = units[name]
        unit.exit_initialization()
        if name in steppers:  # model exchange: the initial event iteration, then continuous-time mode
            steppers[name].start(t0)
    # A chunk of communication points: each point a copy of the frame (all values).
    width = ctypes.sizeof(frame)
    chunk = np.zeros((CHUNK_ROWS, width), dtype=np.uint8)
    base, source, memmove = chunk.ctypes.data, ctypes.addressof(frame), ctypes.memmove

    def flush(k: int) -> None:  # rows of the points up to k, since the last flush
        first = k - k % CHUNK_ROWS
        size = k - first + 1
        values = {name: chunk[:size, at:at + dtype.itemsize].view(dtype)[:, 0].astype(np.float64)
                  for name, at, dtype in columns}
        sink(t0 + np.arange(first, k + 1) * h, values)

    previous.clear()
    calls = []  # (doStep, component, unit, its sub-steps or None, its messages)
    for plan in ordered:
        fixed = fixed_step(plan.unit.md) if plan.unit.kind == "cs" else None
        count = None if fixed is None or math.isclose(fixed, h, rel_tol=1e-12) else sub_steps(h, fixed)
        do_step = plan.do_step if count is None else _SubSteps(plan.do_step, count, fixed)
        calls.append((do_step, plan.component, plan.unit, None if count is None else do_step, plan.unit.messages))
    warned: dict[str, list] = {}  # FMU -> [warnings, first time, its log then]
    step, no_set_state_prior = ctypes.c_double(h), ctypes.c_int(1)
    for k in range(n + 1):
        t = t0 + k * h
        before_step(k)
        propagate(k)
        row = k % CHUNK_ROWS
        memmove(base + row * width, source, width)
        if k == n or row == CHUNK_ROWS - 1:
            flush(k)
        if k == n:
            break
        now = ctypes.c_double(t)
        for do_step, component, unit, sub, log in calls:
            errors = log.errors
            status = do_step(component, now, step, no_set_state_prior)
            if status == 0:
                continue
            at = t if sub is None else sub.at
            if status == 1:  # the step was taken: noted, and the run goes on
                if unit.name not in warned:  # its log then, read once (not at every warned step)
                    warned[unit.name] = [0, at, unit.log_tail()]
                warned[unit.name][0] += 1
                continue
            what = (f"{unit.function_name('DoStep')} at t = {at:.6g} s with step size "
                    + (f"{h:g} s" if sub is None else f"{sub.fixed:g} s (its fixed step, {sub.count} a "
                       f"communication step of {h:g} s)"))
            hint = _first_step_hint(unit, t0, h) if k == 0 else ""
            if status == 2 and unit.kind == "cs":  # fmi2Discard: the FMU cannot go on; the rows so far stand
                if row != CHUNK_ROWS - 1:
                    flush(k)
                message = f"{unit.name}: {what} returned discard{unit.log_tail()}"
                # The FMU ends the simulation (a Modelica terminate()), unless it logged an error in the
                # step (pythonfmu says fmi2Terminated after any discarded step, a failed one too).
                if unit.terminated() and log.errors == errors:
                    return (_warning_notes(order, warned), f"{message}, asking to end the simulation "
                            f"(fmi2Terminated); the run stopped at t = {t:.6g} s, before the stop time "
                            f"{system.stop_s:g} s", None)
                return _warning_notes(order, warned), None, message + hint
            unit.fail(what, status, hint=hint)
    return _warning_notes(order, warned), None, None


def _first_step_hint(unit: FmuUnit, start_s: float, step_s: float) -> str:
    """What a co-simulation FMU failing its first step may want: the start time or the step of
    its DefaultExperiment (an export with its clock or its step compiled in: Simulink's FMI Kit)."""
    if unit.kind != "cs":
        return ""
    hints = []
    start, step = experiment_value(unit.md, "startTime"), experiment_value(unit.md, "stepSize")
    if start is not None and not math.isclose(start, start_s, rel_tol=1e-12, abs_tol=1e-12):
        hints.append(f"its DefaultExperiment starts at {start:g} s, not {start_s:g} s ([system] start = {start:g})")
    taken = step if fixed_step(unit.md) is not None and sub_steps(step_s, step or 0.0) else step_s  # its own, or h
    if step is not None and step > 0 and not math.isclose(step, taken, rel_tol=1e-12):
        hints.append(f"its DefaultExperiment step is {step:g} s, not {step_s:g} s ([system] step = {step:g}, "
                     f"ikf cosim --step {step:g})")
    return f" ({'; '.join(hints)})" if hints else ""


def _warning_notes(order: list[str], warned: dict[str, list]) -> tuple[str, ...]:
    """One note per FMU whose doStep returned fmi2Warning: how often, first when, what it logged."""
    notes = []
    for name in order:
        if name in warned:
            count, first, tail = warned[name]
            times = "once" if count == 1 else f"{count} times"
            notes.append(f"{name}: its doStep returned warning {times}, first at t = {first:.6g} s{tail}")
    return tuple(notes)
