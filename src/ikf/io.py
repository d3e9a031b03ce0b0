"""Files: CSV logs and calibration samples in, estimates out, the sensor-model JSON.

The edge of the toolkit: the core (``models``, ``estimation``) never touches a file.
Every problem a user's file can have ends in an :class:`~ikf.core.errors.IkfError` naming the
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
from typing import NamedTuple

import numpy as np

from ikf.core.errors import IkfError, InputValueError, LogError, NoiseTableError
from ikf.models.log import Log
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve

MODEL_FORMAT = "ikf-sensor-model"
#: 2 added the curve form (sharp, linear) and the continuous noise fit; version 1 files
#: (spline curves, step-function noise) still load.
MODEL_VERSION = 2


class Columns(NamedTuple):
    """Columns read from a CSV file: ``{role: float array}`` and each data row's line number."""

    values: dict[str, np.ndarray]
    lines: np.ndarray


def read_columns(path, columns: dict[str, str], optional: frozenset[str] = frozenset()) -> Columns:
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
    header, lines = None, []
    values = {role: [] for role in columns}
    with handle:
        reader = csv.reader(handle)
        for row in reader:
            if not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue  # blank and comment lines; reader.line_num still counts them
            if header is None:
                header = [h.strip() for h in row]
                missing = [name for name in columns.values() if name not in header]
                if missing:
                    raise LogError(f"{path}: no column {', '.join(map(repr, missing))}; the file has columns "
                                   f"{', '.join(map(repr, header))}")
                index = {role: header.index(name) for role, name in columns.items()}
                continue
            line = reader.line_num
            lines.append(line)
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
    if header is None:
        raise LogError(f"{path}: the file is empty (expected a header row and data)")
    if not lines:
        raise LogError(f"{path}: the file has a header but no data rows")
    return Columns({role: np.array(v) for role, v in values.items()}, np.array(lines))


def read_log(path, *, time: str, velocity: str, voltage: str, truth: str | None = None) -> Log:
    """A recorded experiment as a :class:`~ikf.models.log.Log`.

    An empty or NaN voltage is a dropped sample (a missed observation, counted in the
    output); an empty or NaN time, velocity or truth is an error naming its line.
    """
    columns = {"time": time, "velocity": velocity, "voltage": voltage}
    if truth is not None:
        columns["truth"] = truth
    data = read_columns(path, columns, optional=frozenset({"voltage"}))
    try:
        columns = data.values
        return Log(columns["time"], columns["velocity"], columns["voltage"], columns.get("truth"))
    except LogError as exc:
        where = f"{path}, line {data.lines[exc.row]}" if exc.row is not None else str(path)
        raise LogError(exc.message, exc.row, where) from None


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder."""
    return atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def atomic_write(path, write) -> Path:
    """Call ``write(binary_handle)`` on a temporary file, then rename it to ``path``.

    Raises :class:`~ikf.core.errors.InputValueError` naming the path if it cannot be written;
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
    arrays = [np.asarray(columns[n]) for n in names]
    # Whole-number columns (bins, flags) stay whole numbers; floats keep full precision.
    formats = [(lambda x: str(int(x))) if a.dtype.kind in "iub" else (lambda x: repr(float(x))) for a in arrays]
    rows = zip(*arrays)
    lines = [",".join(names)] + [",".join(f(x) for f, x in zip(formats, row)) for row in rows]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def model_to_json(sensor: SensorCurve, table: NoiseTable, extra: dict | None = None) -> str:
    """The sensor model file: curve (form and parameters, valid branch) and noise table
    (bins, per-bin figures, continuous fit) in one JSON document; ``extra`` adds sections
    (``ikf calibrate`` adds ``"calibration"``: sensor kind, the branch search, sample
    counts, spike fractions and the command)."""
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
    version = document.get("version", 1)
    if not isinstance(version, int) or version > MODEL_VERSION:
        raise NoiseTableError(f"{path}: sensor model version {version!r} is newer than this ikf reads "
                              f"({MODEL_VERSION}); update ikf or recalibrate with `ikf calibrate`")
    try:
        sensor = SensorCurve.from_dict(document["sensor"])
        table = NoiseTable.from_dict(document["noise_table"])
    except KeyError as exc:
        raise NoiseTableError(f"{path}: missing section {exc}") from None
    except IkfError as exc:
        raise type(exc)(f"{path}: {exc}") from None
    return sensor, table
