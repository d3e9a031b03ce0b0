r"""Steady-state gain and covariance of the indirect Kalman filter, per voltage bin.

What the filter does in each bin of the noise table if the readings stayed in that bin:
its steady prior and posterior covariance, gain, pole, time constant, settling time,
noise bandwidth, and how sensitive all that is to the bin's noise figure. Beside each
bin, the *conventional* filter's one constant-R gain and what its covariance claims
against what its error variance would actually be with that bin's noise: where the
paper's argument (a constant R trusts the sensor too much where it is noisy) shows up in
numbers.

The models are :mod:`ikf.estimation.model`'s. The steady state solves the filtering DARE
:math:`P = \mathcal{R}(P) = F (P - P H^T S^{-1} H P) F^T + Q_m`: in closed form for the
random walk, :math:`P^- = (Q + \sqrt{Q^2 + 4 Q R}) / 2`, otherwise with
``scipy.linalg.solve_discrete_are`` (at most two Newton steps on the DARE polish its
answer, as iterative refinement). The sensitivities come from the implicit function theorem:
differentiating the fixed point gives the discrete Lyapunov equation

.. math:: dP = \bar A\, dP\, \bar A^T + \partial_\theta \mathcal{R}\, d\theta, \qquad
          \bar A = F (I - K H),

solved by ``scipy.linalg.solve_discrete_lyapunov``, with the partial derivatives of the
Riccati map (and of the gain and posterior) by CasADi's automatic differentiation of the
one symbolic statement of the filter (:func:`ikf.estimation.symbolic.cycle_partials`,
imported when a steady state is solved). Switching transients have a closed form too
(:func:`switching_transients`), so the work is bounded whatever the parameters.

Parameters outside what double precision resolves (a filter slower than
:data:`RESOLUTION`'s inverse in steps, or so fast that its posterior variance is below
:data:`RESOLUTION` of its prior) are refused with :class:`OutOfRange`, naming the values
and the reason. Units SI: m, s, m^2; the bias state of the drift model in m/s.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import linalg

from ikf.core.checks import check_scalar
from ikf.core.errors import ModelError
from ikf.core.noise import bin_r, pooled_r
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve
from ikf.estimation.model import (DEFAULT_BIAS_PSD, MODELS, OutOfRange, check_error_model, check_magnitude,
                                  check_model, check_parameters, check_variance, default_q_bias, model_matrices)

__all__ = ["DEFAULT_BIAS_PSD", "MODELS", "METHODS", "RESOLUTION", "SETTLE_BANDS", "OutOfRange", "SteadyState",
           "BinGain", "GainTable", "check_error_model", "check_model", "default_q_bias", "model_matrices",
           "steady_state", "gain_table", "suboptimal_covariance", "switching_transients"]

#: Settling bands reported per bin (fractions of the initial transient).
SETTLE_BANDS = (0.01, 0.05)
#: How the DARE is solved: the random walk's closed form, or SciPy's Schur-method solver.
METHODS = ("closed-form", "solve_discrete_are")
#: Smallest relative quantity the analysis relies on: the filter's ``1 - |pole|`` (so its
#: time constant is at most 1e9 steps) and ``R / S = 1 - K`` (its posterior variance at
#: least 1e-9 of the prior). The Lyapunov solves lose about ``eps / RESOLUTION`` of
#: relative accuracy at these edges, 1e-7; beyond them the figures would be noise.
RESOLUTION = 1e-9


class SteadyState(NamedTuple):
    r"""Steady state of one model for one R (NumPy, SI units).

    Attributes
    ----------
    p_prior, p_post : ndarray, shape (n, n)
        Steady prior and posterior covariance (m^2; bias entries m^2/s and (m/s)^2).
    gain : ndarray, shape (n,)
        Kalman gain (filter form, applied to the innovation at the same step).
    innovation_variance : float
        ``H P- H^T + R``, m^2.
    dgain, dp_prior, dp_post : ndarray, shapes (n, 4), (n, n, 4), (n, n, 4)
        Derivatives with respect to ``theta = (r, q, q_bias, dt)``
        (:data:`ikf.estimation.symbolic.THETA`), by the implicit function theorem.
    method : str
        One of :data:`METHODS`.
    residual : float
        Largest scaled residual of the DARE, :math:`|\mathcal{R}(P) - P|_{ij} /
        \sqrt{P_{ii} P_{jj}}` (0 for the closed form).
    """

    p_prior: np.ndarray
    p_post: np.ndarray
    gain: np.ndarray
    innovation_variance: float
    dgain: np.ndarray
    dp_prior: np.ndarray
    dp_post: np.ndarray
    method: str
    residual: float


# -- one R ---------------------------------------------------------------------------
def steady_state(r_m2, q_m2, *, model: str = "random-walk", dt_s: float = 0.01, q_bias=None,
                 method: str | None = None) -> SteadyState:
    """Checked steady state of one model for one R.

    Parameters
    ----------
    r_m2 : float
        Measurement noise variance, m^2, > 0.
    q_m2 : float
        Position-error process noise per step, m^2, > 0.
    model : {"random-walk", "drift"}
    dt_s : float
        Sampling time, s, > 0.
    q_bias : float, optional
        Drift model's bias random-walk variance per step, (m/s)^2, > 0; default
        :func:`ikf.estimation.model.default_q_bias`.
    method : {"closed-form", "solve_discrete_are"}, optional
        Default: the closed form for the random walk (the only model that has one),
        SciPy's DARE solver otherwise (it solves the random walk too; tests compare).

    Raises
    ------
    ModelError
        Non-positive or non-finite Q, R, dt; a drift model that is undetectable or not
        stabilisable; :class:`OutOfRange` for parameters double precision cannot resolve.
    """
    q, qb, dt = check_parameters(model, q_m2, q_bias, dt_s)
    r = check_magnitude("R", check_variance("R", r_m2, "m^2"), "m^2")
    return _solve(model, r, q, qb, dt, method, "the steady state")


def _method(model: str, method: str | None) -> str:
    method = method or ("closed-form" if model == "random-walk" else "solve_discrete_are")
    if method not in METHODS:
        raise ModelError(f"unknown steady-state method {method!r}; choose one of {', '.join(METHODS)}")
    if method == "closed-form" and model != "random-walk":
        raise ModelError(f"the {model} model's Riccati equation has no closed form here; use solve_discrete_are")
    return method


def _solve(model: str, r: float, q: float, qb: float, dt: float, method: str | None, what: str) -> SteadyState:
    """The DARE's stabilising solution and its sensitivities for checked parameters.

    ``what`` names the filter in messages ("bin 3", "the conventional filter").
    """
    method = _method(model, method)
    with np.errstate(all="ignore"):  # overflow and underflow are refused below, with the values
        return _solve_checked(model, r, q, qb, dt, method, what)


def _solve_checked(model: str, r: float, q: float, qb: float, dt: float, method: str, what: str) -> SteadyState:
    from ikf.estimation import symbolic  # CasADi, for the partial derivatives

    F, H, Qm = model_matrices(model, q, qb, dt)
    n = F.shape[0]
    values = _values(model, r, q, qb, dt)
    # P- >= Q_m, and the Riccati map is monotone, so P- >= R(Q_m) and S >= H R(Q_m) H^T + R:
    # a gain this close to 1 is known before solving.
    s_low = (H @ _cycle(Qm, F, H, Qm, r) @ H.T).item() + r
    if not np.isfinite(s_low):
        raise OutOfRange(f"{what}: the steady state overflows double precision ({values})")
    if r / s_low < RESOLUTION:
        raise _too_fast(what, values, r / s_low, bound=True)
    if method == "closed-form":
        # Positive root of P^2 - Q P - Q R = 0 (the scalar DARE), without squaring Q.
        P = np.array([[0.5 * q + 0.5 * math.sqrt(q) * math.sqrt(q + 4.0 * r)]])
        residual = 0.0
    else:
        P, residual = _dare(F, H, Qm, r, what, values)
    s = (H @ P @ H.T).item() + r
    K = P @ H.T / s
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(K)) and 0 < s < math.inf):
        raise OutOfRange(f"{what}: the steady state overflows double precision ({values})")
    _check_resolved(what, values, F, H, K, r / s)
    theta = np.array([r, q, qb, dt])
    cp = symbolic.cycle_partials(model, P, theta)
    a_bar = F @ (np.eye(n) - cp.gain.reshape(n, 1) @ H)
    d_prior = np.empty((n, n, 4))
    for i in range(4):
        c = cp.dcycle_dtheta[:, i].reshape(n, n, order="F")
        d_prior[:, :, i] = _lyapunov(a_bar, c, np.sqrt(np.diag(P)), what)
    vec = d_prior.reshape(n * n, 4, order="F")
    return SteadyState(
        p_prior=P, p_post=cp.p_post, gain=cp.gain, innovation_variance=cp.innovation_variance,
        dgain=cp.dgain_dp @ vec + cp.dgain_dtheta, dp_prior=d_prior,
        dp_post=(cp.dpost_dp @ vec + cp.dpost_dtheta).reshape(n, n, 4, order="F"),
        method=method, residual=residual)


def _lyapunov(A, C, scale, what: str) -> np.ndarray:
    """``X = A X A^T + C`` by ``scipy.linalg.solve_discrete_lyapunov``, on states scaled by
    ``scale`` (``T = diag(scale)``, a similarity transform: the drift model's entries span
    many decades, the scaled equation does not). An ill-conditioned solve is refused
    (:class:`OutOfRange`), not warned about."""
    if scale is None:
        _, (scale, _) = linalg.matrix_balance(A, permute=False, separate=True)
    t = np.asarray(scale, dtype=float)
    t = np.where(np.isfinite(t) & (t > 0), t, 1.0)
    C = C / np.outer(t, t)
    with warnings.catch_warnings():
        warnings.simplefilter("error", linalg.LinAlgWarning)
        try:
            X = linalg.solve_discrete_lyapunov(A * t[None, :] / t[:, None], (C + C.T) / 2)
        except linalg.LinAlgWarning as exc:
            raise OutOfRange(f"{what}: a discrete Lyapunov equation of the analysis is too ill-conditioned for "
                             f"double precision ({exc})") from None
    X = X * np.outer(t, t)
    return (X + X.T) / 2


def _values(model: str, r: float, q: float, qb: float, dt: float) -> str:
    text = f"R = {r:.4g} m^2, Q = {q:.4g} m^2"
    return text + (f", Q_b = {qb:.4g} (m/s)^2, dt = {dt:.4g} s" if model == "drift" else "")


def _too_fast(what: str, values: str, r_over_s: float, bound: bool = False) -> OutOfRange:
    return OutOfRange(
        f"{what}: the process noise is too large against the measurement noise ({values}): the filter would "
        f"take each reading almost as it is, its gain {'at least ' if bound else ''}1 - {r_over_s:.3g}, and its "
        f"posterior variance would be under {RESOLUTION:.0e} of its prior, which double precision does not "
        "resolve; lower Q or raise R")


def _check_resolved(what: str, values: str, F, H, K, r_over_s: float) -> None:
    """Refuse a steady state too slow or too fast for double precision (:data:`RESOLUTION`)."""
    if r_over_s < RESOLUTION:
        raise _too_fast(what, values, r_over_s)
    log_rho = _log_pole(_closed_loop_minus_identity(F, H, K))
    if -log_rho < RESOLUTION:
        raise OutOfRange(
            f"{what}: the process noise is too small against the measurement noise ({values}): the filter would "
            f"take {-1.0 / log_rho:.3g} steps to forget an error (its time constant), more than the "
            f"{1 / RESOLUTION:.0e} that double precision resolves; raise Q{' or Q_b' if F.shape[0] > 1 else ''} "
            "or lower R")


def _dare(F, H, Qm, r: float, what: str, values: str) -> tuple[np.ndarray, float]:
    """``scipy.linalg.solve_discrete_are`` on the dual system, polished by at most two
    Newton steps on the DARE (each a discrete Lyapunov solve), and its scaled residual.

    An ill-conditioned step inside the solvers (a ``LinAlgWarning``) is judged by the
    residual and the stability of the answer, not shown.
    """
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", linalg.LinAlgWarning)
        try:
            P = linalg.solve_discrete_are(F.T, H.T, Qm, np.array([[r]]))
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise OutOfRange(f"{what}: the noise variances are too far apart in scale for double precision "
                             f"({values}): scipy.linalg.solve_discrete_are finds no steady state "
                             f"({str(exc).rstrip('.')})") from None
        P = (P + P.T) / 2
        res, a_bar = _residual(P, F, H, Qm, r)
        best = _scaled(res, P)
        for _ in range(2):
            if not np.isfinite(best) or best == 0.0:
                break
            try:
                candidate = P + _lyapunov(a_bar, res, np.sqrt(np.abs(np.diag(P))), what)
            except (OutOfRange, ValueError, np.linalg.LinAlgError):  # keep the unpolished answer
                break
            candidate = (candidate + candidate.T) / 2
            res_c, a_c = _residual(candidate, F, H, Qm, r)
            if not _scaled(res_c, candidate) < best:
                break
            P, res, a_bar, best = candidate, res_c, a_c, _scaled(res_c, candidate)
        stable = bool(np.all(np.isfinite(P)) and np.all(np.isfinite(a_bar))) and \
            bool(np.all(np.linalg.eigvalsh(P) > 0)) and np.max(np.abs(np.linalg.eigvals(a_bar))) < 1.0
    if not stable or not best < 1e-9:
        raise OutOfRange(f"{what}: the noise variances are too far apart in scale for double precision "
                         f"({values}): the Riccati equation's solution is not resolved (scaled residual "
                         f"{best:.3g})")
    return P, float(best)


def _cycle(P, F, H, Qm, r: float) -> np.ndarray:
    """One covariance cycle :math:`\\mathcal{R}(P)` (NumPy)."""
    s = (H @ P @ H.T).item() + r
    return F @ (P - (P @ H.T / s) @ (H @ P)) @ F.T + Qm


def _residual(P, F, H, Qm, r: float) -> tuple[np.ndarray, np.ndarray]:
    """``R(P) - P`` and ``F (I - K H)``. With ``F = I + N`` the residual is summed as
    :math:`Q_m - K S K^T + N P^+ + P^+ N^T + N P^+ N^T`, never subtracting P from F P F^T."""
    n = F.shape[0]
    s = (H @ P @ H.T).item() + r
    K = P @ H.T / s
    kskt = K @ K.T * s
    p_post = P - kskt
    N = F - np.eye(n)
    res = Qm - kskt + N @ p_post + p_post @ N.T + N @ p_post @ N.T
    return (res + res.T) / 2, F @ (np.eye(n) - K @ H)


def _scaled(res, P) -> float:
    d = np.sqrt(np.abs(np.diag(P)))
    with np.errstate(all="ignore"):
        return float(np.max(np.abs(res) / np.outer(d, d)))


def _closed_loop_minus_identity(F, H, K) -> np.ndarray:
    """:math:`(I - K H) F - I`, computed as :math:`(F - I) - K H F` so that a pole near 1
    keeps its distance from 1 (the estimator's transition; ``-K`` for the random walk)."""
    n = F.shape[0]
    return (F - np.eye(n)) - np.asarray(K, dtype=float).reshape(n, 1) @ (H @ F)


def _log_pole(D) -> float:
    r""":math:`\ln \rho` of the spectral radius of ``I + D``, accurate for a pole near 1:
    :math:`\ln|1 + \mu| = \frac12 \operatorname{log1p}(2 \operatorname{Re}\mu + |\mu|^2)`."""
    mu = np.linalg.eigvals(D)
    with np.errstate(divide="ignore"):
        return float(np.max(0.5 * np.log1p(2 * mu.real + np.abs(mu) ** 2)))


def suboptimal_covariance(F, H, Qm, gain, r_true, scale=None) -> tuple[np.ndarray, np.ndarray]:
    """True steady error covariance of a filter that uses ``gain`` while the noise is ``r_true``.

    With :math:`A = F (I - K H)` the prior error obeys
    :math:`\\varepsilon^-_{k+1} = A \\varepsilon^-_k - F K v_k + w_k`, so

    .. math:: X^- = A X^- A^T + F K R K^T F^T + Q_m, \\qquad
              X^+ = (I - K H) X^- (I - K H)^T + K R K^T.

    Parameters
    ----------
    F, H, Qm : array_like, shapes (n, n), (1, n), (n, n)
    gain : array_like, shape (n,)
    r_true : float
        The measurement noise variance the filter actually meets, m^2.
    scale : array_like, shape (n,), optional
        Typical size of each state's error (e.g. the square roots of the diagonal of the
        covariance that ``gain`` was designed for): the Lyapunov equation is solved on
        states scaled by it. Default: the balancing of ``A``.

    Returns
    -------
    x_prior, x_post : ndarray, shape (n, n)

    Raises
    ------
    OutOfRange
        If the Lyapunov equation is too ill-conditioned for double precision.
    """
    K = np.asarray(gain, dtype=float).reshape(-1, 1)
    n = K.shape[0]
    ikh = np.eye(n) - K @ H
    A = F @ ikh
    x_prior = _lyapunov(A, F @ K @ K.T @ F.T * r_true + Qm, scale, "the suboptimal covariance")
    x_post = ikh @ x_prior @ ikh.T + K @ K.T * r_true
    return x_prior, x_post


# -- per bin -------------------------------------------------------------------------
class BinGain(NamedTuple):
    """Steady-state figures of one voltage bin (SI units; matrices as nested tuples).

    Attributes
    ----------
    index : int
    v_low, v_high, v_mean : float
        Bin edges and mean reading, V.
    sigma_v : float
        Voltage noise std of the bin, V.
    sigma_l : float
        Distance noise std at the bin mean, m (:math:`\\sigma_V / |dV/dL|`).
    r : float
        Measurement noise variance, m^2 (``sigma_l**2``).
    p_prior, p_post : float
        Steady position-error variance before and after the update, m^2.
    gain : float
        Steady gain on the position error (filter form: applied at the same step).
    innovation_variance : float
        ``p_prior + r``, m^2.
    pole : float
        Spectral radius of the estimator's transition :math:`(I - K H) F`; ``1 - K`` for
        the random walk.
    poles : tuple of complex
        All its eigenvalues.
    tau_steps, tau_s : float
        Time constant of the slowest mode, :math:`-1/\\ln|\\lambda|` steps, and in s.
    settle_steps_1pct, settle_steps_5pct : int
        Steps for the slowest mode to decay to 1 % and 5 %: :math:`\\lceil \\ln b /
        \\ln|\\lambda| \\rceil`.
    noise_gain : float
        :math:`\\sum_k h_k^2` of the impulse response from z to the position-error
        estimate: the fraction of white measurement noise variance that passes
        (``K / (2 - K)`` for the random walk).
    enbw_hz : float
        Equivalent noise bandwidth, :math:`\\frac{f_s}{2} \\sum h_k^2 / (\\sum h_k)^2`, Hz.
    dgain_dr, dgain_dq, dgain_dq_bias : float
        :math:`\\partial K / \\partial R` (1/m^2), :math:`\\partial K / \\partial Q`
        (1/m^2), :math:`\\partial K / \\partial Q_b` ((s/m)^2), by the implicit function
        theorem (CasADi's partial derivatives, a discrete Lyapunov solve).
    dp_dr, dp_dq : float
        :math:`\\partial P^- / \\partial R` (dimensionless), :math:`\\partial P^- /
        \\partial Q` (steps).
    dp_post_dr, dp_post_dq : float
        The same for :math:`P^+`.
    dgain_std10 : float
        First-order change of K if the bin's std were 10 % larger:
        :math:`\\partial K / \\partial R \\cdot 2 R \\cdot 0.1`.
    dgain_std10_rel : float
        ``dgain_std10 / gain``: the relative gain error a 10 % std error causes.
    gain_conventional : float
        The conventional filter's steady gain (one constant R for every bin).
    gain_conventional_error : float
        ``gain_conventional / gain - 1``: how far the constant-R gain is from this
        bin's optimal gain (positive: it trusts the sensor too much here).
    p_post_conventional : float
        Position-error variance the conventional filter *claims*, m^2.
    p_post_conventional_actual : float
        Its actual steady error variance with this bin's noise, m^2
        (:func:`suboptimal_covariance`).
    nees_conventional : float
        ``p_post_conventional_actual / p_post_conventional``: the conventional filter's
        expected NEES in steady state in this bin (1 is truthful, > 1 over-confident).
    gain_vector : tuple of float, shape (n,)
    p_prior_matrix, p_post_matrix : tuple of tuples, shape (n, n)
    dgain_dr_vector, dgain_dq_vector : tuple of float, shape (n,)
    """

    index: int
    v_low: float
    v_high: float
    v_mean: float
    sigma_v: float
    sigma_l: float
    r: float
    p_prior: float
    p_post: float
    gain: float
    innovation_variance: float
    pole: float
    poles: tuple
    tau_steps: float
    tau_s: float
    settle_steps_1pct: int
    settle_steps_5pct: int
    noise_gain: float
    enbw_hz: float
    dgain_dr: float
    dgain_dq: float
    dgain_dq_bias: float
    dp_dr: float
    dp_dq: float
    dp_post_dr: float
    dp_post_dq: float
    dgain_std10: float
    dgain_std10_rel: float
    gain_conventional: float
    gain_conventional_error: float
    p_post_conventional: float
    p_post_conventional_actual: float
    nees_conventional: float
    gain_vector: tuple
    p_prior_matrix: tuple
    p_post_matrix: tuple
    dgain_dr_vector: tuple
    dgain_dq_vector: tuple

    def to_json(self) -> dict:
        """JSON-ready dict (complex poles as ``[re, im]`` pairs)."""
        out = self._asdict()
        out["poles"] = [[p.real, p.imag] for p in self.poles]
        for key in ("gain_vector", "dgain_dr_vector", "dgain_dq_vector"):
            out[key] = list(out[key])
        for key in ("p_prior_matrix", "p_post_matrix"):
            out[key] = [list(row) for row in out[key]]
        return out


@dataclass(frozen=True)
class GainTable:
    """Steady-state gain analysis of every bin of a noise table (see :func:`gain_table`).

    Attributes
    ----------
    model : str
    q : float
        Position-error process noise per step, m^2.
    q_bias : float
        Bias random-walk variance per step, (m/s)^2 (0 for the random walk).
    dt : float
        Sampling time, s.
    r_conventional : float
        The conventional filter's constant R, m^2.
    method : str
        How the DARE was solved, one of :data:`METHODS`.
    sensor_name, table_source : str
    bins : tuple of BinGain
    """

    model: str
    q: float
    q_bias: float
    dt: float
    r_conventional: float
    method: str
    sensor_name: str
    table_source: str
    bins: tuple

    @property
    def n_bins(self) -> int:
        return len(self.bins)

    def column(self, field: str) -> np.ndarray:
        """One scalar field over the bins, shape (n_bins,)."""
        return np.array([getattr(b, field) for b in self.bins], dtype=float)

    def to_json(self) -> dict:
        """``{"model", "q", "dt", "bins": [...]}`` plus the other settings (names fixed for scripts)."""
        return {"model": self.model, "q": self.q, "dt": self.dt, "q_bias": self.q_bias,
                "r_conventional": self.r_conventional, "method": self.method,
                "sensor": self.sensor_name, "table_source": self.table_source,
                "bins": [b.to_json() for b in self.bins]}

    def csv_columns(self) -> dict[str, np.ndarray]:
        """The scalar fields as columns (one row per bin), for :func:`ikf.io.write_columns`."""
        skip = {"poles", "gain_vector", "p_prior_matrix", "p_post_matrix", "dgain_dr_vector", "dgain_dq_vector"}
        cols = {name: self.column(name) for name in BinGain._fields if name not in skip}
        n = len(self.bins[0].gain_vector) if self.bins else 1
        if n > 1:
            for i in range(n):
                cols[f"gain_{i}"] = np.array([b.gain_vector[i] for b in self.bins])
                for j in range(i, n):
                    cols[f"p_prior_{i}{j}"] = np.array([b.p_prior_matrix[i][j] for b in self.bins])
                    cols[f"p_post_{i}{j}"] = np.array([b.p_post_matrix[i][j] for b in self.bins])
        return cols

    def to_pandas(self):
        """:meth:`csv_columns` as a :class:`pandas.DataFrame`, one row per bin (needs pandas)."""
        from ikf.text import pandas_module

        pandas = pandas_module()
        return pandas.DataFrame(self.csv_columns())


def _impulse_figures(F, H, K, D, dt, scale) -> tuple[float, float]:
    """``(sum h^2, ENBW Hz)`` of z -> position-error estimate, :math:`h_k = H A^k K`
    (``D = A - I``; ``scale``: the states' typical sizes, for the Lyapunov solve)."""
    n = K.size
    Kc = K.reshape(n, 1)
    X = _lyapunov(np.eye(n) + D, Kc @ Kc.T, scale, "the noise bandwidth")
    energy = float((H @ X @ H.T).item())
    dc = float((H @ np.linalg.solve(-D, Kc)).item())
    return energy, energy / dc ** 2 / (2.0 * dt)


def _settle(log_rho: float, band: float) -> int:
    r"""Steps for a mode with :math:`\ln|\lambda|` = ``log_rho`` to decay to ``band``."""
    return 0 if log_rho == -math.inf else int(math.ceil(math.log(band) / log_rho))


def _bin_gain(index, table, sigma_l2, ss, conv, F, H, Qm, dt) -> BinGain:
    K = ss.gain
    D = _closed_loop_minus_identity(F, H, K)
    poles = 1.0 + np.linalg.eigvals(D)
    rho = float(np.max(np.abs(poles)))
    log_rho = _log_pole(D)
    tau = -1.0 / log_rho
    energy, enbw = _impulse_figures(F, H, K, D, dt, np.sqrt(np.diag(ss.p_prior)))
    _, x_post = suboptimal_covariance(F, H, Qm, conv.gain, sigma_l2, scale=np.sqrt(np.diag(conv.p_prior)))
    dk_dr = float(ss.dgain[0, 0])
    dgain_std10 = dk_dr * 2.0 * sigma_l2 * 0.1
    return BinGain(
        index=index, v_low=float(table.edges_v[index]), v_high=float(table.edges_v[index + 1]),
        v_mean=float(table.mean_v[index]), sigma_v=float(table.std_v[index]),
        sigma_l=math.sqrt(sigma_l2), r=float(sigma_l2),
        p_prior=float(ss.p_prior[0, 0]), p_post=float(ss.p_post[0, 0]), gain=float(K[0]),
        innovation_variance=ss.innovation_variance, pole=rho,
        poles=tuple(complex(p) for p in sorted(poles, key=lambda p: (-abs(p), p.imag))),
        tau_steps=tau, tau_s=tau * dt,
        settle_steps_1pct=_settle(log_rho, SETTLE_BANDS[0]), settle_steps_5pct=_settle(log_rho, SETTLE_BANDS[1]),
        noise_gain=energy, enbw_hz=enbw,
        dgain_dr=dk_dr, dgain_dq=float(ss.dgain[0, 1]), dgain_dq_bias=float(ss.dgain[0, 2]),
        dp_dr=float(ss.dp_prior[0, 0, 0]), dp_dq=float(ss.dp_prior[0, 0, 1]),
        dp_post_dr=float(ss.dp_post[0, 0, 0]), dp_post_dq=float(ss.dp_post[0, 0, 1]),
        dgain_std10=dgain_std10, dgain_std10_rel=dgain_std10 / float(K[0]),
        gain_conventional=float(conv.gain[0]), gain_conventional_error=float(conv.gain[0] / K[0] - 1.0),
        p_post_conventional=float(conv.p_post[0, 0]), p_post_conventional_actual=float(x_post[0, 0]),
        nees_conventional=float(x_post[0, 0] / conv.p_post[0, 0]),
        gain_vector=tuple(float(k) for k in K),
        p_prior_matrix=tuple(tuple(float(x) for x in row) for row in ss.p_prior),
        p_post_matrix=tuple(tuple(float(x) for x in row) for row in ss.p_post),
        dgain_dr_vector=tuple(float(x) for x in ss.dgain[:, 0]),
        dgain_dq_vector=tuple(float(x) for x in ss.dgain[:, 1]),
    )


def gain_table(sensor: SensorCurve, table: NoiseTable, q_m2: float, *, model: str = "random-walk",
               dt_s: float = 0.01, q_bias: float | None = None, r_conventional_m2: float | None = None,
               method: str | None = None) -> GainTable:
    """Steady-state gain, covariance, pole, settling and sensitivities for every bin.

    Each bin's R is :func:`ikf.core.noise.bin_r` (m^2): the bin's voltage variance
    carried into distance through the curve's slope, averaged over the bin's distance span.

    Parameters
    ----------
    sensor : SensorCurve
    table : NoiseTable
        Every bin must have samples (``count > 0``).
    q_m2 : float
        Position-error process noise per step, m^2, > 0 (the study's default is
        :func:`ikf.estimation.study.default_q`).
    model : {"random-walk", "drift"}
        The paper's scalar error model, or the two-state error + velocity-bias model.
    dt_s : float
        Sampling time, s (default 0.01, the paper scenario's).
    q_bias : float, optional
        Drift model only: bias random-walk variance per step, (m/s)^2; default
        :func:`default_q_bias`.
    r_conventional_m2 : float, optional
        The conventional filter's constant R; default :func:`ikf.core.noise.pooled_r`.
    method : {"closed-form", "solve_discrete_are"}, optional
        DARE solver (default: closed form for the random walk, SciPy's otherwise).

    Returns
    -------
    GainTable

    Raises
    ------
    ModelError
        Q, R or dt not finite and positive; a bin without samples; a drift model that is
        undetectable or not stabilisable; :class:`OutOfRange` for a bin or a conventional
        R whose steady state double precision cannot resolve (naming which and why).
    """
    q, qb, dt = check_parameters(model, q_m2, q_bias, dt_s)
    empty = np.flatnonzero(table.count == 0)
    if empty.size:
        k = int(empty[0])
        raise ModelError(f"bin {k} ({table.edges_v[k]:.3f}-{table.edges_v[k + 1]:.3f} V) of the noise table has "
                         "no samples: its noise figure is not measured, so its gain cannot be computed "
                         "(recalibrate with more data there, or fewer bins)")
    r_bins = bin_r(sensor, table)
    bad = ~np.isfinite(r_bins) | (r_bins <= 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise ModelError(f"bin {k}'s R must be finite and > 0 m^2, got {r_bins[k]!r}")
    r_conv = pooled_r(sensor, table) if r_conventional_m2 is None else r_conventional_m2
    r_conv = check_magnitude("the conventional filter's R", check_variance("the conventional filter's R", r_conv,
                                                                           "m^2"), "m^2")
    for k, r in enumerate(r_bins):
        check_magnitude(f"bin {k}'s R", float(r), "m^2")
    F, H, Qm = model_matrices(model, q, qb, dt)
    conv = _solve(model, r_conv, q, qb, dt, method, "the conventional filter")
    bins = []
    for i, r in enumerate(r_bins):
        ss = _solve(model, float(r), q, qb, dt, method, f"bin {i}")
        bins.append(_bin_gain(i, table, float(r), ss, conv, F, H, Qm, dt))
    return GainTable(model=model, q=q, q_bias=qb, dt=dt, r_conventional=r_conv, method=conv.method,
                     sensor_name=sensor.name, table_source=table.source, bins=tuple(bins))


# -- switching -----------------------------------------------------------------------
#: Bits of the step counts :func:`switching_transients` resolves (counts below 2**62).
_BITS = 62


def switching_transients(gt: GainTable, band: float = 0.01) -> np.ndarray:
    r"""Steps the covariance takes to settle after the readings move from bin i to bin j.

    Start from bin i's steady prior covariance and run the Riccati recursion with bin j's
    R; the entry ``[i, j]`` is the first step from which the prior covariance stays within
    ``band`` of bin j's steady state, measured scale-free as

    .. math:: \lVert P_j^{-1/2} P^-(k) P_j^{-1/2} - I \rVert_2 \le b

    (for the random walk, :math:`|P^-(k)/P_j - 1| \le b`). The diagonal is 0.

    No recursion is run: with :math:`\bar A = F (I - K_j H)`, :math:`S_j = H P_j H^T + R_j`
    and :math:`E_k = P^-(k) - P_j`,

    .. math:: E_k = \bar A^k E_0 (I + O_k E_0)^{-1} \bar A^{kT}, \qquad
              O_k = \sum_{i<k} \bar A^{iT} H^T S_j^{-1} H \bar A^i,

    and :math:`O_{a+b} = O_a + \bar A^{aT} O_b \bar A^a`. The Riccati map is monotone in P
    and in R, so from another bin's steady state :math:`P^-(k)` moves monotonically (in
    the Loewner order) to :math:`P_j` and the distance above only shrinks: the count is
    found bit by bit (binary lifting over :math:`\bar A^{2^b}` and :math:`O_{2^b}`), 62
    evaluations whatever the parameters. Powers are kept as :math:`\bar A^k - I`, so
    that a pole near 1 loses no precision.

    Parameters
    ----------
    gt : GainTable
    band : float
        Relative band, default 0.01 (1 %).

    Returns
    -------
    ndarray of int, shape (n_bins, n_bins)
    """
    band = check_scalar("band", band, positive=True, error=ModelError)
    F, H, _ = model_matrices(gt.model, gt.q, gt.q_bias, gt.dt)
    steady = np.array([np.array(b.p_prior_matrix) for b in gt.bins])
    out = _settling_steps(F, H, steady, np.array([b.r for b in gt.bins]), band)
    np.fill_diagonal(out, 0)
    return out


def _settling_steps(F, H, P, r, band: float) -> np.ndarray:
    """``[i, j]``: the first k from which ``||P_j^{-1/2} E_k P_j^{-1/2}||_2 <= band`` when
    the recursion with ``r[j]`` starts from ``P[i]`` (``P`` shape (m, n, n); see
    :func:`switching_transients`). Every array below carries the target j first, then
    the start i."""
    m, n = P.shape[0], P.shape[1]
    eye = np.eye(n)
    T = lambda X: np.swapaxes(X, -1, -2)  # noqa: E731
    s = (H @ P @ H.T)[:, 0, 0] + r                        # (m,)
    K = P @ H.T / s[:, None, None]                         # (m, n, 1)
    w, v = np.linalg.eigh(P)
    M = (v * w[:, None, :] ** -0.5) @ T(v)                 # P_j^{-1/2}
    E0 = P[None, :] - P[:, None]                           # [j, i] = P_i - P_j

    def distance(Dk, Ok):
        A = eye + Dk
        G = np.linalg.solve(eye + E0 @ Ok, E0)
        X = M[:, None] @ A @ G @ T(A) @ M[:, None]
        return np.max(np.abs(np.linalg.eigvalsh((X + T(X)) / 2)), axis=-1)

    # Doubling tables per target j: D[b] = A^(2^b) - I, O[b] = O_(2^b), shape (m, 1, n, n).
    D, O = [((F - eye) - F @ K @ H)[:, None]], [(H.T @ H / s[:, None, None])[:, None]]
    for _ in range(_BITS - 1):
        A = eye + D[-1]
        D.append(2 * D[-1] + D[-1] @ D[-1])
        O.append(O[-1] + T(A) @ O[-1] @ A)
    k = np.zeros((m, m), dtype=np.int64)
    Dk, Ok = np.zeros((m, m, n, n)), np.zeros((m, m, n, n))
    outside = distance(Dk, Ok) > band
    for bit in reversed(range(_BITS)):
        A = eye + Dk
        D_try = Dk + D[bit] + Dk @ D[bit]
        O_try = Ok + T(A) @ O[bit] @ A
        take = outside & (distance(D_try, O_try) > band)
        k = np.where(take, k + (1 << bit), k)
        Dk = np.where(take[..., None, None], D_try, Dk)
        Ok = np.where(take[..., None, None], O_try, Ok)
    if np.any(k >= (1 << _BITS) - 1):
        raise OutOfRange(f"the covariance does not settle within 2^{_BITS} steps")
    return np.where(outside, k + 1, 0).T
