"""Steady-state gain and covariance of the indirect Kalman filter, per voltage bin.

What the filter does in each bin of the noise table if the readings stayed in that bin:
its steady prior and posterior covariance, gain, pole, time constant, settling time,
noise bandwidth, and how sensitive all that is to the bin's noise figure. Beside each
bin, the *conventional* filter's one constant-R gain and what its covariance claims
against what its error variance would actually be with that bin's noise: where the
paper's argument (a constant R trusts the sensor too much where it is noisy) shows up in
numbers.

The symbolic work (DARE, automatic differentiation) is in :mod:`ikf.estimation.symbolic`;
this module checks inputs, derives the per-bin figures and keeps them in immutable
values. Units SI: m, s, m^2; the bias state of the drift model in m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import linalg

from ikf.core.checks import check_scalar
from ikf.core.errors import ModelError
from ikf.core.noise import bin_r, pooled_r
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve

#: Default spectral density of the drift model's bias random walk, (m/s)^2 per s: the
#: per-step variance is this times dt. 1e-6 (m/s)^2/s lets the bias wander about
#: 0.6 mm/s in 0.4 s, the size and pace of the scale-error term s*v of the default
#: odometry (0.5 % of 0.1 m/s) as the cart accelerates in the paper's scenario.
DEFAULT_BIAS_PSD = 1e-6
#: Settling bands reported per bin (fractions of the initial transient).
SETTLE_BANDS = (0.01, 0.05)


def default_q_bias(dt_s: float) -> float:
    """The drift model's default bias random-walk variance per step, (m/s)^2: ``1e-6 * dt``."""
    return DEFAULT_BIAS_PSD * float(dt_s)


# -- model checks ---------------------------------------------------------------------
#: The error models, by the name the command line uses (equations in :mod:`ikf.estimation.symbolic`).
MODELS = ("random-walk", "drift")


def check_model(model: str) -> str:
    """Return ``model`` if it is one of :data:`MODELS`, else raise :class:`ModelError` naming it."""
    if model not in MODELS:
        raise ModelError(f"unknown error model {model!r}; choose one of {', '.join(MODELS)}")
    return model


def model_matrices(model: str, q_m2, q_bias, dt_s, array=None):
    """``F (n, n), H (1, n), Q_m (n, n)`` of an error model.

    The one statement of the two models (equations in :mod:`ikf.estimation.symbolic`):
    random walk ``F = [[1]], H = [[1]], Q_m = [[Q]]``; drift ``F = [[1, dt], [0, 1]],
    H = [[1, 0]], Q_m = diag(Q, Q_b)``.

    Parameters
    ----------
    model : {"random-walk", "drift"}
    q_m2 : float or symbol
        Position-error process noise per step, m^2.
    q_bias : float or symbol
        Bias random-walk variance per step, (m/s)^2 (unused by the random walk).
    dt_s : float or symbol
        Sampling time, s (unused by the random walk).
    array : callable, optional
        Builds a matrix from nested lists of entries; default NumPy float arrays.
        :mod:`ikf.estimation.symbolic` passes ``casadi.blockcat`` so that the entries can be
        CasADi symbols (this module never imports CasADi).

    Returns
    -------
    F, H, Q_m
    """
    if check_model(model) == "random-walk":
        rows = ([[1.0]], [[1.0]], [[q_m2]])
    else:
        rows = ([[1.0, dt_s], [0.0, 1.0]], [[1.0, 0.0]], [[q_m2, 0.0], [0.0, q_bias]])
    build = array or (lambda m: np.array(m, dtype=float))
    return tuple(build(m) for m in rows)


def check_error_model(F, H, Qm, names=None) -> None:
    """Refuse a model whose DARE has no stabilising solution (PBH tests).

    The filter's steady state exists and is stable iff ``(F, H)`` is detectable (every
    mode with :math:`|\\lambda| \\ge 1` shows in the measurement) and ``(F, Q_m^{1/2})``
    is stabilisable (every such mode is driven by process noise):

    .. math:: \\operatorname{rank} [\\lambda I - F;\\ H] = n, \\quad
              \\operatorname{rank} [\\lambda I - F,\\ Q_m^{1/2}] = n
              \\quad \\forall \\lambda \\in \\operatorname{eig} F,\\ |\\lambda| \\ge 1.

    Parameters
    ----------
    F : array_like, shape (n, n)
    H : array_like, shape (1, n)
    Qm : array_like, shape (n, n), symmetric positive semi-definite
    names : sequence of str, optional
        State names for the message.

    Raises
    ------
    ModelError
        Naming the mode that is undetectable or not driven by noise.
    """
    F, H, Qm = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (F, H, Qm))
    n = F.shape[0]
    names = names or [f"x{i}" for i in range(n)]
    w, v = np.linalg.eigh((Qm + Qm.T) / 2)
    if np.any(w < -1e-12 * max(1.0, np.abs(w).max())):
        raise ModelError(f"the process noise covariance must be positive semi-definite, eigenvalues {w.tolist()}")
    g = v * np.sqrt(np.clip(w, 0, None))
    tol = 1e-12
    for lam in np.linalg.eigvals(F):
        if abs(lam) < 1 - 1e-12:
            continue
        obs = np.vstack([lam * np.eye(n) - F, H])
        if np.linalg.matrix_rank(obs, tol=tol * max(1.0, np.abs(obs).max())) < n:
            mode = _null_mode(np.vstack([lam * np.eye(n) - F, H]), names)
            raise ModelError(f"the error model is undetectable: its mode {mode} (eigenvalue {lam.real:.4g}) never "
                             "reaches the measurement, so the filter cannot correct it")
        ctrb = np.hstack([lam * np.eye(n) - F, g])
        if np.linalg.matrix_rank(ctrb, tol=tol * max(1.0, np.abs(ctrb).max())) < n:
            mode = _null_mode(np.hstack([lam * np.eye(n) - F, g]).T, names)
            raise ModelError(f"the error model is not stabilisable: its mode {mode} (eigenvalue {lam.real:.4g}) "
                             "is driven by no process noise, so the filter's gain on it dies out and it is never "
                             "corrected (give it a positive process noise, e.g. --q-bias > 0)")


def _null_mode(M: np.ndarray, names) -> str:
    """The state combination spanning M's null space, for a message."""
    _, _, vh = np.linalg.svd(M)
    vec = vh[-1].real
    parts = [f"{c:+.3g}*{name}" for c, name in zip(vec, names) if abs(c) > 1e-9]
    return " ".join(parts) if len(parts) > 1 else names[int(np.argmax(np.abs(vec)))]


def _check_inputs(model: str, q_m2, q_bias, dt_s) -> tuple[float, float, float]:
    check_model(model)
    q = _checked("Q", q_m2, "m^2")
    # dt first: with dt = 0 the drift model is also undetectable, but the reason is dt.
    dt = _checked("dt", dt_s, "s")
    if model == "drift":
        qb = _checked("Q_b (the bias random-walk variance)", default_q_bias(dt) if q_bias is None else q_bias,
                      "(m/s)^2", strict=False)
        # Q_b = 0 is caught here, with the reason, before any solver sees it.
        check_error_model(*model_matrices(model, q, qb, dt), names=["e", "b"])
    else:
        qb = 0.0
    return q, qb, dt


def _checked(name: str, value, unit: str, *, strict: bool = True) -> float:
    """:func:`ikf.core.checks.check_scalar` with one message for every bad value, unit included:
    ``"NAME must be finite and > 0 UNIT, got VALUE"`` (``>= 0`` unless ``strict``)."""
    try:
        return check_scalar(name, value, positive=strict, nonnegative=not strict, error=ModelError)
    except ModelError:
        if np.ndim(value) != 0:  # a shape error: check_scalar's own message says it
            raise
        raise ModelError(f"{name} must be finite and {'>' if strict else '>='} 0 {unit}, got {float(value)!r}") \
            from None


# -- one R ---------------------------------------------------------------------------
def steady_state(r_m2, q_m2, *, model: str = "random-walk", dt_s: float = 0.01, q_bias=None,
                 method: str | None = None):
    """Checked steady state of one model for one R: :class:`ikf.estimation.symbolic.SteadyState`.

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
        :func:`default_q_bias`.
    method : {"closed-form", "rootfinder"}, optional

    Raises
    ------
    ModelError
        Non-positive or non-finite Q, R, dt; a drift model that is undetectable or not
        stabilisable; a root finder that does not converge.
    """
    from ikf.estimation import symbolic

    q, qb, dt = _check_inputs(model, q_m2, q_bias, dt_s)
    r = _checked("R", r_m2, "m^2")
    return symbolic.solve_steady_state(model, r, q, qb, dt, method)


def suboptimal_covariance(F, H, Qm, gain, r_true) -> tuple[np.ndarray, np.ndarray]:
    """True steady error covariance of a filter that uses ``gain`` while the noise is ``r_true``.

    With :math:`A = F (I - K H)` the prior error obeys
    :math:`\\varepsilon^-_{k+1} = A \\varepsilon^-_k - F K v_k + w_k`, so

    .. math:: X^- = A X^- A^T + F K R K^T F^T + Q_m, \\qquad
              X^+ = (I - K H) X^- (I - K H)^T + K R K^T.

    Returns
    -------
    x_prior, x_post : ndarray, shape (n, n)
    """
    K = np.asarray(gain, dtype=float).reshape(-1, 1)
    n = K.shape[0]
    ikh = np.eye(n) - K @ H
    A = F @ ikh
    x_prior = linalg.solve_discrete_lyapunov(A, F @ K @ K.T @ F.T * r_true + Qm)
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
        (1/m^2), :math:`\\partial K / \\partial Q_b` ((s/m)^2), by CasADi AD.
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
        How the DARE was solved ("closed-form" or "rootfinder").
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
        import pandas

        return pandas.DataFrame(self.csv_columns())


def _impulse_figures(F, H, K, dt) -> tuple[float, float]:
    """``(sum h^2, ENBW Hz)`` of z -> position-error estimate, :math:`h_k = H A^k K`."""
    n = K.size
    Kc = K.reshape(n, 1)
    A = (np.eye(n) - Kc @ H) @ F
    X = linalg.solve_discrete_lyapunov(A, Kc @ Kc.T)
    energy = float((H @ X @ H.T).item())
    dc = float((H @ np.linalg.solve(np.eye(n) - A, Kc)).item())
    return energy, energy / dc ** 2 / (2.0 * dt)


def _settle(rho: float, band: float) -> int:
    return 0 if rho == 0 else int(math.ceil(math.log(band) / math.log(rho)))


def _bin_gain(index, table, sigma_l2, ss, conv, F, H, Qm, dt) -> BinGain:
    K = ss.gain
    n = K.size
    A = (np.eye(n) - K.reshape(n, 1) @ H) @ F
    poles = np.linalg.eigvals(A)
    rho = float(np.max(np.abs(poles)))
    tau = -1.0 / math.log(rho)
    energy, enbw = _impulse_figures(F, H, K, dt)
    _, x_post = suboptimal_covariance(F, H, Qm, conv.gain, sigma_l2)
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
        settle_steps_1pct=_settle(rho, SETTLE_BANDS[0]), settle_steps_5pct=_settle(rho, SETTLE_BANDS[1]),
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
    carried into distance through the curve's slope at the bin mean.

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
    method : {"closed-form", "rootfinder"}, optional
        DARE solver (default: closed form for the random walk, root finder otherwise).

    Returns
    -------
    GainTable

    Raises
    ------
    ModelError
        Q, R or dt not finite and positive; a bin without samples; a drift model that is
        undetectable or not stabilisable.
    """
    from ikf.estimation import symbolic

    q, qb, dt = _check_inputs(model, q_m2, q_bias, dt_s)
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
    r_conv = _checked("the conventional filter's R", r_conv, "m^2")
    F, H, Qm = model_matrices(model, q, qb, dt)
    conv = symbolic.solve_steady_state(model, r_conv, q, qb, dt, method)
    bins = []
    for i, r in enumerate(r_bins):
        ss = symbolic.solve_steady_state(model, float(r), q, qb, dt, method)
        bins.append(_bin_gain(i, table, float(r), ss, conv, F, H, Qm, dt))
    return GainTable(model=model, q=q, q_bias=qb, dt=dt, r_conventional=r_conv, method=conv.method,
                     sensor_name=sensor.name, table_source=table.source, bins=tuple(bins))


# -- switching -----------------------------------------------------------------------
def _prior_sequences(gt: GainTable, j: int, p0: np.ndarray, steps: int) -> np.ndarray:
    """Prior covariances over ``steps`` cycles with bin j's R from each start in ``p0``.

    Returns shape (steps + 1, n_starts, n, n).
    """
    r = gt.bins[j].r
    if gt.model == "random-walk":
        # The scalar recursion is the filter's own (ikf.estimation.filtering), run on a zero log.
        from ikf.estimation.filtering import filter_pass

        starts = p0[:, 0, 0]
        res = filter_pass(np.zeros((steps + 1, starts.size)), r, gt.q, 0.0, starts)
        return res.p_prior[:, :, None, None]
    from ikf.estimation import symbolic

    theta = (r, gt.q, gt.q_bias, gt.dt)
    return np.stack([symbolic.riccati_iterate(gt.model, p, theta, steps) for p in p0], axis=1)


def switching_transients(gt: GainTable, band: float = 0.01, max_steps: int = 10_000_000) -> np.ndarray:
    """Steps the covariance takes to settle after the readings move from bin i to bin j.

    Start from bin i's steady prior covariance and run the Riccati recursion with bin j's
    R; the entry ``[i, j]`` is the first step from which the prior covariance stays within
    ``band`` of bin j's steady state, measured scale-free as

    .. math:: \\lVert P_j^{-1/2} P^-(k) P_j^{-1/2} - I \\rVert_2 \\le b

    (for the random walk, :math:`|P^-(k)/P_j - 1| \\le b`). The diagonal is 0.

    Parameters
    ----------
    gt : GainTable
    band : float
        Relative band, default 0.01 (1 %).
    max_steps : int
        Give up (``ModelError``) beyond this many steps.

    Returns
    -------
    ndarray of int, shape (n_bins, n_bins)
    """
    band = check_scalar("band", band, positive=True, error=ModelError)
    n_bins = gt.n_bins
    steady = np.array([np.array(b.p_prior_matrix) for b in gt.bins])
    out = np.zeros((n_bins, n_bins), dtype=np.int64)
    for j in range(n_bins):
        w, v = np.linalg.eigh(steady[j])
        inv_sqrt = v @ np.diag(w ** -0.5) @ v.T
        # The covariance error decays like the pole squared; start with a horizon past
        # the band and double it until the tail is well inside.
        steps = max(16, 4 * _settle(gt.bins[j].pole ** 2, band))
        while True:
            seq = _prior_sequences(gt, j, steady, steps)
            dev = np.linalg.norm(inv_sqrt @ seq @ inv_sqrt - np.eye(seq.shape[-1]), ord=2, axis=(-2, -1))
            if np.all(dev[-1] <= band / 10):
                break
            steps *= 2
            if steps > max_steps:
                raise ModelError(f"the covariance did not settle within {max_steps} steps in bin {j}")
        outside = dev > band
        last = np.where(outside.any(axis=0), steps + 1 - np.argmax(outside[::-1], axis=0), 0)
        out[:, j] = last
    np.fill_diagonal(out, 0)
    return out
