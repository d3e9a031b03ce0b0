"""Whole filter passes: :func:`filter_pass` runs :func:`ikf.core.kalman.step` over a log.

The pass is compiled with Numba (the same step functions, compiled and inlined; the loop
cached on disk, keyed by the code it compiles); ``compiled=False`` runs the same loop in
plain Python, with identical results (the tests hold them equal). :func:`paper_filter`
keeps the paper's own notation reachable.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ikf.core.checks import check_array, check_scalar
from ikf.core.errors import ModelError
from ikf.core.kalman import (DEFAULT_PATIENCE, USED, linearised_reading, normalised_innovation_squared, predict,
                             predict_drift, predicted_bin, screen, screen_reading, sensor_screen, sensor_update,
                             sensor_screen_voltage, sensor_update_voltage, step_r, update, update_drift,
                             update_voltage)
from ikf.core.sensor import SensorCurve, _hermite, branch_reading


class FilterResult(NamedTuple):
    """A whole filter pass; every array has the shape of ``z``: ``(T,)`` or ``(T, B)``.

    The pass stores what cannot be derived (posterior, gain, which steps were observed)
    with its inputs; priors and innovations are derived on access.

    Attributes
    ----------
    err_post, p_post : ndarray
        Error estimate (m) and variance (m^2) after the update at each step.
    gain : ndarray
        Kalman gain K (0 on missed steps).
    observed : ndarray of bool
        Whether the step used a measurement.
    z, r, q : ndarray
        The measurements, the measurement noise variances used (NaN where missed) and
        the process noise variances of the pass.
    err0, p0 : ndarray, shape () or (B,)
        The prior at step 0.
    status : ndarray of int8, optional
        How :func:`ikf.core.kalman.screen` decided each step (:data:`~ikf.core.kalman.USED`,
        ...); None for a pass without screening (then ``observed`` says it all).
    p_added : ndarray, optional
        Variance added to the prior by a re-acquisition after a run of gate rejections, m^2.
    drift : FusionResult, optional
        A two-state pass (see :class:`Drift`): the whole fused result, whose ``drift_post``
        is the drift estimate and whose innovations are the priors' (the position error's
        prior is no longer the previous posterior).
    """

    err_post: np.ndarray
    p_post: np.ndarray
    gain: np.ndarray
    observed: np.ndarray
    z: np.ndarray
    r: np.ndarray
    q: np.ndarray
    err0: np.ndarray
    p0: np.ndarray
    status: np.ndarray | None = None
    p_added: np.ndarray | None = None
    drift: "FusionResult | None" = None

    @property
    def err_prior(self) -> np.ndarray:
        """Error estimate before the update at each step, m."""
        if self.drift is not None:  # e' = e + g d: not derivable from the position error alone
            return np.where(self.observed, self.z - self.drift.innovation[:, 0], np.nan)
        return np.concatenate([self.err0[None], self.err_post[:-1]])

    @property
    def p_prior(self) -> np.ndarray:
        """Error variance before the update at each step, m^2 (NaN on missed steps of a two-state pass)."""
        if self.drift is not None:
            return self.drift.innovation_variance[:, 0] - self.r
        prior = np.concatenate([self.p0[None], self.p_post[:-1] + self.q[:-1]])
        return prior if self.p_added is None else prior + self.p_added

    @property
    def innovation(self) -> np.ndarray:
        """``z - err_prior``, m (NaN on missed steps)."""
        if self.drift is not None:
            return self.drift.innovation[:, 0]
        return np.where(self.observed, self.z - self.err_prior, np.nan)

    @property
    def innovation_variance(self) -> np.ndarray:
        """``P_prior + R``, m^2 (NaN on missed steps)."""
        if self.drift is not None:
            return self.drift.innovation_variance[:, 0]
        return np.where(self.observed, self.p_prior + self.r, np.nan)

    @property
    def nis(self) -> np.ndarray:
        """Normalised innovation squared of each used reading (NaN elsewhere)."""
        return normalised_innovation_squared(self.innovation, self.innovation_variance)


def _fusion_loop(z, r, q, err0, p0, x_dr, z_near, dropped, edges, n_bins, r_by_bin, spans, gates, patience,
                 voltage, curve_form, curve_params, curve_knots, n_knots, curve_ends,
                 state_out, sensor_out, observed_out, status_out):
    """The pass over (S, T, B) inputs: per step, :func:`sensor_update` for each sensor, then one prediction.

    ``edges``/``r_by_bin`` hold each sensor's per-bin rule padded to the longest
    (``n_bins[s]`` bins; 0: R as given); ``spans[s]`` its valid range (NaN: no acceptance
    by prediction); ``gates[s]`` its gate. Inputs are laid out (sensor, step, run), each
    sensor's a contiguous copy (or view) of its own; outputs (run, step, [sensor,]
    quantity), so that a step writes one contiguous block (a handful of write streams
    instead of one per sensor and quantity): ``state_out`` the posterior error and
    variance, ``sensor_out`` the gain, R used, variance added by a re-acquisition,
    innovation and its variance of each reading.

    A sensor with ``curve_form[s] >= 0`` is updated in its own units
    (:func:`sensor_update_voltage`, its ``r_by_bin`` the reading's variance) with its
    reading ``voltage[s]``, the curve linearised at each prediction by
    :func:`branch_reading`: ``curve_params[s]``, ``curve_knots[s, :, :n_knots[s]]`` (u, v,
    d) and ``curve_ends[s]`` (``l_min, l_max, sign``) as :class:`~ikf.core.sensor.BranchArrays`.
    """
    n_sensors, n_steps, n_runs = z.shape
    no_edges, no_r = np.zeros(1), np.zeros(0)  # the per-bin rule of a sensor without one
    for b in range(n_runs):
        err = err0[b]
        p = p0[b]
        runs = np.zeros(n_sensors, dtype=np.int64)
        z_last = np.full(n_sensors, np.nan)
        for k in range(n_steps):
            for s in range(n_sensors):
                # Arrays are passed as expressions, never assigned to a variable in the loop:
                # each assignment counts references (atomically), which cost more than the step.
                n = n_bins[s]
                if curve_form[s] >= 0:  # the update in volts (always with a rule)
                    m = n_knots[s]
                    h, slope = branch_reading(x_dr[s, k, b] - err, curve_form[s], curve_params[s, 0],
                                              curve_params[s, 1], curve_params[s, 2], curve_knots[s, 0, :m],
                                              curve_knots[s, 1, :m], curve_knots[s, 2, :m], curve_ends[s, 2],
                                              curve_ends[s, 0], curve_ends[s, 1])
                    (err, p, gain, innovation, innovation_variance, r_used, status, added, runs[s],
                     z_last[s]) = sensor_update_voltage(
                        err, p, z[s, k, b], r[s, k, b], dropped[s, k, b], x_dr[s, k, b], z_near[s, k, b], spans[s, 0],
                        spans[s, 1], gates[s], runs[s], patience, z_last[s], edges[s, :n + 1], r_by_bin[s, :n],
                        voltage[s, k, b], h, slope)
                elif n > 0:  # a view of the per-bin rule only where there is one
                    (err, p, gain, innovation, innovation_variance, r_used, status, added, runs[s],
                     z_last[s]) = sensor_update(err, p, z[s, k, b], r[s, k, b], dropped[s, k, b], x_dr[s, k, b],
                                                z_near[s, k, b], spans[s, 0], spans[s, 1], gates[s], runs[s],
                                                patience, z_last[s], edges[s, :n + 1], r_by_bin[s, :n])
                else:
                    (err, p, gain, innovation, innovation_variance, r_used, status, added, runs[s],
                     z_last[s]) = sensor_update(err, p, z[s, k, b], r[s, k, b], dropped[s, k, b], x_dr[s, k, b],
                                                z_near[s, k, b], spans[s, 0], spans[s, 1], gates[s], runs[s],
                                                patience, z_last[s], no_edges, no_r)
                sensor_out[b, k, s, 0] = gain
                sensor_out[b, k, s, 1] = r_used
                sensor_out[b, k, s, 2] = added
                sensor_out[b, k, s, 3] = innovation
                sensor_out[b, k, s, 4] = innovation_variance
                status_out[b, k, s] = status
                observed_out[b, k, s] = gain > 0.0  # P > 0: a used reading has K > 0
            state_out[b, k, 0] = err
            state_out[b, k, 1] = p
            err, p = predict(err, p, q[k, b])


def _fusion_loop_drift(z, r, q, err0, p0, x_dr, z_near, dropped, edges, n_bins, r_by_bin, spans, gates, patience,
                       voltage, curve_form, curve_params, curve_knots, n_knots, curve_ends,
                       g, q_drift, drift0, p_drift0, state_out, sensor_out, observed_out, status_out):
    """:func:`_fusion_loop` with the two-state error ``(e, d)``: each reading screened on ``P00``,
    updated with :func:`update_drift`, one :func:`predict_drift` per step (``g``, ``q_drift``: (T, B)).

    A sensor updated in its own units (``curve_form[s] >= 0``, as in :func:`_fusion_loop`) is
    screened by :func:`sensor_screen_voltage` and updates with its linearised reading, which
    is the update in volts. ``state_out`` holds the posterior ``e``, ``P00``, ``d``, ``P01`` and ``P11``.
    """
    n_sensors, n_steps, n_runs = z.shape
    no_edges, no_r = np.zeros(1), np.zeros(0)
    for b in range(n_runs):
        err, drift = err0[b], drift0[b]
        p00, p01, p11 = p0[b], 0.0, p_drift0[b]
        runs = np.zeros(n_sensors, dtype=np.int64)
        z_last = np.full(n_sensors, np.nan)
        for k in range(n_steps):
            for s in range(n_sensors):
                n = n_bins[s]
                z_k = z[s, k, b]
                if curve_form[s] >= 0:  # in volts: the linearised reading is the measurement
                    m = n_knots[s]
                    h, slope = branch_reading(x_dr[s, k, b] - err, curve_form[s], curve_params[s, 0],
                                              curve_params[s, 1], curve_params[s, 2], curve_knots[s, 0, :m],
                                              curve_knots[s, 1, :m], curve_knots[s, 2, :m], curve_ends[s, 2],
                                              curve_ends[s, 0], curve_ends[s, 1])
                    z_k, r_used, _, status, added, runs[s], z_last[s] = sensor_screen_voltage(
                        err, p00, z_k, r[s, k, b], dropped[s, k, b], x_dr[s, k, b], z_near[s, k, b], spans[s, 0],
                        spans[s, 1], gates[s], runs[s], patience, z_last[s], edges[s, :n + 1], r_by_bin[s, :n],
                        voltage[s, k, b], h, slope)
                elif n > 0:  # arrays as expressions, not variables (see _fusion_loop)
                    r_used, status, added, runs[s], z_last[s] = sensor_screen(
                        err, p00, z_k, r[s, k, b], dropped[s, k, b], x_dr[s, k, b], z_near[s, k, b], spans[s, 0],
                        spans[s, 1], gates[s], runs[s], patience, z_last[s], edges[s, :n + 1], r_by_bin[s, :n])
                else:
                    r_used, status, added, runs[s], z_last[s] = sensor_screen(
                        err, p00, z_k, r[s, k, b], dropped[s, k, b], x_dr[s, k, b], z_near[s, k, b], spans[s, 0],
                        spans[s, 1], gates[s], runs[s], patience, z_last[s], no_edges, no_r)
                p00 += added
                sensor_out[b, k, s, 1] = r_used
                sensor_out[b, k, s, 2] = added
                used = status == USED and z_k == z_k and r_used == r_used and r_used < np.inf
                if used:
                    (err, drift, p00, p01, p11, sensor_out[b, k, s, 0], sensor_out[b, k, s, 3],
                     sensor_out[b, k, s, 4]) = update_drift(err, drift, p00, p01, p11, z_k, r_used)
                else:
                    sensor_out[b, k, s, 0] = 0.0
                    sensor_out[b, k, s, 3] = np.nan
                    sensor_out[b, k, s, 4] = np.nan
                status_out[b, k, s] = status
                observed_out[b, k, s] = used
            state_out[b, k, 0] = err
            state_out[b, k, 1] = p00
            state_out[b, k, 2] = drift
            state_out[b, k, 3] = p01
            state_out[b, k, 4] = p11
            err, drift, p00, p01, p11 = predict_drift(err, drift, p00, p01, p11, g[k, b], q[k, b], q_drift[k, b])


_compiled_loop = None
_compiled_drift_loop = None


def _jit(numba, fn, cache=False, **compiled_helpers):
    """Compile ``fn`` with the module-level functions it calls replaced by compiled ones.

    Helpers are inlined into their callers (no per-call reference counting of array
    arguments); the loop itself is cached on disk, so a new process does not compile it.
    """
    rebound = type(fn)(fn.__code__, dict(fn.__globals__, **compiled_helpers), fn.__name__)
    return numba.njit(cache=True)(rebound) if cache else numba.njit(inline="always")(rebound)


def _cache_dir(numba) -> str:
    """Where the compiled loop is cached: a folder named by a digest of the code it compiles.

    Numba keys its disk cache on the decorated function's own file only, so a change to
    :mod:`ikf.core.kalman` alone (the step it inlines) would load a stale loop; a folder per
    digest of both sources (and of Numba's version) cannot. Under ``NUMBA_CACHE_DIR`` if
    set, else beside this module if writable, else in the user's cache folder.
    """
    from ikf.core import kalman, sensor

    digest = hashlib.sha256(numba.__version__.encode())
    for module_file in (kalman.__file__, sensor.__file__, __file__):
        digest.update(Path(module_file).read_bytes())
    here = Path(__file__).parent / "__pycache__"
    base = os.environ.get("NUMBA_CACHE_DIR") or (
        str(here) if os.access(here if here.exists() else here.parent, os.W_OK)
        else str(Path.home() / ".cache" / "ikf"))
    return os.path.join(base, f"ikf-numba-{digest.hexdigest()[:16]}")


def _loop(drift: bool = False):
    """The compiled pass (``drift``: the two-state one), built once per process on first use
    (cached on disk across processes)."""
    global _compiled_loop, _compiled_drift_loop
    if (_compiled_drift_loop if drift else _compiled_loop) is None:
        import numba

        r_jit = _jit(numba, step_r, predicted_bin=_jit(numba, predicted_bin))
        reading_jit = _jit(numba, screen_reading, screen=_jit(numba, screen))
        screen_jit = _jit(numba, sensor_screen, step_r=r_jit, screen_reading=reading_jit)
        screen_voltage_jit = _jit(numba, sensor_screen_voltage, step_r=r_jit, screen_reading=reading_jit,
                                  linearised_reading=_jit(numba, linearised_reading))
        saved = numba.config.CACHE_DIR
        numba.config.CACHE_DIR = _cache_dir(numba)  # read when the dispatcher is made
        try:
            if drift:
                _compiled_drift_loop = _jit(numba, _fusion_loop_drift, cache=True, sensor_screen=screen_jit,
                                            sensor_screen_voltage=screen_voltage_jit,
                                            update_drift=_jit(numba, update_drift),
                                            predict_drift=_jit(numba, predict_drift),
                                            branch_reading=_jit(numba, branch_reading, _hermite=_jit(numba, _hermite)))
            else:
                update_jit = _jit(numba, sensor_update, sensor_screen=screen_jit, update=_jit(numba, update))
                voltage_jit = _jit(numba, sensor_update_voltage, sensor_screen_voltage=screen_voltage_jit,
                                   update_voltage=_jit(numba, update_voltage))
                _compiled_loop = _jit(numba, _fusion_loop, cache=True, sensor_update=update_jit,
                                      sensor_update_voltage=voltage_jit, predict=_jit(numba, predict),
                                      branch_reading=_jit(numba, branch_reading, _hermite=_jit(numba, _hermite)))
        finally:
            numba.config.CACHE_DIR = saved
    return _compiled_drift_loop if drift else _compiled_loop


def _per_step(name: str, value, shape: tuple[int, int]) -> np.ndarray:
    """``value`` as a (T, B) float array: a scalar, a (T,) sequence (leading time axis), or (T, B)."""
    array = np.asarray(value, dtype=float)
    if array.ndim == 1 and array.shape[0] == shape[0]:
        array = array[:, None]
    try:
        return np.broadcast_to(array, shape)  # a view: constant R or Q costs no copy
    except ValueError:
        raise ModelError(f"{name} has shape {array.shape}; expected a scalar, ({shape[0]},) or {shape}") from None


class Acceptance(NamedTuple):
    """What acceptance by prediction needs, arrays shaped like ``z``.

    Attributes
    ----------
    x_dr_m : ndarray
        Dead-reckoned position, m (the prediction is ``x_dr - err_prior``).
    z_near : ndarray
        ``x_dr - x_near`` for the fold-back branch's distance of the same voltage, m; NaN
        where the voltage has no fold-back pre-image.
    dropped : ndarray of bool
        Samples that are missing altogether (NaN voltage).
    span_m : tuple of float
        ``(lo, hi)``: the valid range of the sensor, m; the sensor observes when the
        prediction lies inside.
    """

    x_dr_m: np.ndarray
    z_near: np.ndarray
    dropped: np.ndarray
    span_m: tuple[float, float]


class VoltageUpdate(NamedTuple):
    """The update in the sensor's own units for a channel (see :func:`ikf.core.kalman.update_voltage`).

    The channel's ``r_by_prediction`` then gives the *reading's* noise variance per bin
    (V^2, or the ranger's unit squared), chosen by the predicted position, and its ``z``
    (the distance form's reading) only says which readings lie on the valid branch and
    starts the prior.

    Attributes
    ----------
    voltage_v : ndarray
        The readings (V), shaped like the channel's ``z``.
    curve : SensorCurve
        The sensor's curve, linearised at each prediction.
    """

    voltage_v: np.ndarray
    curve: SensorCurve


class Channel(NamedTuple):
    """One sensor's part of a fused pass; arrays shaped like the pass's ``(T,)`` or ``(T, B)``.

    Attributes
    ----------
    z : ndarray
        Measurements ``x_dr - x_sensor``, m (NaN: missed), against this sensor's own
        dead-reckoned position (delayed by its lag).
    r : ndarray
        Measurement noise variance per step, m^2 (NaN or inf: missed), broadcastable to ``z``.
    r_by_prediction : tuple, optional
        ``(x_dr, distance_edges_m, r_by_bin_m2)``, as :func:`filter_pass`'s.
    acceptance : Acceptance, optional
        As :func:`filter_pass`'s.
    gate : float
        This sensor's chi-square gate; 0: off.
    voltage : VoltageUpdate, optional
        Update in the sensor's own units (needs ``r_by_prediction``, in those units).
    """

    z: np.ndarray
    r: np.ndarray
    r_by_prediction: tuple | None = None
    acceptance: Acceptance | None = None
    gate: float = 0.0
    voltage: VoltageUpdate | None = None


class Drift(NamedTuple):
    """The second error state of the two-state model: a drift ``d`` of the odometry.

    ``e(k+1) = e(k) + g(k) d(k)``, ``d`` a random walk. Arrays broadcast to ``(T,)`` or ``(T, B)``.

    Attributes
    ----------
    g : array_like
        What the drift multiplies per step: ``dt`` (s) for a velocity bias (m/s), the
        commanded travel ``v dt`` (m) for a scale error (the fraction not travelled).
    q_drift : float or array_like
        Random-walk variance of ``d`` per step (> 0).
    d0, p_drift0 : float or array_like, shape (B,)
        Prior of the drift: mean and variance (> 0).
    """

    g: np.ndarray
    q_drift: float
    d0: float = 0.0
    p_drift0: float = 0.04


class FusionResult(NamedTuple):
    """A fused pass over S sensors: the shared state ``(T,)``/``(T, B)``, the sensors' ``(T, S)``/``(T, S, B)``.

    Attributes
    ----------
    err_post, p_post : ndarray
        Error estimate (m) and variance (m^2) after all of a step's updates.
    gain, innovation, innovation_variance, r, p_added : ndarray
        Per sensor and step: the gain (0 where not used), innovation (m) and its variance
        (m^2) (NaN where not used), the R chosen (m^2) and the variance added by a
        re-acquisition (m^2).
    observed : ndarray of bool
        Whether each sensor's reading updated the filter.
    status : ndarray of int8
        How :func:`ikf.core.kalman.screen` decided each reading.
    z, q, err0, p0 : ndarray
        The measurements, the process noise and the prior at step 0.
    drift_post, p_drift_post, p_cross_post : ndarray, optional
        With a :class:`Drift`: the drift estimate, its variance and its covariance with
        the position error after each step's updates; None otherwise.
    """

    err_post: np.ndarray
    p_post: np.ndarray
    gain: np.ndarray
    innovation: np.ndarray
    innovation_variance: np.ndarray
    r: np.ndarray
    p_added: np.ndarray
    observed: np.ndarray
    status: np.ndarray
    z: np.ndarray
    q: np.ndarray
    err0: np.ndarray
    p0: np.ndarray
    drift_post: np.ndarray | None = None
    p_drift_post: np.ndarray | None = None
    p_cross_post: np.ndarray | None = None

    @property
    def nis(self) -> np.ndarray:
        """Normalised innovation squared of each used reading (NaN elsewhere), per sensor."""
        return normalised_innovation_squared(self.innovation, self.innovation_variance)


def _channel_arrays(index: int, channel: Channel, shape: tuple[int, int]):
    """One channel's (T, B) inputs to the loop: z, r, x_dr, z_near, dropped, rule, span."""
    where = f"sensor {index}: " if index >= 0 else ""
    z = np.asarray(channel.z, dtype=float)
    z2 = z.reshape(shape) if z.size == shape[0] * shape[1] else None
    if z2 is None or z.ndim not in (1, 2):
        raise ModelError(f"{where}z must have shape {shape[:1] if shape[1] == 1 else shape}, got {z.shape}")
    if np.isinf(z2).any():
        k = tuple(int(i) for i in np.argwhere(np.isinf(z2))[0])
        raise ModelError(f"{where}z must be finite or NaN (missed), got {float(z2[k])!r} at step {k[0]}")
    r_in = np.asarray(channel.r, dtype=float)
    bad_r = r_in <= 0  # NaN compares False: a missed observation, not an error
    if bad_r.any():
        k = np.argwhere(bad_r)[0]
        raise ModelError(f"{where}R must be > 0 m^2, got {float(r_in[tuple(k)])!r} at step {int(k[0]) if k.size else 0}")
    r2 = _per_step("R", r_in, shape)
    if channel.r_by_prediction is None:
        x_dr, edges, r_by_bin = None, np.zeros(1), np.zeros(0)
    else:
        x_dr, edges, r_by_bin = channel.r_by_prediction
        x_dr = check_array("x_dr", x_dr, shape=z.shape, error=ModelError).reshape(shape)
        r_by_bin = check_array("R per bin", r_by_bin, ndim=1, min_size=1, positive=True, error=ModelError)
        edges = check_array("bin distance edges", edges, shape=(r_by_bin.size + 1,), increasing=True,
                            error=ModelError)
    gate = check_scalar("gate", channel.gate, nonnegative=True, error=ModelError)
    acceptance = channel.acceptance
    if acceptance is None:
        # No acceptance: a NaN z is missed whether or not it is marked dropped (screen), so nothing to mark.
        z_near, dropped, span = None, None, (np.nan, np.nan)
    else:
        x_dr = check_array("x_dr", acceptance.x_dr_m, shape=z.shape, error=ModelError).reshape(shape)
        z_near = np.asarray(acceptance.z_near, dtype=float).reshape(shape)
        dropped = np.asarray(acceptance.dropped, dtype=np.bool_).reshape(shape)
        span = tuple(check_array("valid range", acceptance.span_m, shape=(2,), increasing=True, error=ModelError))
    if channel.voltage is None:
        voltage = None
    else:
        if channel.r_by_prediction is None:
            raise ModelError(f"{where}the update in volts needs the reading's noise per bin by prediction "
                             "(r_by_prediction)")
        voltage = np.asarray(channel.voltage.voltage_v, dtype=float)
        if voltage.shape != z.shape:
            raise ModelError(f"{where}the readings have shape {voltage.shape}, z {z.shape}")
        voltage = voltage.reshape(shape)
    return z2, r2, x_dr, z_near, dropped, edges, r_by_bin, span, gate, voltage


def fusion_pass(channels, q, err0=0.0, p0=None, *, patience: int = DEFAULT_PATIENCE, drift: Drift | None = None,
                compiled: bool = True) -> FusionResult:
    """Run the indirect Kalman filter over a log with several range sensors.

    Every sensor measures the same error state (its position minus the dead-reckoned
    one); at each step each sensor's reading is screened and used in turn
    (:func:`ikf.core.kalman.sensor_update`, in the order given), then the state is
    predicted once. The sequential scalar updates equal the stacked update (the noises
    are independent) and let each sensor keep its own R rule, gate and acceptance.

    Parameters
    ----------
    channels : sequence of Channel
        The sensors, at least one; their arrays all shaped ``(T,)`` or ``(T, B)``.
    q : float or array_like, broadcastable to ``(T,)`` / ``(T, B)``
        Process noise variance per step, m^2, > 0.
    err0, p0 : float or array_like, shape (B,)
        Prior at step 0 (m, m^2); ``p0`` defaults to the smallest finite R of the first
        step at which any sensor has a reading.
    patience : int
        Consecutive gate rejections (per sensor) after which the next reading re-acquires.
    drift : Drift, optional
        Run the two-state error model (position error and an odometry drift) instead of
        the random walk.
    compiled : bool
        Use the Numba-compiled loop when available (the results are identical).

    Returns
    -------
    FusionResult
    """
    channels = list(channels)
    if not channels:
        raise ModelError("a fused pass needs at least one sensor")
    z_first = np.asarray(channels[0].z, dtype=float)
    if z_first.ndim not in (1, 2):
        raise ModelError(f"z must have shape (T,) or (T, B), got {z_first.shape}")
    single = z_first.ndim == 1
    shape = (z_first.shape[0], 1 if single else z_first.shape[1])
    parts = [_channel_arrays(i if len(channels) > 1 else -1, c, shape) for i, c in enumerate(channels)]
    n_steps, n_runs = shape
    n_sensors = len(parts)

    def stack(i, dtype=float, absent=0.0):  # (S, T, B): an input no sensor has stays an uncopied constant
        given = [part[i] for part in parts]
        if all(a is None for a in given):
            return np.broadcast_to(np.asarray(absent, dtype=dtype), (n_sensors, n_steps, n_runs))
        given = [np.broadcast_to(absent, shape) if a is None else np.asarray(a, dtype=dtype) for a in given]
        return given[0][None] if n_sensors == 1 else np.stack(given)  # one contiguous copy per sensor

    z3, r3, x_dr3, z_near3, dropped3 = stack(0), stack(1), stack(2), stack(3, absent=np.nan), stack(4, np.bool_)
    n_bins = np.array([part[6].size for part in parts], dtype=np.int64)
    width = int(n_bins.max())
    edges = np.zeros((n_sensors, width + 1))
    r_by_bin = np.zeros((n_sensors, max(width, 1)))
    for s, part in enumerate(parts):
        edges[s, :n_bins[s] + 1] = part[5][:n_bins[s] + 1]
        r_by_bin[s, :n_bins[s]] = part[6]
    spans = np.array([part[7] for part in parts], dtype=float)
    gates = np.array([part[8] for part in parts], dtype=float)
    voltage3 = stack(9, absent=np.nan)
    branches = [None if c.voltage is None else c.voltage.curve.branch_arrays() for c in channels]
    n_knots = np.array([2 if a is None else a.u.size for a in branches], dtype=np.int64)
    curve_form = np.array([-1 if a is None else a.form for a in branches], dtype=np.int64)
    curve_params = np.zeros((n_sensors, 3))
    curve_knots = np.zeros((n_sensors, 3, int(n_knots.max())))
    curve_ends = np.zeros((n_sensors, 3))
    for s, a in enumerate(branches):
        if a is not None:
            curve_params[s] = a.params
            curve_knots[s, :, :a.u.size] = (a.u, a.v, a.d)
            curve_ends[s] = (a.l_min, a.l_max, a.sign)
    q_in = np.asarray(q, dtype=float)
    bad_q = ~(q_in > 0) | np.isinf(q_in)
    if bad_q.any():
        k = np.argwhere(bad_q)[0]
        raise ModelError(f"Q must be finite and > 0 m^2, got {float(q_in[tuple(k)])!r} at step {int(k[0]) if k.size else 0}")
    q2 = _per_step("Q", q_in, shape)
    if p0 is None:
        finite = np.isfinite(r3) & np.isfinite(z3)  # (S, T, B)
        any_step = finite.any(axis=0)
        first = np.argmax(any_step, axis=0)
        at_first = np.where(finite[:, first, np.arange(n_runs)], r3[:, first, np.arange(n_runs)], np.inf).T
        p0 = np.where(any_step.any(axis=0), at_first.min(axis=1), 1.0)
    err0 = check_array("err0", np.broadcast_to(np.asarray(err0, dtype=float), (n_runs,)), ndim=1)
    p0 = check_array("p0", np.broadcast_to(np.asarray(p0, dtype=float), (n_runs,)), ndim=1, positive=True)
    state = np.empty((n_runs, n_steps, 2 if drift is None else 5))
    per_sensor = np.empty((n_runs, n_steps, n_sensors, 5))
    observed = np.empty((n_runs, n_steps, n_sensors), dtype=np.bool_)
    status = np.empty((n_runs, n_steps, n_sensors), dtype=np.int8)
    common = (z3, r3, q2, np.ascontiguousarray(err0), np.ascontiguousarray(p0), x_dr3, z_near3, dropped3, edges,
              n_bins, r_by_bin, spans, gates, int(patience))
    if drift is None:
        (_loop() if compiled else _fusion_loop)(*common, voltage3, curve_form, curve_params, curve_knots, n_knots,
                                                curve_ends, state, per_sensor, observed, status)
    else:
        g = _per_step("drift g", check_array("drift g", drift.g, finite=True, error=ModelError), shape)
        q_drift = _per_step("drift Q", np.asarray(drift.q_drift, dtype=float), shape)
        if not (np.all(q_drift > 0) and np.all(np.isfinite(q_drift))):
            raise ModelError(f"the drift's Q must be finite and > 0, got {float(np.min(q_drift))!r}")
        d0 = check_array("drift d0", np.broadcast_to(np.asarray(drift.d0, dtype=float), (n_runs,)), ndim=1,
                         finite=True, error=ModelError)
        pd0 = check_array("drift p_drift0", np.broadcast_to(np.asarray(drift.p_drift0, dtype=float), (n_runs,)),
                          ndim=1, positive=True, error=ModelError)
        (_loop(drift=True) if compiled else _fusion_loop_drift)(
            *common, voltage3, curve_form, curve_params, curve_knots, n_knots, curve_ends, g, q_drift, np.ascontiguousarray(d0), np.ascontiguousarray(pd0), state, per_sensor, observed,
            status)
    for array in (state, per_sensor, observed, status):
        array.setflags(write=False)  # results are values: read-only views of what the pass wrote

    def shared(a):  # (B, T) -> (T,) or (T, B)
        return a[0] if single else a.T

    def sensors(a):  # (B, T, S) -> (T, S) or (T, S, B)
        return a[0] if single else a.transpose(1, 2, 0)

    extra = () if drift is None else (shared(state[..., 2]), shared(state[..., 4]), shared(state[..., 3]))
    return FusionResult(shared(state[..., 0]), shared(state[..., 1]),
                        *(sensors(per_sensor[..., i]) for i in (0, 3, 4, 1, 2)),
                        sensors(observed), sensors(status), z3[:, :, 0].T if single else z3.transpose(1, 0, 2),
                        q2[:, 0] if single else q2, err0[0] if single else err0, p0[0] if single else p0, *extra)


def filter_pass(z, r, q, err0=0.0, p0=None, *, r_by_prediction=None, acceptance: Acceptance | None = None,
                gate: float = 0.0, patience: int = DEFAULT_PATIENCE, drift: Drift | None = None,
                voltage: VoltageUpdate | None = None, compiled: bool = True) -> FilterResult:
    """Run the indirect Kalman filter over a whole log (or a batch of logs) with one sensor.

    The one-sensor case of :func:`fusion_pass`.

    Parameters
    ----------
    z : array_like, shape (T,) or (T, B)
        Measurements ``x_dr - x_ir``, m; NaN marks a missed observation.
    r : array_like, broadcastable to ``z``
        Measurement noise variance per step, m^2 (a leading time axis); NaN or inf marks a
        missed observation; otherwise must be > 0.
    q : float or array_like, broadcastable to ``z``
        Process noise variance per step, m^2, > 0.
    err0 : float or array_like, shape (B,)
        Prior error estimate at step 0, m.
    p0 : float or array_like, shape (B,), optional
        Prior variance at step 0, m^2 (> 0); default: the first finite R.
    r_by_prediction : tuple, optional
        ``(x_dr, distance_edges_m, r_by_bin_m2)``: choose each observed step's R with
        :func:`step_r` from the predicted position ``x_dr - err_prior`` (``x_dr``
        shaped like ``z``); ``r`` then only marks missed steps (NaN or inf) and gives
        ``p0``'s default.
    acceptance : Acceptance, optional
        Decide whether the sensor observes from the prediction (see
        :func:`ikf.core.kalman.screen`); ``z`` NaN where a reading is off the branch.
    gate : float
        Chi-square threshold of the innovation gate on the NIS; 0 (default) turns it off.
    patience : int
        Consecutive gate rejections after which the next reading re-acquires.
    drift : Drift, optional
        The two-state error model (see :func:`fusion_pass`).
    voltage : VoltageUpdate, optional
        Update in the sensor's own units (:func:`ikf.core.kalman.update_voltage`):
        ``r_by_prediction`` then gives the reading's variance per bin (V^2), ``z`` only
        which readings are on the branch; the result's ``z`` is the linearised reading
        (:func:`ikf.core.kalman.linearised_reading`) where used.
    compiled : bool
        Use the Numba-compiled loop when available (the results are identical).

    Returns
    -------
    FilterResult
    """
    z = np.asarray(z, dtype=float)
    if z.ndim not in (1, 2):
        raise ModelError(f"z must have shape (T,) or (T, B), got {z.shape}")
    gate = check_scalar("gate", gate, nonnegative=True, error=ModelError)
    fused = fusion_pass([Channel(z, r, r_by_prediction, acceptance, gate, voltage)], q, err0, p0, patience=patience,
                        drift=drift, compiled=compiled)
    screening = acceptance is not None or gate > 0
    one = (lambda a: a[:, 0])  # the sensor axis of one sensor
    z_used = fused.z[:, 0]
    if voltage is not None:  # the linearised reading: its innovation against the prior is the pass's
        prior = np.concatenate([fused.err0[None], fused.err_post[:-1]])
        if drift is not None:  # predict_drift: e(k) = e(k-1) + g(k-1) d(k-1)
            g = np.broadcast_to(np.asarray(drift.g, dtype=float).reshape(fused.err_post.shape[:1] + (-1,) * (
                fused.err_post.ndim - 1)) if np.ndim(drift.g) else drift.g, fused.err_post.shape)
            prior[1:] = prior[1:] + g[:-1] * fused.drift_post[:-1]
        z_used = np.where(one(fused.observed), prior + one(fused.innovation), z_used)
    return FilterResult(fused.err_post, fused.p_post, one(fused.gain), one(fused.observed), z_used,
                        one(fused.r), fused.q, fused.err0, fused.p0,
                        one(fused.status) if screening else None, one(fused.p_added) if screening else None,
                        None if drift is None else fused)


def paper_filter(x_encoder, x_sensor, r, q, err0=0.0, p0=None) -> FilterResult:
    """The paper's equations (2)-(4) in its own notation.

    The paper writes the error as ``err(k) = x_ideal(k) - x_sensor(k)`` with the position
    ``x_encoder`` from eq. (1) standing in for ``x_ideal``, measures ``z(k) = err(k) +
    w(k)`` and runs the scalar filter with ``err(k+1|k) = err(k|k)``,
    ``P(k+1|k) = P(k|k) + Q`` (the seed prints ``x_sensor`` for ``P`` here: corrected),
    ``K = P(k+1|k) / (P(k+1|k) + R)`` and the usual update. This is exactly
    :func:`filter_pass` with ``z = x_encoder - x_sensor``; the corrected sensor position
    is ``x_encoder - err``.
    """
    z = np.asarray(x_encoder, dtype=float) - np.asarray(x_sensor, dtype=float)
    return filter_pass(z, r, q, err0, p0)
