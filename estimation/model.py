"""The error models of the gain analysis, stated once: names, matrices, parameter checks.

A NumPy-only leaf: :mod:`ikf.estimation.steady_state` (the numbers) and
:mod:`ikf.estimation.symbolic` (the same filter as CasADi expressions) both import it,
and it imports neither.

``"random-walk"`` (the paper's model, one state, the error ``e`` in m)
    .. math:: e_{k+1} = e_k + w_k, \\quad \\operatorname{var} w = Q, \\qquad z_k = e_k + v_k,
              \\quad \\operatorname{var} v = R.

``"drift"`` (two states: the error ``e`` in m and the odometry's velocity bias ``b`` in
m/s, so dead reckoning drifts)
    .. math:: e_{k+1} = e_k + \\Delta t\\, b_k + w_{e,k}, \\quad b_{k+1} = b_k + w_{b,k},
              \\quad z_k = e_k + v_k,

    with :math:`\\operatorname{var} w_e = Q` (m^2) and :math:`\\operatorname{var} w_b =
    Q_b` ((m/s)^2).

Units SI: m, s, m^2; the bias state of the drift model in m/s.
"""

from __future__ import annotations

import numpy as np

from ikf.core.checks import check_scalar
from ikf.core.errors import ModelError

#: The error models, by the name the command line uses.
MODELS = ("random-walk", "drift")
#: State names (and units) of each model.
STATES = {"random-walk": ("e [m]",), "drift": ("e [m]", "b [m/s]")}
#: Default spectral density of the drift model's bias random walk, (m/s)^2 per s: the
#: per-step variance is this times dt. 1e-6 (m/s)^2/s lets the bias wander about
#: 0.6 mm/s in 0.4 s, the size and pace of the scale-error term s*v of the default
#: odometry (0.5 % of 0.1 m/s) as the cart accelerates in the paper's scenario.
DEFAULT_BIAS_PSD = 1e-6


def check_model(model: str) -> str:
    """Return ``model`` if it is one of :data:`MODELS`, else raise :class:`ModelError` naming it."""
    if model not in MODELS:
        raise ModelError(f"unknown error model {model!r}; choose one of {', '.join(MODELS)}")
    return model


def n_states(model: str) -> int:
    """Number of states of ``model`` (1 or 2)."""
    return len(STATES[check_model(model)])


def default_q_bias(dt_s: float) -> float:
    """The drift model's default bias random-walk variance per step, (m/s)^2: ``1e-6 * dt``."""
    return DEFAULT_BIAS_PSD * float(dt_s)


def model_matrices(model: str, q_m2, q_bias, dt_s, array=None):
    """``F (n, n), H (1, n), Q_m (n, n)`` of an error model.

    The one statement of the two models (equations in the module docstring): random walk
    ``F = [[1]], H = [[1]], Q_m = [[Q]]``; drift ``F = [[1, dt], [0, 1]], H = [[1, 0]],
    Q_m = diag(Q, Q_b)``.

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


# -- checks ---------------------------------------------------------------------------
def check_error_model(F, H, Qm, names=None) -> None:
    """Refuse a model whose DARE has no stabilising solution (PBH tests).

    The filter's steady state exists and is stable iff ``(F, H)`` is detectable (every
    mode with :math:`|\\lambda| \\ge 1` shows in the measurement) and ``(F, Q_m^{1/2})``
    is stabilisable (every such mode is driven by process noise):

    .. math:: \\operatorname{rank} [\\lambda I - F;\\ H] = n, \\quad
              \\operatorname{rank} [\\lambda I - F,\\ Q_m^{1/2}] = n
              \\quad \\forall \\lambda \\in \\operatorname{eig} F,\\ |\\lambda| \\ge 1.

    The ranks are taken after equilibrating rows and columns (a diagonal scaling on
    either side keeps the rank), so that a noise of 1e-8 beside one of 1e30 still counts:
    the test is about structure, not about the size of the entries.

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
    if not (np.all(np.isfinite(F)) and np.all(np.isfinite(H)) and np.all(np.isfinite(Qm))):
        raise ModelError("the error model's matrices must be finite")
    w, v = np.linalg.eigh(Qm / 2 + Qm.T / 2)
    if np.any(w < -1e-12 * max(1.0, np.abs(w).max())):
        raise ModelError(f"the process noise covariance must be positive semi-definite, eigenvalues {w.tolist()}")
    g = v * np.sqrt(np.clip(w, 0, None))
    for lam in np.linalg.eigvals(F):
        if abs(lam) < 1 - 1e-12:
            continue
        obs = np.vstack([lam * np.eye(n) - F, H])
        if _rank(obs) < n:
            raise ModelError(f"the error model is undetectable: its mode {_null_mode(obs, names)} (eigenvalue "
                             f"{lam.real:.4g}) never reaches the measurement, so the filter cannot correct it")
        ctrb = np.hstack([lam * np.eye(n) - F, g])
        if _rank(ctrb) < n:
            raise ModelError(f"the error model is not stabilisable: its mode {_null_mode(ctrb.T, names)} "
                             f"(eigenvalue {lam.real:.4g}) is driven by no process noise, so the filter's gain on "
                             "it dies out and it is never corrected (give it a positive process noise, "
                             "e.g. --q-bias > 0)")


def _rank(M: np.ndarray, tol: float = 1e-12) -> int:
    """Numerical rank of M after scaling every nonzero row, then column, to a largest entry of 1."""
    M = np.array(M, dtype=complex)
    with np.errstate(all="ignore"):  # a subnormal peak: its row scales to inf, caught below
        for axis in (1, 0):
            peak = np.abs(M).max(axis=axis, keepdims=True)
            M = M / np.where(peak > 0, peak, 1.0)
    M = np.where(np.isfinite(M), M, 1.0)
    return int(np.linalg.matrix_rank(M, tol=tol))


def _null_mode(M: np.ndarray, names) -> str:
    """The state combination spanning M's null space, for a message."""
    _, _, vh = np.linalg.svd(M)
    vec = vh[-1].real
    parts = [f"{c:+.3g}*{name}" for c, name in zip(vec, names) if abs(c) > 1e-9]
    return " ".join(parts) if len(parts) > 1 else names[int(np.argmax(np.abs(vec)))]


#: The magnitudes (SI units) a variance or a sampling time may have: products of two
#: stay well inside double precision, and no steady state underflows.
MAGNITUDE = (1e-150, 1e150)


class OutOfRange(ModelError):
    """Parameters outside what the analysis resolves in double precision (the message says
    which and why)."""


def check_magnitude(name: str, value: float, unit: str) -> float:
    """Return ``value`` if it is 0 or within :data:`MAGNITUDE`, else raise :class:`OutOfRange`."""
    lo, hi = MAGNITUDE
    if value != 0 and not lo <= abs(value) <= hi:
        raise OutOfRange(f"{name} = {value:.4g} {unit} is out of range: the gain analysis takes variances and "
                         f"sampling times between {lo:.0e} and {hi:.0e} (SI units), so that their products stay "
                         "within double precision")
    return value


def check_variance(name: str, value, unit: str, *, strict: bool = True) -> float:
    """:func:`ikf.core.checks.check_scalar` with one message for every bad value, unit included:
    ``"NAME must be finite and > 0 UNIT, got VALUE"`` (``>= 0`` unless ``strict``)."""
    try:
        return check_scalar(name, value, positive=strict, nonnegative=not strict, error=ModelError)
    except ModelError:
        if np.ndim(value) != 0:  # a shape error: check_scalar's own message says it
            raise
        raise ModelError(f"{name} must be finite and {'>' if strict else '>='} 0 {unit}, got {float(value)!r}") \
            from None


def check_parameters(model: str, q_m2, q_bias, dt_s) -> tuple[float, float, float]:
    """Checked ``(Q, Q_b, dt)`` of a model: finite and positive (``Q_b >= 0``, default
    :func:`default_q_bias`; 0 for the random walk), and a drift model that is detectable
    and stabilisable (:func:`check_error_model`).

    Raises
    ------
    ModelError
        Naming the parameter and the reason; dt before the model checks (with dt = 0 the
        drift model is also undetectable, but the reason is dt). :class:`OutOfRange` for a
        magnitude outside :data:`MAGNITUDE`.
    """
    check_model(model)
    q = check_variance("Q", q_m2, "m^2")
    dt = check_variance("dt", dt_s, "s")
    check_magnitude("Q", q, "m^2")
    check_magnitude("dt", dt, "s")
    if model == "drift":
        qb = check_variance("Q_b (the bias random-walk variance)", default_q_bias(dt) if q_bias is None else q_bias,
                            "(m/s)^2", strict=False)
        check_magnitude("Q_b", qb, "(m/s)^2")
        # Q_b = 0 is caught here, with the reason, before any solver sees it.
        check_error_model(*model_matrices(model, q, qb, dt), names=["e", "b"])
    else:
        qb = 0.0
    return q, qb, dt
