"""The indirect Kalman filter written once in CasADi: step, Riccati map, steady state, C code.

This is the only module that imports CasADi. It states the filter symbolically, for two
error models of the dead-reckoned position, with the noise variances and the sampling
time as symbols:

``"random-walk"`` (the paper's model, one state, the error ``e`` in m)
    .. math:: e_{k+1} = e_k + w_k, \\quad \\operatorname{var} w = Q, \\qquad z_k = e_k + v_k,
              \\quad \\operatorname{var} v = R.

``"drift"`` (two states: the error ``e`` in m and the odometry's velocity bias ``b`` in
m/s, so dead reckoning drifts)
    .. math:: e_{k+1} = e_k + \\Delta t\\, b_k + w_{e,k}, \\quad b_{k+1} = b_k + w_{b,k},
              \\quad z_k = e_k + v_k,

    with :math:`\\operatorname{var} w_e = Q` (m^2) and :math:`\\operatorname{var} w_b =
    Q_b` ((m/s)^2).

With :math:`F`, :math:`H = [1, 0, ...]` and :math:`Q_m = \\operatorname{diag}(Q, Q_b)` the
update and prediction are the textbook ones,

.. math::
    S = H P H^T + R, \\quad K = P H^T / S, \\quad x^+ = x + K (z - H x), \\quad
    P^+ = (I - K H) P, \\qquad x^-_{k+1} = F x^+_k, \\quad P^-_{k+1} = F P^+_k F^T + Q_m,

which for the random walk are exactly :func:`ikf.core.kalman.step` (tests check it to
1e-12). Every other symbolic object here (the Riccati map, its steady state, the
sensitivities, the generated C step) is built by composing these two functions.

Steady state: the prior covariance solves the filtering DARE
:math:`P = F (P - P H^T S^{-1} H P) F^T + Q_m`. For the random walk it has the closed form
:math:`P^- = (Q + \\sqrt{Q^2 + 4 Q R}) / 2`; otherwise it is found by a CasADi Newton
root finder on the scaled unknowns (covariances of the drift model span many decades).
CasADi's automatic differentiation through either (through the root finder by the
implicit function theorem) gives the sensitivities of P and K to R, Q and Q_b.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import numpy as np

from ikf.estimation.steady_state import check_model, model_matrices
from ikf.core.errors import ModelError

#: State names (and units) of each model.
STATES = {"random-walk": ("e [m]",), "drift": ("e [m]", "b [m/s]")}
#: Order of the parameter vector ``theta`` of the steady-state functions.
THETA = ("r", "q", "q_bias", "dt")


def n_states(model: str) -> int:
    """Number of states of ``model`` (1 or 2)."""
    return len(STATES[check_model(model)])


class SymbolicFilter(NamedTuple):
    """The filter of one error model as CasADi functions (``n`` states).

    Attributes
    ----------
    model : str
    n : int
    update : casadi.Function
        ``(x[n], P[n,n], z, r) -> (x_post, P_post, gain[n], innovation, innovation_variance)``.
    predict : casadi.Function
        ``(x, P, q, q_bias, dt) -> (x_next, P_next)``.
    step : casadi.Function
        ``(x, P, z, r, q, q_bias, dt, observed) -> (x_post, P_post, gain, innovation,
        innovation_variance, x_next, P_next)``: update (skipped, gain 0, when
        ``observed`` is 0) then predict, like :func:`ikf.core.kalman.step`.
    riccati : casadi.Function
        ``(P_prior, r, q, q_bias, dt) -> P_prior_next``: one covariance cycle.
    """

    model: str
    n: int
    update: ca.Function
    predict: ca.Function
    step: ca.Function
    riccati: ca.Function


@lru_cache(maxsize=None)
def symbolic_filter(model: str = "random-walk") -> SymbolicFilter:
    """Build (once per model) the CasADi functions of :class:`SymbolicFilter`."""
    n = n_states(model)
    x, P = ca.SX.sym("x", n), ca.SX.sym("P", n, n)
    z, r, q, qb, dt = (ca.SX.sym(s) for s in ("z", "r", "q", "q_bias", "dt"))
    observed = ca.SX.sym("observed")
    F, H, Qm = model_matrices(model, q, qb, dt, array=ca.blockcat)

    s = H @ P @ H.T + r
    gain = P @ H.T / s
    innovation = z - H @ x
    update = ca.Function("ikf_update", [x, P, z, r],
                         [x + gain @ innovation, (ca.SX.eye(n) - gain @ H) @ P, gain, innovation, s],
                         ["x", "P", "z", "r"], ["x_post", "P_post", "gain", "innovation", "innovation_variance"])
    predict = ca.Function("ikf_predict", [x, P, q, qb, dt], [F @ x, F @ P @ F.T + Qm],
                          ["x", "P", "q", "q_bias", "dt"], ["x_next", "P_next"])

    x_upd, p_upd, k_upd, nu, s_upd = update(x, P, z, r)
    # if_else keeps a missed step's NaN z out of the result: the unselected branch is
    # multiplied by nothing, it is not evaluated into the output.
    x_post = ca.if_else(observed, x_upd, x)
    p_post = ca.if_else(observed, p_upd, P)
    k_post = ca.if_else(observed, k_upd, ca.SX.zeros(n))
    x_next, p_next = predict(x_post, p_post, q, qb, dt)
    step = ca.Function("ikf_step", [x, P, z, r, q, qb, dt, observed],
                       [x_post, p_post, k_post, nu, s_upd, x_next, p_next],
                       ["x", "P", "z", "r", "q", "q_bias", "dt", "observed"],
                       ["x_post", "P_post", "gain", "innovation", "innovation_variance", "x_next", "P_next"])

    _, p_cycle, _, _, _ = update(ca.SX.zeros(n), P, 0, r)
    _, p_cycle = predict(ca.SX.zeros(n), p_cycle, q, qb, dt)
    riccati = ca.Function("ikf_riccati", [P, r, q, qb, dt], [p_cycle],
                          ["P", "r", "q", "q_bias", "dt"], ["P_next"])
    return SymbolicFilter(model, n, update, predict, step, riccati)


# -- steady state --------------------------------------------------------------------
def _vech(M):
    """The lower triangle of a symmetric ``(n, n)`` matrix, column by column: a CasADi
    column for a CasADi matrix, else a NumPy vector of length ``n (n + 1) / 2``."""
    n = M.shape[0]
    entries = [M[i, j] for j in range(n) for i in range(j, n)]
    return ca.vertcat(*entries) if isinstance(M, (ca.SX, ca.MX)) else np.array(entries, dtype=float)


def _unvech(v, n: int):
    """The symmetric ``(n, n)`` matrix of :func:`_vech`'s vector (CasADi in, CasADi out; else NumPy)."""
    rows = [[None] * n for _ in range(n)]
    k = 0
    for j in range(n):
        for i in range(j, n):
            rows[i][j] = rows[j][i] = v[k]
            k += 1
    return ca.blockcat(rows) if isinstance(v, (ca.SX, ca.MX)) else np.array(rows, dtype=float)


class SteadyStateFunctions(NamedTuple):
    """CasADi functions of the steady state of one model (see :func:`steady_state_functions`).

    ``solve(theta, guess, scale) -> (p_prior_vech, residual)`` with ``theta = (r, q,
    q_bias, dt)``; ``derive(theta, p_prior_vech) -> (P_prior, P_post, gain, S, dK/dtheta,
    dPprior/dtheta, dPpost/dtheta)`` where the derivatives are of the column-major
    vectorised matrices, shape ``(n*n, 4)`` and ``(n, 4)`` for the gain. ``derive`` is
    evaluated at the solution but differentiates the *solution map* theta -> P (closed
    form or root finder), not the point.
    """

    method: str
    solve: ca.Function | None
    derive: ca.Function


@lru_cache(maxsize=None)
def steady_state_functions(model: str = "random-walk", method: str | None = None) -> SteadyStateFunctions:
    """Steady-state solution map and its derivatives as CasADi functions.

    Parameters
    ----------
    model : {"random-walk", "drift"}
    method : {"closed-form", "rootfinder"}, optional
        Default: the closed form for the random walk (the only model that has one), the
        root finder otherwise. The root finder works for the random walk too (tests
        compare the two).
    """
    f = symbolic_filter(model)
    n = f.n
    method = method or ("closed-form" if model == "random-walk" else "rootfinder")
    if method == "closed-form" and model != "random-walk":
        raise ModelError(f"the {model} model's Riccati equation has no closed form here; use the root finder")
    if method not in ("closed-form", "rootfinder"):
        raise ModelError(f"unknown steady-state method {method!r}")
    theta = ca.SX.sym("theta", 4)
    r, q, qb, dt = (theta[i] for i in range(4))
    m = n * (n + 1) // 2

    if method == "closed-form":
        # Positive root of P^2 - Q P - Q R = 0 (the scalar DARE).
        p_map = (q + ca.sqrt(q * q + 4 * q * r)) / 2
        solve = None
    else:
        # Newton on y with P = scale .* y, residual scaled alike: unscaled, the Jacobian
        # mixes entries from 1e-12 to 1e-5 and Newton diverges from ordinary guesses.
        y, scale = ca.SX.sym("y", m), ca.SX.sym("scale", m)
        p_sym = _unvech(y * scale, n)
        residual = (_vech(f.riccati(p_sym, r, q, qb, dt)) - y * scale) / scale
        g = ca.Function("dare_residual", [y, ca.vertcat(theta, scale)], [residual])
        finder = ca.rootfinder("dare", "newton", g, {"abstol": 1e-15, "abstolStep": 1e-16,
                                                     "max_iter": 100, "error_on_fail": False,
                                                     "show_eval_warnings": False})
        guess = ca.SX.sym("guess", m)
        y_sol = finder(guess / scale, ca.vertcat(theta, scale))
        solve = ca.Function("dare_solve", [theta, guess, scale], [y_sol * scale, g(y_sol, ca.vertcat(theta, scale))],
                            ["theta", "guess", "scale"], ["p_prior", "residual"])
        # The same expression is the derivative map: ``derive`` is called with the
        # solution as the guess, and AD differentiates theta -> P through the root
        # finder by the implicit function theorem.
        p_map = y_sol * scale

    p_prior = _unvech(p_map, n) if method == "rootfinder" else p_map
    _, p_post, gain, _, s = f.update(ca.SX.zeros(n), p_prior, 0, r)
    inputs = [theta] if method == "closed-form" else [theta, guess, scale]
    outs = [p_prior, p_post, gain, s,
            ca.jacobian(ca.vec(gain), theta), ca.jacobian(ca.vec(p_prior), theta),
            ca.jacobian(ca.vec(p_post), theta)]
    derive = ca.Function("dare_derive", inputs, outs)
    return SteadyStateFunctions(method, solve, derive)


class SteadyState(NamedTuple):
    """Steady state of one model for one R (NumPy, SI units).

    Attributes
    ----------
    p_prior, p_post : ndarray, shape (n, n)
        Steady prior and posterior covariance (m^2; bias entries m^2/s and (m/s)^2).
    gain : ndarray, shape (n,)
        Kalman gain (filter form, applied to the innovation at the same step).
    innovation_variance : float
        ``H P- H^T + R``, m^2.
    dgain, dp_prior, dp_post : ndarray, shapes (n, 4), (n, n, 4), (n, n, 4)
        Derivatives with respect to ``theta = (r, q, q_bias, dt)``.
    method : str
    residual : float
        Largest scaled residual of the DARE (0 for the closed form).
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


def riccati_iterate(model: str, p0, theta, steps: int) -> np.ndarray:
    """``steps`` cycles of the covariance recursion from ``p0``: the prior after each.

    Parameters
    ----------
    p0 : array_like, shape (n, n)
    theta : sequence of 4 floats
        ``(r, q, q_bias, dt)``.

    Returns
    -------
    ndarray, shape (steps + 1, n, n)
        ``P-(0) = p0, P-(1), ..., P-(steps)``.
    """
    f = symbolic_filter(model)
    r, q, qb, dt = (float(v) for v in theta)
    P = ca.SX.sym("P", f.n, f.n)
    cycle = ca.Function("cycle", [P], [f.riccati(P, r, q, qb, dt)])
    out = np.asarray(cycle.mapaccum(int(steps))(np.asarray(p0, dtype=float).reshape(f.n, f.n)))
    seq = out.reshape(f.n, int(steps), f.n).transpose(1, 0, 2) if f.n > 1 else out.reshape(int(steps), 1, 1)
    return np.concatenate([np.asarray(p0, dtype=float).reshape(1, f.n, f.n), seq])


def solve_steady_state(model: str, r: float, q: float, q_bias: float = 0.0, dt: float = 0.01,
                       method: str | None = None) -> SteadyState:
    """The DARE's stabilising solution and its sensitivities for one R (no input checks;
    :func:`ikf.estimation.steady_state.steady_state` is the checked entry point).

    Raises
    ------
    ModelError
        If the root finder does not converge to a positive-definite, stabilising solution.
    """
    fns = steady_state_functions(model, method)
    theta = np.array([r, q, q_bias, dt], dtype=float)
    n = n_states(model)
    if fns.method == "closed-form":
        args = [theta]
        residual = 0.0
    else:
        # Newton from a few Riccati cycles started at Q_m (any PSD start iterates to the
        # stabilising solution, so enough cycles put Newton in its basin); a root that is
        # not positive definite and stabilising is rejected and the start moved closer.
        F, H, Qm = model_matrices(model, q, q_bias, dt)
        p_vech, residual = None, math.inf
        for cycles in (20, 200, 2000, 20000):
            start = riccati_iterate(model, Qm, theta, cycles)[-1]
            candidate = _vech(start)
            if not np.all(np.isfinite(candidate)):
                break
            for _ in range(2):  # solve, then polish with the solution's own scale
                scale = _scale_of(candidate, n)
                sol, res = fns.solve(theta, candidate, scale)
                candidate = np.asarray(sol, dtype=float).ravel()
                if not np.all(np.isfinite(candidate)):
                    break
            if np.all(np.isfinite(candidate)) and _stabilising(candidate, F, H, r, n):
                p_vech, residual = candidate, float(np.max(np.abs(np.asarray(res))))
                break
        if p_vech is None or residual > 1e-9:
            raise ModelError(f"the Riccati equation's root finder found no stabilising solution for "
                             f"R = {r:.4g} m^2, Q = {q:.4g} m^2, Q_b = {q_bias:.4g} (m/s)^2, dt = {dt:.4g} s")
        args = [theta, p_vech, scale]
    p_prior, p_post, gain, s, dk, dpp, dpo = (np.asarray(v, dtype=float) for v in fns.derive(*args))
    p_prior = p_prior.reshape(n, n)
    return SteadyState(
        p_prior=p_prior, p_post=p_post.reshape(n, n), gain=gain.reshape(n),
        innovation_variance=float(s.ravel()[0]),
        dgain=dk.reshape(n, 4),
        # ca.vec is column-major; a symmetric matrix makes the order immaterial.
        dp_prior=dpp.reshape(n, n, 4), dp_post=dpo.reshape(n, n, 4),
        method=fns.method, residual=residual)


def _stabilising(p_vech: np.ndarray, F: np.ndarray, H: np.ndarray, r: float, n: int) -> bool:
    """Whether a vech'd prior covariance is positive definite and its filter stable."""
    P = _unvech(p_vech, n)
    if np.any(np.linalg.eigvalsh(P) <= 0):
        return False
    K = P @ H.T / (H @ P @ H.T + r)
    return bool(np.max(np.abs(np.linalg.eigvals((np.eye(n) - K @ H) @ F))) < 1.0)


def _scale_of(p_vech: np.ndarray, n: int) -> np.ndarray:
    """Per-entry scale sqrt(|P_ii P_jj|) of a vech'd covariance (never zero)."""
    diag = np.abs(np.diag(_unvech(p_vech, n)))
    diag = np.where(diag > 0, diag, max(diag.max(), 1e-300))
    return _vech(np.sqrt(np.outer(diag, diag)))


# -- code generation -----------------------------------------------------------------
class GeneratedC(NamedTuple):
    """C sources of one filter step and a whole pass (see :func:`generate_c`).

    Attributes
    ----------
    directory : Path
    step_source, step_header, pass_source : Path
    step_name, pass_name : str
        The C symbols: CasADi's ``int step_name(const double** arg, double** res,
        long long* iw, double* w, int mem)`` and
        ``int pass_name(long long T, const double* z, const double* r, const double* q,
        double q_bias, double dt, const double* x0, const double* p0, double* x_post,
        double* p_post, double* gain)`` (arrays row-major, ``(T, n)`` and ``(T, n, n)``;
        returns 0; -1 if the CasADi step needs larger work buffers than the driver's;
        -2 if the CasADi step itself reports a failure at some sample, in which case
        the outputs hold the samples before it).
    n : int
    """

    directory: Path
    step_source: Path
    step_header: Path
    pass_source: Path
    step_name: str
    pass_name: str
    n: int


_PASS_TEMPLATE = r"""/* One indirect Kalman filter pass over a log, calling the CasADi-generated step.
 * Generated by ikf.estimation.symbolic.generate_c; model "{model}", {n} state(s).
 * A sample whose z or r is not finite is a missed observation (predict only),
 * as in ikf.core.kalman.step. */
#include <math.h>
#include "{header}"

#define IKF_N {n}
#define IKF_WORK 256

int {pass_name}(long long T, const double* z, const double* r, const double* q,
                double q_bias, double dt, const double* x0, const double* p0,
                double* x_post, double* p_post, double* gain) {{
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    const casadi_real* arg[32];
    casadi_real* res[32];
    casadi_int iw[IKF_WORK];
    casadi_real w[IKF_WORK];
    double x[IKF_N], P[IKF_N * IKF_N], xn[IKF_N], Pn[IKF_N * IKF_N];
    double nu, s, observed, zk, rk, qk, qb = q_bias, h = dt;
    long long k;
    int i;
    {step}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    if (sz_arg > 32 || sz_res > 32 || sz_iw > IKF_WORK || sz_w > IKF_WORK) return -1;
    for (i = 0; i < IKF_N; ++i) x[i] = x0[i];
    for (i = 0; i < IKF_N * IKF_N; ++i) P[i] = p0[i];
    for (k = 0; k < T; ++k) {{
        zk = z[k]; rk = r[k]; qk = q[k];
        observed = (isfinite(zk) && isfinite(rk)) ? 1.0 : 0.0;
        arg[0] = x; arg[1] = P; arg[2] = &zk; arg[3] = &rk; arg[4] = &qk;
        arg[5] = &qb; arg[6] = &h; arg[7] = &observed;
        /* CasADi matrices are column-major; P is symmetric, so row-major is the same. */
        res[0] = x_post + k * IKF_N; res[1] = p_post + k * IKF_N * IKF_N;
        res[2] = gain + k * IKF_N; res[3] = &nu; res[4] = &s; res[5] = xn; res[6] = Pn;
        if ({step}(arg, res, iw, w, 0)) return -2;
        for (i = 0; i < IKF_N; ++i) x[i] = xn[i];
        for (i = 0; i < IKF_N * IKF_N; ++i) P[i] = Pn[i];
    }}
    return 0;
}}
"""


def generate_c(directory, model: str = "random-walk", prefix: str = "ikf") -> GeneratedC:
    """Write the C code of one filter step (CasADi ``Function.generate``) and a pass driver.

    The step is :attr:`SymbolicFilter.step` of ``model``; the driver loops it over a log,
    which is what a microcontroller or a native FMU would run. Compile both files
    together (``cc -shared -fPIC -O2 step.c pass.c -lm``).

    Parameters
    ----------
    directory : path-like
        Existing folder to write ``{prefix}_step_{model}.c/.h`` and ``{prefix}_pass_{model}.c``.
    model : {"random-walk", "drift"}
    prefix : str
        C identifier prefix.

    Returns
    -------
    GeneratedC
    """
    f = symbolic_filter(model)
    directory = Path(directory)
    if not directory.is_dir():
        raise ModelError(f"{directory}: cannot write generated C code, not a folder")
    tag = model.replace("-", "_")
    step_name, pass_name = f"{prefix}_step_{tag}", f"{prefix}_pass_{tag}"
    step_fn = ca.Function(step_name, f.step.sx_in(), f.step.call(f.step.sx_in()),
                          f.step.name_in(), f.step.name_out())
    source = f"{step_name}.c"
    gen = ca.CodeGenerator(source, {"with_header": True, "casadi_real": "double", "casadi_int": "long long"})
    gen.add(step_fn)
    gen.generate(str(directory) + "/")
    header = f"{step_name}.h"
    pass_path = directory / f"{pass_name}.c"
    pass_path.write_text(_PASS_TEMPLATE.format(model=model, n=f.n, header=header, pass_name=pass_name,
                                               step=step_name))
    return GeneratedC(directory, directory / source, directory / header, pass_path, step_name, pass_name, f.n)
