"""Files: CSV logs and calibration samples in, estimates out, the sensor-model JSON.

The edge of the toolkit: the core (``models``, ``estimation``) never touches a file.
Every problem a user's file can have ends in an :class:`~ikf.errors.IkfError` naming the
file, the column and the line; outputs are written to a temporary file and renamed, so
a failure never leaves a half-written file behind.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from ikf.errors import InputValueError, LogError, NoiseTableError, SensorModelError
from models.log import Log
from models.noise_table import NoiseTable
from models.sensor import SensorCurve

MODEL_FORMAT = "ikf-sensor-model"
MODEL_VERSION = 1


def read_columns(path, columns: dict[str, str], optional: frozenset[str] = frozenset()) -> dict[str, np.ndarray]:
    """Read named columns of a CSV file with a header row as float arrays.

    Parameters
    ----------
    path : path-like
    columns : dict
        ``{role: column name in the file}``, e.g. ``{"time": "t_s"}``.
    optional : set of str
        Roles whose empty cells become NaN instead of an error (e.g. a dropped voltage).

    Raises
    ------
    LogError
        On a missing file, an empty file, a missing column (the message lists the columns
        the file has), or a cell that is not a number (the message names line and column).
    """
    path = Path(path)
    try:
        handle = path.open(newline="", encoding="utf-8-sig")
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot be read ({exc.strerror})") from None
    with handle:
        reader = csv.reader(row for row in handle if row.strip() and not row.lstrip().startswith("#"))
        header = next(reader, None)
        if header is None:
            raise LogError(f"{path}: the file is empty (expected a header row and data)")
        header = [h.strip() for h in header]
        missing = [name for name in columns.values() if name not in header]
        if missing:
            raise LogError(f"{path}: no column {', '.join(map(repr, missing))}; the file has columns "
                           f"{', '.join(map(repr, header))}")
        index = {role: header.index(name) for role, name in columns.items()}
        values = {role: [] for role in columns}
        for line, row in enumerate(reader, start=2):
            for role, col in index.items():
                cell = row[col].strip() if col < len(row) else ""
                if cell == "" or cell.lower() == "nan":
                    if role not in optional:
                        raise LogError(f"{path}, line {line}: column {columns[role]!r} is empty or NaN")
                    values[role].append(math.nan)
                    continue
                try:
                    values[role].append(float(cell))
                except ValueError:
                    raise LogError(f"{path}, line {line}: column {columns[role]!r} holds {cell!r}, "
                                   "not a number") from None
    if not values or not next(iter(values.values())):
        raise LogError(f"{path}: the file has a header but no data rows")
    return {role: np.array(v) for role, v in values.items()}


def read_log(path, *, time: str, velocity: str, voltage: str, truth: str | None = None) -> Log:
    """A recorded experiment as a :class:`~models.log.Log`.

    An empty or NaN voltage is a dropped sample (a missed observation, counted in the
    output); an empty or NaN time, velocity or truth is an error naming its line.
    """
    columns = {"time": time, "velocity": velocity, "voltage": voltage}
    if truth is not None:
        columns["truth"] = truth
    data = read_columns(path, columns, optional=frozenset({"voltage"}))
    try:
        return Log(data["time"], data["velocity"], data["voltage"], data.get("truth"))
    except LogError as exc:
        where = f", line {exc.row + 2}" if exc.row is not None else ""
        raise LogError(f"{path}{where}: {exc}", exc.row) from None


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder."""
    return atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def atomic_write(path, write) -> Path:
    """Call ``write(binary_handle)`` on a temporary file, then rename it to ``path``.

    Raises :class:`~ikf.errors.InputValueError` naming the path if it cannot be written;
    nothing is left behind on failure.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputValueError(f"{path}: cannot write, folder {str(folder)!r} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InputValueError(f"{path}: cannot write ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions of a new file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_columns(path, columns: dict[str, np.ndarray]) -> Path:
    """Write equal-length columns as a CSV file with a header (full float precision)."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    lines = [",".join(names)] + [",".join(repr(float(x)) for x in row) for row in data]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def model_to_json(sensor: SensorCurve, table: NoiseTable, extra: dict | None = None) -> str:
    """The sensor model file: curve and noise table in one JSON document."""
    document = {"format": MODEL_FORMAT, "version": MODEL_VERSION,
                "sensor": sensor.to_dict(), "noise_table": table.to_dict()}
    if extra:
        document.update(extra)
    return json.dumps(document, indent=2)


def read_model(path) -> tuple[SensorCurve, NoiseTable]:
    """Read a sensor model file written by ``ikf calibrate`` (or :func:`model_to_json`)."""
    path = Path(path)
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise NoiseTableError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise NoiseTableError(f"{path}: cannot be read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise NoiseTableError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(document, dict) or document.get("format") != MODEL_FORMAT:
        raise NoiseTableError(f"{path}: not an ikf sensor model (expected \"format\": \"{MODEL_FORMAT}\")")
    try:
        sensor = SensorCurve.from_dict(document["sensor"])
        table = NoiseTable.from_dict(document["noise_table"])
    except KeyError as exc:
        raise NoiseTableError(f"{path}: missing section {exc}") from None
    except (SensorModelError, NoiseTableError) as exc:
        raise type(exc)(f"{path}: {exc}") from None
    return sensor, table
