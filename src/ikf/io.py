"""Files: CSV logs and calibration samples in, estimates out, the sensor-model JSON.

The edge of the toolkit: the core (``models``, ``estimation``) never touches a file.
Every problem a user's file can have ends in an :class:`~ikf.core.errors.IkfError` naming the
file, the column and the line; outputs are written to a temporary file and renamed, so
a failure never leaves a half-written file behind.
"""

from __future__ import annotations

import bz2
import contextlib
import csv
import errno
import gzip
import io
import json
import lzma
import math
import os
import re
import shutil
import stat
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ikf.core.errors import IkfError, InputValueError, LogError, NoiseTableError
from ikf.models.log import Log, check_motion_units
from ikf.core.noise import bin_distance_edges, bin_r
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve
from ikf.text import NUMBER, parse_number

MODEL_FORMAT = "ikf-sensor-model"
#: 2 added the curve form (sharp, linear) and the continuous noise fit; version 1 files
#: (spline curves, step-function noise) still load.
MODEL_VERSION = 2


class Columns(NamedTuple):
    """Columns read from a CSV file: ``{role: float array}``, each data row's line number and,
    when a units row follows the header, ``{role: (its text for the role's column, its line)}``;
    ``notes``: what the reader did that a user should hear of (rows it skipped), one line each;
    ``clocked``: the roles whose cells were times of day or dates (already seconds)."""

    values: dict[str, np.ndarray]
    lines: np.ndarray
    units: dict | None = None
    notes: tuple[str, ...] = ()
    #: Roles (of ``clock``) that held times of day or dates, read as seconds.
    clocked: frozenset = frozenset()


#: Cells that mean "no value" where a value may be missing (an optional role): what loggers,
#: spreadsheets, R and pandas write for one, and an infinite reading (a ranger without echo).
#: ``ovf`` is what an Arduino's ``Serial.print(float)`` writes for a value beyond 4.29e9 (it writes
#: ``nan`` and ``inf`` too).
MISSING_CELLS = frozenset({"", "nan", "+nan", "-nan", "na", "n/a", "#n/a", "#na", "<na>", "null", "none", "-",
                           "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity", "ovf"})

#: Data rows that cannot be read (a cell in a column read that is not a number, more cells than
#: the header, too few to hold a required column) are skipped, and named in a note, while they are
#: at most this share of the data rows: a serial link's noise garbles a line now and then, and a
#: logger stopped mid-line cuts the last one off. More is refused, naming the first.
MAX_UNREADABLE_SHARE = 0.01
#: How many lines may come before the header (a board's banner, "Starting...", "Sensor ready").
MAX_PREAMBLE_LINES = 20

#: A units row under the header: every cell a short unit name (``s``, ``m``, ``[V]``, ``(mm)``, ``m/s``, ``-``).
_UNIT_CELL = re.compile(r"[\[(]?\s*[^\W\d_][\w/^*·.%° -]{0,14}\s*[\])]?|[-%°]?")


#: Compressed CSV is read transparently, recognised by its first bytes (not its name).
_COMPRESSED = ((b"\x1f\x8b", "gzip", gzip.open), (b"BZh", "bzip2", bz2.open),
               (b"\xfd7zXZ\x00", "xz", lzma.open))


def open_text(path, error: type[IkfError] = LogError, errors: str = "strict"):
    """``path`` opened as UTF-8 text (BOM allowed), decompressing gzip, bzip2 or xz.

    Returns ``(text stream, compression name or None)``. A pipe works too (the first bytes
    are peeked, not consumed); a device such as ``/dev/zero`` is refused. Raises ``error``
    naming the file if it cannot be opened; decoding problems surface while reading and
    are named by :func:`decoding_problem` (with ``errors="surrogateescape"``, bytes that are
    not UTF-8 are read as lone surrogates instead, for the reader to judge line by line).
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
        if stat.S_ISDIR(mode):
            raise error(f"{path}: is a folder, not a file")
        if not (stat.S_ISREG(mode) or stat.S_ISFIFO(mode)):
            raise error(f"{path}: is not a regular file (a device?)")
        raw = path.open("rb")
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except OSError as exc:
        raise error(f"{path}: cannot be read ({exc.strerror})") from None
    magic = raw.peek(6)[:6]
    found = next(((name, opener) for m, name, opener in _COMPRESSED if magic.startswith(m)), None)
    if found is None:
        return io.TextIOWrapper(raw, encoding="utf-8-sig", errors=errors, newline=""), None
    return io.TextIOWrapper(found[1](raw, "rb"), encoding="utf-8-sig", errors=errors, newline=""), found[0]


#: A byte that is not UTF-8, as read with ``errors="surrogateescape"``.
_NOT_UTF8 = re.compile("[\udc80-\udcff]")


def _not_utf8(text: str) -> UnicodeDecodeError:
    """The decoding error of a line read with ``errors="surrogateescape"`` (for :func:`decoding_problem`)."""
    raw = text.encode("utf-8", "surrogateescape")
    start = _NOT_UTF8.search(text)
    at = len(text[:start.start()].encode("utf-8", "surrogateescape"))
    return UnicodeDecodeError("utf-8", raw, at, at + 1, "invalid start byte")


def decoding_problem(path, exc: Exception, compression: str | None = None) -> str:
    """One line naming the file and why its bytes are not (``compression``-compressed) UTF-8 text."""
    if isinstance(exc, UnicodeDecodeError):
        byte = exc.object[exc.start:exc.start + 1].hex()
        hint = "UTF-16 (save it as UTF-8)" if exc.object[:2] in (b"\xff\xfe", b"\xfe\xff") else \
            "save it as UTF-8, or compress it with gzip, bzip2 or xz"
        return f"{path}: not UTF-8 text (it holds the byte 0x{byte}, which UTF-8 cannot decode there); {hint}"
    what = f"a damaged {compression} file" if compression else "not readable text"
    return f"{path}: {what} ({str(exc) or type(exc).__name__})"


def read_columns(path, columns: dict[str, str], optional: frozenset[str] = frozenset(),
                 positive: frozenset[str] = frozenset(), clock: frozenset[str] = frozenset(),
                 blank: frozenset[str] = frozenset()) -> Columns:
    """Read named columns of a CSV file with a header row as float arrays.

    Parameters
    ----------
    path : path-like
        A UTF-8 CSV file, plain or compressed with gzip, bzip2 or xz.
    columns : dict
        ``{role: column name in the file}``, e.g. ``{"time": "t_s"}``.
    optional : set of str
        Roles whose empty cells become NaN instead of an error (e.g. a dropped voltage).
    positive : set of str
        Roles whose values must be > 0 (e.g. a reference distance).
    blank : set of str
        Roles whose empty cells become NaN, but whose missing cell (a row cut short) makes the row
        unreadable, as for a required role (a truth that drops out, at the end of a row).
    clock : set of str
        Roles whose cells may also be a time of day (``12:00:03.250``) or an ISO-8601 date and
        time (``2024-05-01T12:00:03.250``, UTC unless it says otherwise), read as seconds (since
        midnight, or since 1970).

    Lines before the header that do not name every column (a board's banner, at most
    :data:`MAX_PREAMBLE_LINES`) are skipped. A data row that cannot be read (a cell that is not
    a finite number, more cells than the header, too few for a required column) is skipped and
    named in ``notes`` while such rows are at most :data:`MAX_UNREADABLE_SHARE` of the rows.

    Raises
    ------
    LogError
        On a missing, empty or undecodable file, a missing or duplicated column (the
        message lists the columns the file has), or more unreadable rows than
        :data:`MAX_UNREADABLE_SHARE` (the message names the first one's line and column).
    """
    path = Path(path)
    # Every column given by number (1, 2, ...): the file may have no header, its first line data.
    by_number = all(_COLUMN_NUMBER.fullmatch(name) for name in columns.values())
    named = {}
    for role, name in columns.items():
        if name in named:
            raise LogError(f"{path}: column {name!r} is given for both {named[name]} and {role} (--{named[name]} "
                           f"and --{role}); give each its own column")
        named[name] = role
    # Bytes that are not UTF-8 make a data row unreadable (serial noise) and are skipped in a banner;
    # in a comment or a header, or where no header is found, the file is not UTF-8 text.
    handle, compression = open_text(path, errors="surrogateescape")
    header, lines, units, preamble, unreadable, undecodable, first_undecodable = None, [], None, [], [], None, None
    values = {role: [] for role in columns}
    clocked: set = set()
    numbered, widest = False, 0  # a header made up of the column numbers (no header); the most cells of a data row
    try:
        with handle:
            lines_in, dialect = _delimited(handle, () if by_number else tuple(columns.values()), by_number)
            decimal_comma = dialect["delimiter"] != ","
            reader = csv.reader(lines_in, **dialect)
            for row in reader:
                text = "".join(row)
                if _NOT_UTF8.search(text):
                    if header is not None and not row[0].lstrip().startswith("#"):
                        bad = _not_utf8(text)
                        first_undecodable = first_undecodable or (reader.line_num, bad)
                        unreadable.append((reader.line_num, f"bytes that are not UTF-8 text "
                                                            f"(0x{bad.object[bad.start:bad.end].hex()})", None))
                        continue
                    undecodable = undecodable or _not_utf8(text)
                    if row[0].lstrip().startswith("#"):
                        raise undecodable
                if not text.strip() or row[0].lstrip().startswith("#"):
                    continue  # blank and comment lines; reader.line_num still counts them
                line = reader.line_num
                if header is not None and [c.strip() for c in row] == header:
                    continue  # the header again: the logger restarted (a time that goes back is the log's check)
                if header is not None and not lines and not unreadable and units is None \
                        and _units_row(row, index.values()):
                    units = {role: (row[col].strip(), line) for role, col in index.items() if col < len(row)}
                    continue
                if header is None and by_number and _numbered_header(row):  # labels, not positions: by them
                    header = [c.strip() for c in row]
                    _check_header(path, header, line, columns)
                    index = {role: header.index(name) for role, name in columns.items()}
                    continue
                if header is None and by_number and _numbers_only(row):
                    # No header (or one skipped before, as a banner): this line is data. Rows are
                    # read as wide as the largest number asked for; a row short of it is unreadable.
                    header = [str(k + 1) for k in range(max(int(name) for name in columns.values()))]
                    numbered, index = True, {role: int(name) - 1 for role, name in columns.items()}
                    if (len(preamble) >= 2 and len(preamble[-1][0]) == len(preamble[-2][0]) > 1
                            and _units_row(preamble[-1][0], index.values())):  # a header, then its units row
                        cells, at = preamble[-1]
                        units = {role: (cells[col], at) for role, col in index.items() if col < len(cells)}
                elif header is None:
                    names = [h.strip() for h in row]
                    if any(name not in names for name in columns.values()):
                        preamble.append((names, line))  # a banner before the header, or a header without them
                        if len(preamble) <= MAX_PREAMBLE_LINES:
                            continue
                        if undecodable is not None:
                            raise undecodable
                        _check_header(path, *_likely_header(preamble, columns), columns)
                    header = names
                    _check_header(path, header, line, columns)
                    index = {role: header.index(name) for role, name in columns.items()}
                    continue
                widest = max(widest, len(row))
                try:
                    cells = _data_row(path, row, line, header, index, columns, optional, positive, clock,
                                      decimal_comma, dialect["delimiter"] == " ", blank, clocked, numbered)
                except _Unreadable as bad:
                    unreadable.append((line, bad.args[0], bad.args[1] if len(bad.args) > 1 else None))
                    continue
                lines.append(line)
                for role, value in cells.items():
                    values[role].append(value)
    except (UnicodeDecodeError, EOFError, OSError, lzma.LZMAError) as exc:
        raise LogError(decoding_problem(path, exc, compression)) from None
    except csv.Error as exc:
        raise LogError(f"{path}, line {reader.line_num}: not readable as CSV ({exc})") from None
    if header is None and undecodable is not None:
        raise LogError(decoding_problem(path, undecodable, compression))
    if header is None and preamble:
        _check_header(path, *_likely_header(preamble, columns), columns)
    if header is None:
        raise LogError(f"{path}: the file is empty (expected a header row and data)")
    beyond = [name for name in columns.values() if numbered and int(name) > widest]
    if beyond and widest:
        raise LogError(f"{path}: no column {', '.join(map(repr, beyond))}; its rows have {widest} columns: give "
                       f"numbers from 1 to {widest}")
    notes = ()
    if unreadable:
        rows = len(lines) + len(unreadable)
        if len(unreadable) > MAX_UNREADABLE_SHARE * rows:
            line, reason, role = unreadable[0]
            if first_undecodable is not None and first_undecodable[0] == line:  # a file in another encoding
                raise LogError(f"{path}, line {line}: " + decoding_problem(path, first_undecodable[1],
                                                                           compression).split(": ", 1)[1])
            # In a file long enough that one such row would have been skipped, say why these are not.
            why = "" if rows * MAX_UNREADABLE_SHARE < 1 else (
                f" ({len(unreadable)} of the {rows} rows cannot be read; ikf skips such rows, as a serial link's "
                f"noise, only while they are at most {MAX_UNREADABLE_SHARE:.0%} of the rows)")
            raise LogError(f"{path}, line {line}: {reason}{why}", column=role)
        shown = "; ".join(f"line {line}: {reason}" for line, reason, _ in unreadable[:3])
        more = f"; and {len(unreadable) - 3} more" if len(unreadable) > 3 else ""
        notes = (f"{path}: skipped {len(unreadable)} of {rows} rows that cannot be read (serial noise, a line cut "
                 f"off?): {shown}{more}",)
    if not lines:
        raise LogError(f"{path}: the file has a header but no data rows")
    return Columns({role: np.array(v) for role, v in values.items()}, np.array(lines), units, notes,
                   frozenset(clocked))


def first_lines(lines) -> str:
    """The first three of the file ``lines`` a note names (``102, 502, 902 ...``)."""
    return ", ".join(str(int(line)) for line in lines[:3]) + (" ..." if len(lines) > 3 else "")


class _Unreadable(Exception):
    """A data row that cannot be read: its reason, without file and line (and the role of the cell at fault)."""


def _likely_header(preamble: list, columns: dict[str, str]) -> tuple[list[str], int]:
    """Of the ``(cells, line)`` before the data, the header that lacks a column: the first with the most
    of ``columns`` (and then the most cells that are not numbers: a banner has one, a data row none)."""
    return max(preamble, key=lambda p: (sum(name in p[0] for name in columns.values()),
                                        sum(NUMBER.fullmatch(c) is None and c.lower() not in MISSING_CELLS
                                            for c in p[0]), -p[1]))


def _check_header(path, header: list[str], line: int, columns: dict[str, str]) -> None:
    """Refuse a header (on ``line``) that names a column twice or lacks one of ``columns`` (listing what
    it has: names are matched exactly, as typed)."""
    where = f"{path}, line {line}"
    twice = sorted({h for h in header if h and header.count(h) > 1})
    if twice:
        raise LogError(f"{where}: column {', '.join(map(repr, twice))} appears more than once in the header")
    missing = [name for name in columns.values() if name not in header]
    if missing and _numbered_header(header):
        raise LogError(f"{path}, line {line}: the header labels the columns {', '.join(map(repr, header))} (as "
                       f"pandas' to_csv does): give those labels, which {', '.join(map(repr, missing))} is none of")
    if missing and all(_COLUMN_NUMBER.fullmatch(name) for name in columns.values()):
        raise LogError(f"{path}, line {line}: the header names the columns {', '.join(map(repr, header))}, and "
                       "no data line follows within the lines read: give the columns by name")
    if missing and _numbers_only(header):  # a file without a header: its first line is data
        shown = ", ".join(header[:4]) + (", ..." if len(header) > 4 else "")
        numbers = [name for name in columns.values() if re.fullmatch(r"[+-]?\d+", name.strip())]
        wrong = [name for name in numbers if not _COLUMN_NUMBER.fullmatch(name)]
        if wrong:
            raise LogError(f"{path}: the file has no header line (line {line} holds only numbers: {shown}); its "
                           f"columns are numbered from 1 to {len(header)}, got {wrong[0]!r}")
        if numbers:
            named = [name for name in columns.values() if name not in numbers]
            raise LogError(f"{path}: the file has no header line (line {line} holds only numbers: {shown}); give "
                           f"every column by its number, counting from 1 (not {', '.join(map(repr, named))} by name)")
        first = next(iter(columns))
        option = f"--sensor {first[7:]}=1:MODEL.json" if first.startswith("sensor:") else f"--{first} 1"
        raise LogError(f"{path}: the file has no header line (line {line} holds only numbers: {shown}); give "
                       f"each column by its number, counting from 1 (e.g. {option} for the first)")
    if missing:
        raise LogError(f"{path}: no column {', '.join(map(repr, missing))}; the file has "
                       f"columns {', '.join(map(repr, header))}")


#: A column given by its number, counting from 1 (for a file without a header).
_COLUMN_NUMBER = re.compile(r"[1-9]\d{0,3}")


def _numbers_only(cells) -> bool:
    """Whether ``cells`` (a line) are all numbers (a decimal comma allowed), times of day or
    dates, or missing values, at least one of them a value: data, not a header."""
    cells = [c.strip() for c in cells]
    values = [c for c in cells if c.lower() not in MISSING_CELLS]
    return bool(values) and all(NUMBER.fullmatch(c.replace(",", ".", 1)) or clock_seconds(c) is not None
                                for c in values)


def _numbered_header(cells) -> bool:
    """Whether ``cells`` are a header of column numbers: 0, 1, 2, ... or 1, 2, 3, ... (pandas'
    ``to_csv`` of unnamed columns, its index column's header empty), not data."""
    cells = [c.strip() for c in cells]
    if len(cells) > 1 and cells[0] == "":
        cells = cells[1:]
    return len(cells) > 1 and all(c.isdigit() for c in cells) and [int(c) for c in cells] in (
        list(range(len(cells))), list(range(1, len(cells) + 1)))


def _data_row(path, row, line, header, index, columns, optional, positive, clock, decimal_comma,
              spaced=False, blank=frozenset(), clocked: set | None = None, numbered: bool = False) -> dict:
    """``{role: value}`` of one data row; raises :class:`_Unreadable` for a row that cannot be read
    and :class:`LogError` for a value that is readable but not allowed (a distance <= 0). ``spaced``:
    the columns are separated by spaces, where an empty cell cannot be told, so a short row is unreadable.
    ``numbered``: the file has no header, its columns given by number (cells beyond them are fine)."""
    if not numbered and len(row) > len(header) and "".join(row[len(header):]).strip():
        raise _Unreadable(f"{len(row)} cells, but the header names {len(header)} columns")
    if spaced and len(row) < len(header):
        raise _Unreadable(f"{len(row)} cells, but the header names {len(header)} columns (separated by spaces, a "
                          "missing cell cannot be told: write nan)")
    cells = {}
    for role, col in index.items():
        if col >= len(row) and role not in optional:
            count = "1 cell" if len(row) == 1 else f"{len(row)} cells"
            where_from = "columns count from 1" if numbered else f"the header names {len(header)} columns"
            raise _Unreadable(f"{count}, too few for column {columns[role]!r} ({where_from})")
        text = row[col].strip() if col < len(row) else ""
        where = f"{path}, line {line}: column {columns[role]!r}"
        try:
            value = _cell(text, role in optional or role in blank, where, decimal_comma, role in clock)
        except LogError as exc:
            raise _Unreadable(str(exc).split(f"line {line}: ", 1)[1], role) from None
        if role in positive and not (value > 0 or math.isnan(value)):  # NaN: a dropped row
            raise LogError(f"{where} holds {text!r:.40}; it must be > 0")
        if clocked is not None and role in clock and text and not NUMBER.fullmatch(text):
            clocked.add(role)  # a time of day or a date, now seconds
        cells[role] = value
    return cells


#: Units a distance column may be logged in (``--distance-unit``), with their size in metres.
DISTANCE_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: A distance column converted from cm or mm whose typical (90th-percentile) value is below this
#: (m) was in metres: no sensor of these kinds is calibrated with 90 % of its samples nearer.
MIN_PLAUSIBLE_DISTANCE_M = 0.05


def distances_in_metres(values, unit: str = "m", error: type[IkfError] = LogError, option: str = "--distance-unit",
                        column_option: str = "--distance") -> np.ndarray:
    """A distance column logged in ``unit`` (a key of :data:`DISTANCE_UNITS`), in metres.

    Judged, as calibration judges it, on the typical (90th-percentile) finite value: one
    beyond :data:`ikf.models.calibration.MAX_PLAUSIBLE_DISTANCE_M` in metres is refused
    with an ``error`` naming the ``option`` (``--distance-unit`` of ``ikf calibrate``,
    ``--truth-unit`` of ``ikf run``) that reads it (both, when centimetres and millimetres would
    both give a plausible distance), and one converted from cm or mm to below
    :data:`MIN_PLAUSIBLE_DISTANCE_M` as metres given the wrong unit. ``column_option`` is the
    option that names the column (``--distance``, ``--truth``).

    Parameters
    ----------
    values : array_like, shape (n,)
        The column as logged; NaN where a row has none.
    unit : {"m", "cm", "mm"}
    error : type
        The exception raised.
    option, column_option : str
        The options the messages name.

    Returns
    -------
    ndarray, shape (n,)
        Distances, m.
    """
    from ikf.models.calibration import MAX_PLAUSIBLE_DISTANCE_M

    if unit not in DISTANCE_UNITS:
        raise InputValueError(f"distance unit must be one of {', '.join(DISTANCE_UNITS)}, got {unit!r}")
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values) & (values > 0)]
    if finite.size == 0:
        return values * DISTANCE_UNITS[unit]
    top = float(np.quantile(finite, 0.9))
    if top * DISTANCE_UNITS[unit] > MAX_PLAUSIBLE_DISTANCE_M:
        smaller = [u for u, size in DISTANCE_UNITS.items()
                   if size < DISTANCE_UNITS[unit] and top * size <= MAX_PLAUSIBLE_DISTANCE_M]
        names = {"m": "metres", "cm": "centimetres", "mm": "millimetres"}
        if not smaller:
            raise error(f"distance values up to {top:g} are beyond {MAX_PLAUSIBLE_DISTANCE_M:g} m even read as "
                        f"millimetres: check that {column_option} names the reference distance column")
        readings = " or ".join(f"{top * DISTANCE_UNITS[u]:.3g} m in {u}" for u in smaller)
        raise error(f"distance values up to {top:g} look like {' or '.join(names[u] for u in smaller)}, not "
                    f"{names[unit]} ({readings}): give {' or '.join(f'{option} {u}' for u in smaller)}")
    if unit != "m" and top * DISTANCE_UNITS[unit] < MIN_PLAUSIBLE_DISTANCE_M:
        larger = [u for u, size in DISTANCE_UNITS.items() if size > DISTANCE_UNITS[unit]
                  and MIN_PLAUSIBLE_DISTANCE_M <= top * size <= MAX_PLAUSIBLE_DISTANCE_M]
        readings = " or ".join(f"{top * DISTANCE_UNITS[u]:.3g} m" + (f" in {u}" if u != "m" else " as metres")
                               for u in larger)
        fixes = " or ".join(f"{option} {u}" if u != "m" else f"leave out {option} {unit}"
                            for u in larger) or f"check that {column_option} names the reference distance column"
        raise error(f"distance values up to {top:g} are only {top * DISTANCE_UNITS[unit]:.3g} m read as {unit}, "
                    "nearer than a calibration sweep reaches" + (f" ({readings})" if larger else "") + f": {fixes}")
    return values * DISTANCE_UNITS[unit]


def check_units_row(path, data: Columns, columns: dict[str, str], units: dict[str, str],
                    error: type[IkfError] = LogError, option: str = "--distance-unit") -> None:
    """Refuse a units row under the header (``data.units``) that gives a column another
    distance unit than it is read in, naming the ``option`` (``--distance-unit``) that reads it.

    ``columns``: ``{role: column name}``; ``units``: ``{role: unit it is read in}`` (a key of
    :data:`DISTANCE_UNITS`). A unit row's other words (``s``, ``V``, ``[m/s]``) are not checked.
    """
    for role, unit in units.items():
        if not data.units or role not in data.units:
            continue
        text, line = data.units[role]
        given = text.strip("[]() ").lower()
        if given in DISTANCE_UNITS and given != unit:
            raise error(f"{path}, line {line}: the units row gives {text!r} for column {columns[role]!r}, but it is "
                        f"read in {unit}: give {option} {given}")


#: The Arduino IDE's serial monitor, with "Show timestamp", starts each line with the time it came.
_MONITOR_STAMP = re.compile(r"\d\d:\d\d:\d\d\.\d\d\d -> ")


def _named_header(lines: list[str], names) -> str | None:
    """The separator of the first of ``lines`` that, split by it, holds every column of ``names``
    (a comma, semicolon, tab, or spaces: a banner line holding one of them is no header), or None."""
    for line in lines:
        bare = _MONITOR_STAMP.sub("", line, count=1).strip()
        for delimiter in (",", ";", "\t", " "):
            cells = [c.strip() for c in (bare.split() if delimiter == " " else bare.split(delimiter))]
            if len(cells) > 1 and all(name in cells for name in names):
                return delimiter
    return None


def _delimited(handle, names=(), by_number: bool = False):
    """``(lines, dialect options)`` for :class:`csv.reader`: commas, or the semicolons or tabs
    that the header line shows (as spreadsheets in many locales write CSV), or else the spaces it
    shows (one or more: ``print(t, v, ir)``, aligned columns); the header is the first line
    that holds every column of ``names`` split by its separator, else the first line with a
    separator, after a banner without one (``Starting...``). ``by_number``: the columns are
    given by number, and the separator is the one that splits the first line of data into
    numbers (a banner or header before it may hold another). A capture of the Arduino IDE's
    serial monitor with its timestamps (``12:00:03.250 -> ``) is read without them."""
    import itertools

    if names or by_number:  # look ahead for the header, or the first line of data: a banner may hold a separator
        ahead = list(itertools.islice(handle, MAX_PREAMBLE_LINES + 2))
        handle = itertools.chain(ahead, handle)
        if by_number:
            found = next((sep for sep in map(_data_separator, ahead) if sep is not None), None)
        else:
            found = _named_header(ahead, names)
        if found is not None and not _EXCEL_SEP.fullmatch(next((x for x in ahead if x.strip()), "")):
            return _separated(handle, found, any(_MONITOR_STAMP.match(x) for x in ahead))
    head = []
    for line in handle:
        head.append(line)
        if line.strip() and not line.lstrip().startswith("#"):
            break
    header = head[-1] if head else ""
    declared = _EXCEL_SEP.fullmatch(header)
    if declared:  # Excel's first line "sep=;" names the separator: read the header after it
        head[-1] = "\n"  # a blank line, still counted as a line
        for line in handle:
            head.append(line)
            if line.strip() and not line.lstrip().startswith("#"):
                break
        return itertools.chain(head, handle), {"delimiter": declared.group(1), "skipinitialspace": True}
    skipped = 0  # a banner before the header ("Starting..."): the header is the first line with a separator
    while header.strip() and not any(c in header for c in ",;\t") and skipped < MAX_PREAMBLE_LINES:
        line = next(handle, None)
        if line is None:
            break
        head.append(line)
        if line.strip() and not line.lstrip().startswith("#"):
            header, skipped = line, skipped + 1
    delimiter = ","
    stamped = _MONITOR_STAMP.match(header) is not None  # a capture of the Arduino IDE's serial monitor
    bare = _MONITOR_STAMP.sub("", header, count=1) if stamped else header
    if "," not in bare:
        delimiter = max(";\t", key=bare.count) if any(c in bare for c in ";\t") else ","
    delimiter = _data_separator(bare) or delimiter  # a first line of data (no header): 0,097;3,201
    if delimiter == "," and "," not in bare and re.search(r"\S\s+\S", bare.strip()) is not None:
        delimiter = " "  # columns separated by spaces (Python's print(t, v, ir), aligned columns)
    return _separated(itertools.chain(head, handle), delimiter, stamped)


def _data_separator(line: str) -> str | None:
    """The separator that splits ``line`` (a serial monitor's timestamp taken off) into two or more
    numbers: semicolons or tabs first (their cells may hold decimal commas), then commas, then
    spaces; None for a line that is not data (a header, a banner, a comment)."""
    bare = _MONITOR_STAMP.sub("", line, count=1).strip()
    if bare.startswith("#"):
        return None
    for delimiter in (";", "\t", ",", " "):
        cells = bare.split() if delimiter == " " else bare.split(delimiter)
        if len(cells) > 1 and _numbers_only(cells):
            return delimiter
    return None


#: Excel's first line naming the separator (``sep=;``).
_EXCEL_SEP = re.compile(r"\s*sep=(.)\s*")


def _separated(lines, delimiter: str, stamped: bool):
    """``(lines, dialect options)`` for lines separated by ``delimiter`` (``" "``: runs of spaces,
    joined into one), the serial monitor's timestamps taken off each line when ``stamped``."""
    if stamped:
        lines = (_MONITOR_STAMP.sub("", line, count=1) for line in lines)
    if delimiter == " ":
        lines = (" ".join(line.split()) for line in lines)
    return lines, {"delimiter": delimiter, "skipinitialspace": True}


def _units_row(row, columns) -> bool:
    """Whether ``row`` (the first after the header) names units: every cell a short unit name
    (never a number: a name starts with a letter), one of the read ``columns`` holding one."""
    cells = [c.strip() for c in row]
    return (all(_UNIT_CELL.fullmatch(c) for c in cells)
            and any(col < len(cells) and cells[col].lower() not in MISSING_CELLS for col in columns))


def _cell(cell: str, optional: bool, where: str, decimal_comma: bool = False, clock: bool = False) -> float:
    """One cell as a finite float; a missing value (:data:`MISSING_CELLS`) is NaN where
    ``optional``, else an error. ``decimal_comma``: the file is separated by semicolons or
    tabs, so ``1,5`` is one and a half (as spreadsheets in many locales write it). ``clock``:
    a time of day or an ISO-8601 date and time is read as seconds (:func:`clock_seconds`)."""
    if cell.lower() in MISSING_CELLS and (optional or cell == "" or cell.lower() == "nan"):
        if not optional:
            raise LogError(f"{where} is empty or NaN")
        return math.nan
    if clock and not NUMBER.fullmatch(cell):
        seconds = clock_seconds(cell)
        if seconds is not None:
            return seconds
    if decimal_comma and cell.count(",") == 1 and "." not in cell:
        cell = cell.replace(",", ".")
    try:
        return parse_number(cell)
    except ValueError:
        kind = "not a number" if NUMBER.fullmatch(cell) is None else "too large for a float"
        if NUMBER.fullmatch(cell.replace(",", ".", 1)) is not None:
            kind += " (a decimal comma? write numbers with a decimal point)"
        elif decimal_comma and NUMBER.fullmatch(cell.replace(".", "").replace(",", ".", 1)) is not None:
            kind += " (a thousands separator? write numbers without one)"
        elif clock and re.search(r"\d[:/]\d", cell):
            kind += (" (a date or time ikf cannot read: write it as ISO-8601, 2024-05-01T12:00:03.250, as a time of "
                     "day, 12:00:03.250, or in seconds)")
        elif _WITH_UNIT.fullmatch(cell):
            kind += " (a number with its unit? write the number alone)"
        raise LogError(f"{where} holds {cell!r:.40}, {kind}") from None


#: A number followed by a unit (``12.3cm``, ``1234 ms``), which a logger may print in every cell.
_WITH_UNIT = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*(?:[a-zA-Zµ°%]{1,3}|[a-zA-Z]{1,2}/s)")


_TIME_OF_DAY = re.compile(r"(\d{1,2}):([0-5]\d):([0-5]\d(?:[.,]\d+)?)", re.ASCII)
_ISO_DATE = re.compile(r"\d{4}-\d{2}-\d{2}([T ]|$)", re.ASCII)


def clock_seconds(text: str) -> float | None:
    """A time of day (``HH:MM:SS``, ``HH:MM:SS.fff``) as seconds since midnight, or an ISO-8601 date
    and time (``2024-05-01T12:00:03.250``, ``...Z``, ``...+02:00``; UTC unless it gives an offset) as
    seconds since 1970; None for anything else. A log that passes midnight is unwrapped by
    :func:`time_axis`."""
    import datetime

    found = _TIME_OF_DAY.fullmatch(text)
    if found:
        hours, minutes, seconds = int(found[1]), int(found[2]), float(found[3].replace(",", "."))
        return hours * 3600.0 + minutes * 60.0 + seconds if hours < 24 else None
    if _ISO_DATE.match(text):
        try:
            moment = datetime.datetime.fromisoformat(text.replace("Z", "+00:00"))
        except ValueError:
            return None
        if moment.tzinfo is None:
            moment = moment.replace(tzinfo=datetime.timezone.utc)
        return moment.timestamp()
    return None


#: The option of ``ikf run`` (and ``tune``, ``report``) that gives the unit of the ``--truth`` column.
TRUTH_UNIT_OPTION = "--truth-unit"


class Truth(NamedTuple):
    """A log's reference position in metres (NaN where it has none) and what reading it did."""

    metres: np.ndarray | None
    notes: tuple[str, ...]


def truth_in_metres(path, data: Columns, column: str | None, unit: str = "m") -> Truth:
    """A log's reference position (the ``"truth"`` role of ``data``, the column ``column`` of
    ``path``) logged in ``unit`` (a key of :data:`DISTANCE_UNITS`, ``--truth-unit``), in metres.

    The column is judged and converted as ``ikf calibrate --distance-unit`` judges its distance
    column (:func:`distances_in_metres`, :func:`check_units_row`): a truth in cm or mm read as
    metres, or in metres read as mm, is refused with a :class:`LogError` naming
    :data:`TRUTH_UNIT_OPTION`. A reference's out-of-range code (:func:`_out_of_range_code`) and an
    empty cell are steps without a truth (NaN): the figures leave them out, and the notes say how many.
    ``column`` None (no ``--truth``): no truth, ``Truth(None, ())``.
    """
    if column is None:
        return Truth(None, ())
    check_units_row(path, data, {"truth": column}, {"truth": unit}, LogError, TRUTH_UNIT_OPTION)
    try:
        metres = distances_in_metres(data.values["truth"], unit, LogError, TRUTH_UNIT_OPTION, "--truth")
    except LogError as exc:
        raise LogError(exc.message, where=f"{path}: column {column!r}") from None
    metres = np.array(metres, dtype=float)
    notes = []
    missing = int(np.isnan(metres).sum())
    with np.errstate(invalid="ignore"):
        at_or_below_zero = metres <= 0.0
    if at_or_below_zero.any():  # a distance from the sensor: 0 or -1 is a reference that lost the target
        notes.append(f"{path}: column {column!r} reads 0 or less on {int(at_or_below_zero.sum())} rows (a "
                     "reference's code for no target: a distance from the sensor is positive); those rows are "
                     "not scored")
        metres[at_or_below_zero] = np.nan
    code = _out_of_range_code(metres)
    if code is not None:
        at = metres == code
        rest = metres[np.isfinite(metres) & ~at]
        notes.append(f"{path}: column {column!r} reads {code:g} m on {int(at.sum())} rows, apart from all its other "
                     f"values ({rest.min():.3g}-{rest.max():.3g} m): a reference's out-of-range code, not a "
                     "position; those rows are not scored")
        metres[at] = np.nan
    if missing:
        notes.append(f"{path}: column {column!r} is empty on {missing} of {metres.size} rows (a reference that "
                     "dropped out): the figures are over the rows that have one")
    return Truth(metres, tuple(notes))


#: A truth's largest value on a few rows is a code when every run of it starts with a jump of at
#: least this (m) and this many of the other rows' median steps.
CODE_MIN_JUMP_M = 0.5
CODE_JUMP_STEPS = 50.0


def _out_of_range_code(metres: np.ndarray) -> float | None:
    """The largest value of a truth if it is a laser reference's out-of-range code (8.19 m,
    65.535 m), which ``ikf calibrate`` drops too (:func:`ikf.models.calibration.reference_code`):
    on many rows, apart from all the others by more than their span; or on any rows, each run of
    it entered by a jump of :data:`CODE_MIN_JUMP_M` and :data:`CODE_JUMP_STEPS` median steps (a
    position cannot jump so); else None."""
    from ikf.models.calibration import CODE_MIN_ROWS

    finite = metres[np.isfinite(metres)]
    if finite.size < 2 * CODE_MIN_ROWS:
        return None
    top = float(finite.max())
    rest = finite[finite != top]
    count = finite.size - rest.size
    if count >= CODE_MIN_ROWS and rest.size >= CODE_MIN_ROWS and top - rest.max() > np.ptp(rest):
        return top
    # Fewer rows, or a track long against the code: a position sampled row by row cannot jump to
    # one value and back by much more than its steps; a code does, every time.
    if rest.size < CODE_MIN_ROWS:
        return None
    order = np.flatnonzero(np.isfinite(metres))
    values = metres[order]
    coded = values == top
    before = np.flatnonzero(coded[1:] & ~coded[:-1])  # the rows just before each run of the code
    if before.size == 0:
        return None
    steps = np.abs(np.diff(values[~coded]))
    jump = float(np.min(top - values[before]))
    return top if jump > max(CODE_MIN_JUMP_M, CODE_JUMP_STEPS * float(np.median(steps))) else None


#: Counters a logger's clock may wrap at, with their period in s and what wraps there: an Arduino's
#: ``micros()`` (2^32 us, 71.6 min), ``millis()`` (2^32 ms) and a time of day (midnight).
CLOCK_WRAPS = ((2.0 ** 32 * 1e-6, "micros() (2^32 us)"), (2.0 ** 32 * 1e-3, "millis() (2^32 ms)"),
               (86400.0, "a time of day (midnight)"))
#: A wrap is taken where the time, once a period is added, goes on within this many median steps.
WRAP_MAX_STEPS = 10


def log_columns(path, columns: dict[str, str], optional: frozenset[str], time_unit: str = "s") -> Columns:
    """A log's columns (:func:`read_columns`; ``columns`` has a ``"time"`` role, which may also be
    a time of day or an ISO-8601 date and time) with its time axis read by :func:`time_axis`.

    An empty truth cell (a reference that drops out) is a step without a truth (NaN), as an empty
    reading is a missed one."""
    from ikf.models.log import TIME_UNITS

    if time_unit not in TIME_UNITS:
        raise InputValueError(f"time unit must be one of {', '.join(TIME_UNITS)}, got {time_unit!r}")
    # A reference that drops out leaves those steps unscored (truth_in_metres).
    data = read_columns(path, columns, optional=optional, clock=frozenset({"time"}), blank=frozenset({"truth"}))
    if "time" in data.clocked and time_unit != "s":
        raise LogError(f"{path}: column {columns['time']!r} holds times of day or dates, read as seconds: leave out "
                       f"--time-unit {time_unit}")
    return time_axis(path, data, columns["time"], TIME_UNITS[time_unit])


def time_axis(path, data: Columns, column: str, size_s: float = 1.0) -> Columns:
    """``data`` with its ``"time"`` role in s (multiplied by ``size_s``, the size of its unit in s),
    a row that repeats the one before it in every column dropped (a logger that wrote a line twice;
    while such rows are at most :data:`MAX_UNREADABLE_SHARE` of the rows, as unreadable ones) and a
    clock that wrapped (:data:`CLOCK_WRAPS`: ``micros()`` after 71.6 min, a time of day at midnight,
    in the column's unit) unwrapped, each named in ``notes``. A time that goes back
    otherwise (a board reset) is left for :class:`~ikf.models.log.Log` to refuse."""
    values = {role: np.asarray(v, dtype=float) for role, v in data.values.items()}
    lines, notes = np.asarray(data.lines), list(data.notes)
    time = values["time"] * size_s
    stacked = np.column_stack(list(values.values()))
    twice = np.zeros(time.size, dtype=bool)
    twice[1:] = np.all((stacked[1:] == stacked[:-1]) | (np.isnan(stacked[1:]) & np.isnan(stacked[:-1])), axis=1)
    if twice.sum() > max(1, MAX_UNREADABLE_SHARE * time.size):  # not a line now and then: every line, or a coarse clock
        k = int(np.argmax(twice))
        raise LogError(f"{path}, line {lines[k]}: {int(twice.sum())} of the {time.size} rows repeat the row before "
                       "in every column (a logger that writes each line twice, or a clock coarser than its rate?): "
                       "write each row once, with a time that moves")
    if twice.any() and twice.sum() <= MAX_UNREADABLE_SHARE * time.size:  # else Log refuses the repeated time
        rows = "1 row that repeats" if twice.sum() == 1 else f"{int(twice.sum())} rows that repeat"
        notes.append(f"{path}: skipped {rows} the row before in every column (a line written twice): "
                     f"line {first_lines(lines[twice])}")
        keep = ~twice
        values, lines, time = {role: v[keep] for role, v in values.items()}, lines[keep], time[keep]
    steps = np.diff(time)
    forward = steps[steps > 0]
    if forward.size and (steps < 0).any():
        step = float(np.median(forward))
        raw = time.copy()  # the column as the clock counted, each wrap judged on it (not on the unwrapped)
        for k in np.flatnonzero(steps < 0) + 1:
            for period_s, what in CLOCK_WRAPS:
                period = period_s if size_s != 1.0 else _period_in_column(period_s, step)
                after = raw[k] + period - raw[k - 1]
                if raw[k - 1] <= period * (1 + 1e-12) and raw[k] >= 0 and 0 < after <= WRAP_MAX_STEPS * step:
                    time[k:] += period
                    notes.append(f"{path}, line {lines[k]}: column {column!r} goes from {raw[k - 1]:.9g} back to "
                                 f"{raw[k]:.9g}: the clock of {what} wrapped; unwrapped (+{period:.10g})")
                    break
    values["time"] = time
    return Columns(values, lines, data.units, tuple(notes), data.clocked)


def _period_in_column(period_s: float, step: float) -> float:
    """A clock's wrap ``period_s`` in the unit of a time column read as seconds whose median step is
    ``step``: s, or the ms, us or ns its steps say (a log whose unit the units check then refuses)."""
    from ikf.models.log import MAX_PLAUSIBLE_STEP_S, plausible_time_unit

    if step <= MAX_PLAUSIBLE_STEP_S:
        return period_s
    return period_s / plausible_time_unit(step)[2]


def read_log(path, *, time: str, velocity: str, voltage: str, truth: str | None = None,
             check_units: bool = True, velocity_scale: float = 1.0, truth_unit: str = "m",
             time_unit: str = "s") -> Log:
    """A recorded experiment as a :class:`~ikf.models.log.Log`.

    An empty or NaN voltage is a dropped sample (a missed observation, counted in the
    output), an empty or NaN truth a step left out of the figures; an empty or NaN time or
    velocity makes the row unreadable (skipped while
    such rows are rare, :func:`read_columns`). The time, in ``time_unit`` (``--time-unit``: s,
    ms, us, ns; or a time of day, an ISO-8601 date and time), is read by :func:`time_axis` (a row
    written twice dropped, a wrapped clock unwrapped). With ``check_units``, velocities and time
    steps that look like cm/s or ms are refused (:func:`~ikf.models.log.check_motion_units`) after
    the velocity is multiplied by ``velocity_scale`` (``--velocity-scale 0.01`` for a log in
    cm/s). The truth, logged in ``truth_unit`` (``--truth-unit``: m, cm or mm), is converted to m
    as it is read (:func:`truth_in_metres`, which refuses a unit its values contradict). What the
    reading did is in the log's ``notes``.
    """
    columns = {"time": time, "velocity": velocity, "voltage": voltage}
    if truth is not None:
        columns["truth"] = truth
    data = log_columns(path, columns, frozenset({"voltage"}), time_unit)
    reference = truth_in_metres(path, data, truth, truth_unit)
    try:
        values = data.values
        log = Log(values["time"], values["velocity"] * velocity_scale, values["voltage"], reference.metres,
                  notes=data.notes + reference.notes)
        if check_units:
            check_motion_units(log, "time" in data.clocked)
        return log
    except LogError as exc:
        where = f"{path}, line {data.lines[exc.row]}" if exc.row is not None else str(path)
        if exc.column in columns:  # the column as the user named it, not its role
            where += f": column {columns[exc.column]!r}"
        raise LogError(exc.message, exc.row, where) from None


def check_outputs(outputs: dict, inputs=()) -> None:
    """Refuse, before any work starts, outputs that cannot be written or would overwrite an input.

    Parameters
    ----------
    outputs : dict
        ``{option: path or None}``, e.g. ``{"-o": "out.csv", "--ssp": None}``.
    inputs : iterable of path-like or None
        Files the command reads; an output may be none of them (by resolved path or inode).

    Raises
    ------
    InputValueError
        Naming the option and the path: a folder, a missing or read-only folder, an
        input file, or the same file as another output.
    """
    given = {option: Path(p) for option, p in outputs.items() if p is not None}
    sources = [Path(p) for p in inputs if p is not None]
    seen: dict[Path, str] = {}
    for option, path in given.items():
        folder = _final(path).parent
        if path.is_dir():
            raise InputValueError(f"{path}: {option} is a folder; give a file name in it")
        if is_stream(path):  # a device or a pipe (/dev/null, /dev/stdout): written in place
            if not os.access(path, os.W_OK):
                raise InputValueError(f"{path}: cannot write, {option} is not writable")
        elif not folder.is_dir():
            raise InputValueError(f"{path}: cannot write, folder {str(folder)!r} does not exist")
        elif not os.access(folder, os.W_OK | os.X_OK):
            raise InputValueError(f"{path}: cannot write, folder {str(folder)!r} is not writable")
        for source in sources:
            if _same_file(path, source):
                raise InputValueError(f"{path}: {option} would overwrite the input {source}; give another "
                                      "output file")
        resolved = path.resolve()
        if resolved in seen:
            raise InputValueError(f"{path}: {option} and {seen[resolved]} name the same file")
        seen[resolved] = option


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # same inode: hard links, symbolic links, ../ detours
    except OSError:  # one of them does not exist (yet)
        return a.resolve() == b.resolve()


def json_text(document) -> str:
    """Strict JSON (RFC 8259): a NaN or infinity becomes ``null``, never bare ``NaN``."""
    return json.dumps(_finite_or_null(document), indent=2, allow_nan=False)


def _finite_or_null(value):
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, np.ndarray):
        return _finite_or_null(value.tolist())
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not JSON (write null)")


def loads_strict(text: str):
    """``json.loads`` that refuses the non-standard ``NaN``, ``Infinity`` and ``-Infinity``."""
    return json.loads(text, parse_constant=_refuse_constant)


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder."""
    return atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def atomic_write(path, write) -> Path:
    """Call ``write(binary_handle)`` on a temporary file, then rename it to ``path``.

    Raises :class:`~ikf.core.errors.InputValueError` naming the path if it cannot be written;
    nothing is left behind on failure.
    """
    with atomic_open(path) as handle:
        write(handle)
    return Path(path)


@contextlib.contextmanager
def atomic_open(path):
    """A binary handle on a temporary file beside ``path``, renamed to ``path`` when the block ends.

    The temporary file lives in ``path``'s own folder (a hidden ``.NAME.*.tmp``), so the
    rename is atomic and nothing is written elsewhere; if the block raises (Ctrl-C
    included), the temporary file is removed and ``path`` is left as it was.

    Raises
    ------
    InputValueError
        Naming the path, if its folder is missing or the file cannot be created.
    """
    path = Path(path)
    if is_stream(path):  # a device or a pipe: nothing to rename (and /dev/null must stay a device)
        try:
            with open(path, "wb") as handle:
                yield handle
        except OSError as exc:
            _raise_write_error(path, exc)
        return
    final = _final(path)  # through a symbolic link: the file it names is replaced, the link kept
    folder = final.parent
    if final.is_dir():
        raise InputValueError(f"{path}: is a folder; give a file name in it")
    if not folder.is_dir():
        raise InputValueError(f"{path}: cannot write, folder {str(folder)!r} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InputValueError(f"{path}: cannot write ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as handle:
            yield handle
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions of a new file
        os.replace(tmp, final)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            _raise_write_error(path, exc)
        raise


def is_stream(path) -> bool:
    """Whether ``path`` exists and is neither a regular file nor a folder (a device, a pipe:
    written in place, never replaced)."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _final(path: Path) -> Path:
    """``path`` with symbolic links followed (the file a write must replace)."""
    return Path(os.path.realpath(path)) if os.path.islink(path) else path


#: What a failing write says (a full disk, a quota, a reader that left): named as the output's.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EPIPE, errno.EFBIG, errno.EDQUOT, errno.EIO}


def _raise_write_error(path: Path, exc: OSError):
    """Re-raise a failed write to ``path`` as one line naming it (other OSErrors unchanged)."""
    if exc.errno in _WRITE_ERRNOS and exc.filename is None:
        raise InputValueError(f"{path}: cannot write ({exc.strerror})") from None
    raise exc


#: Rows formatted at a time when writing a CSV: memory stays bounded whatever the length.
WRITE_CHUNK_ROWS = 10_000


class CsvStream:
    """A CSV with a header, written chunk by chunk on a binary handle (full float precision).

    Whole-number columns (integer or boolean arrays: bins, flags) are written as whole
    numbers, floats with ``repr`` (they read back exactly).
    """

    def __init__(self, handle, names):
        self._handle = handle
        self.names = list(names)
        handle.write((",".join(self.names) + "\n").encode("utf-8"))

    def write(self, arrays) -> None:
        """Append rows: one array per column, all of one length."""
        arrays = [np.asarray(a) for a in arrays]
        if len(arrays) != len(self.names):
            raise ValueError(f"{len(arrays)} columns for a header of {len(self.names)}")
        formats = [(lambda x: str(int(x))) if a.dtype.kind in "iub" else (lambda x: repr(float(x)))
                   for a in arrays]
        rows = len(arrays[0]) if arrays else 0
        for start in range(0, rows, WRITE_CHUNK_ROWS):
            chunk = zip(*(a[start:start + WRITE_CHUNK_ROWS].tolist() for a in arrays))
            self._handle.write("".join(",".join(f(x) for f, x in zip(formats, row)) + "\n"
                                       for row in chunk).encode("utf-8"))


def write_columns(path, columns: dict[str, np.ndarray]) -> Path:
    """Write equal-length columns as a CSV file with a header (full float precision), streamed."""
    with atomic_open(path) as handle:
        CsvStream(handle, columns).write(list(columns.values()))
    return Path(path)


def cache_folder() -> Path:
    """The folder where ikf may keep working files that belong to no output file.

    ``$IKF_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/ikf``, else ``~/.cache/ikf``
    (created when needed). ``ikf cosim`` without ``-o`` unpacks its FMUs here, in a
    temporary folder removed when the run ends; with an output, they go beside it.
    """
    explicit = os.environ.get("IKF_CACHE_DIR")
    if explicit:
        folder = Path(explicit)
    else:
        base = os.environ.get("XDG_CACHE_HOME")
        folder = (Path(base) if base else Path.home() / ".cache") / "ikf"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputValueError(f"{folder}: cannot create the cache folder ({exc.strerror}); set IKF_CACHE_DIR "
                              "to a writable folder") from None
    return folder


@contextlib.contextmanager
def scratch_folder(parent=None, prefix: str = "ikf_"):
    """A hidden temporary folder (``.PREFIX*``) in ``parent``, removed when the block ends (Ctrl-C included).

    ``parent`` is an output's own folder; None: :func:`cache_folder`. Never the system's
    temporary folder.
    """
    parent = (cache_folder() if parent is None else Path(parent)).resolve()  # FMPy needs absolute paths
    try:
        folder = Path(tempfile.mkdtemp(prefix=f".{prefix}", dir=parent))
    except OSError as exc:
        raise InputValueError(f"{parent}: cannot make a working folder there ({exc.strerror})") from None
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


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
        document = loads_strict(path.read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise NoiseTableError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise NoiseTableError(f"{path}: is a folder, not a file") from None
    except UnicodeDecodeError as exc:
        raise NoiseTableError(decoding_problem(path, exc)) from None
    except OSError as exc:
        raise NoiseTableError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise NoiseTableError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except (ValueError, RecursionError) as exc:  # NaN/Infinity (loads_strict), absurd nesting
        raise NoiseTableError(f"{path}: not valid JSON ({exc})") from None
    check_model_document(path, document)
    try:
        sensor = SensorCurve.from_dict(document["sensor"])
        table = NoiseTable.from_dict(document["noise_table"])
    except IkfError as exc:
        raise type(exc)(f"{path}: {exc}") from None
    # A noise std wider than the whole binned voltage span is not a noise (often millivolts).
    span = float(table.edges_v[-1] - table.edges_v[0])
    if table.std_v.max() > span:
        k = int(np.argmax(table.std_v))
        raise NoiseTableError(f"{path}: noise_table std_v of bin {k} is {float(table.std_v[k]):g} V, wider than "
                              f"the bins' whole span ({span:g} V): not a noise std in volts (millivolts?)")
    return sensor, table


def check_model_fit(path, sensor: SensorCurve, table: NoiseTable) -> None:
    """Refuse a model whose noise table does not fit its curve (bins off the valid branch),
    naming the file: every command would fail on it later, or (``gains``) run on nonsense."""
    try:
        bin_distance_edges(sensor, table)
        bin_r(sensor, table)
    except IkfError as exc:
        raise NoiseTableError(f"{path}: {exc}") from None


def check_model_document(path, document) -> None:
    """Refuse a parsed model file that is not this format's, version or shape (before reading values)."""
    if not isinstance(document, dict) or document.get("format") != MODEL_FORMAT:
        raise NoiseTableError(f"{path}: not an ikf sensor model (expected \"format\": \"{MODEL_FORMAT}\")")
    version = document.get("version")
    if type(version) is not int or not 1 <= version <= MODEL_VERSION:
        raise NoiseTableError(f"{path}: \"version\" is {json.dumps(version)}; this ikf reads versions 1 to "
                              f"{MODEL_VERSION} (write it again with this ikf's `ikf calibrate`)")
    for section in ("sensor", "noise_table"):
        if section not in document:
            raise NoiseTableError(f"{path}: missing section '{section}'")
        if not isinstance(document[section], dict):
            raise NoiseTableError(f"{path}: \"{section}\" must be an object {{...}}, got "
                                  f"{json.dumps(document[section])[:40]}")
        for key, value in document[section].items():  # lists of numbers hold JSON numbers only
            bad = _not_number(value) if isinstance(value, list) else None
            if bad is not None:
                raise NoiseTableError(f"{path}: \"{section}\".\"{key}\" holds {json.dumps(bad)[:40]}, not a "
                                      "number (write numbers without quotes)")


def _not_number(value):
    """The first leaf of a (nested) JSON list that is a string or a Boolean, else None."""
    for item in value:
        if isinstance(item, list):
            found = _not_number(item)
            if found is not None:
                return found
        elif isinstance(item, (str, bool)):
            return item
    return None
