"""The indirect (error-state) Kalman filter: pure predict/update functions and one pass.

The state is the *error* of the dead-reckoned position,

.. math:: e(k) = x_{dr}(k) - x(k),

a random walk with variance ``Q`` per step (the odometry's error growth). The IR sensor
gives a position ``x_ir = x + n``, so the measurement

.. math:: z(k) = x_{dr}(k) - x_{ir}(k) = e(k) - n(k)

observes the error with noise variance ``R(k)``. The corrected position is
``x_hat = x_dr - e_hat``. Per step, with prior ``(e, P)``:

.. math::
    S = P + R, \\quad K = P / S, \\quad
    e^+ = e + K (z - e), \\quad P^+ = (1 - K) P, \\qquad
    e^-_{k+1} = e^+_k, \\quad P^-_{k+1} = P^+_k + Q.

These are the paper's equations (3)-(4) (with its typesetting corrected: ``P``, not
``x_sensor``, in the covariance lines, and ``Q`` and ``R`` variances, not standard
deviations). :func:`paper_filter` keeps the paper's own notation reachable.

A step whose ``z`` or ``R`` is not finite is a *missed observation*: predict only
(``K = 0``). ``R`` may change every step (a leading time axis), which is how the proposed
filter switches R by voltage bin.

:func:`step` is the one implementation of the arithmetic: the estimator FMU calls it
directly and :func:`ikf.estimation.filtering.filter_pass` runs it, compiled with Numba,
over whole arrays. This module needs NumPy at most (it runs inside the FMUs).
"""

from __future__ import annotations

import math



def predict(err: float, p: float, q: float) -> tuple[float, float]:
    """Time update of the random-walk error: ``(e, P) -> (e, P + Q)``."""
    return err, p + q


def update(err: float, p: float, z: float, r: float) -> tuple[float, float, float, float, float]:
    """Measurement update with ``z = e + w``, ``var(w) = R``.

    Returns
    -------
    err_post, p_post, gain, innovation, innovation_variance : float
    """
    innovation_variance = p + r
    gain = p / innovation_variance
    innovation = z - err
    return err + gain * innovation, (1.0 - gain) * p, gain, innovation, innovation_variance


def step(err: float, p: float, z: float, r: float, q: float):
    """One filter cycle: update with ``z`` (unless missed), then predict to the next step.

    Parameters
    ----------
    err, p : float
        Prior error estimate (m) and variance (m^2) at this step.
    z : float
        Measurement ``x_dr - x_ir`` (m); NaN for a missed observation.
    r : float
        Measurement noise variance (m^2); NaN or infinite for a missed observation.
    q : float
        Process noise variance added by the prediction to the next step (m^2).

    Returns
    -------
    tuple
        ``(err_post, p_post, gain, innovation, innovation_variance, observed,
        err_next, p_next)``; for a missed step the innovation terms are NaN and the gain 0.
    """
    observed = math.isfinite(z) and math.isfinite(r)
    if observed:
        err_post, p_post, gain, innovation, innovation_variance = update(err, p, z, r)
    else:
        err_post, p_post, gain, innovation, innovation_variance = err, p, 0.0, math.nan, math.nan
    err_next, p_next = predict(err_post, p_post, q)
    return err_post, p_post, gain, innovation, innovation_variance, observed, err_next, p_next


def predicted_bin(x_pred_m: float, distance_edges_m) -> int:
    """Index (in distance order) of the bin that the *predicted* position falls in.

    Parameters
    ----------
    x_pred_m : float
        Predicted position, m.
    distance_edges_m : array, shape (n + 1,)
        Bin edges as distances, increasing (the voltage edges through the sensor curve).
        Beyond either end the nearest bin is taken.
    """
    n = distance_edges_m.shape[0] - 1
    for j in range(1, n):
        if x_pred_m < distance_edges_m[j]:
            return j - 1
    return n - 1


def step_r(err_prior: float, r: float, x_dr_m: float, distance_edges_m, r_by_bin_m2) -> float:
    """The R (m^2) of one step: ``r`` itself, or by the prediction rule if one is given.

    With a non-empty ``r_by_bin_m2`` (in distance order) an observed step (finite ``r``)
    takes the R of the bin of its predicted position ``x_dr - err_prior``. Choosing the bin
    from the prediction instead of the current reading keeps R independent of that
    reading's noise: a bin chosen by the noisy voltage gives readings whose noise raised
    the voltage into a quieter bin more weight than the others, and biases the estimate
    (see ``BinnedR`` in :mod:`ikf.core.noise`).
    """
    if r_by_bin_m2.shape[0] == 0 or not math.isfinite(r):  # no rule, or a missed reading
        return r
    return r_by_bin_m2[predicted_bin(x_dr_m - err_prior, distance_edges_m)]
