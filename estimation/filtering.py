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
from ikf.core.kalman import (DEFAULT_PATIENCE, USED, normalised_innovation_squared, predict, predicted_bin,
                             screen, step, step_r, update)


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

    @property
    def err_prior(self) -> np.ndarray:
        """Error estimate before the update at each step, m."""
        return np.concatenate([self.err0[None], self.err_post[:-1]])

    @property
    def p_prior(self) -> np.ndarray:
        """Error variance before the update at each step, m^2."""
        prior = np.concatenate([self.p0[None], self.p_post[:-1] + self.q[:-1]])
        return prior if self.p_added is None else prior + self.p_added

    @property
    def innovation(self) -> np.ndarray:
        """``z - err_prior``, m (NaN on missed steps)."""
        return np.where(self.observed, self.z - self.err_prior, np.nan)

    @property
    def innovation_variance(self) -> np.ndarray:
        """``P_prior + R``, m^2 (NaN on missed steps)."""
        return np.where(self.observed, self.p_prior + self.r, np.nan)

    @property
    def nis(self) -> np.ndarray:
        """Normalised innovation squared of each used reading (NaN elsewhere)."""
        return normalised_innovation_squared(self.innovation, self.innovation_variance)


def _filter_loop(z, r, q, err0, p0, x_dr, distance_edges, r_by_bin, z_near, dropped, span, gate, patience,
                 out, observed_out, status_out):
    """The pass over (T, B) arrays: :func:`step_r`, :func:`screen` and :func:`step` per element.

    Outputs are laid out (quantity, run, step) so that each run writes contiguously; with
    a non-empty ``r_by_bin`` the R actually used is written to ``out[3]``; with screening
    (a non-empty ``span`` or ``gate > 0``) the status goes to ``status_out`` and the
    variance added by a re-acquisition to ``out[4]``.
    """
    n_steps, n_runs = z.shape
    by_prediction = r_by_bin.shape[0] > 0
    accepting = span.shape[0] > 0
    screening = accepting or gate > 0.0
    lo = span[0] if accepting else 0.0
    hi = span[1] if accepting else 0.0
    for b in range(n_runs):
        err = err0[b]
        p = p0[b]
        run = 0
        for k in range(n_steps):
            r_k = r[k, b]
            z_k = z[k, b]
            if by_prediction:  # tested here too, so that a plain pass pays no call
                r_k = step_r(err, r_k, x_dr[k, b], distance_edges, r_by_bin)
                out[3, b, k] = r_k
            if screening:
                status, added, run = screen(err, p, z_k, r_k, dropped[k, b], x_dr[k, b], z_near[k, b],
                                            accepting, lo, hi, gate, run, patience)
                status_out[b, k] = status
                out[4, b, k] = added
                if status != USED:
                    z_k = np.nan
                p += added
            (out[0, b, k], out[1, b, k], out[2, b, k], _, _,
             observed_out[b, k], err, p) = step(err, p, z_k, r_k, q[k, b])


_compiled_loop = None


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
    from ikf.core import kalman

    digest = hashlib.sha256(numba.__version__.encode())
    for module_file in (kalman.__file__, __file__):
        digest.update(Path(module_file).read_bytes())
    here = Path(__file__).parent / "__pycache__"
    base = os.environ.get("NUMBA_CACHE_DIR") or (
        str(here) if os.access(here if here.exists() else here.parent, os.W_OK)
        else str(Path.home() / ".cache" / "ikf"))
    return os.path.join(base, f"ikf-numba-{digest.hexdigest()[:16]}")


def _loop():
    """The compiled pass, built once per process on first use (cached on disk across processes)."""
    global _compiled_loop
    if _compiled_loop is None:
        import numba

        step_jit = _jit(numba, step, predict=_jit(numba, predict), update=_jit(numba, update))
        r_jit = _jit(numba, step_r, predicted_bin=_jit(numba, predicted_bin))
        saved = numba.config.CACHE_DIR
        numba.config.CACHE_DIR = _cache_dir(numba)  # read when the dispatcher is made
        try:
            _compiled_loop = _jit(numba, _filter_loop, cache=True, step=step_jit, step_r=r_jit,
                                  screen=_jit(numba, screen))
        finally:
            numba.config.CACHE_DIR = saved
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


def filter_pass(z, r, q, err0=0.0, p0=None, *, r_by_prediction=None, acceptance: Acceptance | None = None,
                gate: float = 0.0, patience: int = DEFAULT_PATIENCE, compiled: bool = True) -> FilterResult:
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
    acceptance : Acceptance, optional
        Decide whether the sensor observes from the prediction (see
        :func:`ikf.core.kalman.screen`); ``z`` NaN where a reading is off the branch.
    gate : float
        Chi-square threshold of the innovation gate on the NIS; 0 (default) turns it off.
    patience : int
        Consecutive gate rejections after which the next reading re-acquires.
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
    gate = check_scalar("gate", gate, nonnegative=True, error=ModelError)
    screening = acceptance is not None or gate > 0
    if acceptance is None:
        z_near, dropped, span = np.broadcast_to(np.nan, z2.shape), ~np.isfinite(z2), np.zeros(0)
        if screening and r_by_prediction is None:
            x_dr = np.broadcast_to(0.0, z2.shape)
    else:
        x_dr = check_array("x_dr", acceptance.x_dr_m, shape=z.shape, error=ModelError).reshape(z2.shape)
        z_near = np.asarray(acceptance.z_near, dtype=float).reshape(z2.shape)
        dropped = np.asarray(acceptance.dropped, dtype=np.bool_).reshape(z2.shape)
        span = check_array("valid range", acceptance.span_m, shape=(2,), increasing=True, error=ModelError)
    out = np.empty((5 if screening else 3 if r_by_prediction is None else 4, n_runs, z2.shape[0]))
    observed = np.empty((n_runs, z2.shape[0]), dtype=np.bool_)
    status = np.empty((n_runs if screening else 0, z2.shape[0]), dtype=np.int8)
    loop = _loop() if compiled else _filter_loop
    loop(z2, r2, q2, np.ascontiguousarray(err0), np.ascontiguousarray(p0), x_dr, edges, r_by_bin,
         z_near, dropped, span, float(gate), int(patience), out, observed, status)
    if r_by_prediction is not None:
        r2 = out[3].T
    for array in (out, observed, status):
        array.setflags(write=False)  # results are values: read-only views of what the pass wrote
    shaped = [a[0] if single else a.T for a in (*out[:3], observed)]
    inputs = [a[:, 0] if single else a for a in (z2, r2, q2)]
    extra = [None, None] if not screening else [a[0] if single else a.T for a in (status, out[4])]
    return FilterResult(*shaped, *inputs, err0[0] if single else err0, p0[0] if single else p0, *extra)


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
