"""Provenance of a report: what produced it, from which inputs, so that it can be redone.

Everything here is derived from the inputs and the installed software, never from the
clock, so that the same inputs give the same bytes. The report's date is
``SOURCE_DATE_EPOCH`` when that is set (the reproducible-builds convention), otherwise
the latest modification time of the input files.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import NamedTuple

from ikf.core.errors import ReportError

#: Distributions whose versions decide the report's numbers and drawing.
PACKAGES = ("ikf", "numpy", "scipy", "control", "numba", "casadi", "fmpy", "pythonfmu",
            "matplotlib", "pypdf")


class InputFile(NamedTuple):
    """One file the report read: its role, path as given, size (bytes) and SHA-256."""

    role: str
    path: str
    size_bytes: int
    sha256: str


class Provenance(NamedTuple):
    """Enough to regenerate a report.

    Attributes
    ----------
    command : str
        The ``ikf report`` command line that decides the content (output path and
        ``--quiet`` left out: they do not change a byte of it).
    date : datetime
        The report's date (UTC).
    date_source : str
        Where the date comes from.
    python : str
        Interpreter version and platform.
    packages : tuple of (str, str)
        Distribution name and version.
    seeds : tuple of (str, str)
        What each random stream is seeded with.
    files : tuple of InputFile
    digests : tuple of (str, str)
        SHA-256 of derived inputs (the noise table and sensor curve as canonical JSON).
    """

    command: str
    date: datetime
    date_source: str
    python: str
    packages: tuple[tuple[str, str], ...]
    seeds: tuple[tuple[str, str], ...]
    files: tuple[InputFile, ...]
    digests: tuple[tuple[str, str], ...]

    @property
    def regenerate(self) -> str:
        """The shell command that gives the same bytes again."""
        return f"SOURCE_DATE_EPOCH={int(self.date.timestamp())} {self.command}"


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def canonical_json_sha256(document: dict) -> str:
    """SHA-256 of ``document`` as canonical JSON (sorted keys, no spaces, UTF-8)."""
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return sha256_bytes(text.encode("utf-8"))


def input_file(role: str, path) -> InputFile:
    """Describe an input file; :class:`ReportError` if it cannot be read."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ReportError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    return InputFile(role, str(path), len(data), sha256_bytes(data))


def package_versions(names=PACKAGES) -> tuple[tuple[str, str], ...]:
    """Installed version of each distribution (``"not installed"`` where absent)."""
    versions = []
    for name in names:
        try:
            versions.append((name, metadata.version(name)))
        except metadata.PackageNotFoundError:
            versions.append((name, "not installed"))
    return tuple(versions)


def report_date(paths, environ=None) -> tuple[datetime, str]:
    """The report's date: ``SOURCE_DATE_EPOCH`` or the newest input file's modification.

    Parameters
    ----------
    paths : iterable of path-like
        The input files.
    environ : mapping, optional
        Environment to read ``SOURCE_DATE_EPOCH`` from (default ``os.environ``).

    Returns
    -------
    date : datetime, UTC, whole seconds
    source : str

    Raises
    ------
    ReportError
        If ``SOURCE_DATE_EPOCH`` is not a whole number of seconds.
    """
    environ = os.environ if environ is None else environ
    epoch = environ.get("SOURCE_DATE_EPOCH")
    if epoch:
        try:
            seconds = int(epoch)
        except ValueError:
            raise ReportError(f"SOURCE_DATE_EPOCH must be a whole number of seconds, got {epoch!r}") from None
        source = "SOURCE_DATE_EPOCH"
    else:
        seconds = max(int(Path(p).stat().st_mtime) for p in paths)
        source = "latest modification time of the input files (set SOURCE_DATE_EPOCH to choose)"
    return datetime.fromtimestamp(seconds, timezone.utc), source


def python_description() -> str:
    """Interpreter and platform, e.g. ``CPython 3.11.9 on Linux x86_64``."""
    return f"{platform.python_implementation()} {platform.python_version()} on {platform.system()} {platform.machine()}"
