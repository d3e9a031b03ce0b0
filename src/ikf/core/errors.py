"""The domain exceptions of ikf, in one place.

Every error a user can cause derives from :class:`IkfError` and from the built-in
exception a Python user would expect (``ValueError`` or ``TypeError``), so that
``except ValueError`` keeps working in user code while the command line can turn any
:class:`IkfError` into a one-line message and a non-zero exit.
"""


class IkfError(Exception):
    """Base of all ikf errors that a user's input can cause."""


class InputValueError(IkfError, ValueError):
    """A value has the wrong shape, sign, order or is not finite."""


class InputTypeError(IkfError, TypeError):
    """A value is of a type that cannot be used."""


class NoiseTableError(InputValueError):
    """A voltage-binned noise table is inconsistent (edges, variances, counts)."""


class SensorModelError(InputValueError):
    """A sensor curve cannot be built or used as asked."""


class CalibrationError(InputValueError):
    """Calibration samples cannot produce a sensor model and noise table."""


class LogError(InputValueError):
    """A recorded or simulated log is unusable (columns, time axis, NaN rows).

    ``row`` is the 0-based data row the problem is in, where there is one; the message
    names it as "(row k)" unless a file reader gives ``where`` (file and line) instead.
    ``column`` is the role of the column at fault (``"time"``, ``"velocity"``, ...), so
    that a file reader can name the column as its file does.
    """

    def __init__(self, message: str, row: int | None = None, where: str | None = None,
                 column: str | None = None):
        self.message, self.row, self.where, self.column = message, row, where, column
        if where is not None:
            text = f"{where}: {message}"
        else:
            text = message if row is None else f"{message} (row {row})"
        super().__init__(text)


class ModelError(InputValueError):
    """A filter model is unusable (non-positive noise, unstable or undetectable)."""


class CosimError(InputValueError):
    """An FMU, a system description or a co-simulation cannot be run as asked."""


class ReportError(InputValueError):
    """A report cannot be produced from the given inputs."""


def field_problem(what: str, exc: Exception) -> str:
    """What is wrong with a description read from a file (``what``: "noise table", ...), given the
    KeyError or TypeError that building it raised: a key missing, or the checker's own words."""
    if isinstance(exc, IkfError):  # e.g. "bin standard deviation must be numeric, got ..."
        return f"{what}: {exc}"
    return f"{what} lacks or mistypes {exc}"
