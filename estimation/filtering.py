"""Whole filter passes: :func:`filter_pass` runs :func:`ikf.core.kalman.step` over a log.

The pass is compiled with Numba (the same step functions, compiled and inlined; the loop
cached on disk) and falls back to plain Python where Numba cannot be imported; the
results are identical. :func:`paper_filter` keeps the paper's own notation reachable.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ikf.core.checks import check_array
from ikf.core.errors import ModelError
from ikf.core.kalman import predict, predicted_bin, step, step_r, update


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

    @property
    def err_prior(self) -> np.ndarray:
        """Error estimate before the update at each step, m."""
        return np.concatenate([self.err0[None], self.err_post[:-1]])

    @property
    def p_prior(self) -> np.ndarray:
        """Error variance before the update at each step, m^2."""
        return np.concatenate([self.p0[None], self.p_post[:-1] + self.q[:-1]])

    @property
    def innovation(self) -> np.ndarray:
        """``z - err_prior``, m (NaN on missed steps)."""
        return np.where(self.observed, self.z - self.err_prior, np.nan)

    @property
    def innovation_variance(self) -> np.ndarray:
        """``P_prior + R``, m^2 (NaN on missed steps)."""
        return np.where(self.observed, self.p_prior + self.r, np.nan)


def _filter_loop(z, r, q, err0, p0, x_dr, distance_edges, r_by_bin, out, observed_out):
    """The pass over (T, B) arrays: :func:`step_r` and :func:`step` per element.

    Outputs are laid out (quantity, run, step) so that each run writes contiguously; with
    a non-empty ``r_by_bin`` the R actually used is written to ``out[3]``.
    """
    n_steps, n_runs = z.shape
    by_prediction = r_by_bin.shape[0] > 0
    for b in range(n_runs):
        err = err0[b]
        p = p0[b]
        for k in range(n_steps):
            r_k = r[k, b]
            if by_prediction:  # tested here too, so that a plain pass pays no call
                r_k = step_r(err, r_k, x_dr[k, b], distance_edges, r_by_bin)
                out[3, b, k] = r_k
            (out[0, b, k], out[1, b, k], out[2, b, k], _, _,
             observed_out[b, k], err, p) = step(err, p, z[k, b], r_k, q[k, b])


_compiled_loop = None


def _jit(numba, fn, cache=False, **compiled_helpers):
    """Compile ``fn`` with the module-level functions it calls replaced by compiled ones.

    Helpers are inlined into their callers (no per-call reference counting of array
    arguments); the loop itself is cached on disk, so a new process does not compile it.
    """
    rebound = type(fn)(fn.__code__, dict(fn.__globals__, **compiled_helpers), fn.__name__)
    return numba.njit(cache=True)(rebound) if cache else numba.njit(inline="always")(rebound)


def _loop():
    """The compiled pass (built once, on first use) or, without Numba, the Python one."""
    global _compiled_loop
    if _compiled_loop is None:
        try:
            import numba
        except ImportError:  # Numba is optional: the same loop runs uncompiled
            _compiled_loop = _filter_loop
        else:
            step_jit = _jit(numba, step, predict=_jit(numba, predict), update=_jit(numba, update))
            r_jit = _jit(numba, step_r, predicted_bin=_jit(numba, predicted_bin))
            _compiled_loop = _jit(numba, _filter_loop, cache=True, step=step_jit, step_r=r_jit)
    return _compiled_loop


def _per_step(name: str, value, shape: tuple[int, int]) -> np.ndarray:
    """``value`` as a (T, B) float array: a scalar, a (T,) sequence (leading time axis), or (T, B)."""
    array = np.asarray(value, dtype=float)
    if array.ndim == 1 and array.shape[0] == shape[0]:
        array = array[:, None]
    try:
        return np.broadcast_to(array, shape)  # a view: constant R or Q costs no copy
    except ValueError:
        raise ModelError(f"{name} has shape {array.shape}; expected a scalar, ({shape[0]},) or {shape}") from None


def filter_pass(z, r, q, err0=0.0, p0=None, *, r_by_prediction=None, compiled: bool = True) -> FilterResult:
    """Run the indirect Kalman filter over a whole log (or a batch of logs).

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
    compiled : bool
        Use the Numba-compiled loop when available (the results are identical).

    Returns
    -------
    FilterResult
    """
    z = np.asarray(z, dtype=float)
    if z.ndim not in (1, 2):
        raise ModelError(f"z must have shape (T,) or (T, B), got {z.shape}")
    if np.isinf(z).any():
        k = tuple(int(i) for i in np.argwhere(np.isinf(z))[0])
        raise ModelError(f"z must be finite or NaN (missed), got {float(z[k])!r} at step {k[0]}")
    single = z.ndim == 1
    z2 = z[:, None] if single else z
    r_in, q_in = np.asarray(r, dtype=float), np.asarray(q, dtype=float)
    bad_r = r_in <= 0  # NaN compares False: a missed observation, not an error
    if bad_r.any():
        k = np.argwhere(bad_r)[0]
        raise ModelError(f"R must be > 0 m^2, got {float(r_in[tuple(k)])!r} at step {int(k[0]) if k.size else 0}")
    bad_q = ~(q_in > 0) | np.isinf(q_in)
    if bad_q.any():
        k = np.argwhere(bad_q)[0]
        raise ModelError(f"Q must be finite and > 0 m^2, got {float(q_in[tuple(k)])!r} at step {int(k[0]) if k.size else 0}")
    r2 = _per_step("R", r_in, z2.shape)
    q2 = _per_step("Q", q_in, z2.shape)
    n_runs = z2.shape[1]
    if p0 is None:
        finite = np.isfinite(r2) & np.isfinite(z2)
        first = np.argmax(finite, axis=0)
        p0 = np.where(finite.any(axis=0), r2[first, np.arange(n_runs)], 1.0)
    err0 = check_array("err0", np.broadcast_to(np.asarray(err0, dtype=float), (n_runs,)), ndim=1)
    p0 = check_array("p0", np.broadcast_to(np.asarray(p0, dtype=float), (n_runs,)), ndim=1, positive=True)
    if r_by_prediction is None:
        x_dr, edges, r_by_bin = np.broadcast_to(0.0, z2.shape), np.zeros(1), np.zeros(0)
    else:
        x_dr, edges, r_by_bin = r_by_prediction
        x_dr = check_array("x_dr", x_dr, shape=z.shape, error=ModelError).reshape(z2.shape)
        r_by_bin = check_array("R per bin", r_by_bin, ndim=1, min_size=1, positive=True, error=ModelError)
        edges = check_array("bin distance edges", edges, shape=(r_by_bin.size + 1,), increasing=True,
                            error=ModelError)
    out = np.empty((3 if r_by_prediction is None else 4, n_runs, z2.shape[0]))
    observed = np.empty((n_runs, z2.shape[0]), dtype=np.bool_)
    loop = _loop() if compiled else _filter_loop
    loop(z2, r2, q2, np.ascontiguousarray(err0), np.ascontiguousarray(p0), x_dr, edges, r_by_bin, out, observed)
    if r_by_prediction is not None:
        r2 = out[3].T
    out.setflags(write=False)  # results are values: read-only views of what the pass wrote
    observed.setflags(write=False)
    shaped = [a[0] if single else a.T for a in (*out[:3], observed)]
    inputs = [a[:, 0] if single else a for a in (z2, r2, q2)]
    return FilterResult(*shaped, *inputs, err0[0] if single else err0, p0[0] if single else p0)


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
