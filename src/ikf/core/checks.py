"""One named checker for array shapes and values.

All user-facing functions pass their numeric inputs through :func:`check_array` so that
a typo ends with an :class:`~ikf.core.errors.InputValueError` that names the argument and the
offending value, never with a traceback from deep inside NumPy.
"""

from __future__ import annotations

import numpy as np

from ikf.core.errors import InputTypeError, InputValueError


def _describe(values: np.ndarray, bad: np.ndarray) -> str:
    if values.ndim == 0:
        return repr(float(values))
    index = np.argwhere(bad)[0]
    where = int(index[0]) if index.size == 1 else tuple(int(i) for i in index)
    return f"{float(values[tuple(index)])!r} at index {where}"


def check_array(
    name: str,
    value,
    *,
    ndim: int | tuple[int, ...] | None = None,
    shape: tuple[int | None, ...] | None = None,
    finite: bool = True,
    allow_nan: bool = False,
    positive: bool = False,
    nonnegative: bool = False,
    increasing: bool = False,
    min_size: int = 0,
    error: type[InputValueError] = InputValueError,
) -> np.ndarray:
    """Return ``value`` as a float array after checking it, or raise naming ``name``.

    Parameters
    ----------
    name : str
        The argument's name as the user knows it (used in the message).
    value : array_like
        The value to check.
    ndim : int or tuple of int, optional
        Accepted numbers of dimensions.
    shape : tuple, optional
        Expected shape; ``None`` entries accept any length.
    finite : bool
        Reject infinities and NaN (NaN is accepted when ``allow_nan``).
    positive, nonnegative : bool
        Reject values ``<= 0`` or ``< 0``.
    increasing : bool
        Require a 1-D array in strictly increasing order.
    min_size : int
        Minimum number of elements.
    error : type
        The :class:`~ikf.core.errors.InputValueError` subclass to raise.

    Returns
    -------
    numpy.ndarray of float
    """
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"{name} must be numeric, got {value!r:.80}") from exc
    if ndim is not None:
        accepted = (ndim,) if isinstance(ndim, int) else ndim
        if array.ndim not in accepted:
            raise error(f"{name} must have {' or '.join(map(str, accepted))} dimension(s), got shape {array.shape}")
    if shape is not None:
        if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
            wanted = tuple("any" if s is None else s for s in shape)
            raise error(f"{name} must have shape {wanted}, got {array.shape}")
    if array.size < min_size:
        raise error(f"{name} needs at least {min_size} value(s), got {array.size}")
    if finite:
        bad = ~np.isfinite(array)
        if allow_nan:
            bad &= ~np.isnan(array)
        if bad.any():
            raise error(f"{name} must be finite, got {_describe(array, bad)}")
    compare = np.nan_to_num(array, nan=np.inf) if allow_nan else array
    if positive and (compare <= 0).any():
        raise error(f"{name} must be > 0, got {_describe(array, compare <= 0)}")
    if nonnegative and (compare < 0).any():
        raise error(f"{name} must be >= 0, got {_describe(array, compare < 0)}")
    if increasing:
        if array.ndim != 1:
            raise error(f"{name} must be one-dimensional to be increasing, got shape {array.shape}")
        steps = np.diff(array)
        if (steps <= 0).any():
            k = int(np.argmax(steps <= 0))
            raise error(
                f"{name} must be strictly increasing, but value {float(array[k + 1])!r} at index {k + 1} "
                f"follows {float(array[k])!r}"
            )
    return array


def check_scalar(name: str, value, *, positive: bool = False, nonnegative: bool = False,
                 error: type[InputValueError] = InputValueError) -> float:
    """Return ``value`` as a finite float, or raise naming ``name`` (see :func:`check_array`)."""
    return float(check_array(name, value, ndim=0, positive=positive, nonnegative=nonnegative, error=error))
