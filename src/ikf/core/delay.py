"""A sensor's lag: what a sampled signal was some time ago, from its samples.

A sensor that lags by ``L`` seconds measures the position at ``t - L``. Both the fused
replay (:func:`ikf.estimation.fusion.delayed`, whole arrays) and the fused estimator FMU
(a bounded history of ``(t, x_dr)``, one scalar per step) take that value with
:func:`value_at`, the one interpolation rule. NumPy only (it runs inside the FMUs).
"""

from __future__ import annotations

import numpy as np


def value_at(time_s, values, at_s):
    """``values`` at the times ``at_s``, linearly interpolated between samples, held beyond the ends.

    Parameters
    ----------
    time_s : array_like, shape (T,)
        Sample times, s, strictly increasing (T >= 1).
    values : array_like, shape (T,) or (T, B)
        The samples (a leading time axis).
    at_s : float or array_like, shape (N,)
        Where to take the values, s.

    Returns
    -------
    float or ndarray
        Shape ``at_s``'s followed by ``values``' trailing axes. A time before the first
        sample takes the first sample; one at or after the last, the last.
    """
    t = np.asarray(time_s, dtype=float)
    values = np.asarray(values, dtype=float)
    at = np.asarray(at_s, dtype=float)
    if t.size == 1:
        return np.broadcast_to(values[0], at.shape + values.shape[1:]).copy()[()]
    index = np.clip(np.searchsorted(t, at, side="right") - 1, 0, t.size - 2)
    w = np.clip((at - t[index]) / (t[index + 1] - t[index]), 0.0, 1.0)
    w = np.reshape(w, w.shape + (1,) * (values.ndim - 1))
    return ((1.0 - w) * values[index] + w * values[index + 1])[()]


def delayed(time_s, values, lag_s: float):
    """``values`` (shape (T,) or (T, B)) at ``t - lag_s`` for every sample time ``t`` (:func:`value_at`)."""
    if lag_s == 0.0:
        return values
    t = np.asarray(time_s, dtype=float)
    return value_at(t, values, t - lag_s)
