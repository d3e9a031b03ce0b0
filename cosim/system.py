"""The system description: which FMUs, their parameters, how they connect, how long to run.

A TOML (or JSON) file such as::

    [system]
    name = "paper"
    step = 0.01            # communication step, s
    stop = 15.6            # stop time, s (start defaults to 0)
    truth = "rig.x_ref"    # or { var = "plant.x", offset = 0.2, scale = -1.0 }

    [fmus.rig]
    path = "rig.fmu"                     # relative to the file
    parameters = { mode = 1 }

    [fmus.sensor]
    path = "sensor.fmu"
    parameters = { seed = 3, run = 0 }
    # tolerance = 1e-8     # relative tolerance (fmi2SetupExperiment; a model-exchange FMU's integrator)

    [[connections]]
    from = "rig.x"
    to = "sensor.distance"
    offset = 0.0           # dst = offset + scale * src
    scale = 1.0

    # or, without options:  connections = ["rig.v -> odometry.v_true", ...]

Connections carry ``dst = offset + scale * src`` (where the sensor sits and which way it
looks). A source written ``rig.der(x)`` (or ``der(rig.x)``) is the master's backward finite
difference of output ``x`` (for a plant without a velocity output). A destination that is a parameter is set
once, in initialisation mode, from the source's initial value (e.g. the estimator's start
``x0`` from the plant's initial position). Every problem in a description is collected
and reported together as one :class:`~ikf.core.errors.CosimError`; a key the format does not
know (``stpo``, ``parameter``, ``[[connection]]``) is a problem, at every level, so that a
misspelling never silently runs a different system. Connections are numbered from 1, in
file order, in every message.
"""

from __future__ import annotations

import difflib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from ikf.core.errors import CosimError

#: The keys each table of a system description accepts (anything else is refused).
TOP_KEYS = ("system", "fmus", "connections")
SYSTEM_KEYS = ("name", "step", "stop", "start", "truth", "estimates", "record")
FMU_KEYS = ("path", "parameters", "tolerance")
CONNECTION_KEYS = ("from", "to", "offset", "scale")
SIGNAL_KEYS = ("var", "offset", "scale")


class Connection(NamedTuple):
    """``dst_fmu.dst_var = offset + scale * src_fmu.src_var`` at every communication point."""

    src_fmu: str
    src_var: str
    dst_fmu: str
    dst_var: str
    offset: float = 0.0
    scale: float = 1.0
    #: The source FMU has a variable named ``src_var`` even if it reads ``der(x)`` (a
    #: Modelica tool exports a state's derivative so): read it, no finite difference.
    exported: bool = False

    @property
    def difference_of(self) -> str | None:
        """The output whose finite difference is the source (``der(x)`` -> ``x``), else None."""
        if not self.exported and self.src_var.startswith("der(") and self.src_var.endswith(")"):
            return self.src_var[4:-1]
        return None

    def __str__(self) -> str:
        text = f"{self.src_fmu}.{self.src_var} -> {self.dst_fmu}.{self.dst_var}"
        if self.offset != 0.0 or self.scale != 1.0:
            text += f" (offset {self.offset:g}, scale {self.scale:g})"
        return text


class FmuSpec(NamedTuple):
    """One FMU instance: its name in the system, its file, its parameter values, and the
    relative tolerance it is given (``tolerance``, None: not given).

    A tolerance given is passed to ``fmi2SetupExperiment``; a model-exchange FMU is
    integrated with it (without one: its DefaultExperiment tolerance, else
    :data:`ikf.cosim.model_exchange.DEFAULT_TOLERANCE`).
    """

    name: str
    path: Path
    parameters: dict
    tolerance: float | None = None


class Signal(NamedTuple):
    """A variable seen through ``offset + scale * value`` (the truth of the metrics)."""

    fmu: str
    var: str
    offset: float = 0.0
    scale: float = 1.0

    def __str__(self) -> str:
        return f"{self.fmu}.{self.var}"


@dataclass(frozen=True)
class System:
    """A co-simulation set-up; see the module docstring for the file format.

    Attributes
    ----------
    name : str
    fmus : tuple of FmuSpec
    connections : tuple of Connection
        ``(src_fmu, src_var, dst_fmu, dst_var, offset, scale)`` each, in file order.
    step_s, stop_s, start_s : float
        Communication step, stop and start time, s.
    truth : Signal or None
        The reference the estimates are measured against.
    estimates : tuple of str
        FMUs whose ``x_hat`` is an estimate; default: every FMU with an ``x_hat`` output.
    record : tuple of str
        Extra ``fmu.var`` to record (all outputs and connected inputs always are).
    """

    name: str
    fmus: tuple
    connections: tuple
    step_s: float
    stop_s: float
    start_s: float = 0.0
    truth: Signal | None = None
    estimates: tuple | None = None
    record: tuple = field(default_factory=tuple)

    @property
    def n_steps(self) -> int:
        """Number of communication steps from start to stop."""
        return int(round((self.stop_s - self.start_s) / self.step_s))

    def fmu(self, name: str) -> FmuSpec:
        for spec in self.fmus:
            if spec.name == name:
                return spec
        raise CosimError(f"the system has no FMU {name!r}; it has {', '.join(s.name for s in self.fmus)}")

    @classmethod
    def from_dict(cls, data: dict, base_dir=".", source: str = "system") -> "System":
        """Build and check a system from a parsed TOML/JSON document (paths relative to ``base_dir``)."""
        problems: list[str] = []
        base = Path(base_dir)
        if not isinstance(data, dict):
            raise CosimError(f"{source}: expected a table at the top level")
        _unknown_keys(data, TOP_KEYS, "the top level", problems)
        head = data.get("system", {})
        if not isinstance(head, dict):
            problems.append("[system] must be a table")
            head = {}
        _unknown_keys(head, SYSTEM_KEYS, "[system]", problems)
        name = str(head.get("name", Path(source).stem))
        step = _number(head, "step", problems, "[system] step", positive=True)
        stop = _number(head, "stop", problems, "[system] stop")
        start = _number(head, "start", problems, "[system] start", default=0.0)
        if None not in (step, stop, start) and stop <= start:
            problems.append(f"[system] stop ({stop} s) must be after start ({start} s)")
        elif None not in (step, stop, start):
            problems += [f"[system] {p}" for p in [whole_steps_problem(start, stop, step)] if p]
        fmus = []
        table = data.get("fmus")
        if not isinstance(table, dict) or not table:
            problems.append("[fmus] must list at least one FMU, e.g. [fmus.plant] path = \"plant.fmu\"")
            table = {}
        for fmu_name, entry in table.items():
            if not fmu_name.isidentifier():
                problems.append(f"FMU name {fmu_name!r} must be an identifier (letters, digits, _)")
            if not isinstance(entry, dict):
                problems.append(f"[fmus.{fmu_name}] must be a table with path = \"FILE.fmu\"")
                continue
            _unknown_keys(entry, FMU_KEYS, f"[fmus.{fmu_name}]", problems)
            if "path" not in entry:
                problems.append(f"[fmus.{fmu_name}] needs a path = \"FILE.fmu\"")
                continue
            if not isinstance(entry["path"], str):
                problems.append(f"[fmus.{fmu_name}] path must be a string, got {entry['path']!r}")
                continue
            path = Path(entry["path"])
            path = path if path.is_absolute() else base / path
            if not path.is_file():
                problems.append(f"[fmus.{fmu_name}] path {str(path)!r}: "
                                + ("is a folder, not an FMU file" if path.is_dir() else "no such file"))
            parameters = entry.get("parameters", {})
            if not isinstance(parameters, dict):
                problems.append(f"[fmus.{fmu_name}] parameters must be a table of name = value")
                parameters = {}
            for key, value in parameters.items():
                if not isinstance(value, (bool, int, float, str)):
                    problems.append(f"[fmus.{fmu_name}] parameter {key!r} has value {value!r}; expected a "
                                    "number, boolean or string")
            tolerance = None
            if "tolerance" in entry:
                tolerance = _number(entry, "tolerance", problems, f"[fmus.{fmu_name}] tolerance", positive=True)
                if tolerance is not None and tolerance >= 1.0:
                    problems.append(f"[fmus.{fmu_name}] tolerance must be a relative tolerance below 1 "
                                    f"(e.g. 1e-6), got {entry['tolerance']!r}")
                    tolerance = None
            fmus.append(FmuSpec(fmu_name, path, dict(parameters), tolerance))
        names = {spec.name for spec in fmus} | set(table)
        connections = []
        raw = data.get("connections", [])
        if not isinstance(raw, list):
            problems.append("connections must be a list ([[connections]] tables or \"a.x -> b.y\" strings)")
            raw = []
        for number, item in enumerate(raw, start=1):
            connection = _connection(item, number, problems)
            if connection is None:
                continue
            for role, fmu_name in (("source", connection.src_fmu), ("destination", connection.dst_fmu)):
                if fmu_name not in names:
                    problems.append(f"{connection_label(number, connection)}: the {role} FMU {fmu_name!r} "
                                    "is not in [fmus]")
            connections.append(connection)
        if len(table) > 1 and not raw and isinstance(data.get("connections", []), list):
            problems.append(f"no connections: the {len(table)} FMUs would run unconnected; add "
                            "[[connections]] tables (from = \"a.x\", to = \"b.y\")")
        seen = {}
        for number, c in enumerate(connections, start=1):
            key = (c.dst_fmu, c.dst_var)
            if key in seen:
                problems.append(f"{c.dst_fmu}.{c.dst_var} is connected twice "
                                f"({connection_label(*seen[key])} and {connection_label(number, c)})")
            else:
                seen[key] = (number, c)
        truth = None
        if "truth" in head:
            truth = _signal(head["truth"], "[system] truth", problems)
            if truth is not None and truth.fmu not in names:
                problems.append(f"[system] truth {truth}: FMU {truth.fmu!r} is not in [fmus]")
        estimates = head.get("estimates")
        if estimates is not None:
            if not isinstance(estimates, list) or any(e not in names for e in estimates):
                problems.append(f"[system] estimates must list FMU names from [fmus], got {estimates!r}")
                estimates = None
            else:
                estimates = tuple(estimates)
        record = head.get("record", [])
        if not isinstance(record, list) or any(not isinstance(r, str) or "." not in r for r in record):
            problems.append(f"[system] record must list \"fmu.var\" names, got {record!r}")
            record = []
        if problems:
            raise CosimError(f"{source}: " + "; ".join(problems))
        return cls(name, tuple(fmus), tuple(connections), step, stop, start, truth, estimates, tuple(record))

    def to_dict(self, relative_to=None) -> dict:
        """The description as a TOML/JSON-ready document (paths relative to ``relative_to``)."""
        def path(p: Path) -> str:
            if relative_to is not None:
                try:
                    return Path(p).resolve().relative_to(Path(relative_to).resolve()).as_posix()
                except ValueError:
                    pass
            return str(Path(p).resolve())

        head = {"name": self.name, "step": self.step_s, "stop": self.stop_s, "start": self.start_s}
        if self.truth is not None:
            head["truth"] = {"var": str(self.truth), "offset": self.truth.offset, "scale": self.truth.scale}
        if self.estimates is not None:
            head["estimates"] = list(self.estimates)
        if self.record:
            head["record"] = list(self.record)
        return {
            "system": head,
            "fmus": {s.name: {"path": path(s.path), "parameters": dict(s.parameters),
                              **({} if s.tolerance is None else {"tolerance": s.tolerance})} for s in self.fmus},
            "connections": [{"from": f"{c.src_fmu}.{c.src_var}", "to": f"{c.dst_fmu}.{c.dst_var}",
                             "offset": c.offset, "scale": c.scale} for c in self.connections],
        }


def whole_steps_problem(start: float, stop: float, step: float) -> str | None:
    """Why ``stop`` is not ``start`` plus a whole number of steps, or None if it is.

    The master runs whole steps only; a stop between two would silently end earlier.
    """
    steps = (stop - start) / step
    n = round(steps)
    if n >= 1 and abs(steps - n) <= 1e-9 * max(n, 1):
        return None
    below, above = start + max(math.floor(steps), 1) * step, start + max(math.ceil(steps), 1) * step
    return (f"stop {stop:g} s is not a whole number of steps of {step:g} s from {start:g} s "
            f"({steps:.6g} steps); use stop = {below:.10g} or {above:.10g}")


def load_system(path) -> System:
    """Read a system description (``.toml`` or ``.json``)."""
    path = Path(path)
    from ikf.io import decoding_problem, loads_strict

    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise CosimError(f"{path}: no such system description") from None
    except UnicodeDecodeError as exc:
        raise CosimError(decoding_problem(path, exc)) from None
    except OSError as exc:
        raise CosimError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        data = loads_strict(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, ValueError, RecursionError) as exc:
        raise CosimError(f"{path}: not valid {'JSON' if path.suffix.lower() == '.json' else 'TOML'} ({exc})") from None
    return System.from_dict(data, path.parent, str(path))


def to_toml(document: dict) -> str:
    """Write :meth:`System.to_dict`'s document as TOML (the subset this format needs)."""
    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{_key(k)} = {value(x)}" for k, x in v.items()) + " }"
        raise CosimError(f"cannot write {v!r} to TOML")

    lines = ["[system]"] + [f"{_key(k)} = {value(v)}" for k, v in document["system"].items()]
    for name, entry in document["fmus"].items():
        lines += ["", f"[fmus.{name}]", f"path = {value(entry['path'])}",
                  f"parameters = {value(entry['parameters'])}"]
        if "tolerance" in entry:
            lines.append(f"tolerance = {value(entry['tolerance'])}")
    for c in document["connections"]:
        lines += ["", "[[connections]]"] + [f"{k} = {value(v)}" for k, v in c.items()]
    return "\n".join(lines) + "\n"


def connection_label(number: int, connection) -> str:
    """``connection N (src -> dst)``: how every message names a connection (N from 1)."""
    return f"connection {number} ({connection})"


def _unknown_keys(table: dict, accepted: tuple, label: str, problems: list) -> None:
    """Add a problem for every key of ``table`` not in ``accepted`` (naming table, key and the accepted keys)."""
    for key in table:
        if key in accepted:
            continue
        close = difflib.get_close_matches(str(key), accepted, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        problems.append(f"{label}: unknown key {key!r} (accepted: {', '.join(accepted)}){hint}")


def _key(k: str) -> str:
    return k if k.replace("_", "").isalnum() else json.dumps(k)


def _number(table: dict, key: str, problems: list, label: str, *, positive=False, default=None):
    if key not in table:
        if default is None:
            problems.append(f"{label} is missing")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        problems.append(f"{label} must be a finite number, got {value!r}")
        return None
    if positive and value <= 0:
        problems.append(f"{label} must be > 0, got {value!r}")
        return None
    return float(value)


def _split(text, label: str, problems: list):
    if not isinstance(text, str) or "." not in text:
        problems.append(f"{label}: expected \"fmu.variable\", got {text!r}")
        return None
    text = text.strip()
    if text.startswith("der(") and text.endswith(")") and "." in text[4:-1]:  # der(rig.x) is rig.der(x)
        fmu, var = text[4:-1].split(".", 1)
        var = f"der({var})"
    else:
        fmu, var = text.split(".", 1)
    if not fmu or not var:
        problems.append(f"{label}: expected \"fmu.variable\", got {text!r}")
        return None
    return fmu, var


def _connection(item, number: int, problems: list) -> Connection | None:
    text = item if isinstance(item, str) else (
        f"{item.get('from', '?')} -> {item.get('to', '?')}" if isinstance(item, dict) else repr(item))
    label = f"connection {number} ({text})"
    if isinstance(item, str):
        if "->" not in item:
            problems.append(f"{label}: expected \"src_fmu.var -> dst_fmu.var\", got {item!r}")
            return None
        left, right = item.split("->", 1)
        item = {"from": left.strip(), "to": right.strip()}
    if not isinstance(item, dict) or "from" not in item or "to" not in item:
        _unknown_keys(item if isinstance(item, dict) else {}, CONNECTION_KEYS, label, problems)
        problems.append(f"{label}: expected a string \"a.x -> b.y\" or a table with from and to, got {item!r}")
        return None
    src, dst = _split(item["from"], f"{label} from", problems), _split(item["to"], f"{label} to", problems)
    offset = _number(item, "offset", problems, f"{label} offset", default=0.0)
    scale = _number(item, "scale", problems, f"{label} scale", default=1.0)
    _unknown_keys(item, CONNECTION_KEYS, label, problems)
    if src is None or dst is None or offset is None or scale is None:
        return None
    return Connection(src[0], src[1], dst[0], dst[1], offset, scale)


def _signal(item, label: str, problems: list) -> Signal | None:
    if isinstance(item, str):
        item = {"var": item}
    if not isinstance(item, dict) or "var" not in item:
        problems.append(f"{label}: expected \"fmu.var\" or {{ var = \"fmu.var\", offset = .., scale = .. }}")
        return None
    _unknown_keys(item, SIGNAL_KEYS, label, problems)
    parts = _split(item["var"], label, problems)
    offset = _number(item, "offset", problems, f"{label} offset", default=0.0)
    scale = _number(item, "scale", problems, f"{label} scale", default=1.0)
    if parts is None or offset is None or scale is None:
        return None
    return Signal(parts[0], parts[1], offset, scale)
