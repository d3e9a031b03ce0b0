"""Low-cost odometry: a noisy, biased, mis-scaled velocity, integrated for dead reckoning.

The paper's equation (1), ``x_encoder(k+1) = x_encoder(k) + t v(k)``, with the velocity
from a low-cost source instead of the ideal encoder. Its position error is the state of
the indirect Kalman filter.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ikf.core.checks import check_array, check_scalar


class OdometryParams(NamedTuple):
    """Error model of the odometry velocity ``v_odo = (1 + scale) v + bias + noise``.

    Attributes
    ----------
    noise_std_mps : float
        Standard deviation of the white velocity noise, m/s (default 0.02).
    bias_mps : float
        Constant velocity bias, m/s (default 0.0005).
    scale_error : float
        Relative scale-factor error, e.g. a wheel-radius error (default 0.005 = 0.5 %).

    The defaults are assumptions for a low-cost wheel odometer (the paper's encoder is
    ideal); the bias and scale error make dead reckoning drift in a way the random-walk
    error model only approximates (the two-state model of the gain analysis covers it).
    """

    noise_std_mps: float = 0.02
    bias_mps: float = 0.0005
    scale_error: float = 0.005

    def checked(self) -> "OdometryParams":
        """Return self after checking the values (std >= 0, all finite)."""
        check_scalar("odometry noise_std_mps", self.noise_std_mps, nonnegative=True)
        check_scalar("odometry bias_mps", self.bias_mps)
        check_scalar("odometry scale_error", self.scale_error)
        return self


def odometry_velocity(v_true_mps, standard_normal, params: OdometryParams) -> np.ndarray:
    """The odometry's velocity reading (m/s) for true velocity and unit white noise."""
    v = np.asarray(v_true_mps, dtype=float)
    return (1.0 + params.scale_error) * v + params.bias_mps + params.noise_std_mps * np.asarray(standard_normal)


def dead_reckoning(time_s, v_odo_mps, x_anchor_m, anchor_index=0) -> np.ndarray:
    """Integrate the odometry velocity (forward Euler, the paper's eq. (1)).

    .. math:: x(k+1) = x(k) + (t_{k+1} - t_k)\\, v(k), \\qquad x(k_0) = x_0

    Parameters
    ----------
    time_s : array_like, shape (T,)
    v_odo_mps : array_like, shape (T,) or (T, B)
    x_anchor_m : float or array_like, shape (B,)
        Position at step ``anchor_index``.
    anchor_index : int or array_like of int, shape (B,)

    Returns
    -------
    ndarray, same shape as ``v_odo_mps``
    """
    time = np.asarray(time_s, dtype=float)
    v = np.asarray(v_odo_mps, dtype=float)
    dt = np.diff(time).reshape((-1,) + (1,) * (v.ndim - 1))
    travelled = np.concatenate([np.zeros((1,) + v.shape[1:]), np.cumsum(dt * v[:-1], axis=0)])
    anchor = np.asarray(anchor_index)
    at_anchor = travelled[anchor] if v.ndim == 1 else np.take_along_axis(
        travelled, np.broadcast_to(anchor, v.shape[1:])[None, :], axis=0)[0]
    return np.asarray(x_anchor_m) + travelled - at_anchor


def odometry_step_variance(params: OdometryParams, v_true_mps, dt_s: float) -> float:
    """Mean-square growth of the dead-reckoning error per step, m^2: the default Q.

    The error grows each step by ``dt (scale v + bias + noise)``; its mean square over
    the given velocity profile is

    .. math:: Q = \\Delta t^2 \\left(\\sigma_v^2 + \\overline{(s\\,v + b)^2}\\right).
    """
    v = check_array("true velocity", v_true_mps, ndim=1, min_size=1)
    systematic = params.scale_error * v + params.bias_mps
    return float(dt_s ** 2 * (params.noise_std_mps ** 2 + np.mean(systematic ** 2)))


def lagged_velocity(time_s, v_odo_mps, lag_s: float) -> np.ndarray:
    """A commanded velocity as the drive follows it: a first-order lag of time constant ``lag_s``.

    A robot's log often records the *command*; the wheels reach it with a lag, so dead
    reckoning on the command runs ahead at every start and behind at every stop (``v tau``,
    6 cm at 0.2 m/s and 0.3 s). The lag is discretised exactly for each step
    (``alpha = 1 - exp(-dt / tau)``), starting at the first command; ``lag_s = 0``
    returns the velocity itself.

    Parameters
    ----------
    time_s : array_like, shape (T,)
    v_odo_mps : array_like, shape (T,) or (T, B)
    lag_s : float
        Time constant, s (>= 0).
    """
    lag = check_scalar("drive lag", lag_s, nonnegative=True)
    v = np.asarray(v_odo_mps, dtype=float)
    if lag == 0.0:
        return v
    dt = np.diff(np.asarray(time_s, dtype=float))
    out = np.empty_like(v)
    out[0] = v[0]
    for k in range(1, v.shape[0]):  # the drive answers the last command
        out[k] = lag_step(out[k - 1], v[k - 1], float(dt[k - 1]), lag)
    return out


def lag_step(y_mps, v_mps, dt_s, lag_s):
    """One step of the drive's first-order lag (:func:`lagged_velocity`): its velocity ``dt_s`` later.

    .. math:: y(k) = y(k-1) + \\alpha\\,(v(k-1) - y(k-1)), \\qquad \\alpha = 1 - e^{-\\Delta t / \\tau}

    Plain arithmetic on scalars (or arrays for ``y_mps``, ``v_mps``), so that the native
    estimator FMU's C is generated from it (:mod:`ikf.estimation.codegen`) and gives the same bits.

    Parameters
    ----------
    y_mps : float or ndarray
        The drive's velocity now, m/s.
    v_mps : float or ndarray
        The commanded velocity now, m/s.
    dt_s : float
        The step, s.
    lag_s : float
        Time constant, s (> 0).
    """
    alpha = 1.0 - math.exp(-dt_s / lag_s)
    return y_mps + alpha * (v_mps - y_mps)
