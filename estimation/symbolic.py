"""The indirect Kalman filter written once in CasADi: step, Riccati map, derivatives, C code.

With :mod:`ikf.estimation.codegen` (the native FMUs' C, traced from :mod:`ikf.core.kalman`)
the only module that imports CasADi. It states the filter symbolically, for the
two error models of :mod:`ikf.estimation.model` (the random walk of the paper and the
drift model with a velocity-bias state; their matrices come from
:func:`ikf.estimation.model.model_matrices`), with the noise variances and the sampling
time as symbols.

With :math:`F`, :math:`H = [1, 0, ...]` and :math:`Q_m = \\operatorname{diag}(Q, Q_b)` the
update and prediction are the textbook ones,

.. math::
    S = H P H^T + R, \\quad K = P H^T / S, \\quad x^+ = x + K (z - H x), \\quad
    P^+ = (I - K H) P, \\qquad x^-_{k+1} = F x^+_k, \\quad P^-_{k+1} = F P^+_k F^T + Q_m,

which for the random walk are exactly :func:`ikf.core.kalman.step` (tests check it to
1e-12). Every other symbolic object here (the Riccati map, its partial derivatives, the
generated C step) is built by composing these two functions.

The steady state itself (the filtering DARE :math:`P = F (P - P H^T S^{-1} H P) F^T + Q_m`)
is solved in :mod:`ikf.estimation.steady_state` (closed form for the random walk,
``scipy.linalg.solve_discrete_are`` otherwise); its sensitivities come from the implicit
function theorem there, with the partial derivatives of one covariance cycle from
:func:`cycle_partials` here (CasADi's automatic differentiation). This module never imports
:mod:`ikf.estimation.steady_state`.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import numpy as np

from ikf.core.errors import ModelError
from ikf.estimation.model import model_matrices, n_states

#: Order of the parameter vector ``theta`` of :func:`cycle_partials` and the steady state.
THETA = ("r", "q", "q_bias", "dt")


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


# -- partial derivatives for the steady state ------------------------------------------
class CyclePartials(NamedTuple):
    """Partial derivatives of one covariance cycle and of the update at a point (NumPy).

    With ``theta = (r, q, q_bias, dt)`` and matrices vectorised column-major (``vec``):

    Attributes
    ----------
    gain : ndarray, shape (n,)
    p_post : ndarray, shape (n, n)
    innovation_variance : float
    dcycle_dp : ndarray, shape (n*n, n*n)
        :math:`\\partial\\, \\mathrm{vec}\\, \\mathcal{R}(P) / \\partial\\, \\mathrm{vec}\\, P` of the
        Riccati map :attr:`SymbolicFilter.riccati`; equals :math:`\\bar A \\otimes \\bar A`
        with :math:`\\bar A = F (I - K H)` (tests check it).
    dcycle_dtheta : ndarray, shape (n*n, 4)
    dgain_dp, dgain_dtheta : ndarray, shapes (n, n*n), (n, 4)
    dpost_dp, dpost_dtheta : ndarray, shapes (n*n, n*n), (n*n, 4)
    """

    gain: np.ndarray
    p_post: np.ndarray
    innovation_variance: float
    dcycle_dp: np.ndarray
    dcycle_dtheta: np.ndarray
    dgain_dp: np.ndarray
    dgain_dtheta: np.ndarray
    dpost_dp: np.ndarray
    dpost_dtheta: np.ndarray


@lru_cache(maxsize=None)
def _partials_function(model: str) -> ca.Function:
    f = symbolic_filter(model)
    n = f.n
    P, theta = ca.SX.sym("P", n, n), ca.SX.sym("theta", 4)
    r, q, qb, dt = (theta[i] for i in range(4))
    cycle = ca.vec(f.riccati(P, r, q, qb, dt))
    _, p_post, gain, _, s = f.update(ca.SX.zeros(n), P, 0, r)
    post = ca.vec(p_post)
    return ca.Function("ikf_cycle_partials", [P, theta],
                       [gain, p_post, s, ca.jacobian(cycle, P), ca.jacobian(cycle, theta),
                        ca.jacobian(gain, P), ca.jacobian(gain, theta), ca.jacobian(post, P),
                        ca.jacobian(post, theta)])


def cycle_partials(model: str, p_prior, theta) -> CyclePartials:
    """CasADi's partial derivatives of the covariance cycle and the update at ``p_prior``.

    These are what the implicit function theorem needs to differentiate the steady state
    (:mod:`ikf.estimation.steady_state` does that with a discrete Lyapunov solve): the
    fixed point :math:`P = \\mathcal{R}(P, \\theta)` gives :math:`dP = \\bar A\\, dP\\,
    \\bar A^T + \\partial_\\theta \\mathcal{R}\\, d\\theta`.

    Parameters
    ----------
    model : {"random-walk", "drift"}
    p_prior : array_like, shape (n, n)
    theta : sequence of 4 floats
        ``(r, q, q_bias, dt)``.
    """
    n = n_states(model)
    out = [np.asarray(v, dtype=float) for v in _partials_function(model)(
        np.asarray(p_prior, dtype=float).reshape(n, n), np.asarray(theta, dtype=float))]
    gain, p_post, s, dc_dp, dc_dth, dk_dp, dk_dth, dpo_dp, dpo_dth = out
    return CyclePartials(gain.reshape(n), p_post.reshape(n, n), float(s.ravel()[0]), dc_dp.reshape(n * n, n * n),
                         dc_dth.reshape(n * n, 4), dk_dp.reshape(n, n * n), dk_dth.reshape(n, 4),
                         dpo_dp.reshape(n * n, n * n), dpo_dth.reshape(n * n, 4))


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
